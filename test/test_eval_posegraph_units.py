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


def _circle(n: int = 12, radius: float = 4.0) -> Trajectory:
    """Nodes 1 s apart on a circle, heading along it (a loop back to the start)."""
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / n
        heading = a + math.pi / 2
        poses.append(make_transform([radius * math.cos(a), radius * math.sin(a), 0.0],
                                    [0, 0, math.sin(heading / 2), math.cos(heading / 2)]))
    return Trajectory.from_poses(np.arange(n, dtype=float), np.array(poses))


def _drifted_loop() -> tuple[pg.Odometry, list[pg.LoopFactor], Trajectory]:
    """Drifting odometry round a circle, one correct closing loop and one 3 m off."""
    truth = _circle()
    odometry = pg.simulate_odometry(truth, pg.DriftModel(translation_frac=0.05,
                                                         heading_deg_per_sqrt_m=3.0), seed=3)
    tight = np.diag([1e-4] * 3 + [1e-5] * 3)
    wrong = truth.relative(2, 8) @ make_transform([3.0, 0.0, 0.0], [0, 0, 0, 1])
    return odometry, [pg.LoopFactor(0, 11, truth.relative(0, 11), tight),
                      pg.LoopFactor(2, 8, wrong, tight)], truth


def test_loop_factors_default_to_a_cauchy_kernel_of_width_3() -> None:
    """The documented default: a residual of r sigma costs k^2/2 log(1 + (r/k)^2), k = 3."""
    import gtsam
    from gtsam.symbol_shorthand import X

    factor = pg.LoopFactor(0, 1, np.eye(4), np.eye(6) * 0.01)  # sigma 0.1 on every axis
    v = gtsam.Values()
    v.insert(X(0), pg._pose3(np.eye(4)))
    v.insert(X(1), pg._pose3(make_transform([1.2, 0.0, 0.0], [0, 0, 0, 1])))
    r, k = 1.2 / 0.1, 3.0
    cauchy = 0.5 * k ** 2 * math.log(1 + (r / k) ** 2)
    assert pg.loop_factor(factor).error(v) == pytest.approx(cauchy, rel=1e-9)
    assert pg.loop_factor(factor, 'huber').error(v) == pytest.approx(k * r - k ** 2 / 2)
    assert pg.loop_factor(factor, 'none').error(v) == pytest.approx(r ** 2 / 2)


def test_huber_weight_is_k_over_r_for_widths_below_one() -> None:
    """The guard against r = 0 must not floor r at 1: with k = 0.5, r = 0.8 weighs 0.625."""
    np.testing.assert_allclose(pg.kernel_weight('huber', 0.5, np.array([0.25, 0.5, 0.8, 2.0])),
                               [1.0, 1.0, 0.625, 0.25], rtol=1e-12)
    for kernel in ('cauchy', 'huber', 'none'):  # float64 weights even for integer residuals
        assert pg.kernel_weight(kernel, 3.0, [0, 3]).dtype == np.float64


def test_covariance_symmetry_is_checked_to_a_relative_1e_6() -> None:
    """Off-diagonal pairs may differ by a millionth of themselves, not by ten millionths more."""
    base = np.diag([1e-4] * 6)
    close, far, flipped = base.copy(), base.copy(), base.copy()
    close[0, 1], close[1, 0] = 1e-5, 1e-5 * (1 + 5e-7)
    far[0, 1], far[1, 0] = 1e-5, 1e-5 * (1 + 3e-6)  # within numpy's default rtol of 1e-5
    flipped[0, 1], flipped[1, 0] = 1e-5, -1e-5  # within any rtol of 1 or more
    pg.check_covariance(close, 'close')
    for name, cov in (('far', far), ('flipped', flipped)):
        with pytest.raises(LoopDataError, match=f'{name}: the covariance is not symmetric'):
            pg.check_covariance(cov, name)


def test_the_aligned_ate_of_a_scaled_trajectory_is_its_rms_scale_error() -> None:
    """A rigid fit cannot undo scale: 10 % too large on a 2 m circle is 0.2 m at each node."""
    truth = _circle(8, radius=2.0)
    est = truth.poses.copy()
    est[:, :3, 3] = truth.positions.mean(axis=0) + 1.1 * (truth.positions
                                                         - truth.positions.mean(axis=0))
    got = pg.trajectory_error(est, truth)
    assert got.ate_aligned_rmse_m == pytest.approx(0.2, rel=1e-9)
    assert got.ate_rmse_m == pytest.approx(0.2, rel=1e-9)


