"""Depth Anything V2: the package's DINOv2 ViT (shared with SALAD) plus the DPT head.

`DepthAnythingV2(...).state_dict()` is the authors' flat layout (`pretrained.*` for the ViT,
`depth_head.*` for the head), so a model saved from here loads in their code and vice versa.
Relative and metric models have the same parameters; they differ in the output activation
(ReLU: affine-invariant inverse depth; sigmoid times `max_depth`: metres), which no file
records, so `kind` and `max_depth` are always given by the caller.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dad_ros.depth.config import Dav2Config, resolve_config
from dad_ros.depth.dpt import DPTHead
from dad_ros.depth.names import KINDS
from dad_ros.errors import ConfigError
from dad_ros.model.vit import DinoVisionTransformer


def check_kind(kind: str, max_depth: float | None) -> float | None:
    """Validate a (kind, max_depth) pair; returns max_depth as a float (None for relative).

    Raises:
        ConfigError: an unknown kind, a metric model without a positive finite max_depth, or
            a relative model given one (it would be silently ignored).

    """
    if kind not in KINDS:
        msg = f'depth kind must be one of {", ".join(KINDS)}, got {kind!r}'
        raise ConfigError(msg)
    if kind == 'relative':
        if max_depth is not None:
            msg = ('a maximum depth applies to metric models only; relative models output '
                   'inverse depth without a scale')
            raise ConfigError(msg)
        return None
    if max_depth is None or not math.isfinite(max_depth) or max_depth <= 0:
        msg = f'a metric model needs a positive maximum depth in metres, got {max_depth}'
        raise ConfigError(msg)
    return float(max_depth)


class DepthAnythingV2(nn.Module):
    """Monocular depth network.

    Args:
        config: The architecture (see `dad_ros.depth.config.ENCODERS`).
        kind: 'relative' (ReLU output) or 'metric' (sigmoid x max_depth, metres).
        max_depth: Metric models only: the top of the output range in metres.

    """

    def __init__(self, config: Dav2Config, kind: str = 'relative',
                 max_depth: float | None = None) -> None:
        super().__init__()
        self.config = config
        self.max_depth = check_kind(kind, max_depth)
        self.kind = kind
        self.pretrained = DinoVisionTransformer(config.vit)
        self.depth_head = DPTHead(config)

    @property
    def patch_size(self) -> int:
        """Pixels per patch side (14): network input sides must be multiples of it."""
        return self.config.vit.patch_size

    def forward(self, x: Tensor) -> Tensor:
        """Depth at the network input's resolution.

        Args:
            x: [B, 3, H, W] ImageNet-normalised RGB, H and W multiples of 14.

        Returns:
            [B, H, W]: inverse depth (relative, >= 0) or metres in (0, max_depth) (metric).

        """
        grid = self.pretrained.grid_size(*x.shape[-2:])
        tokens = self.pretrained.intermediate_layers(x, self.config.layers)
        out = self.depth_head(tokens, grid)
        if self.max_depth is None:
            out = F.relu(out)
        else:
            out = torch.sigmoid(out) * self.max_depth
        return out.squeeze(1)


def build_dav2(name_or_config: str | Dav2Config, kind: str = 'relative',
               max_depth: float | None = None, seed: int | None = None) -> DepthAnythingV2:
    """A randomly initialised model in eval mode (for tests, benchmarks and shape checks).

    The ViT gets DINOv2's initialisation, the head PyTorch's defaults. A seed makes the
    weights reproducible without touching the global RNG; `with torch.device('meta'):` gives
    a weightless model.
    """
    config = resolve_config(name_or_config)
    if seed is None:
        model = DepthAnythingV2(config, kind, max_depth)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = DepthAnythingV2(config, kind, max_depth)
    return model.eval()


def random_state(name_or_config: str | Dav2Config, seed: int = 0,
                 half_exact: bool = False) -> dict[str, Tensor]:
    """Seeded random weights in the released key layout, scaled so every layer stays active.

    For tests, benchmarks and parity checks: with DINOv2's own initialisation and PyTorch's
    defaults, most relative outputs sit at the ReLU's zero, which would hide errors. Weights
    are normal with std 1/sqrt(fan-in), norms 1 + 0.1 N, biases 0.1 N, LayerScale in
    [0.05, 0.5], position embedding 0.5 N, and the output bias 1 + 0.1 N (so most relative
    outputs are positive). With `half_exact` every value is rounded to float16 (still
    returned as float32) so the weights can be stored at half the size and reproduced
    exactly.
    """
    config = resolve_config(name_or_config)
    # The shapes come from a model on the meta device: no memory, no initialisation (a real
    # vitl would allocate and initialise 335M parameters just to be thrown away).
    with torch.random.fork_rng(devices=[]), torch.device('meta'):
        shapes = {k: v.shape for k, v in DepthAnythingV2(config).state_dict().items()}
    gen = torch.Generator().manual_seed(seed)
    state: dict[str, Tensor] = {}
    for key, shape in shapes.items():
        noise = torch.randn(shape, generator=gen)
        leaf = key.rsplit('.', 1)[-1]
        if key.endswith('pos_embed'):
            value = 0.5 * noise
        elif key.endswith(('cls_token', 'mask_token')):
            value = noise
        elif leaf == 'gamma':
            value = 0.05 + 0.45 * torch.rand(shape, generator=gen)
        elif key == 'depth_head.scratch.output_conv2.2.bias':
            value = 1.0 + 0.1 * noise  # most relative outputs above the ReLU's zero
        elif leaf == 'bias':
            value = 0.1 * noise
        elif len(shape) == 1:  # LayerNorm weights
            value = 1.0 + 0.1 * noise
        else:
            fan_in = max(1, math.prod(shape[1:]))
            value = noise / math.sqrt(fan_in)
        state[key] = value.half().float() if half_exact else value
    return state
