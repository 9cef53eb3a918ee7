"""Which device and which floating-point precision the network runs on (one rule for train, infer and eval).

``"auto"`` is bf16 autocast where the hardware has bf16 -- CUDA devices that support it, and CPUs whose oneDNN
has native bf16 kernels (AVX512-BF16 / AMX) -- else float32. Elsewhere bf16 would be emulated and slower.
Losses, warps and SSIM always stay float32 (autocast is off around them).
"""
from __future__ import annotations

import os

import torch

from pipeline.errors import SiamdepthError

PRECISIONS = ("auto", "bf16", "fp32")


def pick_device(device: str | torch.device | None = None) -> torch.device:
    """``device`` if given, else CUDA (``cuda:$LOCAL_RANK`` under torchrun) when available, else CPU."""
    if device is not None:
        return torch.device(device)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
    return torch.device("cpu")


def cpu_has_bf16() -> bool:
    """True when this CPU has native bf16 arithmetic (AVX512-BF16 or AMX); else oneDNN would emulate bf16.
    (``torch.ops.mkldnn._is_mkldnn_bf16_supported()`` is not this test: it is true on any AVX512 CPU.)"""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):  # pragma: no cover - older torch builds
        return False


def pick_precision(device: torch.device, precision: str = "auto") -> str:
    """``"bf16"`` or ``"fp32"`` for ``precision`` in ``PRECISIONS`` on ``device`` (see the module doc).
    Measured on this project's 2-core CPU (AMX): inference 2.7-3.9x faster than fp32 at width 1.0."""
    if precision not in PRECISIONS:
        raise SiamdepthError(f"unknown precision '{precision}' (one of {', '.join(PRECISIONS)})")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and cpu_has_bf16() else "fp32"


__all__ = ["PRECISIONS", "cpu_has_bf16", "pick_device", "pick_precision"]
