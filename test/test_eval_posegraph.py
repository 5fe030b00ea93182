"""The GTSAM pose-graph consumer: conventions, drift, robust loops, ATE and the CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.simulate import LoopSimulation, simulate_candidates, simulate_edges
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.util.se3 import invert, make_transform, se3_exp
from dad_ros.verify.edge import LoopEdge


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(size=3) * 5, rng.normal(size=3)]))


def values(**poses: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    for key, pose in poses.items():
        v.insert(X(int(key[1:])), pg._pose3(pose))
    return v


@pytest.fixture(scope='module')
def square() -> Trajectory:
    """Two laps of a 20 m square, a node every metre (1 s apart), turning left at corners."""
    poses = []
    for lap in range(2):
        for side in range(4):
            yaw = side * math.pi / 2
            corner = np.array([[0, 0], [20, 0], [20, 20], [0, 20]][side], dtype=float)
            step = np.array([math.cos(yaw), math.sin(yaw)])
            for k in range(20):
                xy = corner + k * step + 0.3 * lap * np.array([0, 1])
                poses.append(make_transform([*xy, 0.0], [0, 0, math.sin(yaw / 2),
                                                         math.cos(yaw / 2)]))
    return Trajectory.from_poses(np.arange(len(poses), dtype=float), np.array(poses))


# ------------------------------------------------------------------------------- conventions


def test_se3_exp_is_gtsams_expmap_with_the_blocks_swapped() -> None:
    rng = np.random.default_rng(1)
    for scale in (1e-12, 1e-3, 0.5, 2.0):
        d = rng.normal(size=6) * scale
        expected = gtsam.Pose3.Expmap(np.concatenate([d[3:], d[:3]])).matrix()
        np.testing.assert_allclose(se3_exp(d), expected, atol=1e-12)


def test_a_ground_truth_edge_gives_zero_factor_error_only_in_our_direction() -> None:
    rng = np.random.default_rng(2)
    p_match, p_query = random_pose(rng), random_pose(rng)
    t = invert(p_match) @ p_query  # T_match_query
    v = values(x0=p_match, x1=p_query)
    ours = pg.loop_factor(pg.LoopFactor(0, 1, t, np.eye(6) * 1e-2), kernel='none')
    assert ours.error(v) == pytest.approx(0.0, abs=1e-18)
    swapped_keys = pg.loop_factor(pg.LoopFactor(1, 0, t, np.eye(6) * 1e-2), kernel='none')
    assert swapped_keys.error(v) > 10.0
    inverted = pg.loop_factor(pg.LoopFactor(0, 1, invert(t), np.eye(6) * 1e-2), kernel='none')
    assert inverted.error(v) > 10.0


@pytest.mark.parametrize('axis', range(6))
def test_our_covariance_blocks_reach_gtsam_in_its_order(axis) -> None:
    """A 1-sigma right perturbation of the query along any of our axes costs chi2 = 1."""
    rng = np.random.default_rng(3)
    p_match, p_query = random_pose(rng), random_pose(rng)
    sigmas = np.array([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])  # x y z rx ry rz: all distinct
    a = rng.normal(size=(6, 6)) * 0.1
    corr = np.eye(6) + 0.3 * (a + a.T) / 2 * (np.abs(a + a.T) < 0.2)  # a little correlation
    cov = np.diag(sigmas) @ (corr @ corr.T) @ np.diag(sigmas)
    edge = LoopEdge(1.0, 0.0, 1, 0, invert(p_match) @ p_query, cov, 50, 80, 0.7, 0.03)
    delta = np.zeros(6)
    delta[axis] = 1e-4
    factor = pg.loop_factor(pg.LoopFactor(0, 1, edge.T_match_query, edge.covariance), 'none')
    err = factor.error(values(x0=p_match, x1=p_query @ se3_exp(delta)))
    expected = 0.5 * delta @ np.linalg.inv(cov) @ delta
    assert err == pytest.approx(expected, rel=1e-3)
    unswapped = gtsam.BetweenFactorPose3(X(0), X(1), pg._pose3(edge.T_match_query),
                                         gtsam.noiseModel.Gaussian.Covariance(cov))
    wrong = unswapped.error(values(x0=p_match, x1=p_query @ se3_exp(delta)))
    assert wrong != pytest.approx(expected, rel=0.1)


def test_the_reversed_measurement_is_the_same_constraint_seen_from_the_query() -> None:
    """RTAB-Map / LIO-SAM store loops new -> old: inverse transform, adjoint-moved covariance."""
    rng = np.random.default_rng(4)
    p_match, p_query = random_pose(rng), random_pose(rng)
    t = invert(p_match) @ p_query
    cov = np.diag([0.01, 0.04, 0.09, 1e-4, 4e-4, 9e-4])
    t_qm, cov_qm = pg.reverse_measurement(t, cov)
    np.testing.assert_allclose(t_qm, invert(p_query) @ p_match, atol=1e-12)
    forward = pg.loop_factor(pg.LoopFactor(0, 1, t, cov), 'none')
    backward = pg.loop_factor(pg.LoopFactor(1, 0, t_qm, cov_qm), 'none')
    naive = pg.loop_factor(pg.LoopFactor(1, 0, t_qm, cov), 'none')  # covariance not moved
    for _ in range(5):
        v = values(x0=p_match @ se3_exp(rng.normal(size=6) * 0.05),
                   x1=p_query @ se3_exp(rng.normal(size=6) * 0.05))
        assert backward.error(v) == pytest.approx(forward.error(v), rel=1e-9)
        assert naive.error(v) != pytest.approx(forward.error(v), rel=0.05)


def test_kernels_and_their_weights() -> None:
    r = np.array([0.0, 3.0, 30.0])
    np.testing.assert_allclose(pg.kernel_weight('cauchy', 3.0, r), [1.0, 0.5, 1 / 101])
    np.testing.assert_allclose(pg.kernel_weight('huber', 3.0, r), [1.0, 1.0, 0.1])
    np.testing.assert_allclose(pg.kernel_weight('none', 3.0, r), [1.0, 1.0, 1.0])
    with pytest.raises(LoopDataError, match='kernel must be one of'):
        pg.loop_noise(np.eye(6), kernel='tukey')


# ----------------------------------------------------------------------------------- drift


def test_simulated_odometry_drifts_by_the_model_and_is_seeded(square) -> None:
    drift = pg.DriftModel(translation_frac=0.05, heading_deg_per_sqrt_m=1.0)
    a = pg.simulate_odometry(square, drift, seed=4)
    b = pg.simulate_odometry(square, drift, seed=4)
    c = pg.simulate_odometry(square, drift, seed=5)
    np.testing.assert_array_equal(a.increments, b.increments)
    assert not np.allclose(a.increments, c.increments)
    assert a.increments.shape == (len(square) - 1, 4, 4)
    cov = a.covariances[0]  # a 1 m step
    np.testing.assert_allclose(np.sqrt(np.diag(cov)),
                               [0.05] * 3 + [math.radians(0.03)] * 2 + [math.radians(1.0)])
    # the normalised increment errors follow the stated covariance (chi2 with 6 dof: mean 6)
    true = pg.true_increments(square)
    nees = []
    for inc, t, cv in zip(a.increments, true, a.covariances, strict=True):
        d = pg._log_gtsam(invert(t) @ inc)
        nees.append(d @ np.linalg.inv(pg.to_gtsam_order(cv)) @ d)
    assert 5.0 < np.mean(nees) < 7.0
    dead = a.integrate(square.poses[0])
    assert pg.trajectory_error(dead, square).ate_rmse_m > 1.0
    exact = pg.Odometry(true, a.covariances).integrate(square.poses[0])
    np.testing.assert_allclose(exact, square.poses, atol=1e-9)


def test_ate_alignment_forgives_a_rigid_offset_only(square) -> None:
    shift = se3_exp([3.0, -2.0, 0.5, 0.0, 0.0, 0.4])
    moved = np.array([shift @ p for p in square.poses])
    err = pg.trajectory_error(moved, square)
    assert err.ate_aligned_rmse_m == pytest.approx(0.0, abs=1e-9)
    assert err.ate_rmse_m > 2.0
    assert err.rotation_rmse_deg == pytest.approx(math.degrees(0.4))
    same = pg.trajectory_error(square.poses, square)
    assert max(same.ate_rmse_m, same.ate_aligned_rmse_m, same.max_error_m) < 1e-12


# -------------------------------------------------------------------------------- optimiser


DRIFT = pg.DriftModel(translation_frac=0.05, heading_deg_per_sqrt_m=2.0)
SIM = LoopSimulation(exclude_recent_s=30.0, edge_radius_m=1.0, wrong_edges=0)


def test_correct_edges_pull_a_drifted_loop_back(square) -> None:
    edges, ok = simulate_edges(square, SIM, seed=6)
    assert len(edges) >= 40 and all(ok)
    runs = pg.compare(square, pg.GraphSettings(drift=DRIFT, seed=7), edges=edges,
                      edge_verdicts=ok)
    odom, with_edges = runs[0].error, runs[1].error
    assert odom.ate_aligned_rmse_m > 1.0
    assert with_edges.ate_aligned_rmse_m < 0.25 * odom.ate_aligned_rmse_m
    assert with_edges.ate_rmse_m < 0.5 * odom.ate_rmse_m
    assert with_edges.rotation_rmse_deg < odom.rotation_rmse_deg
    assert runs[1].rejected() == (0, 0)
    result = runs[1].result
    assert result is not None and result.final_error < result.initial_error


def test_the_robust_kernel_limits_the_harm_of_wrong_edges(square) -> None:
    sim = LoopSimulation(exclude_recent_s=30.0, edge_radius_m=1.0, wrong_edges=3,
                         wrong_min_distance_m=15.0)
    edges, ok = simulate_edges(square, sim, seed=6)
    assert ok.count(False) == 3
    correct_only = [e for e, good in zip(edges, ok, strict=True) if good]
    ate = {}
    for kernel in ('cauchy', 'huber', 'none'):
        settings = pg.GraphSettings(drift=DRIFT, seed=7, kernel=kernel)
        run = pg.compare(square, settings, edges=edges, edge_verdicts=ok)[1]
        ate[kernel] = run.error.ate_aligned_rmse_m
        if kernel == 'cauchy':
            assert run.rejected() == (0, 3)  # every wrong edge down-weighted, no correct one
    clean = pg.compare(square, pg.GraphSettings(drift=DRIFT, seed=7, kernel='none'),
                       edges=correct_only)[1].error.ate_aligned_rmse_m
    assert ate['cauchy'] < 0.5 * ate['none']
    assert ate['cauchy'] < 0.5 * ate['huber']
    assert ate['cauchy'] < clean + 0.05


def test_unverified_candidates_become_identity_loops_with_the_nominal_covariance(square) -> None:
    cands, ok = simulate_candidates(square, LoopSimulation(exclude_recent_s=30.0,
                                                           candidate_radius_m=3.0), seed=8)
    factors = pg.candidate_factors(cands, square, 2.0, 10.0, verdicts=ok)
    assert len(factors) == len(cands)
    assert all(np.array_equal(f.T_match_query, np.eye(4)) for f in factors)
    np.testing.assert_allclose(np.diag(factors[0].covariance),
                               [4.0] * 3 + [math.radians(10.0) ** 2] * 3)
    assert [f.correct for f in factors] == ok
    ranked = [*cands[:2], type(cands[0])(**{**cands[2].__dict__, 'rank': 2})]
    assert len(pg.candidate_factors(ranked, square, 2.0, 10.0)) == 2
    assert len(pg.candidate_factors(ranked, square, 2.0, 10.0, max_rank=2)) == 3


def test_bad_graph_inputs(square) -> None:
    odom = pg.simulate_odometry(square, seed=1)
    with pytest.raises(LoopDataError, match='loop between nodes 0 and 999'):
        pg.optimise(odom, [pg.LoopFactor(0, 999, np.eye(4), np.eye(6))], square.poses[0])
    with pytest.raises(LoopDataError, match='at least 2 nodes'):
        pg.simulate_odometry(square.subset([0]))
    with pytest.raises(LoopDataError, match='kernel_k must be positive'):
        pg.GraphSettings(kernel_k=0.0)
    with pytest.raises(LoopDataError, match='translation_frac must be >= 0'):
        pg.DriftModel(translation_frac=-0.1)
    with pytest.raises(LoopDataError, match='nominal sigmas must be positive'):
        pg.GraphSettings(nominal_sigma_m=0.0)
    flat = LoopEdge(square.stamps[60], square.stamps[0], 60, 0, square.relative(0, 60),
                    np.zeros((6, 6)), 20, 40, 0.7, 0.02)
    with pytest.raises(LoopDataError, match=r'edge 60\.000 -> 0\.000: the covariance is not '
                       'symmetric positive definite'):
        pg.edge_factors([flat], square)


# --------------------------------------------------------------------------------------- CLI


def write_inputs(square: Trajectory, tmp_path, wrong: int = 2):
    from dad_ros.data.frame import Frame, Pose
    from dad_ros.data.sequence import write_sequence
    from dad_ros.util.se3 import split_transform

    frames = [Frame(stamp=1000.0 + t, rgb=np.zeros((4, 4, 3), np.uint8),
                    pose=Pose(*split_transform(p)))
              for t, p in zip(square.stamps, square.poses, strict=True)]
    write_sequence(frames, tmp_path / 'seq')
    shifted = Trajectory.from_poses(square.stamps + 1000.0, square.poses)
    sim = LoopSimulation(exclude_recent_s=30.0, edge_radius_m=1.0, edge_every=2,
                         wrong_edges=wrong, wrong_min_distance_m=15.0,
                         candidate_radius_m=3.0)
    edges, _ = simulate_edges(shifted, sim, seed=6)
    cands, _ = simulate_candidates(shifted, sim, seed=8)
    (tmp_path / 'edges.jsonl').write_text(''.join(json.dumps(e.to_dict()) + '\n'
                                                  for e in edges))
    (tmp_path / 'cands.jsonl').write_text(''.join(
        json.dumps({'topic': 'candidates', 'rows': [{
            'query_stamp': c.query_stamp, 'match_stamp': c.match_stamp, 'score': c.score,
            'query_id': c.query_id, 'match_id': c.match_id, 'match_session': 0, 'rank': 1}]})
        + '\n' + json.dumps({'topic': 'loop_closure', 'query_stamp': c.query_stamp,
                             'match_stamp': c.match_stamp}) + '\n' for c in cands))
    return tmp_path / 'seq', tmp_path / 'edges.jsonl', tmp_path / 'cands.jsonl'


def test_cli_writes_tables_curves_and_plots(square, tmp_path, capsys) -> None:
    from dad_ros.cli import main

    seq, edges, cands = write_inputs(square, tmp_path)
    out = tmp_path / 'report'
    code = main(['posegraph', '--poses', str(seq), '--edges', str(edges), '--candidates',
                 str(cands), '--radius', '3', '--exclude-recent', '30', '--drift', '0.05',
                 '--heading-drift', '1.0', '--seed', '7', '--every', '3', '--out', str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert 'verified edges (pose within 0.5 m, 5 deg)' in printed
    for name in ('table.md', 'results.json', 'loops.jsonl', 'pr_curve.png', 'trajectories.png'):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / 'results.json').read_text())
    runs = {r['name']: r for r in results['posegraph']['runs']}
    odom = runs['odometry only']['ate_aligned_rmse_m']
    assert runs['odometry + verified edges']['ate_aligned_rmse_m'] < 0.3 * odom
    assert runs['odometry + verified edges']['loops_wrong'] == 2
    assert runs['odometry + verified edges']['rejected_by_kernel']['wrong'] == 2
    by_name = {s['name']: s for s in results['loops']}
    assert by_name['~/loop_closure (published)']['correct'] == \
        by_name['candidates, rank 1 (unverified)']['correct']
    edges_row = next(s for s in results['loops'] if s['criterion'].startswith('pose'))
    assert edges_row['wrong'] == 2 and edges_row['revisits'] > 0
    assert results['nodes'] < len(square)  # every 3rd frame plus the loop ends
    recorded = results['posegraph']['settings']
    assert recorded['seed'] == 7 and recorded['drift']['heading_deg_per_sqrt_m'] == 1.0
    assert set(recorded) >= {f.name for f in dataclasses.fields(pg.GraphSettings)}
    assert set(recorded['drift']) == {f.name for f in dataclasses.fields(pg.DriftModel)}
    table = (out / 'table.md').read_text()
    assert table.count('| odometry only |') == 1 and '## Loop closures' in table
    lines = (out / 'loops.jsonl').read_text().splitlines()
    assert len(lines) == sum(s['published'] for s in results['loops'])


def test_cli_scores_without_a_graph(square, tmp_path) -> None:
    from dad_ros.cli import main

    seq, edges, _ = write_inputs(square, tmp_path, wrong=0)
    out = tmp_path / 'report'
    assert main(['posegraph', '--poses', str(seq), '--edges', str(edges), '--no-graph',
                 '--out', str(out)]) == 0
    assert not (out / 'trajectories.png').exists()
    assert 'posegraph' not in json.loads((out / 'results.json').read_text())


def test_write_report_checks_everything_before_it_writes(square, tmp_path,
                                                         monkeypatch) -> None:
    from dad_ros.eval.loops import report as loop_report
    from dad_ros.eval.loops.errors import MissingDependencyError

    shifted = Trajectory.from_poses(square.stamps, square.poses)
    sim = LoopSimulation(exclude_recent_s=30.0, edge_radius_m=1.0, edge_every=2,
                         wrong_edges=0, candidate_radius_m=3.0)
    edges, _ = simulate_edges(shifted, sim, seed=6)
    flat = LoopEdge(square.stamps[60], square.stamps[0], 60, 0, square.relative(0, 60),
                    np.zeros((6, 6)), 20, 40, 0.7, 0.02)
    out = tmp_path / 'report'
    with pytest.raises(LoopDataError, match='not symmetric positive definite'):
        loop_report.write_report(shifted, out, edges=[*edges, flat])
    assert not out.exists()

    def no_gtsam() -> None:
        raise MissingDependencyError('the pose graph needs GTSAM')

    monkeypatch.setattr(pg, 'require_gtsam', no_gtsam)
    with pytest.raises(MissingDependencyError):
        loop_report.write_report(shifted, out, edges=edges)
    assert not out.exists()

    def broken(*args, **kwargs):
        raise LoopDataError('the graph failed')

    monkeypatch.setattr(pg, 'require_gtsam', lambda: None)
    monkeypatch.setattr(pg, 'compare', broken)
    with pytest.raises(LoopDataError, match='the graph failed'):
        loop_report.write_report(shifted, out, edges=edges)
    assert not out.exists()  # no loop table or curve without the graph it belongs with
    loop_report.write_report(shifted, out, edges=edges, graph=False)
    assert sorted(p.name for p in out.iterdir()) == ['loops.jsonl', 'pr_curve.png',
                                                     'results.json', 'table.md']


def test_cli_bad_inputs_are_one_line_errors(square, tmp_path, capsys) -> None:
    from dad_ros.cli import main

    seq, edges, cands = write_inputs(square, tmp_path)
    stray = tmp_path / 'stray.jsonl'
    first = json.loads(edges.read_text().splitlines()[0])
    stray.write_text(json.dumps({**first, 'query_stamp': 5.0}) + '\n')
    cases = [
        (['--poses', str(seq), '--out', str(tmp_path / 'o')], 'give --edges, --candidates'),
        (['--poses', str(seq), '--edges', str(tmp_path / 'nope.jsonl'), '--out',
          str(tmp_path / 'o')], 'cannot read'),
        (['--poses', str(tmp_path / 'nowhere'), '--edges', str(edges), '--out',
          str(tmp_path / 'o')], 'does not exist'),
        (['--poses', str(seq), '--edges', str(stray), '--out', str(tmp_path / 'o')],
         'stamp 5.000 has no ground-truth frame'),
        (['--poses', str(seq), '--candidates', str(cands), '--radius', '-1', '--out',
          str(tmp_path / 'o')], 'radius_m must be positive'),
    ]
    for argv, message in cases:
        assert main(['posegraph', *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count('\n') == 1, err