def test_self_edges_are_skipped_and_the_others_keep_their_verdicts() -> None:
    truth = _line()
    cov = np.eye(6) * 1e-4

    def edge(query: float, match: float) -> LoopEdge:
        return LoopEdge(query_stamp=query, match_stamp=match, query_id=0, match_id=0,
                        T_match_query=np.eye(4), covariance=cov, inliers=40, matches=80,
                        score=0.9, rms=0.01)

    edges = [edge(3.0, 3.0), edge(7.0, 2.0), edge(4.0, 4.01), edge(9.0, 1.0)]
    got = pg.edge_factors(edges, truth, verdicts=[False, True, False, True])
    assert [(f.match_row, f.query_row, f.correct) for f in got] == [(2, 7, True), (1, 9, True)]
    unjudged = pg.edge_factors(edges, truth)
    assert [(f.match_row, f.query_row, f.correct) for f in unjudged] == [(2, 7, None),
                                                                        (1, 9, None)]


def test_two_nodes_make_a_graph_and_the_default_seed_is_the_settings_seed() -> None:
    truth = _line()
    two = pg.simulate_odometry(truth.subset([0, 1]))
    assert two.increments.shape == (1, 4, 4) and two.covariances.shape == (1, 6, 6)
    with pytest.raises(LoopDataError) as err:
        pg.simulate_odometry(truth.subset([4]))
    assert str(err.value) == 'a pose graph needs at least 2 nodes, got 1'
    # without a seed: the CLI's default run (GraphSettings().seed), not some other draw
    np.testing.assert_array_equal(pg.simulate_odometry(truth).increments,
                                  pg.simulate_odometry(truth, seed=pg.GraphSettings().seed)
                                  .increments)


def test_loops_must_join_nodes_of_the_graph_and_the_start_must_fit_it() -> None:
    odometry, loops, truth = _drifted_loop()
    n = len(truth)
    for match, query in ((n, 0), (0, n), (-1, 3), (3, -1)):
        with pytest.raises(LoopDataError) as err:
            pg.optimise(odometry, [pg.LoopFactor(match, query, np.eye(4), np.eye(6))],
                        truth.poses[0], kernel='none')
        assert str(err.value) == f'loop between nodes {match} and {query} of {n}'
    with pytest.raises(LoopDataError) as err:
        pg.optimise(odometry, loops, truth.poses[0], initial=truth.poses[1:])
    assert str(err.value) == f'initial estimate must be [{n}, 4, 4], got ({n - 1}, 4, 4)'
    # the first and the last node are in the graph, as either end of a loop
    ends = [pg.LoopFactor(0, n - 1, truth.relative(0, n - 1), np.eye(6) * 1e-4),
            pg.LoopFactor(n - 1, 0, truth.relative(n - 1, 0), np.eye(6) * 1e-4)]
    assert pg.optimise(odometry, ends, truth.poses[0]).loop_residuals.shape == (2,)


def test_a_bare_optimise_is_the_default_settings_run_and_converged() -> None:
    """Without a kernel or cap it runs GraphSettings()' Cauchy graph, to LM's tolerance."""
    odometry, loops, truth = _drifted_loop()
    s = pg.GraphSettings()
    bare = pg.optimise(odometry, loops, truth.poses[0])
    explicit = pg.optimise(odometry, loops, truth.poses[0], None, s.kernel, s.kernel_k,
                           s.max_iterations)
    np.testing.assert_array_equal(bare.poses, explicit.poses)
    r = bare.loop_residuals
    np.testing.assert_allclose(bare.loop_weights, 1 / (1 + (r / 3.0) ** 2), rtol=1e-12)
    assert bare.loop_weights[0] > 0.5 > pg.REJECTED_WEIGHT > bare.loop_weights[1]
    np.testing.assert_allclose(bare.poses[0], truth.poses[0], atol=1e-6)  # the anchored node
    # converged: starting again from the solution gains (almost) nothing
    again = pg.optimise(odometry, loops, truth.poses[0], initial=bare.poses)
    assert again.initial_error == pytest.approx(bare.final_error, rel=1e-9)
    assert again.final_error == pytest.approx(bare.final_error, rel=1e-6)
    assert bare.iterations < s.max_iterations
    capped = pg.optimise(odometry, loops, truth.poses[0], max_iterations=1)
    assert capped.iterations == 1 and capped.final_error > bare.final_error


