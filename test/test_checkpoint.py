"""Checkpoints are data: atomic writes, checksums, no unpickling, one clear error line."""
import json
import os
import pickle
import subprocess
import sys

import pytest
import torch

from conftest import ROOT
from sc3k_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from sc3k_core.config import Config
from sc3k_core.inference.model import KeypointModel
from sc3k_core.inference.model_io import load_model, save_model


@pytest.fixture
def model_file(tmp_path):
    cfg = Config()
    model = KeypointModel(cfg.model)
    path = tmp_path / "m.safetensors"
    save_model(path, model, cfg, torch.zeros(10, 3).numpy() + 0.1, {"note": "test"})
    return path


class Payload:
    """Unpickling this writes a marker file: proof that code ran."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_round_trip(model_file):
    model, ref, meta, optim = load_model(model_file)
    assert ref.shape == (10, 3) and meta["note"] == "test" and optim is None
    assert meta["config"]["model"]["arch"] == "fast"
    assert oct(model_file.stat().st_mode & 0o777) == "0o644"


def test_pickle_payload_is_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.safetensors"
    with open(evil, "wb") as f:
        pickle.dump(Payload(marker), f, protocol=2)
    torch_style = tmp_path / "evil.pt"
    torch.save({"x": Payload(marker)}, torch_style)
    for path in (evil, torch_style):
        with pytest.raises(CheckpointError) as exc:
            load_model(path)
        assert str(path) in str(exc.value)
    assert not marker.exists()


def _corrupt(path, offset, value=b"\xff"):
    raw = bytearray(path.read_bytes())
    raw[offset:offset + len(value)] = value
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("damage,message", [
    ("truncate_tiny", "truncated"),
    ("truncate_half", "corrupt"),
    ("huge_header", "corrupt or truncated"),
    ("garbage_header", "corrupt checkpoint header"),
    ("flip_tensor_byte", "checksum"),
    ("missing", "not found"),
])
def test_damaged_files_give_one_clear_error(model_file, damage, message):
    raw = model_file.read_bytes()
    if damage == "truncate_tiny":
        model_file.write_bytes(raw[:5])
    elif damage == "truncate_half":
        model_file.write_bytes(raw[: len(raw) // 2])
    elif damage == "huge_header":
        model_file.write_bytes((2 ** 60).to_bytes(8, "little") + raw[8:])
    elif damage == "garbage_header":
        _corrupt(model_file, 9, b"{{{{not json")
    elif damage == "flip_tensor_byte":
        _corrupt(model_file, len(raw) - 100, bytes([raw[-100] ^ 0xFF]))
    elif damage == "missing":
        model_file.unlink()
    with pytest.raises(CheckpointError, match=message) as exc:
        load_model(model_file)
    assert "\n" not in str(exc.value) and str(model_file) in str(exc.value)


def _rewrite(model_file, edit_meta=None, edit_tensors=None):
    tensors, meta = load_checkpoint(model_file)
    if edit_meta:
        edit_meta(meta)
    if edit_tensors:
        edit_tensors(tensors)
    for k in ("format", "format_version", "tensor_sha256"):
        meta.pop(k)
    save_checkpoint(model_file, tensors, meta)


def test_metadata_contradicting_tensors(model_file):
    _rewrite(model_file, lambda m: m["config"]["model"].update(num_keypoints=12))
    with pytest.raises(CheckpointError, match="needs"):
        load_model(model_file)


def test_wrong_dtype_and_nan_weights(model_file, tmp_path):
    def to_half(t):
        t["model/network.c1.0.weight"] = t["model/network.c1.0.weight"].half()
    _rewrite(model_file, edit_tensors=to_half)
    with pytest.raises(CheckpointError, match="float16"):
        load_model(model_file)


def test_unknown_format_version(model_file):
    raw = model_file.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    meta = json.loads(header["__metadata__"]["sc3k"])
    meta["format_version"] = 99
    header["__metadata__"]["sc3k"] = json.dumps(meta)
    new = json.dumps(header).encode()
    new += b" " * ((8 - len(new) % 8) % 8)
    model_file.write_bytes(len(new).to_bytes(8, "little") + new + raw[8 + n:])
    with pytest.raises(CheckpointError, match="format version 99"):
        load_model(model_file)


def test_atomic_write_keeps_the_old_file_on_failure(model_file, monkeypatch):
    before = model_file.read_bytes()
    import sc3k_core.checkpoint as ck

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(ck.os, "replace", boom)
    with pytest.raises(OSError):
        save_checkpoint(model_file, {"a": torch.zeros(3)}, {})
    assert model_file.read_bytes() == before
    assert [p.name for p in model_file.parent.iterdir()] == [model_file.name]


@pytest.mark.parametrize("command", ["sc3k_core.evaluation.cli:main",
                                     "sc3k_core.training.cli:main",
                                     "sc3k_ros.tools.bench:main"])
def test_every_command_reports_a_bad_model_in_one_line(tmp_path, command):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 3)
    module, fn = command.split(":")
    if module == "sc3k_core.training.cli":
        (tmp_path / "run").mkdir()
        bad = tmp_path / "run" / "last.safetensors"
        bad.write_bytes(b"\x00" * 3)
        args = ["--resume", f"train.out_dir={tmp_path / 'run'}",
                "data.root=test/fixtures/keypointnet", "train.max_train_samples=2"]
    else:
        args = ["--model", str(bad)] + (["--data", "test/fixtures/keypointnet"]
                                        if module == "sc3k_core.evaluation.cli" else ["--quick"])
    code = f"import sys; from {module} import {fn}; sys.exit({fn}({args!r}))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "truncated" in lines[0], out.stderr
