"""Loop-closure scoring on hand-made cases: verdicts, revisits, curves, files and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dad_ros.eval.loops import scoring as lp
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.trajectory import Trajectory, load_trajectory, map_keyframes, nearest_rows
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.util.se3 import make_transform
from dad_ros.verify.edge import LoopEdge


def yaw_pose(x: float, y: float, yaw: float) -> np.ndarray:
    return make_transform([x, y, 0.0], [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


@pytest.fixture
def line() -> Trajectory:
    """Nodes 0..9 at 1 s driving 10 m/s along +x; 10..12 come back (x 5, 15, 90), facing -x."""
    x = [*(10.0 * np.arange(10)), 5.0, 15.0, 90.0]
    yaw = [0.0] * 10 + [math.pi] * 3
    poses = np.array([yaw_pose(xi, 0.0, a) for xi, a in zip(x, yaw, strict=True)])
    return Trajectory.from_poses(np.arange(13, dtype=float), poses)


def cand(q: int, m: int, score: float, rank: int = 1) -> Candidate:
    return Candidate(query_id=q, query_stamp=float(q), match_id=m, match_stamp=float(m),
                     match_session=0, score=score, rank=rank)


def edge(truth: Trajectory, q: int, m: int, inliers: int, offset: float = 0.0,
         yaw_deg: float = 0.0) -> LoopEdge:
    t = truth.relative(m, q) @ yaw_pose(offset, 0.0, math.radians(yaw_deg))
    return LoopEdge(query_stamp=float(q), match_stamp=float(m), query_id=q, match_id=m,
                    T_match_query=t, covariance=np.eye(6) * 1e-4, inliers=inliers, matches=100,
                    score=0.8, rms=0.02)


CONFIG = lp.ScoringConfig(radius_m=8.0, exclude_recent_s=3.0)


def test_revisits_are_queries_with_an_older_true_match_outside_the_window(line) -> None:
    # 10 is near 0 and 1, 11 near 1 and 2, 12 sits on 9 (3 s older: just outside the window)
    assert lp.revisits(line, CONFIG) == {10, 11, 12}
    assert lp.revisits(line, lp.ScoringConfig(radius_m=8.0, exclude_recent_s=3.5)) == {10, 11}


def test_candidates_are_judged_by_place_and_recall_counts_revisits(line) -> None:
    judged = lp.judge_candidates([cand(10, 0, 0.9), cand(11, 5, 0.8), cand(12, 9, 0.7)], line,
                                 CONFIG)
    assert [j.correct for j in judged] == [True, False, True]
    assert judged[1].distance_m == pytest.approx(35.0)
    point = lp.operating_point(judged, lp.revisits(line, CONFIG))
    assert (point.true_positives, point.false_positives, point.detected) == (2, 1, 2)
    assert point.precision == pytest.approx(2 / 3)
    assert point.recall == pytest.approx(2 / 3)
    curve = lp.pr_curve(judged, lp.revisits(line, CONFIG))
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.8, 0.7])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 2 / 3])
    assert curve.max_recall_at_full_precision == pytest.approx(1 / 3)
    assert curve.average_precision == pytest.approx(1 / 3 + (2 / 3) * (1 / 3))


def test_a_second_correct_loop_of_the_same_query_adds_no_recall(line) -> None:
    judged = lp.judge_candidates([cand(10, 0, 0.9), cand(10, 1, 0.8, rank=2)], line, CONFIG)
    point = lp.operating_point(judged, {10, 11, 12})
    assert point.true_positives == 2 and point.detected == 1
    assert point.recall == pytest.approx(1 / 3)


def test_tied_scores_are_accepted_together(line) -> None:
    # A wrong loop tied with the best correct one: no threshold accepts only the correct one.
    judged = lp.judge_candidates([cand(10, 0, 0.9), cand(11, 5, 0.9), cand(12, 9, 0.5)], line,
                                 CONFIG)
    curve = lp.pr_curve(judged, {10, 11, 12})
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.5])
    np.testing.assert_allclose(curve.precision, [0.5, 2 / 3])
    assert curve.max_recall_at_full_precision == 0.0


def test_max_recall_at_full_precision_is_undefined_without_loops_or_revisits(line) -> None:
    assert math.isnan(lp.pr_curve([], {10}).max_recall_at_full_precision)
    judged = lp.judge_candidates([cand(10, 0, 0.9)], line, CONFIG)
    assert math.isnan(lp.pr_curve(judged, set()).max_recall_at_full_precision)
    assert math.isnan(lp.operating_point([], {10}).precision)


def test_edges_need_the_right_transform_not_only_the_right_place(line) -> None:
    edges = [edge(line, 10, 0, 90), edge(line, 12, 9, 50, offset=0.6),
             edge(line, 11, 1, 40, yaw_deg=6.0), edge(line, 11, 2, 30, offset=0.3, yaw_deg=4)]
    pose = lp.judge_edges(edges, line, CONFIG, 'pose')
    assert [j.correct for j in pose] == [True, False, False, True]
    assert pose[1].translation_error_m == pytest.approx(0.6)
    assert pose[2].rotation_error_deg == pytest.approx(6.0)
    assert [j.correct for j in lp.judge_edges(edges, line, CONFIG, 'place')] == [True] * 4
    assert [j.value for j in pose] == [90, 50, 40, 30]  # ranked by inliers
    assert [j.value for j in lp.judge_edges(edges, line, CONFIG, rank_by='score')] == [0.8] * 4


def test_an_edge_in_the_reverse_direction_is_wrong(line) -> None:
    forward = edge(line, 2, 1, 90)  # same heading: a half turn would be its own inverse
    reverse = LoopEdge(forward.query_stamp, forward.match_stamp, 2, 1,
                       np.linalg.inv(forward.T_match_query), forward.covariance, 90, 100, 0.8,
                       0.02)
    verdicts = lp.judge_edges([forward, reverse], line, CONFIG)
    assert [j.correct for j in verdicts] == [True, False]
    assert verdicts[1].translation_error_m == pytest.approx(20.0)


def test_score_loops_rows_and_table(line) -> None:
    sets = lp.score_loops(line, CONFIG, [cand(10, 0, 0.9), cand(11, 5, 0.8),
                                         cand(11, 2, 0.7, rank=2)],
                          [edge(line, 10, 0, 90), edge(line, 12, 9, 50, offset=0.6)])
    names = [(s.name, s.criterion.split()[0]) for s in sets]
    assert names == [('candidates, rank 1 (unverified)', 'place'),
                     ('candidates, all ranks (unverified)', 'place'),
                     ('verified edges', 'pose'), ('verified edges', 'place')]
    assert len(sets[0].judged) == 2 and len(sets[1].judged) == 3
    assert sets[2].point.precision == pytest.approx(0.5)
    assert sets[3].point.precision == pytest.approx(1.0)
    table = lp.loops_table(sets)
    assert table.count('\n') == 6
    assert '| verified edges | pose within 0.5 m, 5 deg | 2 | 1 | 50.0% | 33.3% (1/3) |' in table
    d = sets[2].as_dict()
    assert d['max_recall_at_100p'] == pytest.approx(1 / 3)
    json.dumps([s.as_dict() for s in sets])  # JSON-ready (no NaN objects)


def test_what_loop_closure_published_is_scored_by_place(line) -> None:
    records: list[dict[str, object]] = [
        {'topic': 'loop_closure', 'query_stamp': 10.0, 'match_stamp': 0.0},
        {'topic': 'loop_closure', 'query_stamp': 11.0, 'match_stamp': 5.0},
        {'topic': 'candidates', 'rows': []}]
    published = lp.parse_loop_topic(records)
    sets = lp.score_loops(line, CONFIG, published=published)
    assert [s.name for s in sets] == ['~/loop_closure (published)']
    assert (sets[0].point.true_positives, sets[0].point.false_positives) == (1, 1)
    assert sets[0].curve.max_recall_at_full_precision == 0.0  # one point, precision 50 %
    with pytest.raises(LoopDataError, match='record 1: a loop_closure record needs'):
        lp.parse_loop_topic([{'topic': 'loop_closure', 'query_stamp': 1.0}])


def test_pr_curve_png_is_written(line, tmp_path) -> None:
    sets = lp.score_loops(line, CONFIG, [cand(10, 0, 0.9), cand(11, 5, 0.8)],
                          [edge(line, 10, 0, 90)])
    out = lp.plot_pr_curves(sets, tmp_path / 'pr.png')
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind
    empty = lp.score_loops(line, CONFIG, candidates=None, edges=[])
    assert [s.point.true_positives for s in empty] == [0, 0]
    assert 'n/a' in lp.loops_table(empty)
    assert lp.plot_pr_curves(empty, tmp_path / 'empty.png').stat().st_size > 0


def test_best_f1_threshold() -> None:
    scores = [0.99, 0.98, 0.97, 0.96, 0.95, 0.94]
    correct = [True, False, True, True, False, False]
    # 4 revisits; accepting down to s: TP 1,1,2,3,3,3 -> F1 .4, .33, .57, .75, .67, .6
    assert lp.best_f1_threshold(scores, correct, 4) == pytest.approx(0.96)
    assert lp.best_f1_threshold([0.5, 0.4], [False, False], 2) == pytest.approx(0.5)
    with pytest.raises(LoopDataError, match='no scores'):
        lp.best_f1_threshold([], [], 1)


def test_keep_correct_threshold_accepts_that_fraction_of_the_right_matches() -> None:
    scores = [0.99, 0.98, 0.97, 0.96, 0.95, 0.94, 0.90]
    correct = [True, False, True, True, False, False, True]
    # correct scores 0.99, 0.97, 0.96, 0.90: all four -> 0.90, three -> 0.96, one -> 0.99
    assert lp.keep_correct_threshold(scores, correct, 1.0) == pytest.approx(0.90)
    assert lp.keep_correct_threshold(scores, correct, 0.75) == pytest.approx(0.96)
    assert lp.keep_correct_threshold(scores, correct, 0.7) == pytest.approx(0.96)
    assert lp.keep_correct_threshold(scores, correct, 0.25) == pytest.approx(0.99)
    for keep in (1.0, 0.75, 0.5, 0.25):  # the promise: at least `keep` of them accepted
        t = lp.keep_correct_threshold(scores, correct, keep)
        kept = sum(c and s >= t for s, c in zip(scores, correct, strict=True))
        assert kept >= keep * 4 and kept - 1 < keep * 4
    with pytest.raises(LoopDataError, match='no correct best match'):
        lp.keep_correct_threshold([0.5, 0.4], [False, False], 1.0)
    with pytest.raises(LoopDataError, match='keep must be'):
        lp.keep_correct_threshold(scores, correct, 0.0)


def _unit(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    return np.array([math.cos(a), math.sin(a)])


def test_min_score_calibration_matches_each_frame_as_the_node_would(line) -> None:
    # The `line` fixture's places (10 m apart, then back at x 5, 15, 90); descriptors are unit
    # vectors whose angles say which frame looks like which.
    angles = [0, 40, 80, 120, 160, 200, 240, 280, 320, 345, 3, 170, 346]
    desc = np.array([_unit(a) for a in angles])
    config = lp.ScoringConfig(radius_m=8.0, exclude_recent_s=3.0)
    cal = lp.calibrate_min_score(desc, line.stamps, line.positions, config)
    # Frames 3..12 have a frame at least 3 s older. Best matches (angle closest among those):
    # 3..9 match older frames 30+ m away (9 -> 0 at 15 deg is the best of them); 10 (x 5) -> 0
    # (x 0) at 3 deg is right, 11 (x 15) -> 4 (x 40) at 10 deg wrong, 12 (x 90) -> 9 (x 90,
    # exactly 3 s older: eligible) at 1 deg right.
    assert cal.frames_scored == 10 and cal.revisits == 3  # 10, 11, 12
    # accepting down to cos 3 deg: P 1, R 2/3, F1 .8; down to cos 10 deg: P 2/3, R 2/3
    assert cal.min_score == pytest.approx(math.cos(math.radians(3)))
    assert (cal.accepted, cal.correct) == (2, 2)
    assert cal.precision == 1.0 and cal.recall == pytest.approx(2 / 3)
    assert cal.as_dict()['min_score'] == cal.min_score
    # a wider window leaves frame 12's true match (3 s older) out: it matches elsewhere
    wide = lp.calibrate_min_score(desc, line.stamps, line.positions,
                                  lp.ScoringConfig(radius_m=8.0, exclude_recent_s=3.5))
    assert wide.revisits == 2 and wide.correct == 1
    # for a verifying node: keep every correct best match (10 at 3 deg, 12 at 1 deg), so the
    # threshold goes down to cos 3 deg's right match, not to the wrong 10 deg one
    keep = lp.calibrate_min_score(desc, line.stamps, line.positions, config, keep_correct=1.0)
    assert keep.min_score == pytest.approx(math.cos(math.radians(3)))
    half = lp.calibrate_min_score(desc, line.stamps, line.positions, config, keep_correct=0.5)
    assert half.min_score == pytest.approx(math.cos(math.radians(1)))
    assert (half.accepted, half.correct) == (1, 1)


def test_min_score_calibration_in_chunks_scores_like_the_whole_matrix(monkeypatch) -> None:
    rng = np.random.default_rng(4)
    n = 300
    stamps = np.cumsum(rng.uniform(0.5, 1.5, n))
    stamps[50] = stamps[49]  # equal stamps: the later one may not match the earlier at 0 s
    positions = np.c_[rng.uniform(0, 60, (n, 2)), np.zeros(n)]
    desc = rng.normal(size=(n, 16))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    config = lp.ScoringConfig(radius_m=10.0, exclude_recent_s=20.0)
    whole = lp.calibrate_min_score(desc, stamps, positions, config)
    monkeypatch.setattr(lp, 'CALIBRATION_CHUNK', 7)
    assert lp.calibrate_min_score(desc, stamps, positions, config) == whole
    # the reference: every pair, masked, in one matrix
    eligible = np.tril(stamps[:, None] - stamps[None, :] >= 20.0, k=-1)
    q = np.flatnonzero(eligible.any(axis=1))
    sim = np.where(eligible[q], desc[q] @ desc.T, -np.inf)
    best = np.argmax(sim, axis=1)
    scores = sim[np.arange(len(q)), best]
    correct = np.linalg.norm(positions[best] - positions[q], axis=1) <= 10.0
    assert whole.frames_scored == len(q)
    assert whole.min_score == lp.best_f1_threshold(scores.tolist(), correct.tolist(),
                                                   whole.revisits)
    assert whole.correct == int(np.sum(correct & (scores >= whole.min_score)))


def test_min_score_calibration_refuses_what_it_cannot_use(line) -> None:
    desc = np.eye(13)
    with pytest.raises(LoopDataError, match='positions'):
        lp.calibrate_min_score(desc[:5], line.stamps, line.positions, CONFIG)
    with pytest.raises(LoopDataError, match='nothing to calibrate'):
        lp.calibrate_min_score(desc, line.stamps, line.positions,
                               lp.ScoringConfig(exclude_recent_s=100.0))
    with pytest.raises(LoopDataError, match='ascending'):
        lp.calibrate_min_score(desc, line.stamps[::-1], line.positions, CONFIG)


# --------------------------------------------------------------------------- reading inputs


def test_edges_and_candidates_read_from_dicts_rows_and_candidate_log_records(line,
                                                                              tmp_path) -> None:
    e = edge(line, 10, 0, 90)
    path = tmp_path / 'log.jsonl'
    records = [e.to_dict(),
               {'topic': 'loop_closure_edges', 'rows': [e.to_row(), e.to_dict()]},
               {'topic': 'loop_closure', 'query_stamp': 10.0, 'match_stamp': 0.0},
               {'topic': 'candidates', 'rows': [{'query_stamp': 10.0, 'match_stamp': 0.0,
                                                 'score': 0.9, 'query_id': 10.0,
                                                 'match_id': 0.0, 'match_session': 1.0,
                                                 'rank': 2.0}]}]
    path.write_text('\n'.join(json.dumps(r) for r in records) + '\n\n')
    edges = lp.read_edges(path)
    assert len(edges) == 3
    for got in edges:
        np.testing.assert_allclose(got.T_match_query, e.T_match_query, atol=1e-12)
    cands = lp.read_candidates(path)
    assert len(cands) == 1 and cands[0].rank == 2 and cands[0].match_session == 1


@pytest.mark.parametrize(('text', 'message'), [
    ('{"query_stamp": 1.0', r'bad\.jsonl:1: not a JSON line'),
    ('[1, 2]', r'bad\.jsonl:1: expected a JSON object'),
    ('{"topic": "loop_closure_edges"}', 'without a rows list'),
    ('{"query_stamp": 1.0, "match_stamp": 0.0}', "edge without field 'query_id'"),
    ('{"topic": "loop_closure_edges", "rows": [[1, 2, 3]]}', 'an edge row has 51 values'),
])
def test_bad_edge_files_give_one_line_errors(tmp_path, text, message) -> None:
    path = tmp_path / 'bad.jsonl'
    path.write_text(text + '\n')
    with pytest.raises(LoopDataError, match=message) as err:
        lp.read_edges(path)
    assert '\n' not in str(err.value)


def test_an_edge_covariance_no_pose_graph_can_use_is_refused_when_read(line, tmp_path) -> None:
    bad = edge(line, 10, 0, 30).to_dict()
    bad['cov_00'] = -1.0
    path = tmp_path / 'edges.jsonl'
    path.write_text(json.dumps(edge(line, 11, 1, 30).to_dict()) + '\n' + json.dumps(bad) + '\n')
    with pytest.raises(LoopDataError, match=r'edges\.jsonl: record 2: the covariance is not '
                       'symmetric positive definite'):
        lp.read_edges(path)


def test_every_loop_is_judged_once(line, monkeypatch) -> None:
    calls = []
    real = lp.transform_error

    def counted(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(lp, 'transform_error', counted)
    edges = [edge(line, 10, 0, 30), edge(line, 11, 1, 20, offset=3.0)]
    judgement = lp.judge_loops(line, CONFIG, [cand(10, 0, 0.9)], edges)
    sets = lp.loop_sets(judgement, CONFIG)
    assert len(calls) == 2  # one transform error per edge for the pose and the place rows
    by = {(s.source, s.judged_by): [j.correct for j in s.judged] for s in sets}
    assert by == {('candidates', 'place'): [True], ('edges', 'pose'): [True, False],
                  ('edges', 'place'): [True, True]}
    assert [j.correct for j in judgement.edges] == [True, False]
    assert judgement.revisits == {10, 11, 12}


def test_bad_candidate_files_and_missing_files(tmp_path) -> None:
    path = tmp_path / 'c.jsonl'
    path.write_text(json.dumps({'query_stamp': 1.0, 'match_stamp': 0.0, 'score': 0.5}) + '\n')
    with pytest.raises(LoopDataError, match="candidate without 'query_id'"):
        lp.read_candidates(path)
    path.write_text(json.dumps({'query_stamp': 'x', 'match_stamp': 0.0, 'score': 0.5,
                                'query_id': 1, 'match_id': 0}) + '\n')
    with pytest.raises(LoopDataError, match='non-number'):
        lp.read_candidates(path)
    with pytest.raises(LoopDataError, match='cannot read .*missing.jsonl'):
        lp.read_edges(tmp_path / 'missing.jsonl')


# ------------------------------------------------------------------------------ trajectories


def test_nearest_rows_matches_stamps_and_refuses_strangers() -> None:
    ref = [0.0, 1.0, 2.0, 3.0]
    assert nearest_rows([2.01, 0.0, 2.99, 0.49], ref, tolerance=0.5) == [2, 0, 3, 0]
    with pytest.raises(LoopDataError, match='no ground-truth frame'):
        nearest_rows([5.0], ref)
    with pytest.raises(ValueError, match='no ground-truth stamps'):
        nearest_rows([0.0], [])


def test_loop_ends_outside_the_ground_truth_are_refused(line) -> None:
    with pytest.raises(LoopDataError, match='candidate: stamp 42.000 has no ground-truth'):
        lp.judge_candidates([cand(42, 0, 0.9)], line, CONFIG)


def test_trajectory_validation() -> None:
    with pytest.raises(LoopDataError, match='ascending order'):
        Trajectory.from_poses([1.0, 0.0], np.stack([np.eye(4)] * 2))
    with pytest.raises(LoopDataError, match='N x 4 x 4'):
        Trajectory.from_poses([0.0, 1.0], np.stack([np.eye(4)] * 3))


def test_ground_truth_from_a_sequence_folder_and_a_map(line, tmp_path) -> None:
    from dad_ros.data.frame import Frame, Pose
    from dad_ros.data.sequence import write_sequence
    from dad_ros.mapping import DescriptorMap
    from dad_ros.util.se3 import split_transform

    frames = []
    for t, p in zip(line.stamps, line.poses, strict=True):
        xyz, q = split_transform(p)
        frames.append(Frame(stamp=100.0 + t, rgb=np.zeros((4, 4, 3), np.uint8),
                            pose=Pose(xyz, q)))
    write_sequence(frames, tmp_path / 'seq')
    truth = load_trajectory(tmp_path / 'seq')
    assert len(truth) == 13
    np.testing.assert_allclose(truth.poses, line.poses, atol=1e-9)
    assert len(load_trajectory(tmp_path / 'seq', every=4)) == 4
    with DescriptorMap.open(tmp_path / 'map', dim=4) as store:
        ids = [store.add(np.ones(4), t) for t in (100.0, 103.0, 110.0, 112.0)]
    keys = map_keyframes(truth, tmp_path / 'map')
    assert keys.ids.tolist() == ids
    np.testing.assert_allclose(keys.positions[:, 0], [0.0, 30.0, 5.0, 90.0])
    with pytest.raises(LoopDataError, match='map .*nomap does not exist'):
        map_keyframes(truth, tmp_path / 'nomap')
    with DescriptorMap.open(tmp_path / 'map2', dim=4) as store:
        store.add(np.ones(4), 500.0)
    with pytest.raises(LoopDataError, match='1 of 1 keyframes .* no ground-truth pose'):
        map_keyframes(truth, tmp_path / 'map2')


def test_a_bag_replayed_into_two_sessions_gives_nodes_for_both(line, tmp_path) -> None:
    from dad_ros.mapping import DescriptorMap

    stamps = (1.0, 4.0, 10.0)
    for _ in range(2):  # two sessions, the same bag stamps
        with DescriptorMap.open(tmp_path / 'map', dim=4) as store:
            for t in stamps:
                store.add(np.ones(4), t)
    keys = map_keyframes(line, tmp_path / 'map')
    assert keys.ids.tolist() == [1, 4, 2, 5, 3, 6] and keys.sessions.tolist() == [1, 2] * 3
    assert keys.stamps.tolist() == [1.0, 1.0, 4.0, 4.0, 10.0, 10.0]
    np.testing.assert_allclose(keys.positions[::2], keys.positions[1::2])
    # every session-2 keyframe revisits its session-1 twin (no recency window across
    # sessions); 3 (x 5 m, 10 s) revisits 1 (x 10 m, 1 s) within the session
    assert lp.revisits(keys, CONFIG) == {3, 4, 5, 6}
