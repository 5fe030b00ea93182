"""PlaceRecognizer and KeyframePolicy: the node's pipeline, exercised without ROS."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from node_support import IMAGE_SIZE, revisit_frames, tiny_model

from dad_ros.errors import CheckpointError, ImageFormatError, MapError
from dad_ros.pipeline.gate import KeyframeGate, KeyframePolicy, OdometryCache
from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.pipeline.recognizer import PlaceRecognizer


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_model(tmp_path_factory.mktemp('ckpt'))


def _config(checkpoints, tmp_path, **overrides) -> NodeConfig:
    base, dad, min_score = checkpoints
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  min_score=min_score, top_k=3, exclude_recent_s=2.5, duplicate_window_s=0.5,
                  keyframe_min_interval_s=0.0)
    values.update(overrides)
    return NodeConfig(**values)


# KeyframePolicy -------------------------------------------------------------------------------

def test_policy_time_rule() -> None:
    policy = KeyframePolicy(min_interval_s=1.0)
    assert [policy.accept(t) for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.2)] == [
        True, False, False, True, False, True]


def test_policy_distance_is_travelled_path_length() -> None:
    policy = KeyframePolicy(min_interval_s=0.0, min_distance_m=2.0)
    # Back and forth 1 m steps: 2 m of path although the robot ends where it started.
    positions = [(0, 0, 0), (1, 0, 0), (0, 0, 0), (1, 0, 0), (2, 0, 0)]
    kept = [policy.accept(float(i), p) for i, p in enumerate(positions)]
    assert kept == [True, False, True, False, True]


def test_policy_without_positions_uses_time_only_and_reset() -> None:
    policy = KeyframePolicy(min_interval_s=1.0, min_distance_m=5.0)
    assert policy.accept(0.0) and policy.accept(1.0, None)
    assert policy.accept(2.0, (np.nan, 0, 0))
    assert not policy.accept(2.5)
    policy.reset()
    assert policy.accept(2.6)


@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=60),
       st.floats(0, 5, allow_nan=False))
def test_policy_keyframes_are_at_least_the_interval_apart(stamps, interval) -> None:
    policy = KeyframePolicy(min_interval_s=interval)
    kept = [t for t in sorted(stamps) if policy.accept(t)]
    assert kept[0] == min(stamps)
    assert all(b - a >= interval for a, b in zip(kept, kept[1:], strict=False))


def test_odometry_cache_nearest_within_age() -> None:
    cache = OdometryCache(size=3)
    for stamp in (1.0, 2.0, 3.0, 4.0):
        cache.add(stamp, f'pose{stamp}', 'odom')
    assert cache.nearest(2.1, 0.2) == ('pose2.0', 'odom')
    assert cache.nearest(1.0, 0.5) is None  # evicted (size 3), 2.0 is too far
    assert cache.nearest(10.0, 1.0) is None
    cache.clear()
    assert cache.nearest(3.0, 1.0) is None


def test_gate_keeps_by_policy_attaches_odometry_and_restarts_after_a_time_jump() -> None:
    from dad_ros.data import Pose

    gate = KeyframeGate(NodeConfig(keyframe_min_interval_s=1.0, odom_max_age_s=0.1))
    pose = Pose(np.zeros(3), np.array([0, 0, 0, 1.0]))
    gate.add_odometry(10.0, pose, 'odom')
    first = gate.offer(10.05)
    assert first is not None and first.pose is pose and first.located == (pose, 'odom')
    assert first.epoch == 0
    assert gate.offer(10.5) is None  # within keyframe_min_interval_s
    later = gate.offer(11.2)
    assert later is not None and later.pose is None  # odometry too old
    jumped = gate.offer(5.0)  # a looped bag: the policy restarts at once, a new epoch begins
    assert jumped is not None and jumped.epoch == 1 and jumped.pose is None
    assert gate.offer(4.5) is None  # 0.5 s back is not a jump, and inside the interval
    no_odom = KeyframeGate(NodeConfig(odom_topic='', keyframe_min_interval_s=0.0))
    no_odom.add_odometry(1.0, pose, 'odom')
    offer = no_odom.offer(1.0)
    assert offer is not None and offer.located is None


def _bare_recognizer(use_depth: bool = True, **config) -> PlaceRecognizer:
    from types import SimpleNamespace

    return PlaceRecognizer(None, None, SimpleNamespace(session=1, robot=''), NodeConfig(**config),
                           use_depth=use_depth)


def _query(stamp, n=1):
    from dad_ros.mapping.loop_closure import Candidate
    from dad_ros.pipeline.recognizer import Query

    candidates = [Candidate(0, stamp, i, stamp - 100, 1, 0.9 - i / 10, i + 1) for i in range(n)]
    return Query(stamp, None, '', np.zeros(4), 'student', candidates)


def test_loop_closures_are_rate_limited_in_query_time() -> None:
    rec = _bare_recognizer(loop_closure_min_period_s=1.0)
    sent = [rec.loop_closure(_query(t)) is not None for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.1)]
    assert sent == [True, False, False, True, False, True]
    assert rec.loop_closure(_query(3.0, n=0)) is None  # nothing to send
    assert rec.loop_closure(_query(1.0)) is not None  # stamps went back: the timeline restarts
    assert rec.loop_closure(_query(1.2)) is None
    assert rec.loop_closure(_query(1.3), epoch=1) is not None  # the gate saw the input restart
    best = rec.loop_closure(_query(9.0, n=3))
    assert best is not None and best.rank == 1


def test_prepare_depth_checks_size_validity_scale_and_falls_back() -> None:
    from dad_ros.errors import ImageFormatError as Bad

    rec = _bare_recognizer(depth_scale=2.0)
    depth = np.full((4, 6), 1.5, np.float32)
    np.testing.assert_array_equal(rec.prepare_depth(lambda: depth, (4, 6)), depth * 2)
    with pytest.raises(Bad, match='depth is 6x4 but RGB on .* is 8x4'):
        rec.prepare_depth(lambda: depth, (4, 8))
    with pytest.raises(Bad, match='every depth pixel is invalid'):
        rec.prepare_depth(lambda: np.full((4, 6), np.nan, np.float32), (4, 6))

    def broken() -> np.ndarray:
        raise Bad('truncated')

    with pytest.raises(Bad, match='truncated'):
        rec.prepare_depth(broken, (4, 6))
    fallback = _bare_recognizer(teacher_without_depth=True)
    assert fallback.prepare_depth(broken, (4, 6)) is None
    assert fallback.prepare_depth(lambda: depth, (4, 8)) is None
    # teacher descriptors with depth only for verification: bad depth just means unverifiable
    teacher = _bare_recognizer(use_depth=False, verify='on')
    assert teacher.prepare_depth(broken, (4, 6)) is None


# Start-up errors ------------------------------------------------------------------------------

def test_missing_checkpoints_are_named(checkpoints, tmp_path) -> None:
    with pytest.raises(CheckpointError, match='base_checkpoint is not set'):
        PlaceRecognizer.from_config(_config(checkpoints, tmp_path, base_checkpoint=''))
    with pytest.raises(CheckpointError, match=r'dad_checkpoint .*nope\.pt does not exist'):
        PlaceRecognizer.from_config(_config(checkpoints, tmp_path,
                                            dad_checkpoint=str(tmp_path / 'nope.pt')))
    assert not (tmp_path / 'map').exists()


def test_dad_checkpoint_of_other_base_weights_is_refused(checkpoints, tmp_path) -> None:
    from dad_ros.model import build_model, save_salad

    other = save_salad(build_model('tiny', seed=1), tmp_path / 'other.ckpt')
    with pytest.raises(CheckpointError, match='base weights'):
        PlaceRecognizer.from_config(_config(checkpoints, tmp_path, base_checkpoint=str(other)))


def test_map_of_another_descriptor_kind_is_refused(checkpoints, tmp_path) -> None:
    teacher = _config(checkpoints, tmp_path, dad_checkpoint='')
    rec = PlaceRecognizer.from_config(teacher)
    rec.process(revisit_frames(1, 0)[0])
    rec.close()
    with pytest.raises(MapError, match='fingerprint|preprocess'):
        PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    rec = PlaceRecognizer.from_config(teacher)  # the refused open changed nothing
    assert rec.map_size == 1
    rec.close()


# Per keyframe ---------------------------------------------------------------------------------

def test_student_teacher_and_missing_depth(checkpoints, tmp_path) -> None:
    frame = revisit_frames(1, 0)[0]
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    try:
        assert rec.preprocessor.image_size == (IMAGE_SIZE, IMAGE_SIZE)
        assert rec.preprocessor.max_depth == 30.0  # recorded in the DAD checkpoint
        z_s, kind = rec.encode(frame)
        assert kind == 'student' and z_s.dtype == np.float32
        assert abs(float(np.linalg.norm(z_s)) - 1.0) < 1e-5
        frame.depth = None
        with pytest.raises(ImageFormatError, match='no depth'):
            rec.encode(frame)
        rec.update(rec.config.replace(teacher_without_depth=True))
        z_t, kind = rec.encode(frame)
        assert kind == 'teacher' and not np.allclose(z_s, z_t)
    finally:
        rec.close()


def test_revisits_give_candidates_and_new_ground_none(checkpoints, tmp_path) -> None:
    frames = revisit_frames(n_new=6, n_revisit=3)
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    try:
        results = [rec.process(f) for f in frames]
    finally:
        rec.close()
    for result in results[:6]:
        assert result.candidates == [], f'false candidate at {result.stamp}'
    for i, result in enumerate(results[6:]):
        assert result.candidates, f'revisit {i} found nothing'
        best = result.candidates[0]
        assert best.match_stamp == frames[i].stamp
        assert best.query_stamp == result.stamp
        assert best.match_id == results[i].keyframe_id
        assert best.query_id == result.keyframe_id  # labelled before the insert
        assert best.score >= checkpoints.min_score
        assert result.match_poses[best.match_id].position[0] == frames[i].pose.position[0]
    assert [r.keyframe_id for r in results] == sorted({r.keyframe_id for r in results})
    assert all(r.timings['encode'] > 0 for r in results)


def test_restart_reopens_the_map_and_continues(checkpoints, tmp_path) -> None:
    frames = revisit_frames(n_new=3, n_revisit=1, period=5.0)
    config = _config(checkpoints, tmp_path)
    rec = PlaceRecognizer.from_config(config)
    first = [rec.process(f) for f in frames[:3]]
    session = rec.map.session
    rec.close()
    rec = PlaceRecognizer.from_config(config)
    try:
        assert rec.map_size == 3 and rec.map.session != session
        result = rec.process(frames[3])  # the revisit matches a keyframe of the old session
        assert result.candidates[0].match_id == first[0].keyframe_id
        assert result.candidates[0].match_session == session
        assert result.keyframe_id > first[-1].keyframe_id
    finally:
        rec.close()


def test_insert_off_and_reset(checkpoints, tmp_path) -> None:
    frames = revisit_frames(n_new=2, n_revisit=0)
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, insert_keyframes=False))
    try:
        assert rec.process(frames[0]).keyframe_id is None and rec.map_size == 0
        rec.update(rec.config.replace(insert_keyframes=True))
        rec.process(frames[0])
        rec.process(frames[1])
        assert rec.map_size == 2
        assert 'keyframes' in rec.save_map()
        assert rec.reset_map() == 2 and rec.map_size == 0
    finally:
        rec.close()
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    assert rec.map_size == 0
    rec.close()


def test_reset_map_on_start(checkpoints, tmp_path) -> None:
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    rec.process(revisit_frames(1, 0)[0])
    rec.close()
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, reset_map_on_start=True))
    assert rec.map_size == 0
    rec.close()


def test_run_applies_the_keyframe_policy(checkpoints, tmp_path) -> None:
    frames = revisit_frames(n_new=6, n_revisit=0, period=0.5)
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path))
    try:
        kept = list(rec.run(frames, KeyframePolicy(min_interval_s=1.0)))
    finally:
        rec.close()
    assert [q.stamp for q in kept] == [frames[i].stamp for i in (0, 2, 4)]
