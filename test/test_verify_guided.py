"""Guided re-matching and the reverse direction, on synthetic pairs of known pose."""

from __future__ import annotations

import math

import numpy as np

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import adjoint, invert, make_transform, se3_exp, se3_log, transform_error
from dad_ros.verify import Features, VerifyConfig, verify
from dad_ros.verify.estimate import Estimate, match_features, reversed_estimate
from dad_ros.verify.guided import guided_matches

K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
TRUTH = make_transform([0.5, -0.05, 0.8], [0.0, math.sin(0.1), 0.0, math.cos(0.1)])


def _pixels(x: np.ndarray) -> np.ndarray:
    return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)


def repetitive_pair(rng: np.random.Generator, n: int = 300, unique: int = 12,
                    noise_px: float = 0.3) -> tuple[Features, Features, np.ndarray]:
    """Points in view of both cameras whose descriptors come in look-alike twins.

    All but `unique` points share their descriptor (up to noise) with another point elsewhere
    in the image, as bark or a plantation's rows do: the image-wide ratio test rejects them,
    a window around the predicted pixel holds only one of the twins.
    Returns (query, match, true row of the query keypoint of each match point).
    """
    xm = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 1.5, n), rng.uniform(4, 12, n)], 1)
    xq = xm @ invert(TRUTH)[:3, :3].T + invert(TRUTH)[:3, 3]
    base = rng.integers(0, 256, ((n - unique) // 2 + unique, 128))
    desc = np.concatenate([base, base[unique:]])[:n]
    desc_m = np.clip(desc + rng.normal(0, 3, desc.shape), 0, 255)
    desc_q = np.clip(desc + rng.normal(0, 3, desc.shape), 0, 255)
    order = rng.permutation(n)
    query = Features(_pixels(xq)[order] + rng.normal(0, noise_px, (n, 2)), desc_q[order],
                     xq[order], K)
    match = Features(_pixels(xm), desc_m, xm, K)
    return query, match, np.argsort(order)


def test_guided_matching_finds_the_twins_the_ratio_test_drops() -> None:
    rng = np.random.default_rng(1)
    query, match, row_of = repetitive_pair(rng)
    q_plain, m_plain = match_features(query, match)
    assert len(q_plain) < 25  # the image-wide ratio test keeps little more than the unique
    q_idx, m_idx = guided_matches(query, match, invert(TRUTH), K.matrix(), 40.0, 0.9)
    correct = row_of[m_idx] == q_idx
    assert len(q_idx) > 200 and correct.mean() > 0.97
    assert len(np.unique(q_idx)) == len(q_idx)  # one match per query keypoint


def test_guided_matching_turns_a_rejection_into_an_accurate_loop() -> None:
    query, match, _ = repetitive_pair(np.random.default_rng(2), unique=6)
    plain = verify(query, match, VerifyConfig(guided=False, both_directions=False))
    assert not plain.accepted and plain.reason_key == 'too few inliers'
    guided = verify(query, match)
    assert guided.accepted, guided.reason
    assert guided.estimate.method.startswith('guided')
    err_t, err_r = transform_error(guided.T_match_query, TRUTH)
    assert err_t < 0.02 and err_r < 0.2 and guided.inliers > 150


def test_a_wrong_first_pose_does_not_guide_into_acceptance() -> None:
    """Guided by a pose 1 m / 10 deg off, the windows hold no true match: no loop results."""
    query, match, _ = repetitive_pair(np.random.default_rng(3))
    off = TRUTH @ se3_exp([1.0, 0.0, 0.3, 0.0, math.radians(10), 0.0])
    q_idx, m_idx = guided_matches(query, match, invert(off), K.matrix(), 40.0, 0.9)
    from dad_ros.verify.estimate import _Context

    est = _Context(query, match, VerifyConfig(), (q_idx, m_idx)).pnp()
    if est.T_match_query is not None and est.inliers >= VerifyConfig().min_inliers:
        err_t, _ = transform_error(est.T_match_query, TRUTH)
        assert err_t < 0.05  # whatever passes has found the true pose, not the wrong guess


def test_a_pair_and_its_reverse_give_inverse_transforms() -> None:
    query, match, _ = repetitive_pair(np.random.default_rng(4))
    forward, backward = verify(query, match), verify(match, query)
    assert forward.accepted and backward.accepted
    err_t, err_r = transform_error(forward.T_match_query @ backward.T_match_query, np.eye(4))
    assert err_t < 0.02 and err_r < 0.2


def test_the_other_direction_verifies_when_only_the_query_has_depth() -> None:
    query, match, _ = repetitive_pair(np.random.default_rng(5))
    flat = Features(match.keypoints, match.descriptors, np.full_like(match.points, np.nan), K)
    one_way = verify(query, flat, VerifyConfig(both_directions=False))
    assert not one_way.accepted
    both = verify(query, flat)
    assert both.accepted and both.estimate.method.endswith('reversed')
    err_t, err_r = transform_error(both.T_match_query, TRUTH)
    assert err_t < 0.02 and err_r < 0.2


def test_reversed_covariance_is_the_inverse_pose_covariance() -> None:
    """Monte Carlo: inv(T Exp(d)), d ~ N(0, C), scatters around inv(T) as Ad(T) C Ad(T)^T."""
    rng = np.random.default_rng(6)
    t = se3_exp([0.4, -0.2, 1.0, 0.1, 0.3, -0.2])
    a = rng.normal(size=(6, 6)) * 0.01
    cov = a @ a.T + np.eye(6) * 1e-5
    rev = reversed_estimate(Estimate(method='pnp', T_match_query=t, raw_covariance=cov))
    assert rev.method == 'pnp reversed'
    np.testing.assert_allclose(rev.T_match_query, invert(t), atol=1e-12)
    samples = rng.multivariate_normal(np.zeros(6), cov, 20000)
    deltas = np.array([se3_log(invert(rev.T_match_query) @ invert(t @ se3_exp(d)))
                       for d in samples])
    np.testing.assert_allclose(np.cov(deltas.T), adjoint(t) @ cov @ adjoint(t).T,
                               atol=3e-5 * np.abs(cov).max() / 1e-4)
