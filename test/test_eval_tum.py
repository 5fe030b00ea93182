"""TUM trajectories: our ATE equals evo's, and posegraph runs on a recording's own odometry."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops import tum
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.recorded import edges_from_bag, edges_from_verify, optimise_recorded
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.util.se3 import OPTICAL_IN_BODY, invert, make_transform, se3_exp
from dad_ros.verify.edge import LoopEdge


def lap_square(laps: int = 2, side: int = 15, offset: float = 0.0) -> Trajectory:
    """Laps of a square, a node every metre, 1 s apart (stamps from 1000 s)."""
    poses = []
    for lap in range(laps):
        for k in range(4):
            yaw = k * math.pi / 2
            corner = np.array([[0, 0], [side, 0], [side, side], [0, side]][k], dtype=float)
            step = np.array([math.cos(yaw), math.sin(yaw)])
            for i in range(side):
                xy = corner + i * step + offset * lap
                poses.append(make_transform([*xy, 0.0], [0, 0, math.sin(yaw / 2),
                                                         math.cos(yaw / 2)]))
    return Trajectory.from_poses(1000.0 + np.arange(len(poses), dtype=float), np.array(poses))


def test_tum_round_trip_and_bad_lines(tmp_path) -> None:
    rng = np.random.default_rng(0)
    poses = np.array([se3_exp(rng.normal(size=6)) for _ in range(5)])
    stamps = 1.7e9 + np.arange(5) * 0.1
    path = tum.write_tum(tmp_path / 'a.tum', stamps, poses, 'test')
    first = path.read_text().splitlines()[2].split()
    assert len(first) == 8 and float(first[7]) >= 0  # qw last, non-negative
    back_stamps, back = tum.read_tum(path)
    np.testing.assert_allclose(back_stamps, stamps, atol=1e-9)
    np.testing.assert_allclose(back, poses, atol=1e-6)
    (tmp_path / 'bad.tum').write_text('1 2 3\n')
    with pytest.raises(LoopDataError, match=r'bad.tum:1: a TUM line is 8 finite numbers'):
        tum.read_tum(tmp_path / 'bad.tum')


def test_our_aligned_ate_equals_evos(tmp_path) -> None:
    """evo_ape tum truth est --align (SE(3) Umeyama, no scale): the same RMSE to 1 mm."""
    from evo.core import metrics
    from evo.tools import file_interface

    truth = lap_square()
    rng = np.random.default_rng(3)
    # a drifting estimate in another frame: what alignment must undo, plus what it cannot
    model = pg.DriftModel(0.05, 1.5, 0.05)
    drift = pg.simulate_odometry(truth, model, seed=4).integrate(truth.poses[0])
    offset = se3_exp([3.0, -2.0, 0.5, 0.1, -0.05, 0.8])
    est = np.array([offset @ p @ se3_exp(rng.normal(size=6) * 0.02) for p in drift])
    ours = pg.trajectory_error(est, truth).ate_aligned_rmse_m
    tum.write_tum(tmp_path / 'truth.tum', truth.stamps, truth.poses)
    tum.write_tum(tmp_path / 'est.tum', truth.stamps, est)
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / 'truth.tum'))
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / 'est.tum'))
    traj.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    theirs = ape.get_statistic(metrics.StatisticsType.rmse)
    assert ours > 0.3  # not a trivial case
    assert abs(ours - theirs) < 1e-3


def test_posegraph_writes_tum_files_evo_scores_like_our_table(tmp_path) -> None:
    from evo.core import metrics
    from evo.tools import file_interface

    from dad_ros.eval.loops.report import write_report
    from dad_ros.eval.loops.simulate import LoopSimulation, simulate_edges

    truth = lap_square(offset=0.3)
    sim = LoopSimulation(exclude_recent_s=30.0, edge_radius_m=1.0, edge_every=2,
                         wrong_edges=1, wrong_min_distance_m=10.0, candidate_radius_m=3.0)
    edges, _ = simulate_edges(truth, sim, seed=6)
    results = write_report(truth, tmp_path, edges=edges)
    runs = {r['name']: r for r in results['posegraph']['runs']}
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / tum.TRUTH_FILE))
    for name in ('odometry only', 'odometry + verified edges'):
        traj = file_interface.read_tum_trajectory_file(str(tmp_path / tum.RUN_FILES[name]))
        assert traj.num_poses == len(truth)
        traj.align(ref, correct_scale=False)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, traj))
        assert abs(ape.get_statistic(metrics.StatisticsType.rmse)
                   - runs[name]['ate_aligned_rmse_m']) < 1e-3, name


# ---------------------------------------------------------------------------- a recorded bag


def _edge(truth: Trajectory, q: int, m: int) -> LoopEdge:
    cov = np.diag([0.03 ** 2] * 3 + [math.radians(0.5) ** 2] * 3)
    return LoopEdge(query_stamp=float(truth.stamps[q]), match_stamp=float(truth.stamps[m]),
                    query_id=q, match_id=m, T_match_query=truth.relative(m, q),
                    covariance=cov, inliers=50, matches=80, score=0.9, rms=0.01)


def write_recording(tmp_path, odometry: np.ndarray, stamps: np.ndarray,
                    edges: list[LoopEdge]) -> object:
    """A bag as the robot would record it: RGB, its own odometry, ~/loop_closure_edges."""
    from rosbags.rosbag2 import Writer

    from dad_ros.data.bagwrite import MessageFactory, typestore
    from dad_ros.data.frame import Pose
    from dad_ros.util.se3 import split_transform
    from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL

    store = typestore()
    factory = MessageFactory(store)
    path = tmp_path / 'robot_bag'
    with Writer(path, version=9) as writer:
        rgb = writer.add_connection('/camera/color/image_raw', 'sensor_msgs/msg/Image',
                                    typestore=store)
        odom = writer.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=store)
        loops = writer.add_connection('/vpr_node/loop_closure_edges',
                                      'std_msgs/msg/Float64MultiArray', typestore=store)
        from dad_ros.data import images

        fields = images.image_fields(np.zeros((4, 4, 3), np.uint8), 'rgb8')
        for t, p in zip(stamps, odometry, strict=True):
            ns = int(round(t * 1e9))
            msg = factory.pose_message('odometry', Pose(*split_transform(p)), float(t),
                                       'odom', 'base_link')
            writer.write(odom, ns, store.serialize_cdr(msg, 'nav_msgs/msg/Odometry'))
            writer.write(rgb, ns, store.serialize_cdr(factory.image(fields, float(t), ''),
                                                      'sensor_msgs/msg/Image'))
        multi = store.types['std_msgs/msg/Float64MultiArray']
        layout = store.types['std_msgs/msg/MultiArrayLayout']
        dim = store.types['std_msgs/msg/MultiArrayDimension']
        k = len(EDGE_FIELDS)
        for e in edges:
            msg = multi(layout=layout(dim=[dim(label=EDGE_LABEL, size=1, stride=k),
                                           dim(label=','.join(EDGE_FIELDS), size=k, stride=1)],
                                      data_offset=0),
                        data=np.asarray(e.to_row(), dtype=np.float64))
            writer.write(loops, int(round(e.query_stamp * 1e9)) + 1,
                         store.serialize_cdr(msg, 'std_msgs/msg/Float64MultiArray'))
    return path


def test_posegraph_on_a_recorded_bag_with_its_own_odometry(tmp_path, capsys) -> None:
    from dad_ros.cli import main

    truth = lap_square(offset=0.2)
    drifted = pg.simulate_odometry(truth, pg.DriftModel(0.05, 1.5, 0.05), seed=2)
    odometry = drifted.integrate(truth.poses[0])  # what the robot recorded
    n = len(truth) // 2
    edges = [_edge(truth, n + i, i) for i in range(0, n, 3)]
    bag = write_recording(tmp_path, odometry, truth.stamps, edges)
    assert len(edges_from_bag([bag])) == len(edges)
    out = tmp_path / 'out'
    code = main(['posegraph', '--poses', str(bag), '--odometry', 'recorded', '--edges', str(bag),
                 '--out', str(out)])
    assert code == 0, capsys.readouterr().err
    stamps, recorded = tum.read_tum(out / 'odometry.tum')
    np.testing.assert_allclose(recorded[:, :3, 3], odometry[:, :3, 3], atol=1e-5)
    _, optimised = tum.read_tum(out / 'optimised.tum')
    before = pg.trajectory_error(recorded, truth).ate_aligned_rmse_m
    after = pg.trajectory_error(optimised, truth).ate_aligned_rmse_m
    assert before > 1.0 and after < 0.3 * before
    np.testing.assert_allclose(stamps, truth.stamps)


def test_verify_results_become_base_frame_edges(tmp_path) -> None:
    truth = lap_square(laps=1)
    t_base = truth.relative(3, 10)
    c = OPTICAL_IN_BODY
    t_optical = invert(c) @ t_base @ c
    cov = np.diag([1e-4] * 3 + [1e-5] * 3)
    (tmp_path / 'pairs.jsonl').write_text(json.dumps(
        {'id': 'a', 'query_stamp': 1010.0, 'match_stamp': 1003.0}) + '\n' + json.dumps(
        {'id': 'b', 'query_stamp': 1011.0, 'match_stamp': 1004.0}) + '\n')
    (tmp_path / 'results.jsonl').write_text(json.dumps(
        {'id': 'a', 'accepted': True, 'T_match_query': t_optical.ravel().tolist(),
         'covariance': cov.ravel().tolist(), 'inliers': 40, 'matches': 60}) + '\n' + json.dumps(
        {'id': 'b', 'accepted': False, 'T_match_query': None, 'covariance': None}) + '\n')
    edges = edges_from_verify(tmp_path / 'results.jsonl', tmp_path / 'pairs.jsonl')
    assert len(edges) == 1
    np.testing.assert_allclose(edges[0].T_match_query, t_base, atol=1e-12)
    assert edges[0].query_stamp == 1010.0 and edges[0].inliers == 40
    graph = optimise_recorded(truth, edges)
    assert graph.result.loop_residuals[0] < 1e-3  # consistent with exact odometry
    (tmp_path / 'nostamp.jsonl').write_text(json.dumps({'id': 'a'}) + '\n')
    with pytest.raises(LoopDataError, match='needs T_match_query, covariance, query_stamp'):
        edges_from_verify(tmp_path / 'results.jsonl', tmp_path / 'nostamp.jsonl')


def test_posegraph_cli_takes_verify_results_on_a_recorded_bag(tmp_path, capsys) -> None:
    from dad_ros.cli import main

    truth = lap_square(offset=0.2)
    odometry = pg.simulate_odometry(truth, pg.DriftModel(0.05, 1.5, 0.05),
                                    seed=3).integrate(truth.poses[0])
    bag = write_recording(tmp_path, odometry, truth.stamps, [])
    c = OPTICAL_IN_BODY
    n = len(truth) // 2
    pairs, results = [], []
    for i in range(0, n, 3):
        t_optical = invert(c) @ truth.relative(i, n + i) @ c
        pairs.append({'id': i, 'query_stamp': float(truth.stamps[n + i]),
                      'match_stamp': float(truth.stamps[i])})
        results.append({'id': i, 'accepted': True, 'T_match_query': t_optical.ravel().tolist(),
                        'covariance': np.diag([1e-3] * 3 + [1e-4] * 3).ravel().tolist(),
                        'inliers': 50, 'matches': 70, 'reason': None})
    (tmp_path / 'pairs.jsonl').write_text(''.join(json.dumps(p) + '\n' for p in pairs))
    (tmp_path / 'results.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in results))
    out = tmp_path / 'out'
    code = main(['posegraph', '--poses', str(bag), '--odometry', 'recorded', '--verify-results',
                 str(tmp_path / 'results.jsonl'), '--verify-pairs', str(tmp_path / 'pairs.jsonl'),
                 '--out', str(out)])
    assert code == 0, capsys.readouterr().err
    _, optimised = tum.read_tum(out / 'optimised.tum')
    before = pg.trajectory_error(odometry, truth).ate_aligned_rmse_m
    assert pg.trajectory_error(optimised, truth).ate_aligned_rmse_m < 0.3 * before
