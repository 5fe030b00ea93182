"""Keypoints without depth (`VerifyConfig.detect_without_depth`): sparse depth still verifies."""

from __future__ import annotations

import numpy as np

from dad_ros.sim.pairs import plan_pairs, render_pair
from dad_ros.util.se3 import transform_error
from dad_ros.verify import VerifyConfig, extract_features, verify


def _pair():
    spec = plan_pairs(3, 'forest', n_true=1, n_false=0, size=(320, 240), max_distance=0.8,
                      max_yaw_deg=8)[0]
    return render_pair(spec)


def test_keypoints_outside_valid_depth_are_kept_without_a_point() -> None:
    pair = _pair()
    depth = pair.query_depth.copy()
    depth[:, 160:] = np.nan
    masked = extract_features(pair.query_rgb, depth, pair.intrinsics)
    full = extract_features(pair.query_rgb, depth, pair.intrinsics,
                            VerifyConfig(detect_without_depth=True))
    assert masked.keypoints[:, 0].max() < 164
    right = full.keypoints[:, 0] > 164
    assert right.sum() > 50 and not full.has_depth[right].any()
    assert full.has_depth[~right].mean() > 0.5
    # where depth is valid, the keypoints lift to the same points either way
    key = {tuple(np.round(k, 2)) for k in masked.keypoints[masked.has_depth]}
    shared = [i for i, k in enumerate(full.keypoints) if tuple(np.round(k, 2)) in key]
    assert len(shared) > 0.8 * len(key)


def test_depth_on_opposite_halves_verifies_with_keypoints_without_depth() -> None:
    """Match depth only on the left, query depth only on the right: each side's pixels are
    matched against the other's 3-D points (both directions)."""
    pair = _pair()
    qd, md = pair.query_depth.copy(), pair.match_depth.copy()
    qd[:, :160] = np.nan
    md[:, 160:] = np.nan
    truth = pair.spec.truth()
    results = {}
    for flag in (False, True):
        cfg = VerifyConfig(detect_without_depth=flag)
        q = extract_features(pair.query_rgb, qd, pair.intrinsics, cfg)
        m = extract_features(pair.match_rgb, md, pair.intrinsics, cfg)
        results[flag] = verify(q, m, cfg)
    full = results[True]
    assert full.accepted, full.reason
    err_t, err_r = transform_error(full.T_match_query, truth)
    assert err_t < 0.1 and err_r < 1.0
    masked = results[False]
    assert not masked.accepted or full.inliers > masked.inliers
