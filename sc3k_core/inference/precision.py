"""Matmul precision: what a caller asks for and what this machine can run natively.

bfloat16 pays only where the hardware has it: a CPU with AMX or AVX-512 BF16 (oneDNN's
bfloat16 kernels), or a CUDA device with bfloat16 support. Elsewhere oneDNN has no bfloat16
inner-product primitive at all (AVX2-only CPUs: the fused linear + ReLU op fails to build its
primitive), and plain bfloat16 GEMMs are emulated and about 10x slower than float32. So the
decision is made from capability, not from the existence of an op: `resolve_precision` maps a
requested precision to the one that runs, with the reason when they differ, and every caller
(estimator, node, evaluation, benchmark) reports that reason once.

Setting the environment variable SC3K_NATIVE_BF16=0 turns the check off (bfloat16 never
native): the fallback branch, testable on any machine.
"""
from __future__ import annotations

import functools
import os
from typing import NamedTuple

import torch


# Matmul precision name -> the autocast dtype of the MLPs (None: full float32).
PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}
DISABLE_ENV = "SC3K_NATIVE_BF16"


class PrecisionChoice(NamedTuple):
    requested: str  # a PRECISIONS name
    effective: str  # what runs: requested, or float32 where bfloat16 is not native
    reason: str  # why effective differs from requested; "" when they agree

    @property
    def dtype(self) -> torch.dtype | None:
        return PRECISIONS[self.effective]

    @property
    def fell_back(self) -> bool:
        return self.effective != self.requested

    def message(self) -> str:
        """One line for a log or a report: '' when the requested precision runs."""
        if not self.fell_back:
            return ""
        return (f"precision {self.requested} requested, running {self.effective}: "
                f"{self.reason}")


def _disabled() -> bool:
    return os.environ.get(DISABLE_ENV, "").strip().lower() in ("0", "false", "off", "no")


@functools.lru_cache(maxsize=None)
def _cpu_bfloat16() -> tuple[bool, str]:
    """(native, reason if not) for this process's CPU: hardware bfloat16 (AMX tiles or
    AVX-512 BF16, as cpuinfo reports them) and oneDNN able to build a bfloat16 inner-product
    primitive with the ISA it was allowed (ONEDNN_MAX_CPU_ISA can restrict it)."""
    amx = getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
    avx512_bf16 = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)()
    if not (amx or avx512_bf16):
        capability = torch.backends.cpu.get_cpu_capability()
        return False, (f"this CPU has no native bfloat16 (no AMX, no AVX-512 BF16; torch CPU "
                       f"capability {capability})")
    if not torch.backends.mkldnn.is_available():
        return False, "this torch build has no oneDNN (mkldnn)"
    try:  # the op the fused path runs: a real primitive, or the error oneDNN gives
        x = torch.ones(4, 8, dtype=torch.bfloat16)
        w = torch.ones(8, 8, dtype=torch.bfloat16)
        with torch.inference_mode():
            torch.ops.mkldnn._linear_pointwise(x, w, None, "relu", [], "")
    except (RuntimeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return False, f"oneDNN cannot run bfloat16 here ({first})"
    return True, ""


def bfloat16_support(device: torch.device | str = "cpu") -> tuple[bool, str]:
    """(native, reason if not): whether bfloat16 matmuls run natively on `device`."""
    device = torch.device(device)
    if _disabled():
        return False, f"the native bfloat16 check is turned off ({DISABLE_ENV}=0)"
    if device.type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return True, ""
        return False, f"CUDA device {device} has no bfloat16 support"
    if device.type == "cpu":
        return _cpu_bfloat16()
    return False, f"no bfloat16 path for device type {device.type}"


def resolve_precision(requested: str, device: torch.device | str = "cpu") -> PrecisionChoice:
    """The precision that runs for a requested one (a PRECISIONS name, already validated)."""
    if requested != "bfloat16":
        return PrecisionChoice(requested, requested, "")
    native, reason = bfloat16_support(device)
    if native:
        return PrecisionChoice(requested, requested, "")
    return PrecisionChoice(requested, "float32", reason)


def fused_bfloat16_available() -> bool:
    """Whether network.linear may use oneDNN's fused bfloat16 linear + ReLU on the CPU."""
    return bfloat16_support("cpu")[0]
