"""Torch device selection shared by the estimator and the trainer."""
from __future__ import annotations

import torch


class DeviceError(ValueError):
    """A device that cannot be used here (e.g. cuda without a GPU)."""


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; 'cpu', 'cuda', 'cuda:N' checked."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(f"device '{name}' requested but CUDA is not available")
    try:
        return torch.device(name)
    except RuntimeError:
        raise DeviceError(f"unknown device '{name}' (use auto, cpu, cuda or cuda:N)") from None
