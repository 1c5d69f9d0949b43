"""Mixed precision: which autocast dtype a device runs natively, and the context + scaler for it.

`train.precision` is `auto | fp32 | bf16 | fp16`:
- `auto`: bf16 where the device has native bf16 matrix units (CPU: AVX512-BF16 or AMX; CUDA:
  compute capability >= 8.0, Ampere and later), else fp16 on older CUDA GPUs, else fp32.
- `bf16`: autocast to bfloat16 (no loss scaling: bf16 has fp32's exponent range).
- `fp16`: autocast to float16 with a `torch.amp.GradScaler` (dynamic loss scaling).
- `fp32`: no autocast.
Under autocast the weights, the optimizer state, the losses' reductions and the splat's
scatter stay float32 (torch's autocast op lists); only matmuls and convolutions run in the
lower precision. The VLP losses normalise and take logits in float32 (`vlp/core/losses.py`).
"""
from __future__ import annotations

import contextlib

import torch

from vlp.core.errors import VLPError
from vlp.model.config import PRECISIONS

# the concrete precisions (train.precision's values but `auto`: vlp.model.config.PRECISIONS) -> autocast dtype
DTYPES = {name: getattr(torch, dtype) if dtype else None for name, dtype in PRECISIONS.items() if name != "auto"}


def native_bf16(device: torch.device | str) -> bool:
    """True when `device` has hardware bf16 matmul (so bf16 autocast is faster, not emulated)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return False
        major, _ = torch.cuda.get_device_capability(dev)
        return major >= 8  # Ampere and later have bf16 tensor cores (torch's is_bf16_supported may say yes by emulation)
    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None and fn():
            return True
    return False


def resolve(precision: str, device: torch.device | str) -> str:
    """`auto` -> the concrete precision for `device`; explicit choices are checked."""
    dev = torch.device(device)
    if precision == "auto":
        if native_bf16(dev):
            return "bf16"
        return "fp16" if dev.type == "cuda" else "fp32"
    if precision not in DTYPES:
        raise VLPError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    return precision


def autocast(precision: str, device: torch.device | str):
    """The autocast context for a resolved precision (a no-op for fp32)."""
    dtype = DTYPES[precision]
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def grad_scaler(precision: str, device: torch.device | str):
    """A GradScaler for fp16 (enabled), else a disabled one (its calls are pass-throughs)."""
    return torch.amp.GradScaler(torch.device(device).type, enabled=precision == "fp16")
