"""Photometric augmentation of training RGB: deterministic, bounded, off at strength 0."""

from __future__ import annotations

import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.model.preprocess import IMAGENET_MEAN, IMAGENET_STD
from dad_ros.train.augment import augment, step_generator
from dad_ros.train.config import TrainConfig


def _images(n: int = 6) -> torch.Tensor:
    rgb = torch.rand(n, 3, 28, 28, generator=torch.Generator().manual_seed(1))
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (rgb - mean) / std


def _unnormalise(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return x * std + mean


def test_same_seed_and_step_same_images_other_step_other_images() -> None:
    x = _images()
    a = augment(x, step_generator(0, 5), 0.5)
    b = augment(x, step_generator(0, 5), 0.5)
    c = augment(x, step_generator(0, 6), 0.5)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    assert a.shape == x.shape and a.dtype == x.dtype


def test_strength_zero_is_the_identity_and_results_stay_valid_images() -> None:
    x = _images()
    assert augment(x, step_generator(0, 0), 0.0) is x
    for strength in (0.5, 1.0):
        for geometric in (False, True):
            y = _unnormalise(augment(x, step_generator(3, 1), strength, geometric))
            assert float(y.min()) >= -1e-5 and float(y.max()) <= 1 + 1e-5
    # each image gets its own draw: the per-image brightness changes differ
    y = _unnormalise(augment(x, step_generator(0, 2), 1.0, geometric=False))
    ratio = y.mean(dim=(1, 2, 3)) / _unnormalise(x).mean(dim=(1, 2, 3))
    assert float(ratio.std()) > 0.02


def test_config_refuses_strengths_outside_zero_to_one() -> None:
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match='augment must be in'):
            TrainConfig(bags=['x'], base='tiny', augment=bad).validate()
