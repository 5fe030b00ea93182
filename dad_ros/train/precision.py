"""The number format training steps compute in: the one place that decision is made.

Today `--amp` picks an autocast dtype for the forward pass on CUDA (CPU always runs float32, so
CPU runs stay bit-reproducible). A package-wide `--precision fp32|bf16|auto` (bf16 weights for
the frozen parts, a bf16 teacher cache) replaces it here: `resolve_step_precision` is what the
trainer asks, `StepPrecision` is what the steps use.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class StepPrecision:
    """Autocast dtype of the training forward pass (None: plain float32)."""

    device_type: str
    dtype: torch.dtype | None = None

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        """The context a training forward pass runs in."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def grad_scaler(self) -> torch.amp.GradScaler:
        """A loss scaler, active only for float16 (bf16 has float32's range)."""
        return torch.amp.GradScaler('cuda', enabled=self.dtype == torch.float16)


def resolve_step_precision(amp: str, device: torch.device) -> StepPrecision:
    """Turn `--amp` (auto, bf16, fp16, off) and the device into the steps' precision.

    'auto' is bf16 where the GPU supports it, else fp16; a CPU always gets float32.
    """
    if device.type != 'cuda' or amp == 'off':
        return StepPrecision(device.type)
    if amp == 'auto':
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    else:
        dtype = torch.bfloat16 if amp == 'bf16' else torch.float16
    return StepPrecision(device.type, dtype)
