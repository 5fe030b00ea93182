"""Helpers for the tests of DAv2 depth where it is used: tiny DAv2 files and DAD records."""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: Short side of the tiny DAv2 input in these tests (2 x 2 patches and up: fast).
DAV2_INPUT = 28


def tiny_dav2(directory: Path, seed: int = 2, name: str = 'dav2_tiny.pth') -> Path:
    """A seeded random tiny DAv2 model in the released key layout (the name gives no kind)."""
    import torch

    from dad_ros.depth.model import random_state

    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    torch.save(random_state('tiny', seed=seed), path)
    return path


def dav2_record(path: Path, input_size: int = DAV2_INPUT, depth_norm: str = 'relative',
                kind: str = 'relative') -> dict[str, Any]:
    """The depth record `dad_ros train --depth-source dav2` writes for this model."""
    from dad_ros.depth import DepthEstimator
    from dad_ros.depth.source import Dav2Depth

    estimator = DepthEstimator.load(path, kind, None, input_size)
    return Dav2Depth(estimator).record(depth_norm).to_dict()


def dad_with_record(directory: Path, record: dict[str, Any] | None, image_size: int,
                    depth_norm: str, name: str = 'dad.pt') -> tuple[Path, Path]:
    """A seeded tiny SALAD checkpoint and a DAD checkpoint for it carrying `record`.

    None writes no record: a checkpoint from before dad_ros kept one.
    """
    import torch

    from dad_ros.model import build_model, save_dad, save_salad

    directory.mkdir(parents=True, exist_ok=True)
    model = build_model('tiny', seed=0)
    base = save_salad(model, directory / 'tiny_salad.ckpt')
    with torch.no_grad():
        model.alpha.fill_(0.5)
    config: dict[str, Any] = {'preprocess': {'image_size': [image_size, image_size],
                                             'resize': 'pil', 'max_depth': 30.0,
                                             'depth_norm': depth_norm}}
    if record is not None:
        config['depth'] = record
    return base, save_dad(model, directory / name, config)
