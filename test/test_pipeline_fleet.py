"""The recognizer's fleet glue, ROS-free: which loops are cross-robot and how they are named."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from dad_ros.mapping.loop_closure import Candidate
from dad_ros.pipeline.fleet import cross_robot_records, fleet_diagnostics
from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.pipeline.recognizer import PlaceRecognizer, Query
from dad_ros.verify.edge import LoopEdge


def _candidate(match_id: int, robot: str, score: float = 0.9, rank: int = 1) -> Candidate:
    return Candidate(query_id=-1, query_stamp=20.0, match_id=match_id, match_stamp=5.0,
                     match_session=3, score=score, rank=rank, match_robot=robot,
                     query_robot='b', query_session=7)


def _edge(match_id: int) -> LoopEdge:
    t = np.eye(4)
    t[0, 3] = 1.5
    return LoopEdge(query_stamp=20.0, match_stamp=5.0, query_id=-1, match_id=match_id,
                    T_match_query=t, covariance=np.eye(6) * 0.01, inliers=40, matches=60,
                    score=0.9, rms=0.8)


def test_only_other_robots_matches_become_cross_robot_records() -> None:
    own, verified, unverified = _candidate(1, 'b'), _candidate(2, 'a'), _candidate(3, 'c', 0.7, 2)
    records = cross_robot_records([own, verified, unverified], [_edge(1), _edge(2)], 42,
                                  20_000_000_123)
    assert [(r.edge.match_id, r.match_robot) for r in records] == [(2, 'a'), (3, 'c')]
    for r in records:
        assert (r.query_robot, r.query_session, r.match_session) == ('b', 7, 3)
        assert r.edge.query_id == 42 and r.query_stamp_ns == 20_000_000_123
        assert r.match_stamp_ns == 5_000_000_000
    assert records[0].edge.inliers == 40 and records[0].edge.T_match_query[0, 3] == 1.5
    assert records[1].edge.inliers == 0 and records[1].edge.covariance[0, 0] == -1.0
    np.testing.assert_array_equal(records[1].edge.T_match_query, np.eye(4))
    assert records[1].edge.score == 0.7


def test_lio_sam_loop_closure_never_carries_another_robot() -> None:
    rec = PlaceRecognizer(None, None, SimpleNamespace(session=1, robot='b'), NodeConfig(),
                          use_depth=False)
    other = Query(20.0, None, '', np.zeros(4), 'teacher', [_candidate(2, 'a')])
    assert rec.loop_closure(other) is None
    mixed = Query(40.0, None, '', np.zeros(4), 'teacher',
                  [_candidate(2, 'a'), _candidate(1, 'b', 0.8, 2)])
    best = rec.loop_closure(mixed)
    assert best is not None and best.match_robot == 'b'
    assert fleet_diagnostics(None) == {}
