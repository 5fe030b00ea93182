"""Photometric (and small geometric) augmentation of training images.

Traversals of one place differ in light, colour cast, haze, season and fog while the geometry
stays; augmenting the RGB with random exposure, cast, gamma, contrast, saturation, haze and
noise makes a model meet more of those changes than the recorded traversals hold. Depth is not
touched: it does not change with the light, so a DAD student trained on augmented RGB learns
to lean on it where the colours mislead.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dad_ros.model.preprocess import IMAGENET_MEAN, IMAGENET_STD


def step_generator(seed: int, step: int) -> torch.Generator:
    """A generator for one training step: the same draws on resume, without saving state."""
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))


def augment(x: Tensor, gen: torch.Generator, strength: float, geometric: bool = True) -> Tensor:
    """Random haze, exposure, colour cast, gamma, contrast, saturation and noise.

    Args:
        x: ImageNet-normalised images [B, 3, H, W] (float32, on the CPU or any device).
        gen: a CPU generator: every random draw comes from it (deterministic on CPU).
        strength: 0 returns `x` unchanged; 1 is strong (exposure x0.55-1.45, gamma
            e^+-1, saturation 0.2-1.4, haze up to 60 % on half of the images).
        geometric: also a small random zoom (up to 12 % x strength) and shift.

    Returns:
        Augmented images, normalised as `x`, on its device.

    """
    if strength <= 0:
        return x
    device = x.device
    b = x.shape[0]
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    img = (x.detach().float().cpu() * std + mean).clamp(0, 1)

    def uniform(lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(b, *shape, generator=gen)

    s = float(strength)
    haze = uniform(0, 0.6 * s, 1, 1, 1) * (torch.rand(b, 1, 1, 1, generator=gen) < 0.5)
    haze_colour = uniform(0.35, 0.85, 1, 1, 1) + uniform(-0.05, 0.05, 3, 1, 1)
    img = img * (1 - haze) + haze_colour * haze
    img = img * uniform(1 - 0.45 * s, 1 + 0.45 * s, 1, 1, 1) \
        * uniform(1 - 0.2 * s, 1 + 0.2 * s, 3, 1, 1)
    img = img.clamp(0, 1) ** torch.exp(uniform(-0.5 * s, 0.5 * s, 1, 1, 1))
    level = img.mean(dim=(1, 2, 3), keepdim=True)
    img = (img - level) * uniform(1 - 0.4 * s, 1 + 0.3 * s, 1, 1, 1) + level
    grey = img.mean(dim=1, keepdim=True)
    img = (img - grey) * uniform(1 - 0.8 * s, 1 + 0.4 * s, 1, 1, 1) + grey
    img = img + 0.02 * s * torch.randn(img.shape, generator=gen)
    out = (img.clamp(0, 1) - mean) / std
    if geometric:
        scale = uniform(1 - 0.12 * s, 1.0)
        theta = torch.zeros(b, 2, 3)
        theta[:, 0, 0] = scale
        theta[:, 1, 1] = scale
        theta[:, 0, 2] = uniform(-0.08 * s, 0.08 * s)
        theta[:, 1, 2] = uniform(-0.05 * s, 0.05 * s)
        grid = F.affine_grid(theta, list(out.shape), align_corners=False)
        out = F.grid_sample(out, grid, mode='bilinear', padding_mode='border',
                            align_corners=False)
    return out.to(device=device, dtype=x.dtype)
