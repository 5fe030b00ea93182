"""Pose estimation of verification: geometry, conventions, rejections, base-frame conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.data.frame import Intrinsics
from dad_ros.sim.pairs import plan_pairs, render_all
from dad_ros.util.se3 import (
    OPTICAL_IN_BODY,
    adjoint,
    invert,
    make_transform,
    se3_exp,
    se3_log,
    transform_error,
)
from dad_ros.verify import Features, VerifyConfig, extract_features, verify

K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


def _truth() -> np.ndarray:
    return make_transform([0.6, -0.1, 1.2], [0.0, math.sin(0.09), 0.0, math.cos(0.09)])


def _synthetic_pair(rng: np.random.Generator, n: int = 300, outliers: float = 0.3,
                    noise_px: float = 0.0) -> tuple[Features, Features, np.ndarray]:
    """Features of points seen from two cameras, T_match_query known, some wrong matches."""
    t_mq = _truth()
    xm = np.stack([rng.uniform(-5, 5, n), rng.uniform(-2, 1.5, n), rng.uniform(3, 12, n)], 1)
    xq = xm @ invert(t_mq)[:3, :3].T + invert(t_mq)[:3, 3]

    def pixels(x):
        return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)

    desc = rng.integers(0, 256, (n, 128))
    desc_q = desc.copy()
    wrong = rng.random(n) < outliers
    desc_q[wrong] = rng.integers(0, 256, (int(wrong.sum()), 128))
    pm = pixels(xm)
    pq = pixels(xq) + rng.normal(0, noise_px, (n, 2)) if noise_px else pixels(xq)
    # shuffle the query side so indices carry no information
    order = rng.permutation(n)
    query = Features(pq[order], desc_q[order], xq[order], K)
    match = Features(pm, desc, xm, K)
    return query, match, t_mq


def test_exact_geometry_is_recovered_with_outliers() -> None:
    rng = np.random.default_rng(4)
    query, match, truth = _synthetic_pair(rng, noise_px=0.3)
    result = verify(query, match)
    assert result.accepted, result.reason
    err_t, err_r = transform_error(result.T_match_query, truth)
    assert err_t < 0.02 and err_r < 0.2
    assert 150 < result.inliers <= result.matches
    cov = result.covariance
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov)[0] > 0


def test_reverse_pair_gives_the_inverse_transform() -> None:
    rng = np.random.default_rng(5)
    query, match, truth = _synthetic_pair(rng, noise_px=0.3)
    forward = verify(query, match)
    backward = verify(match, query)
    assert forward.accepted and backward.accepted
    err_t, err_r = transform_error(forward.T_match_query @ backward.T_match_query, np.eye(4))
    assert err_t < 0.03 and err_r < 0.3


def test_covariance_follows_the_noise_not_a_constant() -> None:
    rng = np.random.default_rng(6)
    base = VerifyConfig(depth_sigma_rel2=0.0, cov_floor_t_m=1e-6, cov_floor_r_rad=1e-8)
    pair = _synthetic_pair(rng, noise_px=0.3)[:2]
    quiet = verify(*pair, base.replace(pixel_sigma=0.3))
    loud = verify(*pair, base.replace(pixel_sigma=1.2))
    noisy_depth = verify(*pair, base.replace(pixel_sigma=0.3, depth_sigma_rel2=0.003))
    few = verify(*_synthetic_pair(rng, n=60, noise_px=0.3)[:2], base.replace(pixel_sigma=0.3))
    assert all(v.accepted for v in (quiet, loud, noisy_depth, few))
    tq, tl, td, tf = (np.trace(v.covariance[:3, :3]) for v in (quiet, loud, noisy_depth, few))
    assert tl == pytest.approx(16 * tq, rel=0.05)  # 4x the pixel noise: 16x the variance
    assert td > 1.5 * tq  # far points' depth noise counts too
    assert tf > 2 * tq  # a fifth of the points: a larger covariance
    assert not np.allclose(quiet.covariance, np.eye(6) * quiet.covariance[0, 0])
    # the default floor keeps even a near-perfect fit from a singular or zero covariance
    exact = verify(*_synthetic_pair(rng, noise_px=0.0)[:2])
    assert np.linalg.eigvalsh(exact.covariance)[0] >= 0.9e-8


def _scaled(pair: tuple[Features, Features, np.ndarray], scale: float,
            ) -> tuple[Features, Features]:
    """The same pair with the scene and the baseline `scale` times larger: identical pixels."""
    query, match, _ = pair
    return (Features(query.keypoints, query.descriptors, query.points * scale, K),
            Features(match.keypoints, match.descriptors, match.points * scale, K))


def test_covariance_is_spd_and_larger_for_far_points_at_equal_pixel_residuals() -> None:
    """Depth noise (sigma_z ~ Z^2) makes a farther scene less certain than its pixels say.

    Scaling the scene and the baseline together leaves every pixel, and so every pixel
    residual, unchanged: without depth noise the rotation covariance is then the same (pixels
    constrain directions) and the translation's grows with the scale squared; with depth
    noise both grow faster, and the far scene is the less certain one.
    """
    rng = np.random.default_rng(11)
    pair = _synthetic_pair(rng, noise_px=0.3)
    pixels_only = VerifyConfig(depth_sigma_rel2=0.0, cov_floor_t_m=1e-6, cov_floor_r_rad=1e-8)
    with_depth = pixels_only.replace(depth_sigma_rel2=0.001)
    covs, inliers = {}, {}
    for cfg_name, cfg in (('pixels', pixels_only), ('depth', with_depth)):
        for scale in (0.5, 2.0):
            result = verify(*_scaled(pair, scale), cfg)
            assert result.accepted and result.covariance is not None, result.reason
            covs[cfg_name, scale], inliers[cfg_name, scale] = result.covariance, result.inliers
    for cov in covs.values():
        assert np.allclose(cov, cov.T)
        assert np.linalg.eigvalsh(cov)[0] > 0
    assert inliers['pixels', 0.5] == inliers['pixels', 2.0]
    rot = {key: np.trace(cov[3:, 3:]) for key, cov in covs.items()}
    trans = {key: np.trace(cov[:3, :3]) for key, cov in covs.items()}
    assert rot['pixels', 2.0] == pytest.approx(rot['pixels', 0.5], rel=0.05)
    assert trans['pixels', 2.0] == pytest.approx(16 * trans['pixels', 0.5], rel=0.05)
    assert rot['depth', 2.0] > 1.2 * rot['depth', 0.5]  # 1.36x measured
    assert trans['depth', 2.0] > 1.2 * 16 * trans['depth', 0.5]  # 1.59x measured


def test_base_frame_conversion_conjugates_pose_and_covariance() -> None:
    rng = np.random.default_rng(7)
    query, match, truth = _synthetic_pair(rng, noise_px=0.3)
    result = verify(query, match)
    t_base, cov_base = result.in_base()
    c = OPTICAL_IN_BODY
    np.testing.assert_allclose(t_base, c @ result.T_match_query @ invert(c), atol=1e-12)
    # optical z (forward) becomes base x: the forward motion shows up as +x in the base frame
    assert t_base[0, 3] == pytest.approx(result.T_match_query[2, 3])
    # a right perturbation in the optical frame is the adjoint-mapped one in the base frame
    delta = rng.normal(0, 0.01, 6)
    lhs = c @ (result.T_match_query @ se3_exp(delta)) @ invert(c)
    np.testing.assert_allclose(se3_log(invert(t_base) @ lhs), adjoint(c) @ delta, atol=1e-6)
    np.testing.assert_allclose(cov_base, adjoint(c) @ result.covariance @ adjoint(c).T)
    mount = make_transform([0.2, 0.0, 1.1], [0.0, 0.0, 0.0, 1.0]) @ OPTICAL_IN_BODY
    edge = result.to_edge(10.0, 2.0, 7, 3, 0.8, camera_to_base=mount)
    np.testing.assert_allclose(edge.T_match_query,
                               mount @ result.T_match_query @ invert(mount), atol=1e-12)
    assert edge.inliers == result.inliers and edge.score == 0.8


def test_degenerate_inputs_are_clean_rejections() -> None:
    rng = np.random.default_rng(8)
    query, match, _ = _synthetic_pair(rng)
    empty = Features(np.zeros((0, 2)), np.zeros((0, 128)), np.zeros((0, 3)), K, 0.0)
    blank = Features(np.zeros((0, 2)), np.zeros((0, 128)), np.zeros((0, 3)), K, 0.4)
    few_q, few_m, _ = _synthetic_pair(rng, n=3, outliers=0.0)
    no_depth = Features(match.keypoints, match.descriptors, np.full_like(match.points, np.nan),
                        K)
    dense_q, dense_m, _ = _synthetic_pair(rng, n=8000, outliers=0.0)
    box = np.all(np.abs(dense_q.keypoints - [160, 120]) < 8, axis=1)  # a 16x16 px patch
    clustered_q = Features(dense_q.keypoints[box], dense_q.descriptors[box],
                           dense_q.points[box], K)
    cases = {
        'no valid depth in the match image': (query, empty),
        'too few features in the query image': (blank, match),
        'too few features in the match image': (few_q, few_m),
        'too few 3-D matches': (query, no_depth),
        'inliers clustered': (clustered_q, dense_m),
    }
    one_way = VerifyConfig(both_directions=False)
    for expected, (q, m) in cases.items():
        result = verify(q, m, one_way if expected == 'too few 3-D matches' else None)
        assert not result.accepted, expected
        assert result.reason_key == expected, result.reason
        assert result.T_match_query is None and result.covariance is None
        with pytest.raises(ValueError, match='rejected'):
            result.in_base()
    # the other direction lifts the query's keypoints instead: a match without depth verifies
    both = verify(query, no_depth)
    assert both.accepted and both.estimate.method.endswith('reversed')


@pytest.fixture(scope='module')
def rendered():
    specs = plan_pairs(3, 'forest', n_true=5, n_false=2, size=(320, 240), max_distance=1.2,
                       max_yaw_deg=12) + plan_pairs(4, 'plantation', n_true=0, n_false=2,
                                                    size=(320, 240))
    cfg = VerifyConfig()
    out = []
    for pair in render_all(specs):
        out.append((pair.spec,
                    extract_features(pair.query_rgb, pair.query_depth, pair.intrinsics, cfg),
                    extract_features(pair.match_rgb, pair.match_depth, pair.intrinsics, cfg)))
    return out


def test_rendered_true_pairs_within_targets_and_false_pairs_rejected(rendered) -> None:
    good = 0
    for spec, query, match in rendered:
        result = verify(query, match)
        if not spec.is_true:
            assert not result.accepted, (spec.id, result.inliers)
            continue
        if result.accepted:
            err_t, err_r = transform_error(result.T_match_query, spec.truth())
            assert err_t < 0.5 and err_r < 5.0, (spec.id, err_t, err_r)  # never a wrong loop
            good += err_t <= 0.2 and err_r <= 2.0
    assert good >= 3  # of 5 short-baseline revisits at 320x240


def test_rendered_pair_and_reverse_are_inverse(rendered) -> None:
    checked = 0
    for spec, query, match in rendered:
        forward, backward = verify(query, match), verify(match, query)
        if spec.is_true and forward.accepted and backward.accepted:
            err_t, err_r = transform_error(forward.T_match_query @ backward.T_match_query,
                                           np.eye(4))
            assert err_t < 0.1 and err_r < 1.0, spec.id
            checked += 1
    assert checked >= 2


def test_kabsch_triples_are_distinct_and_uniform() -> None:
    from collections import Counter

    from dad_ros.verify.estimate import _triples

    draws = _triples(np.random.default_rng(1), 5, 60_000)
    assert draws.shape == (60_000, 3) and draws.min() == 0 and draws.max() == 4
    assert np.all(draws[:, 0] != draws[:, 1]) and np.all(draws[:, 1] != draws[:, 2])
    assert np.all(draws[:, 0] != draws[:, 2])
    counts = np.array(list(Counter(map(tuple, draws.tolist())).values()))
    assert len(counts) == 60  # every ordered triple of 5 indices occurs
    chi2 = float(((counts - 1000) ** 2 / 1000).sum())
    assert chi2 < 100  # 59 degrees of freedom: the 99.9 % quantile is 99.6


def test_kabsch_fallback_recovers_the_pose_from_3d_matches() -> None:
    from dad_ros.verify.estimate import _Context

    query, match, truth = _synthetic_pair(np.random.default_rng(8), outliers=0.4)
    est = _Context(query, match, VerifyConfig()).kabsch(np.random.default_rng(0))
    assert est.method == 'kabsch' and est.T_match_query is not None
    err_t, err_r = transform_error(est.T_match_query, truth)
    assert err_t < 0.01 and err_r < 0.1 and est.inliers > 100


def _trunk_pair(rng: np.random.Generator, n_trunk: int = 20, n_coincidences: int = 2,
                n_outliers: int = 60) -> tuple[Features, Features, np.ndarray, np.ndarray]:
    """Matches on one trunk, a few coincidences that fit a wrong pose, and random outliers.

    The trunk is a vertical line 8 m ahead of the match camera: rotating the query about it
    moves none of its points, so the trunk alone cannot tell the true pose from `wrong` (the
    truth turned 25 degrees about the trunk: 2.9 m and 25 degrees away). Two coincidental
    matches elsewhere in the image fit `wrong` exactly: the pose with the most inliers is the
    wrong one, supported by a line in the image plus two points (how a 4.5 m wrong loop with
    12 inliers passed the old spread test on generated forest pairs).
    """
    truth = _truth()
    axis_point = np.array([0.3, 0.0, 8.0])
    turn = make_transform([0.0, 0.0, 0.0], [0.0, math.sin(math.radians(12.5)), 0.0,
                                            math.cos(math.radians(12.5))])
    about_trunk = (make_transform(axis_point, [0, 0, 0, 1]) @ turn
                   @ make_transform(-axis_point, [0, 0, 0, 1]))
    wrong = about_trunk @ truth
    trunk = np.stack([np.full(n_trunk, 0.3), np.linspace(-2.5, 1.2, n_trunk),
                      np.full(n_trunk, 8.0)], 1)
    # seen across the image from the trunk (which the query sees on its left)
    elsewhere_q = np.array([[2.5, -0.8, 7.0], [1.8, 0.9, 8.5], [2.2, 0.2, 6.0]])[:n_coincidences]
    elsewhere = _transform(wrong, elsewhere_q)
    junk = np.stack([rng.uniform(-5, 5, n_outliers), rng.uniform(-2, 1.5, n_outliers),
                     rng.uniform(3, 12, n_outliers)], 1)
    xm = np.concatenate([trunk, elsewhere, junk])
    xq = np.concatenate([_transform(invert(truth), trunk), elsewhere_q,
                         rng.uniform([-5, -2, 3], [5, 1.5, 12], (n_outliers, 3))])

    def pixels(x: np.ndarray) -> np.ndarray:
        return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)

    desc = rng.integers(0, 256, (len(xm), 128))
    query = Features(pixels(xq) + rng.normal(0, 0.2, (len(xq), 2)), desc, xq, K)
    match = Features(pixels(xm), desc, xm, K)
    return query, match, truth, wrong


def _transform(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ t[:3, :3].T + t[:3, 3]


def test_inliers_on_one_trunk_plus_coincidences_are_not_a_loop() -> None:
    """The trunk ambiguity: rejected as clustered, where the untrimmed spread accepted it."""
    query, match, truth, wrong = _trunk_pair(np.random.default_rng(11))
    err_t, err_r = transform_error(wrong, truth)
    assert err_t > 1.0 and err_r > 20.0  # a wrong loop by any standard
    untrimmed = verify(query, match, VerifyConfig(spread_trim=0))
    assert untrimmed.accepted and untrimmed.inliers >= 20  # the failure, reproduced
    assert untrimmed.T_match_query is not None
    err_t, err_r = transform_error(untrimmed.T_match_query, truth)
    assert err_t > 1.0 and err_r > 20.0
    result = verify(query, match)
    assert not result.accepted and result.reason_key == 'inliers clustered', result.reason
    # the same trunk with enough support elsewhere to pin the rotation is still a loop
    query, match, truth, _ = _trunk_pair(np.random.default_rng(12), n_coincidences=0)
    rng = np.random.default_rng(13)
    spread_q, spread_m, _ = _synthetic_pair(rng, n=40, outliers=0.0, noise_px=0.2)
    both = [Features(np.concatenate([a.keypoints, b.keypoints]),
                     np.concatenate([a.descriptors, b.descriptors]),
                     np.concatenate([a.points, b.points]), K)
            for a, b in ((query, spread_q), (match, spread_m))]
    result = verify(both[0], both[1])
    assert result.accepted and result.T_match_query is not None, result.reason
    err_t, err_r = transform_error(result.T_match_query, truth)
    assert err_t < 0.05 and err_r < 0.5


def test_inlier_spread_leaves_out_the_points_that_widen_it_most() -> None:
    from dad_ros.verify.estimate import inlier_spread

    rng = np.random.default_rng(3)
    line = np.stack([160 + rng.normal(0, 1.0, 20), np.linspace(20, 220, 20)], 1)
    widened = np.concatenate([line, [[20.0, 100.0], [300.0, 150.0]]])
    assert inlier_spread(widened, 320, 240) > 0.1
    assert inlier_spread(widened, 320, 240, trim=1) > 0.05  # one is not enough here
    assert inlier_spread(widened, 320, 240, trim=2) < 0.01
    uniform = rng.uniform([0, 0], [320, 240], (60, 2))
    assert inlier_spread(uniform, 320, 240, trim=2) > 0.8 * inlier_spread(uniform, 320, 240)
    assert inlier_spread(uniform[:4], 320, 240, trim=2) == 0.0  # too few left to measure
