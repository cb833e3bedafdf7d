"""Checkpoints are data, never code: safetensors tensors + one JSON metadata entry.

Loading never unpickles. Writes are atomic (temporary file, fsync, rename). A SHA-256 of the
tensor bytes in the metadata detects tampering. Every problem is one CheckpointError whose
message names the file and what is wrong.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
import tempfile

import numpy as np

from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
import torch


FORMAT = "sc3k-checkpoint"
FORMAT_VERSION = 1
META_KEY = "sc3k"
MAX_HEADER_BYTES = 16 * 1024 * 1024


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; str() is one line naming the file and the problem."""


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(name.encode())
        h.update(str(t.dtype).encode() + str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write payload to path so that path is either the old file or the complete new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp's 0600 would make shipped models unreadable to others
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_npz(path: Path, **arrays) -> None:
    """numpy's npz of the arrays, written by atomic_write_bytes (a run's side files: the
    cross-fit's turns, the relabel's frames)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


FORMAT_KEYS = ("format", "format_version", "tensor_sha256")  # what save_checkpoint writes


def content_meta(meta: dict) -> dict:
    """A checkpoint's metadata without the keys save_checkpoint writes anew: a copy to edit and
    save again."""
    return {k: v for k, v in meta.items() if k not in FORMAT_KEYS}


def save_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    meta = dict(meta, format=FORMAT, format_version=FORMAT_VERSION,
                tensor_sha256=_digest(tensors))
    payload = st_save(tensors, metadata={META_KEY: json.dumps(meta)})
    atomic_write_bytes(Path(path), payload)


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """-> (tensors, metadata). Raises CheckpointError."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint not found")
    raw = p.read_bytes()
    if len(raw) < 8:
        raise CheckpointError(f"{p}: truncated checkpoint ({len(raw)} bytes)")
    header_len = int.from_bytes(raw[:8], "little")
    if header_len > MAX_HEADER_BYTES or 8 + header_len > len(raw):
        if raw[:2] == b"\x80\x02" or raw[:2] in (b"PK", b"\x80\x04", b"\x80\x05"):
            raise CheckpointError(f"{p}: looks like a pickle / torch.save file; refusing to load "
                                  "it (pickles can run code); use an sc3k safetensors checkpoint")
        raise CheckpointError(f"{p}: corrupt or truncated checkpoint (header claims "
                              f"{header_len} bytes, file has {len(raw)})")
    try:
        header = json.loads(raw[8:8 + header_len])
        meta = json.loads(header.get("__metadata__", {}).get(META_KEY, "null"))
    except (ValueError, AttributeError, TypeError):
        raise CheckpointError(f"{p}: corrupt checkpoint header") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not an sc3k checkpoint (no sc3k metadata)")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{p}: unsupported checkpoint format version "
                              f"{meta.get('format_version')!r} (this build reads "
                              f"{FORMAT_VERSION})")
    try:
        tensors = st_load(raw)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{p}: corrupt tensor data: {str(exc).splitlines()[0]}") from None
    if _digest(tensors) != meta.get("tensor_sha256"):
        raise CheckpointError(f"{p}: tensor data does not match its checksum (modified or "
                              "corrupted file)")
    return tensors, meta
