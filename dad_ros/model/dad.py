"""Depth-Aware Distillation model: a frozen SALAD teacher and its depth-augmented student.

teacher:  z_t = G(F_v(I))
student:  z_s = G(F_v(I) + alpha * F_d(D))
Depth tokens F_d(D), scaled by the learnable scalar alpha, are added to the RGB patch tokens
before the CLS token, position embedding and blocks; everything else is shared.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dad_ros.errors import ModelConfigError
from dad_ros.model.config import ModelConfig
from dad_ros.model.salad import Salad
from dad_ros.model.vit import DinoVisionTransformer

#: Initial value of alpha: the student starts almost exactly at the teacher.
ALPHA_INIT = 0.01
DEPTH_INITS = ('rgb_sum', 'zero', 'random')


class ModelOutput(NamedTuple):
    """Descriptor plus the backbone outputs it came from (for training and inspection)."""

    descriptor: Tensor  # [B, g + m*l], float32, unit L2 norm
    cls_token: Tensor  # [B, D]
    patch_features: Tensor  # [B, D, h, w]


def make_depth_embed(rgb_proj: nn.Conv2d, init: str = 'rgb_sum') -> nn.Conv2d:
    """Build F_d: Conv2d(1, D, k=p, s=p, bias) shaped like the RGB patch projection.

    Args:
        rgb_proj: The RGB `patch_embed.proj` conv.
        init: 'rgb_sum' (weight = RGB kernel summed over its 3 input channels, so a depth map
            is first seen like a grey image; bias zero so invalid depth (0) adds nothing),
            'zero' (weight and bias zero: the student starts exactly at the teacher), or
            'random' (PyTorch's default conv initialisation).

    Returns:
        The new conv, on rgb_proj's device and dtype.

    """
    if init not in DEPTH_INITS:
        msg = f'depth init must be one of {DEPTH_INITS}, got {init!r}'
        raise ModelConfigError(msg)
    w = rgb_proj.weight
    kh, kw = rgb_proj.kernel_size[:2]
    sh, sw = rgb_proj.stride[:2]
    conv = nn.Conv2d(1, w.shape[0], kernel_size=(kh, kw), stride=(sh, sw), bias=True,
                     device=w.device, dtype=w.dtype)
    bias = conv.bias
    assert bias is not None  # bias=True
    with torch.no_grad():
        if init == 'rgb_sum':
            conv.weight.copy_(w.sum(dim=1, keepdim=True))
            bias.zero_()
        elif init == 'zero':
            conv.weight.zero_()
            bias.zero_()
    return conv


class DadModel(nn.Module):
    """SALAD encoder (teacher) with a learnable depth pathway (student).

    Args:
        backbone: DINOv2 ViT (its state dict is SALAD's `backbone.model.*`).
        aggregator: SALAD head (`aggregator.*`).
        depth_embed: F_d, a Conv2d(1, D, p, p) (see `make_depth_embed`).
        config: The architecture the parts were built from.

    """

    def __init__(self, backbone: DinoVisionTransformer, aggregator: Salad,
                 depth_embed: nn.Conv2d, config: ModelConfig) -> None:
        super().__init__()
        k, stride = depth_embed.kernel_size, depth_embed.stride
        if (depth_embed.in_channels != 1 or depth_embed.out_channels != config.embed_dim
                or k != stride or k[0] != k[1] or depth_embed.bias is None):
            msg = (f'depth_embed must be Conv2d(1, {config.embed_dim}, k, stride=k, bias=True), '
                   f'got {depth_embed}')
            raise ModelConfigError(msg)
        self.backbone = backbone
        self.aggregator = aggregator
        self.depth_embed = depth_embed
        self.alpha = nn.Parameter(torch.tensor(ALPHA_INIT))
        self.config = config
        self._base_fingerprint: str | None = None

    @property
    def descriptor_dim(self) -> int:
        """Length of every descriptor this model returns."""
        return self.aggregator.descriptor_dim

    @property
    def base_fingerprint(self) -> str | None:
        """sha256 of the base SALAD weights this model was built or loaded with (None on meta)."""
        return self._base_fingerprint

    @base_fingerprint.setter
    def base_fingerprint(self, value: str | None) -> None:
        self._base_fingerprint = value

    def depth_tokens(self, depth: Tensor, rgb_shape: torch.Size) -> Tensor:
        """Scaled depth tokens alpha * F_d(depth).

        Args:
            depth: [B, 1, H, W] scaled depth, same B, H, W as the RGB input.
            rgb_shape: Shape of the RGB batch it will be added to.

        Returns:
            [B, n, D].

        """
        if depth.dim() != 4 or depth.shape[1] != 1:
            msg = f'expected depth input [B, 1, H, W], got {tuple(depth.shape)}'
            raise ModelConfigError(msg)
        if depth.shape[0] != rgb_shape[0] or depth.shape[-2:] != rgb_shape[-2:]:
            msg = (f'depth batch {tuple(depth.shape)} does not match RGB batch '
                   f'{tuple(rgb_shape)} (same B, H, W needed)')
            raise ModelConfigError(msg)
        conv = self.depth_embed
        k = conv.kernel_size[0]
        b, _, h, w = depth.shape
        if h % k or w % k:
            msg = f'depth size {h}x{w} is not a multiple of the patch size {k}'
            raise ModelConfigError(msg)
        # A one-channel conv with stride == kernel is a matmul over patches; as one it is
        # about twice as fast on CPU, and folding alpha into the small weight saves a pass.
        patches = depth.to(conv.weight.dtype).reshape(b, h // k, k, w // k, k)
        patches = patches.permute(0, 1, 3, 2, 4).reshape(b, (h // k) * (w // k), k * k)
        bias = None if conv.bias is None else self.alpha * conv.bias
        return F.linear(patches, self.alpha * conv.weight.flatten(1), bias)

    def encode(self, rgb: Tensor, depth: Tensor | None = None) -> ModelOutput:
        """Descriptor and backbone outputs; the student when depth is given, else the teacher.

        Args:
            rgb: [B, 3, H, W] normalised RGB.
            depth: Optional [B, 1, H, W] scaled depth.

        Returns:
            ModelOutput with descriptor [B, g + m*l] float32.

        """
        extra = None if depth is None else self.depth_tokens(depth, rgb.shape)
        feats, cls = self.backbone(rgb, extra)
        desc = self.aggregator(feats, cls).float()
        return ModelOutput(desc, cls, feats)

    def head_outputs(self, rgb: Tensor, depth: Tensor | None = None
                     ) -> tuple[Tensor, Tensor, Tensor]:
        """Everything up to SALAD's optimal transport: (local, scores, glob) in model dtype.

        `self.aggregator.combine(*head_outputs(rgb, depth))` is the descriptor, bit for bit;
        the split lets a reduced-precision or exported network run this part (nearly all of
        the compute) while the transport and normalisations run in float32.

        Args:
            rgb: [B, 3, H, W] normalised RGB.
            depth: Optional [B, 1, H, W] scaled depth (the student).

        Returns:
            local [B, l, n], scores [B, m, n], glob [B, g].

        """
        extra = None if depth is None else self.depth_tokens(depth, rgb.shape)
        feats, cls = self.backbone(rgb.to(self.alpha.dtype), extra)
        return self.aggregator.heads(feats, cls)

    def teacher(self, rgb: Tensor) -> Tensor:
        """z_t: [B, 3, H, W] -> [B, g + m*l] float32, unit norm."""
        return self.encode(rgb).descriptor

    def student(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """z_s: ([B, 3, H, W], [B, 1, H, W]) -> [B, g + m*l] float32, unit norm."""
        return self.encode(rgb, depth).descriptor

    def teacher_target(self, rgb: Tensor) -> Tensor:
        """z_t without building a graph: the distillation target (cheaper than `teacher`)."""
        with torch.no_grad():
            return self.teacher(rgb)

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """Student descriptors if depth is given, else teacher descriptors; [B, g + m*l]."""
        return self.encode(rgb, depth).descriptor


def assemble(config: ModelConfig, depth_init: str = 'rgb_sum') -> DadModel:
    """Construct a randomly initialised model for a config (on the current default device)."""
    backbone = DinoVisionTransformer(config)
    aggregator = Salad(config.embed_dim, config.num_clusters, config.cluster_dim,
                       config.token_dim, config.hidden, config.dropout)
    depth_embed = make_depth_embed(backbone.patch_embed.proj, depth_init)
    return DadModel(backbone, aggregator, depth_embed, config)
