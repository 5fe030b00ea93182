"""Verification features: depth conventions, intrinsics, extraction, serialisation."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dad_ros.data.frame import Intrinsics
from dad_ros.data.images import metric_depth
from dad_ros.errors import ConfigError, ImageFormatError
from dad_ros.verify import FeatureFormatError, Features, VerifyConfig, extract_features


def test_metric_depth_conventions() -> None:
    mm = np.array([[0, 1500], [65535, 20]], dtype=np.uint16)
    m = metric_depth(mm)
    assert m.dtype == np.float32 and math.isnan(m[0, 0])
    assert m[0, 1] == pytest.approx(1.5) and m[1, 0] == pytest.approx(65.535)
    assert metric_depth(mm, depth_scale=0.0001)[0, 1] == pytest.approx(0.15)
    f = np.array([[np.nan, 2.5], [0.0, -1.0], [np.inf, 3.0]], dtype=np.float32)
    out = metric_depth(f)
    assert np.isnan(out[[0, 1, 1, 2], [0, 0, 1, 0]]).all()
    assert out[0, 1] == 2.5 and out[2, 1] == 3.0
    with pytest.raises(ImageFormatError, match='one-channel'):
        metric_depth(np.zeros((4, 4, 3), np.uint16))


def test_intrinsics_scaling_and_camera_info() -> None:
    k = Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)
    half = k.scaled(320, 240)
    assert (half.fx, half.fy) == (250.0, 255.0)
    assert (half.cx, half.cy) == (159.5, 119.5)  # pixel centres: (c + 0.5) s - 0.5
    assert k.for_size(640, 480) is k and k.for_size(320, 240) == half
    with pytest.raises(ValueError, match='aspect'):
        k.for_size(320, 320)
    msg = SimpleNamespace(k=k.matrix().ravel(), width=640, height=480)
    assert Intrinsics.from_camera_info(msg) == k
    with pytest.raises(ValueError, match='positive'):
        Intrinsics.from_camera_info(SimpleNamespace(k=np.zeros(9), width=640, height=480))


def _frame(size=(320, 240)):
    from dad_ros.sim.forest import Appearance, Camera, Forest

    forest = Forest(3, path_length=60.0, detail=1.0)
    cam = Camera(*size)
    pos, heading = forest.path_point(10.0)
    rgb, depth = forest.render(pos[0], pos[1], heading, cam, Appearance())
    return rgb, depth, cam.intrinsics()


def test_extraction_only_where_depth_is_valid_and_lifted_through_the_intrinsics() -> None:
    rgb, depth, k = _frame()
    cfg = VerifyConfig(max_depth_m=15.0)
    f = extract_features(rgb, depth, k, cfg)
    assert len(f) > 100 and f.descriptors.dtype == np.uint8
    # every keypoint lies within the dilated valid-depth mask
    u, v = np.rint(f.keypoints).astype(int).T
    valid = np.isfinite(depth) & (depth <= 15.0)
    near = np.zeros_like(valid)
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            near |= np.roll(np.roll(valid, dy, 0), dx, 1)
    assert near[v, u].all()
    lifted = f.has_depth
    assert lifted.mean() > 0.5
    p, kp = f.points[lifted], f.keypoints[lifted]
    np.testing.assert_allclose(p[:, 0] / p[:, 2] * k.fx + k.cx, kp[:, 0], atol=1e-3)
    np.testing.assert_allclose(p[:, 1] / p[:, 2] * k.fy + k.cy, kp[:, 1], atol=1e-3)
    z_pixel = depth[np.rint(kp[:, 1]).astype(int), np.rint(kp[:, 0]).astype(int)]
    assert np.nanmedian(np.abs(p[:, 2] - z_pixel) / z_pixel) < 0.02


def test_degenerate_images_give_empty_features_not_errors() -> None:
    rgb, depth, k = _frame()
    black = extract_features(np.zeros_like(rgb), depth, k)
    assert len(black) == 0 and black.depth_coverage > 0
    flat = extract_features(np.full_like(rgb, 128), depth, k)
    assert len(flat) == 0
    nodepth = extract_features(rgb, np.full_like(depth, np.nan), k)
    assert len(nodepth) == 0 and nodepth.depth_coverage == 0.0
    assert len(extract_features(rgb, None, k)) == 0
    with pytest.raises(ImageFormatError, match='depth is 160x120'):
        extract_features(rgb, depth[::2, ::2], k)
    scaled = extract_features(rgb[::2, ::2], depth[::2, ::2], k)  # intrinsics follow the size
    assert scaled.intrinsics == k.scaled(160, 120)


def test_serialisation_round_trip_and_corrupt_blobs() -> None:
    rgb, depth, k = _frame((160, 120))
    f = extract_features(rgb, depth, k)
    blob = f.to_bytes()
    back = Features.from_bytes(blob)
    assert back.intrinsics == f.intrinsics and back.depth_coverage == f.depth_coverage
    np.testing.assert_array_equal(back.keypoints, f.keypoints)
    np.testing.assert_array_equal(back.descriptors, f.descriptors)
    np.testing.assert_array_equal(back.points, f.points)  # NaN rows included
    empty = Features.from_bytes(extract_features(rgb, None, k).to_bytes())
    assert len(empty) == 0
    flipped = bytearray(blob)
    flipped[len(blob) // 2] ^= 0x40
    with pytest.raises(FeatureFormatError, match='checksum'):
        Features.from_bytes(bytes(flipped))
    with pytest.raises(FeatureFormatError, match='not a dad_ros feature blob'):
        Features.from_bytes(b'\x89PNG\r\n\x1a\n' + bytes(100))
    with pytest.raises(FeatureFormatError, match='truncated'):
        Features.from_bytes(blob[:20])
    with pytest.raises(FeatureFormatError, match='checksum'):
        Features.from_bytes(blob[:-100])
    newer = bytearray(blob)
    newer[7] = ord('2')
    with pytest.raises(FeatureFormatError, match='version 2'):
        Features.from_bytes(bytes(newer))


def test_more_sift_scale_levels_detect_more_and_still_give_the_true_pose() -> None:
    """`sift_octave_layers` / `sift_precise_upscale` (issue 20): other keypoints, same geometry."""
    from dad_ros.sim.pairs import plan_pairs, render_all
    from dad_ros.util.se3 import transform_error
    from dad_ros.verify import verify

    spec_list = plan_pairs(3, 'forest', n_true=1, n_false=0, size=(320, 240), max_distance=1.0,
                           max_yaw_deg=10)
    finer = VerifyConfig(sift_octave_layers=5, sift_precise_upscale=True)
    for pair in render_all(spec_list):
        plain = extract_features(pair.query_rgb, pair.query_depth, pair.intrinsics)
        query = extract_features(pair.query_rgb, pair.query_depth, pair.intrinsics, finer)
        match = extract_features(pair.match_rgb, pair.match_depth, pair.intrinsics, finer)
        assert query.descriptors.dtype == np.uint8 and len(query) > len(plain)
        result = verify(query, match, finer)
        assert result.accepted, (pair.spec.id, result.reason)
        err_t, err_r = transform_error(result.T_match_query, pair.spec.truth())
        assert err_t <= 0.2 and err_r <= 2.0, (pair.spec.id, err_t, err_r)
    with pytest.raises(ConfigError, match='sift_octave_layers'):
        VerifyConfig(sift_octave_layers=0)
