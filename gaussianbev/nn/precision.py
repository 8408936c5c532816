"""Mixed precision for training (`gbev train --autocast`): which parts run in bfloat16 / float16 and which
must stay float32. (The runtime's `--precision` is another thing: which exported model runs, float32 or int8.)

Under `autocast(mode, device)` torch runs convolutions and matmuls (the image backbone, neck,
gaussian heads and BeV backbone: nearly all the FLOPs) in the low precision; on this CPU bfloat16
uses the AMX / AVX-512-BF16 units. Kept in float32, each with `float32_region()`:
- decoding the gaussians (eqs. 1-6): 1/d - 1 near d = 1 and quaternion products lose metres in
  bfloat16's 8-bit mantissa;
- the rasterizer (projection, binning, front-to-back compositing and its hand-written backward):
  transmittance is a running product of up to hundreds of (1 - alpha) factors;
- the losses and the uncertainty weights (exp(-w) of small differences), and the optimizer state.
BatchNorm keeps float32 weights and running statistics under autocast (its parameters are never
cast). float16 (CUDA only) also needs a gradient scaler; bfloat16 has float32's exponent range.
"""

from __future__ import annotations

import contextlib

import torch

from ..runtime import cpu_features
from ..runtime.errors import UserError

AUTOCAST_MODES = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def native_bf16(device: str) -> bool:
    """Whether bfloat16 runs natively here: a CUDA GPU that supports it, or a CPU with AVX-512-BF16 /
    AMX (elsewhere oneDNN emulates it, slower than float32)."""
    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return cpu_features.native_bf16()


def check_autocast(mode: str, device: str) -> str:
    """The autocast mode a run uses: `auto` is bf16 where it is native (quality measured equal to fp32 at
    equal steps, docs/training.md), else fp32."""
    if mode not in AUTOCAST_MODES:
        raise UserError(f"--autocast must be one of {', '.join(AUTOCAST_MODES)}, got {mode!r}")
    if mode == "fp16" and not device.startswith("cuda"):
        raise UserError("--autocast fp16 needs a CUDA device (on CPU use bf16)")
    if mode == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return mode


def autocast(mode: str, device: str):
    """The autocast context of a training forward (a no-op for fp32)."""
    if mode == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=_DTYPES[mode])


def float32_region(*tensors: torch.Tensor):
    """(context with autocast off, the tensors cast to float32): for code that must stay float32."""
    device_type = tensors[0].device.type if tensors else "cpu"
    ctx = torch.autocast(device_type=device_type, enabled=False) if torch.is_autocast_enabled(device_type) \
        else contextlib.nullcontext()
    return ctx, tuple(t.float() if t is not None and t.is_floating_point() else t for t in tensors)


def grad_scaler(mode: str, device: str):
    """A GradScaler for fp16 on CUDA, else None (bf16 and fp32 need no loss scaling)."""
    if mode == "fp16":
        return torch.amp.GradScaler(torch.device(device).type)
    return None
