"""The DPT head of Depth Anything V2, parameter for parameter.

Module names and creation order give the authors' `depth_head.*` keys (`projects`,
`resize_layers`, `scratch.layer{1-4}_rn`, `scratch.refinenet{1-4}`, `scratch.output_conv1`,
`scratch.output_conv2.{0,2}`), so their files load with strict key checking. Every
upsampling is bilinear with align_corners=True, as theirs is; no ReLU works in place (an
in-place ReLU inside a residual unit would rectify the skip connection too).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from dad_ros.depth.config import Dav2Config


class ResidualConvUnit(nn.Module):
    """conv2(relu(conv1(relu(x)))) + x with 3x3 convolutions; the skip adds the unrectified x."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        """[B, f, h, w] -> [B, f, h, w]."""
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FusionBlock(nn.Module):
    """DPT feature fusion: add the residual-refined skip, refine, upsample, then a 1x1 conv.

    `resConfUnit1` refines the skip input; the deepest block (refinenet4) has none, so its
    `resConfUnit1` is never called, but its weights are in every file and are kept.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        self.resConfUnit1 = ResidualConvUnit(features)  # noqa: N815 - the checkpoint's name
        self.resConfUnit2 = ResidualConvUnit(features)  # noqa: N815 - the checkpoint's name

    def forward(self, x: Tensor, skip: Tensor | None = None,
                size: Sequence[int] | None = None) -> Tensor:
        """Fuse and upsample.

        Args:
            x: [B, f, h, w] the path from the deeper block.
            skip: Optional [B, f, h, w] features of this level.
            size: Output (height, width); None doubles the size (the last block).

        Returns:
            [B, f, *size] (or [B, f, 2h, 2w]).

        """
        out = x if skip is None else x + self.resConfUnit1(skip)
        out = self.resConfUnit2(out)
        if size is None:
            out = F.interpolate(out, scale_factor=2, mode='bilinear', align_corners=True)
        else:
            out = F.interpolate(out, size=tuple(size), mode='bilinear', align_corners=True)
        return self.out_conv(out)


class _Scratch(nn.Module):
    """Container that gives the head's inner layers their `scratch.*` key names."""

    def __init__(self, config: Dav2Config) -> None:
        super().__init__()
        f = config.features
        oc = config.out_channels
        self.layer1_rn = nn.Conv2d(oc[0], f, kernel_size=3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(oc[1], f, kernel_size=3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(oc[2], f, kernel_size=3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(oc[3], f, kernel_size=3, padding=1, bias=False)
        self.refinenet1 = FusionBlock(f)
        self.refinenet2 = FusionBlock(f)
        self.refinenet3 = FusionBlock(f)
        self.refinenet4 = FusionBlock(f)
        self.output_conv1 = nn.Conv2d(f, f // 2, kernel_size=3, padding=1)
        # Indices 0 and 2 carry weights, as in the authors' Sequential (conv, ReLU, conv, act);
        # the final activation is applied by the model, since it is what relative and metric
        # heads differ in.
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(f // 2, config.head_features_2, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(config.head_features_2, 1, kernel_size=1),
        )


class DPTHead(nn.Module):
    """Dense prediction head over four intermediate ViT token maps.

    Args:
        config: The architecture (ViT width, `features`, `out_channels`).

    """

    def __init__(self, config: Dav2Config) -> None:
        super().__init__()
        dim = config.vit.embed_dim
        oc = config.out_channels
        self.patch_size = config.vit.patch_size
        self.projects = nn.ModuleList(nn.Conv2d(dim, c, kernel_size=1) for c in oc)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = _Scratch(config)

    def forward(self, tokens: Sequence[Tensor], grid: tuple[int, int]) -> Tensor:
        """Predict one map at the network input's resolution, before the final activation.

        Args:
            tokens: Four [B, h*w, D] patch-token maps (row-major), shallowest first.
            grid: The patch grid (h, w).

        Returns:
            [B, 1, h * patch, w * patch].

        """
        gh, gw = grid
        levels = []
        for x, project, resize in zip(tokens, self.projects, self.resize_layers, strict=True):
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], gh, gw)
            levels.append(resize(project(x)))
        s = self.scratch
        l1, l2, l3, l4 = (s.layer1_rn(levels[0]), s.layer2_rn(levels[1]),
                          s.layer3_rn(levels[2]), s.layer4_rn(levels[3]))
        path = s.refinenet4(l4, size=l3.shape[2:])
        path = s.refinenet3(path, l3, size=l2.shape[2:])
        path = s.refinenet2(path, l2, size=l1.shape[2:])
        path = s.refinenet1(path, l1)
        out = s.output_conv1(path)
        out = F.interpolate(out, size=(gh * self.patch_size, gw * self.patch_size),
                            mode='bilinear', align_corners=True)
        return s.output_conv2(out)
