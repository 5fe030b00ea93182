"""Camera and depth-sensor defects of the hard pair generator (`dad_ros.sim.sensor`)."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.sim import sensor

FX = 466.0


def _plane(z: float, shape: tuple[int, int] = (120, 160)) -> np.ndarray:
    return np.full(shape, z, dtype=np.float32)


def _robust_std(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def test_active_stereo_noise_grows_with_range_squared_and_stops_at_ten_metres() -> None:
    near = sensor.active_stereo(_plane(2.0), np.random.default_rng(0), FX)
    far = sensor.active_stereo(_plane(8.0), np.random.default_rng(1), FX)
    expected = 0.08 / (FX * 0.05)  # sigma_z / Z^2 from 0.08 px disparity noise
    for depth, z in ((near, 2.0), (far, 8.0)):
        assert _robust_std(depth) / z ** 2 == pytest.approx(expected, rel=0.3)
    assert np.isnan(sensor.active_stereo(_plane(12.0), np.random.default_rng(2), FX)).all()
    assert np.isnan(near[:, :5]).all() and np.isfinite(near[:, 80]).all()  # left band


def test_stereo_depth_is_quantised_in_disparity() -> None:
    depth = sensor.active_stereo(_plane(5.0), np.random.default_rng(0), FX)
    disparity = FX * 0.05 / depth[np.isfinite(depth)]
    steps = disparity * 32
    assert np.allclose(steps, np.round(steps), atol=1e-2)


def test_depth_edges_get_flying_pixels_or_holes() -> None:
    depth = _plane(3.0)
    depth[:, 80:] = 9.0
    out = sensor.active_stereo(depth, np.random.default_rng(0), FX)
    edge = out[:, 79:81]
    between = np.isfinite(edge) & (edge > 3.5) & (edge < 8.0)
    assert between.any() and np.isnan(edge).any()
    interior = out[:, 40:70]
    assert np.nanmax(np.abs(interior - 3.0)) < 0.3  # away from the edge: no mixing


def test_passive_stereo_has_no_depth_on_untextured_image_and_fattens_foreground() -> None:
    rng = np.random.default_rng(0)
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[:, :80] = rng.integers(0, 255, (120, 80, 3))  # texture left, flat grey right
    rgb[:, 80:] = 128
    depth = _plane(9.0)
    depth[:, 40:60] = 2.0  # a trunk in the textured half
    out = sensor.passive_stereo(depth, rgb, np.random.default_rng(1), FX)
    assert np.isnan(out[:, 100:]).all()
    assert np.nanmedian(out[:, 62]) < 3.0  # background next to the trunk reads as trunk
    assert np.nanmedian(out[:, 20]) == pytest.approx(9.0, rel=0.1)


def test_tof_is_short_range_misses_dark_surfaces_and_has_millimetre_noise() -> None:
    rgb = np.full((120, 160, 3), 120, np.uint8)
    rgb[:, :40] = 5
    out = sensor.tof(_plane(3.0), rgb, np.random.default_rng(0))
    assert np.isnan(out[:, :40]).all()
    assert _robust_std(out[:, 50:]) == pytest.approx(0.002 + 0.002 * 3.0, rel=0.2)
    assert np.isnan(sensor.tof(_plane(7.0), rgb, np.random.default_rng(0))).all()


def test_motion_blur_smears_along_its_direction_only() -> None:
    img = np.zeros((64, 64, 3), np.uint8)
    img[32, 32] = 255
    blurred = sensor.motion_blur(img, 9.0, 0.0).astype(float)[:, :, 0]
    rows, cols = np.nonzero(blurred > 0)
    assert cols.max() - cols.min() >= 7 and rows.max() - rows.min() <= 2
    assert blurred.sum() == pytest.approx(255, rel=0.1)  # energy kept (up to rounding)
    assert sensor.motion_blur(img, 0.5, 0.0) is img


def test_exposure_scales_and_saturates() -> None:
    img = np.array([[[10, 100, 200]]], np.uint8)
    assert sensor.exposure(img, 1.0).tolist() == [[[20, 200, 255]]]
    assert sensor.exposure(img, -1.0).tolist() == [[[5, 50, 100]]]


def test_sensor_noise_variance_is_read_plus_shot() -> None:
    img = np.full((200, 200, 3), 100, np.uint8)
    noisy = sensor.sensor_noise(img, np.random.default_rng(0), 4.0, 0.5).astype(float)
    assert noisy.var() == pytest.approx(16.0 + 0.5 * 100, rel=0.1)
    assert sensor.sensor_noise(img, np.random.default_rng(0), 0.0, 0.0) is img
