"""The number format training steps compute in: the one place that decision is made.

`--precision fp32|bf16|fp16|auto` is resolved by `dad_ros.model.precision.resolve_precision`,
the rule `embed`, `eval`, `depth` and the node use: auto is bf16 on CPUs with AVX-512 BF16 or
AMX and on GPUs with bf16, else fp32; fp16 only where the device has fast fp16. In a reduced
precision:

* the forward passes run under autocast;
* bf16: the ViT's frozen matrix weights (every frozen Linear and Conv2d of the backbone) are
  kept in bf16, so autocast does not cast them again on every call (issue 11 measured that
  re-cast at 25% of a bf16 forward); norms, LayerScale, the position table and alpha stay fp32;
* the trainable parameters, their gradients and AdamW's state stay fp32 (the optimiser never
  sees a bf16 parameter);
* all of SALAD (heads, optimal transport, normalisations) runs in fp32 on the ViT's widened
  outputs (`Salad.forward`; its heads in bf16 moved the demo model's descriptors 60x more than
  the bf16 ViT did), and so do the losses;
* bf16: the teacher cache holds bf16 descriptors (half the memory of fp32);
* fp16 (GPUs, and CPUs with AMX-FP16): the weights stay fp32 under autocast, with a loss
  scaler on that device.

fp32 is exactly today's arithmetic: no autocast, nothing cast.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

if TYPE_CHECKING:
    from dad_ros.model.dad import DadModel

#: What `--precision` resolves to, by name: the autocast dtype (None: plain float32).
_AUTOCAST = {'fp32': None, 'bf16': torch.bfloat16, 'fp16': torch.float16}
#: Modules whose frozen weights a bf16 run stores in bf16: the matrix products.
REDUCED_MODULES = (nn.Linear, nn.Conv2d)


@dataclass(frozen=True)
class StepPrecision:
    """How a run's forward passes compute, resolved for its device.

    Attributes:
        device_type: 'cpu' or 'cuda'.
        name: 'fp32', 'bf16' or 'fp16' (never 'auto').
        reason: Why (the resolver's words, e.g. 'auto chose bf16: CPU reports amx_bf16').

    """

    device_type: str
    name: str = 'fp32'
    reason: str = 'fp32 was asked for'

    @property
    def dtype(self) -> torch.dtype | None:
        """Autocast dtype of the forward passes (None: plain float32)."""
        return _AUTOCAST[self.name]

    def autocast(self) -> contextlib.AbstractContextManager[object]:
        """The context every forward pass of the run (steps, caches, mining) runs in."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def grad_scaler(self) -> torch.amp.GradScaler:
        """A loss scaler, active only for float16 (bf16 has float32's range)."""
        return torch.amp.GradScaler(self.device_type, enabled=self.name == 'fp16')

    @property
    def storage_dtype(self) -> torch.dtype:
        """The cached descriptors' dtype: bf16 in a bf16 run, else float32."""
        return torch.bfloat16 if self.name == 'bf16' else torch.float32

    def reduce_frozen(self, model: DadModel) -> int:
        """Store the ViT's frozen matrix weights in bf16 (bf16 runs only); returns how many.

        Call after the mode has set `requires_grad`: a trainable parameter is never touched.
        SALAD's aggregator keeps fp32 weights: it runs in fp32 under autocast
        (`dad_ros.model.salad.Salad.forward`). The model cannot run outside `autocast()`
        afterwards.
        """
        if self.name != 'bf16':
            return 0
        count = 0
        for module in model.backbone.modules():
            if not isinstance(module, REDUCED_MODULES):
                continue
            for param in module.parameters(recurse=False):
                if not param.requires_grad and param.dtype == torch.float32:
                    param.data = param.data.to(torch.bfloat16)
                    count += 1
        return count


def resolve_step_precision(name: str, device: torch.device) -> StepPrecision:
    """Turn `--precision` (fp32, bf16, fp16, auto) and the device into the steps' precision.

    Raises:
        ConfigError: an unknown name, or fp16 on a device without fast fp16.

    """
    from dad_ros.model.precision import resolve_precision

    choice = resolve_precision(name, device)
    return StepPrecision(device.type, choice.name, choice.reason)


def to_storage(z: Tensor, precision: StepPrecision
               ) -> NDArray[np.float32] | NDArray[np.int16]:
    """Descriptors as the cache keeps them: float32, or bf16 bit patterns (int16) in bf16."""
    z = z.detach().cpu().to(precision.storage_dtype)
    return (z.view(torch.int16) if z.dtype == torch.bfloat16 else z).numpy()


def from_storage(stored: NDArray[np.float32] | NDArray[np.int16], precision: StepPrecision
                 ) -> Tensor:
    """The cache's array as a tensor of `precision.storage_dtype` (no copy).

    Raises:
        ValueError: the array is not what `to_storage` writes for this precision.

    """
    want = np.int16 if precision.storage_dtype == torch.bfloat16 else np.float32
    if stored.dtype != want:
        msg = f'cached descriptors are {stored.dtype}, expected {np.dtype(want)}'
        raise ValueError(msg)
    tensor = torch.from_numpy(np.ascontiguousarray(stored))
    return tensor.view(torch.bfloat16) if want == np.int16 else tensor
