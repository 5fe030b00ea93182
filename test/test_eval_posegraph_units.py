"""Pose-graph inputs whose mistakes no optimiser would show: nominal sigmas and stamp matching.

A nominal covariance with sigma instead of sigma squared, or candidate / edge ends matched with
the default stamp tolerance instead of the one asked for, still gives a graph that optimises;
only the numbers are wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.util.se3 import make_transform
from dad_ros.verify.edge import LoopEdge


def _line(n: int = 10) -> Trajectory:
    """Nodes 1 m and 1 s apart along x."""
    poses = np.array([make_transform([float(i), 0.0, 0.0], [0, 0, 0, 1]) for i in range(n)])
    return Trajectory.from_poses(np.arange(n, dtype=float), poses)


def test_nominal_covariance_is_the_squared_sigmas_translation_first() -> None:
    cov = pg.nominal_covariance(0.5, 3.0)
    np.testing.assert_allclose(cov, np.diag([0.25] * 3 + [math.radians(3.0) ** 2] * 3),
                               rtol=1e-12, atol=0)


def test_candidates_are_matched_to_nodes_within_the_tolerance_asked_for() -> None:
    truth = _line()
    late = [Candidate(query_id=9, query_stamp=8.2, match_id=2, match_stamp=1.2,
                      match_session=1, score=0.9, rank=1)]
    with pytest.raises(LoopDataError):
        pg.candidate_factors(late, truth, 0.5, 3.0)  # 0.2 s off: beyond the default 0.05 s
    (factor,) = pg.candidate_factors(late, truth, 0.5, 3.0, tolerance=0.3)
    assert (factor.match_row, factor.query_row) == (1, 8)
    np.testing.assert_array_equal(factor.T_match_query, np.eye(4))
    np.testing.assert_allclose(factor.covariance, pg.nominal_covariance(0.5, 3.0))


def test_edges_are_matched_to_nodes_within_the_tolerance_asked_for() -> None:
    truth = _line()
    t = make_transform([0.1, 0.0, 0.0], [0, 0, 0, 1])
    edge = LoopEdge(query_stamp=7.2, match_stamp=2.2, query_id=8, match_id=3,
                    T_match_query=t, covariance=np.eye(6) * 1e-4, inliers=40, matches=80,
                    score=0.9, rms=0.01)
    with pytest.raises(LoopDataError):
        pg.edge_factors([edge], truth)
    (factor,) = pg.edge_factors([edge], truth, verdicts=[False], tolerance=0.3)
    assert (factor.match_row, factor.query_row, factor.correct) == (2, 7, False)
    np.testing.assert_array_equal(factor.T_match_query, t)


def test_trajectory_error_is_the_rms_of_known_offsets() -> None:
    truth = _line(6)
    offsets = np.array([0.0, 0.1, -0.2, 0.3, 0.0, -0.4])  # along y, metres
    est = truth.poses.copy()
    est[:, 1, 3] += offsets
    yaw = math.radians(2.0)
    est[3, :3, :3] = est[3, :3, :3] @ make_transform([0, 0, 0], [0, 0, math.sin(yaw / 2),
                                                                 math.cos(yaw / 2)])[:3, :3]
    got = pg.trajectory_error(est, truth)
    assert got.ate_rmse_m == pytest.approx(math.sqrt(np.mean(offsets ** 2)), rel=1e-12)
    assert got.max_error_m == pytest.approx(0.4, rel=1e-12)
    assert got.rotation_rmse_deg == pytest.approx(math.sqrt(4.0 / 6), rel=1e-9)
    assert got.ate_aligned_rmse_m < got.ate_rmse_m  # the best rigid fit can only help
    shifted = truth.poses.copy()
    shifted[:, 1, 3] += 0.3
    rigid = pg.trajectory_error(shifted, truth)
    assert rigid.ate_rmse_m == pytest.approx(0.3) and rigid.ate_aligned_rmse_m < 1e-9
    with pytest.raises(LoopDataError, match='5 estimated poses for 6 nodes'):
        pg.trajectory_error(est[:5], truth)


def test_alignment_recovers_a_rigid_motion_of_a_3d_cloud() -> None:
    rng = np.random.default_rng(12)
    pts = rng.normal(size=(30, 3)) * 5 + 10.0  # far from the origin: centring matters
    motion = make_transform([3.0, -2.0, 1.0], [0.1, 0.2, 0.3, math.sqrt(1 - 0.14)])
    moved = pts @ motion[:3, :3].T + motion[:3, 3]
    np.testing.assert_allclose(pg.align_se3(pts, moved), motion, atol=1e-9)
    # a mirror image is not a rotation: the best proper rotation is returned
    mirrored = pts * np.array([1.0, 1.0, -1.0])
    fit = pg.align_se3(pts, mirrored)
    assert np.linalg.det(fit[:3, :3]) == pytest.approx(1.0)


def test_loop_noise_defaults_to_cauchy_and_none_is_plain_gaussian() -> None:
    import gtsam

    cov = np.diag([0.01, 0.02, 0.03, 1e-4, 2e-4, 3e-4])
    robust = pg.loop_noise(cov)
    assert isinstance(robust, gtsam.noiseModel.Robust)
    assert 'Cauchy' in str(robust) or 'cauchy' in str(robust).lower()
    assert not isinstance(pg.loop_noise(cov, 'none'), gtsam.noiseModel.Robust)
    assert isinstance(pg.loop_noise(cov, 'huber', 1.0), gtsam.noiseModel.Robust)
    for bad in (0.0, -1.0):
        with pytest.raises(LoopDataError, match=f'kernel width must be positive, got {bad}'):
            pg.loop_noise(cov, 'cauchy', bad)
    assert isinstance(pg.loop_noise(cov, 'cauchy', 0.5), gtsam.noiseModel.Robust)
    with pytest.raises(LoopDataError, match="kernel must be one of cauchy, huber, none, not 'x'"):
        pg.loop_noise(cov, 'x')


def test_covariances_a_pose_graph_cannot_use_are_refused() -> None:
    good = np.diag([1e-4] * 6)
    pg.check_covariance(good, 'ok')
    skew = good.copy()
    skew[0, 1], skew[1, 0] = 1e-6, 5e-7  # differ by half of themselves: not within rtol 1e-6
    with pytest.raises(LoopDataError, match='edge 1: the covariance is not symmetric positive '
                                            'definite'):
        pg.check_covariance(skew, 'edge 1')
    tiny = np.diag([1e-10] * 6)
    tiny[0, 1] = 2e-12  # positive definite, asymmetric by more than the 1e-12 tolerance
    with pytest.raises(LoopDataError):
        pg.check_covariance(tiny, 'edge 2')
    with pytest.raises(LoopDataError):
        pg.check_covariance(-good, 'edge 3')
