"""PlaceRecognizer and KeyframePolicy: the node's pipeline, exercised without ROS."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from node_support import IMAGE_SIZE, revisit_frames, tiny_checkpoints

from dad_ros.config import NodeConfig
from dad_ros.errors import CheckpointError, ImageFormatError, MapError
from dad_ros.recognizer import KeyframePolicy, PlaceRecognizer

# Revisits of a place score ~0.9986 with the seeded tiny model; other places stay below 0.995.
MIN_SCORE = 0.997


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


def _config(checkpoints, tmp_path, **overrides) -> NodeConfig:
    base, dad = checkpoints
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  min_score=MIN_SCORE, top_k=3, exclude_recent_s=2.5, duplicate_window_s=0.5,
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
        assert best.score >= MIN_SCORE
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
