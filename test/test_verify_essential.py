"""The essential-matrix path (`VerifyConfig.essential`) on synthetic pairs of known pose."""

from __future__ import annotations

import math

import numpy as np

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import invert, make_transform, se3_log, transform_error
from dad_ros.verify import Features, VerifyConfig, verify
from dad_ros.verify import essential as ess
from dad_ros.verify.estimate import _Context

K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
TRUTH = make_transform([0.6, -0.05, 0.9], [0.0, math.sin(0.1), 0.0, math.cos(0.1)])
ESSENTIAL = VerifyConfig(essential=True, two_sided_min_inliers=15)


def _pixels(x: np.ndarray) -> np.ndarray:
    return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)


def _lift(px: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([(px[:, 0] - K.cx) / K.fx * z, (px[:, 1] - K.cy) / K.fy * z, z], 1)


def sparse_pair(rng: np.random.Generator, n: int = 200, with_depth: tuple[int, int] = (10, 10),
                noise_px: float = 0.5, depth_rel2: float = 0.001) -> tuple[Features, Features]:
    """Distinct points seen by both cameras; only a few keypoints per side have depth.

    `with_depth` = (match keypoints with depth, query keypoints with depth), on disjoint
    points, so neither PnP direction nor Kabsch has 15 3-D matches. Pixels carry `noise_px`
    noise and depths `depth_rel2 * Z^2`, as the covariance's noise model assumes.
    """
    xm = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 1.5, n), rng.uniform(3, 10, n)], 1)
    xq = xm @ invert(TRUTH)[:3, :3].T + invert(TRUTH)[:3, 3]
    desc = rng.integers(0, 256, (n, 128))
    px_m = _pixels(xm) + rng.normal(0, noise_px, (n, 2))
    px_q = _pixels(xq) + rng.normal(0, noise_px, (n, 2))
    z_m = np.full(n, np.nan)
    z_q = np.full(n, np.nan)
    order = rng.permutation(n)
    dm, dq = order[:with_depth[0]], order[with_depth[0]:sum(with_depth)]
    z_m[dm] = xm[dm, 2] + rng.normal(0, 1, len(dm)) * depth_rel2 * xm[dm, 2] ** 2
    z_q[dq] = xq[dq, 2] + rng.normal(0, 1, len(dq)) * depth_rel2 * xq[dq, 2] ** 2
    match = Features(px_m, desc, _lift(px_m, z_m), K)
    query = Features(px_q, np.clip(desc + rng.normal(0, 2, desc.shape), 0, 255),
                     _lift(px_q, z_q), K)
    return query, match


def test_relative_pose_recovers_rotation_and_direction() -> None:
    query, match = sparse_pair(np.random.default_rng(0), noise_px=0.2)
    pose, inliers = ess.relative_pose(match.keypoints.astype(float),
                                      query.keypoints.astype(float), K.matrix(), K.matrix(),
                                      1.5, 0.999, 1000)
    t_qm = invert(TRUTH)
    rot_err = np.linalg.norm(se3_log(np.block([[pose[:3, :3].T @ t_qm[:3, :3], np.zeros((3, 1))],
                                               [np.zeros((1, 3)), np.ones((1, 1))]]))[3:])
    direction = t_qm[:3, 3] / np.linalg.norm(t_qm[:3, 3])
    assert rot_err < math.radians(0.5)
    assert abs(np.linalg.norm(pose[:3, 3]) - 1.0) < 1e-6
    assert float(pose[:3, 3] @ direction) > math.cos(math.radians(2))
    assert inliers.mean() > 0.95


