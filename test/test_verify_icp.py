"""ICP on depth clouds seeded by a visual pose: refines a near pose, exposes a wrong one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import invert, make_transform, se3_exp, transform_error
from dad_ros.verify.icp import depth_cloud, register

pytest.importorskip('small_gicp')

TRUTH = make_transform([0.4, 0.0, 0.9], [0.0, math.sin(0.08), 0.0, math.cos(0.08)])


def forest_cloud(rng: np.random.Generator) -> np.ndarray:
    """Match-camera points (optical frame): a ground plane and a few vertical trunks."""
    ground = np.stack([rng.uniform(-6, 6, 6000), np.full(6000, 1.5), rng.uniform(1, 14, 6000)], 1)
    trunks = []
    for cx, cz in ((-2.0, 5.0), (1.5, 7.0), (3.0, 4.0), (-3.5, 9.0), (0.5, 11.0)):
        a, y = rng.uniform(0, 2 * math.pi, 1500), rng.uniform(-3.0, 1.5, 1500)
        trunks.append(np.stack([cx + 0.2 * np.cos(a), y, cz + 0.2 * np.sin(a)], 1))
    return np.concatenate([ground, *trunks])


def test_icp_refines_a_nearby_visual_pose() -> None:
    rng = np.random.default_rng(0)
    match = forest_cloud(rng)
    query = match @ invert(TRUTH)[:3, :3].T + invert(TRUTH)[:3, 3]
    query = query + rng.normal(0, 0.005, query.shape)
    rough = TRUTH @ se3_exp([0.08, -0.03, 0.1, 0.01, 0.02, -0.01])
    result = register(query, match, rough)
    err_t, err_r = transform_error(result.T_match_query, TRUTH)
    assert result.converged and err_t < 0.02 and err_r < 0.3
    assert result.overlap > 0.9 and result.rms_m < 0.05


def test_a_wrong_visual_pose_leaves_little_overlap() -> None:
    rng = np.random.default_rng(1)
    match = forest_cloud(rng)
    query = match @ invert(TRUTH)[:3, :3].T + invert(TRUTH)[:3, 3]
    wrong = TRUTH @ se3_exp([1.5, 0.0, -2.0, 0.0, math.radians(25), 0.0])
    right = register(query, match, TRUTH)
    bad = register(query, match, wrong)
    assert bad.overlap < right.overlap - 0.3
    assert transform_error(bad.T_match_query, TRUTH)[0] > 0.3


def test_depth_cloud_lifts_valid_pixels_only() -> None:
    k = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, :10] = np.nan
    depth[0, 20] = 50.0  # beyond range
    cloud = depth_cloud(depth, k, max_depth_m=20.0, stride=1)
    assert len(cloud) == 48 * 54 - 1
    assert np.allclose(cloud[:, 2], 2.0)
