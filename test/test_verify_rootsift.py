"""RootSIFT matching (`VerifyConfig.root_sift`) on descriptors and a pair of known pose."""

from __future__ import annotations

import math

import numpy as np

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import invert, make_transform, transform_error
from dad_ros.verify import Features, VerifyConfig, verify
from dad_ros.verify.estimate import descriptor_distances, match_features

K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
TRUTH = make_transform([0.4, 0.05, 0.7], [0.0, math.sin(0.08), 0.0, math.cos(0.08)])


def _features(desc: np.ndarray) -> Features:
    n = len(desc)
    return Features(np.zeros((n, 2)), desc, np.full((n, 3), np.nan), K)


def test_rootsift_distance_is_the_hellinger_distance() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 256, (5, 128)), rng.integers(0, 256, (7, 128))
    dist = descriptor_distances(_features(a), _features(b), root_sift=True)
    la, lb = a.sum(axis=1), b.sum(axis=1)
    bc = np.sqrt(a[:, None, :] * b[None, :, :]).sum(axis=2) / np.sqrt(la[:, None] * lb[None])
    assert np.allclose(dist, 2.0 - 2.0 * bc, atol=1e-5)
    plain = descriptor_distances(_features(a), _features(b))
    assert np.allclose(plain, ((a[:, None] - b[None]) ** 2).sum(axis=2), rtol=1e-5)


def test_rootsift_matches_descriptors_whose_scale_changed() -> None:
    """L1 normalisation: a descriptor at half its magnitude still finds its twin."""
    rng = np.random.default_rng(1)
    base = rng.gamma(0.6, 30.0, 128)  # one texture seen at many contrasts: scale differs
    desc = (rng.uniform(0.5, 2.0, (200, 1)) * (base + rng.gamma(0.6, 8.0, (200, 128))))
    desc = desc.clip(0, 255)
    query = _features(np.round(0.5 * desc + rng.normal(0, 0.5, desc.shape)).clip(0, 255))
    match = _features(np.round(desc))
    query = Features(rng.uniform(0, 300, (200, 2)), query.descriptors, query.points, K)
    match = Features(rng.uniform(0, 300, (200, 2)), match.descriptors, match.points, K)
    q_root, m_root = match_features(query, match, distances=descriptor_distances(
        query, match, root_sift=True))
    assert len(q_root) > 180 and np.mean(q_root == m_root) > 0.99
    q_plain, m_plain = match_features(query, match)
    assert np.sum(q_plain == m_plain) < len(q_root) / 2


def test_rootsift_verifies_a_pair_of_known_pose() -> None:
    rng = np.random.default_rng(2)
    n = 250
    xm = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 1.5, n), rng.uniform(3, 12, n)], 1)
    xq = xm @ invert(TRUTH)[:3, :3].T + invert(TRUTH)[:3, 3]

    def pixels(x: np.ndarray) -> np.ndarray:
        return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)

    desc = rng.integers(0, 256, (n, 128))
    wrong = rng.random(n) < 0.3
    desc_q = np.where(wrong[:, None], rng.integers(0, 256, (n, 128)), desc)
    query = Features(pixels(xq) + rng.normal(0, 0.3, (n, 2)), desc_q, xq, K)
    match = Features(pixels(xm), desc, xm, K)
    result = verify(query, match, VerifyConfig(root_sift=True))
    assert result.accepted, result.reason
    err_t, err_r = transform_error(result.T_match_query, TRUTH)
    assert err_t < 0.03 and err_r < 0.3
    assert result.inliers >= 0.6 * n
