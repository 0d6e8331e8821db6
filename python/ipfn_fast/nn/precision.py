"""Which floating-point precision the network runs in: float32, or bfloat16 where the
hardware computes it natively (AMX / AVX512-BF16 CPUs, tensor-core GPUs)."""

from __future__ import annotations

import functools
from pathlib import Path

import torch

__all__ = ["PRECISIONS", "bf16_supported", "resolve_precision"]

PRECISIONS = ("auto", "float32", "bfloat16")


@functools.lru_cache(maxsize=8)
def _cpu_has_native_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def bf16_supported(device: torch.device | str) -> bool:
    """True where bf16 matmuls run natively: a CPU with AMX-BF16 or AVX512-BF16 (read from
    /proc/cpuinfo; elsewhere oneDNN emulates bf16, slower than float32), or a CUDA GPU that
    reports bf16 support."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return device.type == "cpu" and _cpu_has_native_bf16()


def resolve_precision(precision: str, device: torch.device | str) -> torch.dtype:
    """``"auto"`` / ``"float32"`` / ``"bfloat16"`` -> the dtype to run the network in.

    "auto" is bfloat16 exactly where :func:`bf16_supported` says the hardware has it.

    Raises:
        ValueError: an unknown name.
    """
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto":
        return torch.bfloat16 if bf16_supported(device) else torch.float32
    raise ValueError(f"precision must be 'auto', 'float32' or 'bfloat16', got {precision!r}")
