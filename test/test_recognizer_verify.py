"""Verification inside the recognizer: features stored with keyframes, verified loops, old maps.

ROS-free: the recognizer drives the verification step exactly as the node's worker does.
Frames are rendered forest views with texture (`node_support.textured_frames`): three places
tens of metres apart and a revisit of the first 0.6 m ahead and 0.2 m to the left.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from node_support import IMAGE_SIZE, relative_pose, textured_frames, tiny_checkpoints

from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.pipeline.recognizer import PlaceRecognizer
from dad_ros.util.se3 import OPTICAL_IN_BODY, invert, make_transform, transform_error
from dad_ros.verify import Features, LoopEdge
from dad_ros.verify.step import FEATURES, LoopVerifier, StepConfig

PERIOD = 3.0  # s between frames: with exclude_recent_s 2.5 every older frame is a candidate
#: Rejection keys of views that share nothing (docs/verify.md lists them all).
REASONS = {'too few matches', 'too few 3-D matches', 'no PnP pose', 'too few inliers',
           'inliers clustered', '3-D disagreement'}


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


@pytest.fixture(scope='module')
def frames():
    return textured_frames(period=PERIOD)


def _config(checkpoints, tmp_path, **overrides) -> NodeConfig:
    base, dad = checkpoints
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  min_score=-1.0, top_k=5, exclude_recent_s=2.5, duplicate_window_s=0.0,
                  keyframe_min_interval_s=0.0, num_threads=1)
    values.update(overrides)
    return NodeConfig(**values)


def _run(config: NodeConfig, frames) -> tuple[list, PlaceRecognizer]:
    rec = PlaceRecognizer.from_config(config)
    return [rec.process(f) for f in frames], rec


def test_the_revisit_is_verified_and_false_candidates_rejected(checkpoints, tmp_path,
                                                               frames) -> None:
    config = _config(checkpoints, tmp_path, verify_max_loops=5)  # verify every candidate
    results, rec = _run(config, frames)
    try:
        assert rec.verifying
        # every keyframe's features went into the map with it
        for result in results:
            blob = rec.map.attachment(result.keyframe_id, FEATURES)
            assert blob is not None and len(Features.from_bytes(blob)) > 300
        # the second and third place had candidates too (older places): all rejected
        for result in results[1:3]:
            assert result.candidates and not result.edges
            assert {o.status for o in result.verification.outcomes} == {'rejected'}
        revisit = results[3]
        outcomes = revisit.verification.outcomes
        assert [o.candidate.rank for o in outcomes] == sorted(o.candidate.rank for o in outcomes)
        assert len(outcomes) == len(revisit.candidates) == 3
        verified = [o for o in outcomes if o.status == 'verified']
        assert len(verified) == 1 and verified[0].candidate.match_id == results[0].keyframe_id
        assert all(o.reason in REASONS for o in outcomes if o.status == 'rejected')
        (edge,) = revisit.edges
        assert edge.query_id == revisit.keyframe_id and edge.match_id == results[0].keyframe_id
        assert edge.query_stamp == frames[3].stamp and edge.match_stamp == frames[0].stamp
        err_t, err_r = transform_error(edge.T_match_query,
                                       relative_pose(frames[0].pose, frames[3].pose))
        assert err_t < 0.1 and err_r < 1.0, (err_t, err_r)
        assert np.linalg.eigvalsh(edge.covariance)[0] > 0 and edge.inliers >= 10
        assert rec.loop_closure(revisit) is verified[0].candidate
        stats = rec.verifier.stats.snapshot()
        assert stats['verified'] == 1 and stats['rejected'] == 3 + 2  # 1 + 2 before, 2 now
        assert stats['verify_ms_p95'] >= stats['verify_ms_p50'] > 0
        assert sum(stats['rejected_by_reason'].values()) == 5
        assert stats['rejected_by_reason'].keys() <= REASONS
    finally:
        rec.close()


def test_verification_stops_at_the_first_accepted_candidate(checkpoints, tmp_path,
                                                            frames) -> None:
    results, rec = _run(_config(checkpoints, tmp_path), frames)
    rec.close()
    outcomes = results[3].verification.outcomes
    assert outcomes[-1].status == 'verified'
    assert all(o.status == 'rejected' for o in outcomes[:-1])
    assert len(results[3].edges) == 1


def test_without_verification_the_best_candidate_goes_out_unverified(checkpoints, tmp_path,
                                                                     frames) -> None:
    results, rec = _run(_config(checkpoints, tmp_path, verify='off'), frames)
    try:
        assert not rec.verifying
        assert results[1].verification is None and not results[1].edges
        # the old behaviour: the best retrieval candidate, right or wrong
        assert rec.loop_closure(results[1]) is results[1].candidates[0]
        assert not rec.map.has_attachment(results[0].keyframe_id, FEATURES)
    finally:
        rec.close()


@pytest.mark.parametrize('policy', ['reject', 'pass'])
def test_keyframes_of_an_old_map_are_unverifiable(checkpoints, tmp_path, frames,
                                                  policy) -> None:
    # a map written without features (before verification existed, or with verify off)
    _, rec = _run(_config(checkpoints, tmp_path, verify='off'), frames[:3])
    rec.close()
    config = _config(checkpoints, tmp_path, verify_unverifiable=policy)
    rec = PlaceRecognizer.from_config(config)
    try:
        revisit = rec.process(frames[3])
        outcomes = revisit.verification.outcomes
        assert outcomes and not revisit.edges
        assert {o.reason for o in outcomes} == {'map keyframe has no features'}
        stats = rec.verifier.stats.snapshot()
        if policy == 'reject':
            assert {o.status for o in outcomes} == {'unverifiable'}
            assert len(outcomes) == len(revisit.candidates) == 3
            assert rec.loop_closure(revisit) is None
        else:  # passed through unverified: the best candidate, and only up to verify_max_loops
            assert [o.status for o in outcomes] == ['passed']
            assert rec.loop_closure(revisit) is revisit.candidates[0]
        assert stats['unverifiable'] == len(outcomes) and stats['verified'] == 0
        assert stats['unverifiable_by_reason'] == {'map keyframe has no features': len(outcomes)}
        # the new keyframe itself is stored with its features
        assert rec.map.has_attachment(revisit.keyframe_id, FEATURES)
    finally:
        rec.close()


def test_a_frame_without_intrinsics_is_stored_without_features(checkpoints, tmp_path,
                                                               frames) -> None:
    import dataclasses

    blind = dataclasses.replace(frames[3], intrinsics=None)
    results, rec = _run(_config(checkpoints, tmp_path), [*frames[:3], blind])
    try:
        revisit = results[3]
        assert revisit.verification.query_problem == 'no intrinsics'
        assert {o.status for o in revisit.verification.outcomes} == {'unverifiable'}
        assert rec.loop_closure(revisit) is None
        assert not rec.map.has_attachment(revisit.keyframe_id, FEATURES)
        assert rec.verifier.stats.snapshot()['keyframes_without_features'] == 1
    finally:
        rec.close()


def test_teacher_descriptors_can_be_verified_with_depth(checkpoints, tmp_path, frames) -> None:
    results, rec = _run(_config(checkpoints, tmp_path, dad_checkpoint='', verify='on'), frames)
    rec.close()
    assert results[3].kind == 'teacher' and len(results[3].edges) == 1


# Temporal agreement (no rendering: exact synthetic features) ----------------------------------

RNG = np.random.default_rng(0)
WORLD = np.stack([RNG.uniform(-10, 30, 4000), RNG.uniform(-8, 8, 4000),
                  RNG.uniform(0.0, 4.0, 4000)], axis=1)
DESCRIPTORS = RNG.integers(0, 256, (len(WORLD), 128))
K = (300.0, 300.0, 159.5, 119.5, 320, 240)


def _body(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    half = math.radians(yaw_deg) / 2
    return make_transform([x, y, 1.5], [0.0, 0.0, math.sin(half), math.cos(half)])


def _features(body: np.ndarray) -> Features:
    """What a camera at `body` sees of the random world points (exact pixels and depth)."""
    from dad_ros.data.frame import Intrinsics

    k = Intrinsics(*K)
    optical = body @ OPTICAL_IN_BODY
    pts = WORLD @ invert(optical)[:3, :3].T + invert(optical)[:3, 3]
    u = k.fx * pts[:, 0] / pts[:, 2] + k.cx
    v = k.fy * pts[:, 1] / pts[:, 2] + k.cy
    seen = (pts[:, 2] > 0.5) & (u > 0) & (u < 319) & (v > 0) & (v < 239)
    return Features(np.stack([u, v], 1)[seen], DESCRIPTORS[seen], pts[seen], k)


class FakeMap:
    """The one method the verifier reads: stored feature blobs by keyframe id."""

    def __init__(self, bodies: dict[int, np.ndarray]) -> None:
        self.blobs = {i: _features(b).to_bytes() for i, b in bodies.items()}

    def attachment(self, key: int, name: str) -> bytes | None:
        assert name == FEATURES
        return self.blobs[key]


def _pose(t: np.ndarray):
    from dad_ros.data import Pose
    from dad_ros.util.se3 import split_transform

    xyz, q = split_transform(t)
    return Pose(xyz, q)


def _candidate(query_id, stamp, match_id, match_stamp, match_pose, session=1):
    from dad_ros.mapping.loop_closure import Candidate

    return Candidate(query_id, stamp, match_id, match_stamp, session, 0.9, 1,
                     _pose(match_pose))


def test_temporal_agreement_publishes_once_consecutive_loops_agree() -> None:
    maps = {0: _body(0.0, 0.0), 1: _body(1.0, 0.0), 2: _body(2.0, 0.0)}
    dmap = FakeMap(maps)
    queries = [_body(0.3, 0.2, 3.0), _body(1.3, 0.2, 3.0), _body(2.3, 0.2, 3.0)]
    # odometry of the query session lives in its own frame (it never met the map's)
    drift = _body(50.0, -20.0, 40.0)
    step = LoopVerifier(StepConfig(consistency_frames=2))
    statuses = []
    for i, q in enumerate(queries):
        check = step.check(dmap, [_candidate(10 + i, 100.0 + i, i, float(i), maps[i])],
                           _features(q), query_pose=_pose(drift @ q))
        statuses.append([o.status for o in check.outcomes])
        assert check.outcomes[0].verification.accepted
    assert statuses == [['held'], ['verified'], ['verified']]
    edge = check.edges[0]
    assert isinstance(edge, LoopEdge)
    err_t, err_r = transform_error(edge.T_match_query, invert(maps[2]) @ queries[2])
    assert err_t < 0.01 and err_r < 0.1
    assert step.stats.snapshot()['held'] == 1


def test_temporal_agreement_holds_loops_whose_transforms_disagree() -> None:
    maps = {0: _body(0.0, 0.0), 1: _body(1.0, 0.0)}
    dmap = FakeMap(maps)
    queries = [_body(0.3, 0.2), _body(1.3, 0.2)]
    step = LoopVerifier(StepConfig(consistency_frames=2))
    # the second match keyframe's stored pose is 2 m off what its features say: the two loops
    # cannot both be right, so neither chain reaches two keyframes
    stored = {0: maps[0], 1: _body(3.0, 0.0)}
    statuses = []
    for i, q in enumerate(queries):
        check = step.check(dmap, [_candidate(10 + i, 100.0 + i, i, float(i), stored[i])],
                           _features(q), query_pose=_pose(q))
        statuses.append(check.outcomes[0].status)
    assert statuses == ['held', 'held']
    # matches far apart in map time are not neighbours either, poses or not
    step = LoopVerifier(StepConfig(consistency_frames=2, consistency_tolerance_s=0.5))
    for i, q in enumerate(queries):
        check = step.check(dmap, [_candidate(10 + i, 100.0 + i, i, 10.0 * i, maps[i])],
                           _features(q))
    assert check.outcomes[0].status == 'held'
