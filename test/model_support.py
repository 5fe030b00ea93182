"""Helpers shared by the encoder tests: a tiny student whose depth input matters, its inputs."""

from __future__ import annotations

import torch

from dad_ros.model import DadModel, build_model

#: The input size of `student_batch` (9 x 11 patches of 14 px).
SIZE = (126, 154)


def tiny_student() -> DadModel:
    """The tiny preset with alpha 0.5 and a non-zero depth bias, so depth changes descriptors."""
    m = build_model('tiny', seed=4)
    with torch.no_grad():
        m.alpha.fill_(0.5)
        m.depth_embed.bias.copy_(torch.randn(m.depth_embed.bias.shape,
                                             generator=torch.Generator().manual_seed(1)) * 0.1)
    return m


def student_batch() -> tuple[torch.Tensor, torch.Tensor]:
    """Three RGB images and depth maps of `SIZE`, the same on every call."""
    gen = torch.Generator().manual_seed(2)
    return torch.randn(3, 3, *SIZE, generator=gen), torch.rand(3, 1, *SIZE, generator=gen)