def test_triangulated_depths_fix_the_scale() -> None:
    query, match = sparse_pair(np.random.default_rng(1), noise_px=0.0, depth_rel2=0.0)
    t_qm = invert(TRUTH).copy()
    true_norm = float(np.linalg.norm(t_qm[:3, 3]))
    t_qm[:3, 3] /= true_norm  # what the essential matrix knows: the direction only
    rays_m = ess.normalised(match.keypoints.astype(float), K.matrix())
    rays_q = ess.normalised(query.keypoints.astype(float), K.matrix())
    scale, votes = ess.metric_scale(t_qm, rays_m, rays_q, match.points[:, 2].astype(float),
                                    query.points[:, 2].astype(float), 1.0)
    assert votes > 10 and abs(scale - true_norm) < 1e-4 * true_norm


def test_sparse_depth_on_both_sides_verifies_only_with_the_essential_path() -> None:
    query, match = sparse_pair(np.random.default_rng(2))
    plain = verify(query, match)
    assert not plain.accepted and plain.reason_key == 'too few 3-D matches'
    result = verify(query, match, ESSENTIAL)
    assert result.accepted, result.reason
    assert result.estimate.method == 'essential'
    assert result.inliers == 20  # both sides' 3-D matches count, each once
    err_t, err_r = transform_error(result.T_match_query, TRUTH)
    assert err_t < 0.05 and err_r < 0.5


def test_two_sided_ransac_counts_both_sides_without_the_essential_matrix() -> None:
    query, match = sparse_pair(np.random.default_rng(5))
    result = verify(query, match, VerifyConfig(two_sided=True, two_sided_min_inliers=15))
    assert result.accepted, result.reason
    assert result.estimate.method == 'two-sided' and result.inliers == 20
    err_t, err_r = transform_error(result.T_match_query, TRUTH)
    assert err_t < 0.05 and err_r < 0.5


def test_a_pair_and_its_reverse_give_inverse_transforms() -> None:
    query, match = sparse_pair(np.random.default_rng(6))
    forward = verify(query, match, ESSENTIAL)
    backward = verify(match, query, ESSENTIAL)
    assert forward.accepted and backward.accepted
    err_t, err_r = transform_error(forward.T_match_query @ backward.T_match_query, np.eye(4))
    assert err_t < 0.01 and err_r < 0.1


def test_the_sparse_paths_need_their_own_inlier_count() -> None:
    """20 inliers from the two sides pass a gate of 20 and fail one of 21."""
    query, match = sparse_pair(np.random.default_rng(2))
    assert verify(query, match, ESSENTIAL.replace(two_sided_min_inliers=20)).accepted
    result = verify(query, match, ESSENTIAL.replace(two_sided_min_inliers=21))
    assert not result.accepted and result.reason_key == 'too few 3-D matches'


def test_two_sided_covariance_matches_the_scatter_of_its_poses() -> None:
    """NEES of the raw (uninflated) covariance over noisy draws averages chi-square(6)'s 6."""
    rng = np.random.default_rng(3)
    values = []
    for _ in range(15):
        query, match = sparse_pair(rng, n=60, with_depth=(12, 12))
        est = _Context(query, match, ESSENTIAL.replace(two_sided_hypotheses=20)).essential()
        assert est.T_match_query is not None and est.raw_covariance is not None
        delta = se3_log(invert(est.T_match_query) @ TRUTH)
        values.append(float(delta @ np.linalg.solve(est.raw_covariance, delta)))
    # mean of 15 chi-square(6) draws: 6 +- 0.9 (1 sd); a covariance 2x off lands at 3 or 12
    assert 3.5 < float(np.mean(values)) < 9.5


def test_unrelated_geometry_is_not_a_loop() -> None:
    """Matching descriptors on points that do not share a rigid motion: rejected."""
    rng = np.random.default_rng(4)
    query, match = sparse_pair(rng, with_depth=(40, 40))
    order = rng.permutation(len(query))  # each descriptor now sits on another point
    shuffled = Features(query.keypoints[order], query.descriptors, query.points[order], K)
    result = verify(shuffled, match, ESSENTIAL.replace(two_sided=True, essential_iterations=1000))
    assert not result.accepted
