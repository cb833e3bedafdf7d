"""Torch device and thread settings: one validation of device names (config, node,
estimator, trainer), the one place that sets torch's thread count (for the entry points at
start-up and for the node's inference thread per message), and the description of this
machine's CPU that every benchmark and evaluation report carries."""
from __future__ import annotations

import platform

import torch


class DeviceError(ValueError):
    """A device that cannot be used here (e.g. cuda without a GPU)."""


DEVICE_NAMES = "auto, cpu, cuda or cuda:N"


def check_device_name(name: str) -> None:
    """Raise DeviceError unless name is auto, cpu, cuda or cuda:N (no hardware check)."""
    name = str(name)
    if name in ("auto", "cpu", "cuda"):
        return
    if name.startswith("cuda:") and name[5:].isdigit():
        return
    raise DeviceError(f"unknown device '{name}' (use {DEVICE_NAMES})")


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; 'cpu', 'cuda', 'cuda:N' checked."""
    check_device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(f"device '{name}' requested but CUDA is not available")
    device = torch.device(name)
    if device.type == "cuda" and device.index is not None and \
            device.index >= torch.cuda.device_count():
        raise DeviceError(f"device '{name}' requested but only {torch.cuda.device_count()} "
                          "CUDA device(s) are present")
    return device


# torch's own default intra-op thread count (one per physical core, or OMP_NUM_THREADS),
# read before any entry point changes it: what a thread count of 0 stands for.
_TORCH_DEFAULT_THREADS = torch.get_num_threads()


def use_torch_threads(threads: int) -> int:
    """The calling thread's torch intra-op thread count becomes threads (0 = torch's default:
    one per physical core, or OMP_NUM_THREADS), only where it differs; -> the count now in
    use. Called by process entry points (node, CLIs, benchmark) at start-up, which also sets
    the count a new thread starts with, never by library objects. With torch's OpenMP backend
    the team of a parallel op is the calling thread's setting, so the thread that runs the ops
    calls this (the node's inference thread, per message)."""
    wanted = int(threads) if threads > 0 else _TORCH_DEFAULT_THREADS
    if torch.get_num_threads() != wanted:
        torch.set_num_threads(wanted)
    return wanted


# cpuinfo flags that decide which kernels run (precision.py; docs/PERFORMANCE.md).
_ISA_FLAGS = (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("avx512_bf16", "AVX-512 BF16"),
              ("amx_bf16", "AMX"))


def _cpuinfo() -> dict:
    """The first processor's fields of /proc/cpuinfo ({} where there is none)."""
    try:
        text = open("/proc/cpuinfo", encoding="utf-8", errors="replace").read()
    except OSError:
        return {}
    out = {}
    for line in text.split("\n\n", 1)[0].splitlines():
        key, sep, value = line.partition(":")
        if sep:
            out[key.strip()] = value.strip()
    return out


def cpu_description() -> dict:
    """{'cpu_model': e.g. 'AMD EPYC', 'cpu_isa': e.g. 'AVX2' or 'AVX2, AVX-512, AVX-512 BF16,
    AMX'}: what every figure names its machine by."""
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    return {"cpu_model": info.get("model name") or platform.processor() or platform.machine(),
            "cpu_isa": ", ".join(name for flag, name in _ISA_FLAGS if flag in flags) or "unknown"}
