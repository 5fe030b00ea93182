"""Preprocessing: exact Pillow resize, WildCross tensor resize, depth scaling, size checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from dad_ros.errors import ConfigError, ImageFormatError, ModelConfigError
from dad_ros.model import Preprocessor

MEAN = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
STD = torch.tensor([0.229, 0.224, 0.225])[:, None, None]


@pytest.fixture
def photo() -> np.ndarray:
    rng = np.random.default_rng(0)
    # Smooth gradients plus noise, 480 x 640 like a camera frame.
    yy, xx = np.mgrid[0:480, 0:640]
    base = np.stack([xx / 640 * 255, yy / 480 * 255, (xx + yy) % 256], axis=-1)
    return np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8)


def test_pil_mode_equals_pillow_bilinear_bytes(photo: np.ndarray) -> None:
    got = Preprocessor(resize='pil').rgb(photo)
    resized = np.asarray(Image.fromarray(photo).resize((322, 322), Image.Resampling.BILINEAR))
    expected = (torch.from_numpy(resized.copy()).permute(2, 0, 1).float() / 255 - MEAN) / STD
    assert got.shape == (3, 322, 322) and got.dtype == torch.float32
    torch.testing.assert_close(got, expected, atol=0, rtol=0)
    pixels = torch.round((got * STD + MEAN) * 255)
    assert torch.equal(pixels.to(torch.uint8), torch.from_numpy(resized.copy()).permute(2, 0, 1))


def test_pil_mode_on_an_image_of_the_target_size_only_normalises(photo: np.ndarray) -> None:
    square = photo[:322, :322]
    got = Preprocessor().rgb(square)
    expected = (torch.from_numpy(square.copy()).permute(2, 0, 1).float() / 255 - MEAN) / STD
    torch.testing.assert_close(got, expected, atol=0, rtol=0)


def test_tensor_mode_normalises_then_resizes_with_antialias(photo: np.ndarray) -> None:
    got = Preprocessor(resize='tensor', image_size=(322, 434)).rgb(photo)
    x = (torch.from_numpy(photo.copy()).permute(2, 0, 1).float() / 255 - MEAN) / STD
    expected = F.interpolate(x[None], size=(322, 434), mode='bilinear', align_corners=False,
                             antialias=True)[0]
    torch.testing.assert_close(got, expected, atol=0, rtol=0)
    pil = Preprocessor(resize='pil', image_size=(322, 434)).rgb(photo)
    assert (pil - got).abs().max() > 1e-3  # the two published transforms really differ


def test_metric_depth_scaling_and_invalid_values() -> None:
    depth = np.array([[30.0, 120.0, np.nan, np.inf], [0.0, -2.0, 6.0, 60.0]] * 7,
                     dtype=np.float32)
    depth = np.repeat(depth, 7, axis=1)  # 14 x 28
    out = Preprocessor(image_size=(14, 28)).depth(depth)
    assert out.shape == (1, 14, 28)
    row0, row1 = out[0, 0], out[0, 1]
    assert row0[0] == pytest.approx(0.5) and row0[7] == 1.0
    assert row0[14] == 0 and row0[21] == 0
    assert row1[0] == 0 and row1[7] == 0
    assert row1[14] == pytest.approx(0.1) and row1[21] == pytest.approx(1.0)
    ranged = Preprocessor(image_size=(14, 28), max_depth=10.0).depth(depth)
    assert ranged[0, 1, 14] == pytest.approx(0.6) and ranged[0, 0, 0] == 1.0


def test_depth_resize_keeps_invalid_pixels_out_of_valid_ones() -> None:
    depth = np.full((280, 280), 20.0, dtype=np.float32)
    depth[:, 140:] = np.nan
    out = Preprocessor(image_size=(126, 126)).depth(depth)[0]
    assert torch.allclose(out[:, :60], torch.full((126, 60), 20.0 / 60.0))
    assert torch.all(out[:, 66:] == 0)
    # Pixels straddling the edge are either the valid value or 0, never a blend.
    edge = out[:, 60:66]
    assert torch.all((edge == 0) | torch.isclose(edge, torch.tensor(20.0 / 60.0)))


@settings(max_examples=25, deadline=None)
@given(lo=st.floats(0.1, 50.0), span=st.floats(0.01, 100.0), seed=st.integers(0, 999))
def test_relative_depth_spans_zero_to_one(lo: float, span: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth = (lo + span * rng.random((28, 42))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    out = Preprocessor(image_size=(28, 42), depth_norm='relative').depth(depth)[0]
    valid = torch.from_numpy(np.isfinite(depth))
    assert torch.all(out[~valid] == 0)
    assert out[valid].min().item() == pytest.approx(0.0, abs=1e-6)
    assert out[valid].max().item() == pytest.approx(1.0, abs=1e-6)


def test_batch_shapes_and_checks(photo: np.ndarray) -> None:
    pre = Preprocessor(image_size=126)
    depth = np.full((240, 320), 5.0, dtype=np.float32)
    rgb, d = pre.batch([photo, photo], [depth, depth])
    assert rgb.shape == (2, 3, 126, 126) and d.shape == (2, 1, 126, 126)
    assert pre.batch([photo])[1] is None
    with pytest.raises(ImageFormatError, match='got 1 depth maps for 2 images'):
        pre.batch([photo, photo], [depth])
    with pytest.raises(ImageFormatError, match='RGB is 480x640 but depth is 480x480'):
        pre.batch([photo], [np.ones((480, 480), np.float32)])
    with pytest.raises(ImageFormatError, match='empty batch'):
        pre.batch([])


@pytest.mark.parametrize(('kwargs', 'error', 'match'), [
    ({'image_size': 100}, ModelConfigError, 'multiples of the patch size 14'),
    ({'image_size': (322, 300)}, ModelConfigError, '322x300'),
    ({'image_size': 112, 'num_clusters': 64}, ModelConfigError, 'gives 64 patches'),
    ({'image_size': (1, 2, 3)}, ModelConfigError, 'one size or'),
    ({'resize': 'cv2'}, ConfigError, 'resize must be one of'),
    ({'depth_norm': 'log'}, ConfigError, 'depth_norm must be one of'),
    ({'max_depth': 0}, ConfigError, 'max_depth must be a positive'),
])
def test_bad_settings(kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        Preprocessor(**kwargs)


def test_smallest_size_for_64_clusters_is_accepted() -> None:
    assert Preprocessor(image_size=126, num_clusters=64).grid == (9, 9)


@pytest.mark.parametrize(('image', 'match'), [
    (np.zeros((10, 10, 3), np.float32), 'must be a uint8 numpy array'),
    (np.zeros((10, 10), np.uint8), r'shape \[H, W, 3\]'),
    (np.zeros((10, 10, 4), np.uint8), r'shape \[H, W, 3\]'),
    ([[1, 2, 3]], 'must be a uint8 numpy array'),
])
def test_bad_rgb_inputs(image, match) -> None:
    with pytest.raises(ImageFormatError, match=match):
        Preprocessor().rgb(image)


def test_bad_depth_inputs() -> None:
    with pytest.raises(ImageFormatError, match=r'shape \[H, W\]'):
        Preprocessor().depth(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ImageFormatError, match='numeric numpy array'):
        Preprocessor().depth(np.array([['a']]))


def test_config_round_trip() -> None:
    pre = Preprocessor(image_size=(224, 336), resize='tensor', max_depth=40, depth_norm='relative')
    again = Preprocessor.from_config(pre.to_config())
    assert again.to_config() == pre.to_config()
    assert Preprocessor.from_config({}, image_size=126).image_size == (126, 126)
    with pytest.raises(ConfigError, match='unknown preprocessing keys: size'):
        Preprocessor.from_config({'size': 3})


def test_inverted_depth_makes_near_large_and_keeps_invalid_at_zero() -> None:
    from dad_ros.model import Preprocessor

    pre = Preprocessor(image_size=(126, 126), depth_norm='inverted', max_depth=60.0,
                       num_clusters=8)
    depth = np.full((126, 126), 30.0, dtype=np.float32)
    depth[:, :10] = 1.5      # a trunk right in front of the camera
    depth[:, -10:] = np.nan  # sky: no return
    depth[0, 20] = 90.0      # beyond the range: clipped to the far end
    out = pre.depth(depth)[0].numpy()
    assert out[5, 5] == pytest.approx(1 - 1.5 / 60)
    assert out[5, 60] == pytest.approx(0.5)
    assert out[0, 20] == pytest.approx(0.0)
    assert np.all(out[:, -10:] == 0)
    metric = Preprocessor(image_size=(126, 126), max_depth=60.0, num_clusters=8).depth(depth)
    valid = np.isfinite(depth)
    np.testing.assert_allclose(out[valid], 1 - metric[0].numpy()[valid], atol=1e-6)


def test_resolve_preprocessing_precedence() -> None:
    from dad_ros import defaults
    from dad_ros.model import resolve_preprocessing

    recorded = {'preprocess': {'image_size': [126, 126], 'resize': 'tensor', 'max_depth': 30.0,
                               'depth_norm': 'inverted'}}
    fallback = {'image_size': 252, 'resize': 'pil', 'max_depth': 80.0}
    # Nothing recorded: the caller's fallback, then the SALAD-eval defaults.
    assert resolve_preprocessing(None, fallback=fallback).to_config() == {
        'image_size': [252, 252], 'resize': 'pil', 'max_depth': 80.0,
        'depth_norm': defaults.DEPTH_NORM}
    assert resolve_preprocessing().to_config() == {
        'image_size': [defaults.IMAGE_SIZE] * 2, 'resize': defaults.BASE_RESIZE,
        'max_depth': defaults.MAX_DEPTH_M, 'depth_norm': defaults.DEPTH_NORM}
    # A checkpoint's record beats the fallback; explicit overrides beat both; None is unset.
    assert resolve_preprocessing(recorded, fallback=fallback).to_config() == \
        recorded['preprocess']
    got = resolve_preprocessing(recorded, overrides={'image_size': [98, 140], 'resize': None},
                                fallback=fallback).to_config()
    assert got == {**recorded['preprocess'], 'image_size': [98, 140]}


def test_resolve_preprocessing_refuses_bad_input() -> None:
    from dad_ros.errors import CheckpointError
    from dad_ros.model import resolve_preprocessing

    with pytest.raises(CheckpointError, match='malformed preprocess'):
        resolve_preprocessing({'preprocess': [1, 2]})
    with pytest.raises(ConfigError, match='unknown preprocessing keys: size'):
        resolve_preprocessing(overrides={'size': 3})
    with pytest.raises(ModelConfigError, match='patches'):
        resolve_preprocessing(overrides={'image_size': 28}, num_clusters=8)