def test_the_default_iteration_cap_is_what_the_solver_gets(monkeypatch) -> None:
    """GraphSettings' cap reaches LM by default: no test graph needs 100 iterations to show it."""
    import gtsam

    made: list[gtsam.LevenbergMarquardtParams] = []

    class Params(gtsam.LevenbergMarquardtParams):  # records each LM setting optimise builds
        def __init__(self) -> None:
            super().__init__()
            made.append(self)

    monkeypatch.setattr(gtsam, 'LevenbergMarquardtParams', Params)
    odometry, loops, truth = _drifted_loop()
    pg.optimise(odometry, loops, truth.poses[0])
    pg.optimise(odometry, loops, truth.poses[0], max_iterations=7)
    assert [p.getMaxIterations() for p in made] == [pg.GraphSettings().max_iterations, 7]
    assert pg.GraphSettings().max_iterations == 100


def test_the_kernel_width_asked_for_reaches_every_loop_factor() -> None:
    odometry, loops, truth = _drifted_loop()
    narrow = pg.optimise(odometry, loops, truth.poses[0], kernel_k=1.0)
    r = narrow.loop_residuals
    np.testing.assert_allclose(narrow.loop_weights, 1 / (1 + r ** 2), rtol=1e-12)
    # the graph's cost is the Cauchy cost of width 1 (k^2/2 log(1 + r^2)), not of width 3
    wide = pg.optimise(odometry, loops, truth.poses[0], initial=narrow.poses, max_iterations=0)
    assert narrow.final_error < wide.initial_error
    import gtsam
    from gtsam.symbol_shorthand import X

    v = gtsam.Values()
    for row in (2, 8):
        v.insert(X(row), pg._pose3(narrow.poses[row]))
    assert pg.loop_factor(loops[1], 'cauchy', 1.0).error(v) == pytest.approx(
        0.5 * math.log(1 + r[1] ** 2), rel=1e-6)


def test_the_anchor_prior_holds_the_first_node_to_a_micrometre() -> None:
    """A start moved 1 m costs the anchor prior 0.5 (1 m / ANCHOR_SIGMA)^2 more, nothing else."""
    odometry, loops, truth = _drifted_loop()
    start = odometry.integrate(truth.poses[0])
    shift = make_transform([1.0, 0.0, 0.0], [0, 0, 0, 1])
    here = pg.optimise(odometry, loops, truth.poses[0], initial=start, max_iterations=0)
    moved = pg.optimise(odometry, loops, truth.poses[0], initial=shift @ start, max_iterations=0)
    assert moved.initial_error - here.initial_error == pytest.approx(
        0.5 / pg.ANCHOR_SIGMA ** 2, rel=1e-6)


def test_a_loop_the_odometry_agrees_with_has_a_zero_residual() -> None:
    truth = _circle()
    exact = pg.Odometry(pg.true_increments(truth), np.array([np.eye(6) * 1e-4] * 11))
    loop = pg.LoopFactor(0, 11, truth.relative(0, 11), np.eye(6) * 1e-4)
    result = pg.optimise(exact, [loop], truth.poses[0])
    assert result.loop_residuals[0] < 1e-6 and result.loop_weights[0] == pytest.approx(1.0)


def test_the_drift_of_each_axis_is_drawn_independently() -> None:
    """Six draws per increment, not one scaled six ways (which would drift along one line)."""
    truth = _circle()
    odometry = pg.simulate_odometry(truth, pg.DriftModel(translation_frac=0.05), seed=1)
    for inc, true, cov in zip(odometry.increments, pg.true_increments(truth),
                              odometry.covariances, strict=True):
        d = pg._log_gtsam(np.linalg.inv(true) @ inc)  # rotation first
        z = np.concatenate([d[3:], d[:3]]) / np.sqrt(np.diag(cov))
        assert np.std(z) > 0.05, z


def test_single_precision_positions_are_aligned_in_double_precision() -> None:
    """float32 positions (1 km from the origin) give the float64 alignment, not a float32 one."""
    rng = np.random.default_rng(5)
    pts = (rng.normal(size=(40, 3)) * 20 + 1000.0).astype(np.float32)
    motion = make_transform([3.0, -2.0, 1.0], [0.0, 0.0, math.sin(0.2), math.cos(0.2)])
    moved = (pts.astype(np.float64) @ motion[:3, :3].T + motion[:3, 3]).astype(np.float32)
    expected = pg.align_se3(pts.astype(np.float64), moved.astype(np.float64))
    for a, b in ((pts, moved), (pts, moved.astype(np.float64)),
                 (pts.astype(np.float64), moved)):
        np.testing.assert_allclose(pg.align_se3(a, b), expected, rtol=0, atol=1e-9)
