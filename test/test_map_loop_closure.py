"""Candidate selection on hand-made stamps and scores."""

from __future__ import annotations

import numpy as np
import pytest
from test_map_helpers import DIM, descriptors

from dad_ros.errors import ConfigError
from dad_ros.mapping import CandidateSelector, DescriptorMap, Match, SelectorConfig


def m(id_, score, stamp, session=1, pose=None):
    return Match(id=id_, score=score, stamp=stamp, session=session, pose=pose)


def cfg(**kw):
    base = dict(min_score=0.5, top_k=3, exclude_recent_s=30.0, duplicate_window_s=0.0)
    base.update(kw)
    return SelectorConfig(**base)


def test_recent_low_and_self_matches_are_dropped() -> None:
    sel = CandidateSelector(cfg(), session=1)
    matches = [m(1, 0.99, 95.0), m(2, 0.9, 40.0), m(3, 0.3, 10.0), m(7, 1.0, 100.0),
               m(4, 0.8, 10.0)]
    out = sel.select(100.0, matches, query_id=7)
    assert [(c.match_id, c.rank) for c in out] == [(2, 1), (4, 2)]
    assert out[0].query_id == 7 and out[0].query_stamp == 100.0
    assert out[0].match_stamp == 40.0 and out[0].match_session == 1 and out[0].score == 0.9


def test_other_sessions_ignore_the_time_window_unless_scope_all() -> None:
    matches = [m(1, 0.9, 99.0, session=1), m(2, 0.8, 99.5, session=2)]
    assert [c.match_id for c in CandidateSelector(cfg(), session=2).select(100.0, matches)] \
        == [1]
    assert CandidateSelector(cfg(exclude_scope='all'), session=2).select(100.0, matches) == []


def test_top_k_limits_and_orders() -> None:
    sel = CandidateSelector(cfg(top_k=2), session=1)
    out = sel.select(1000.0, [m(i, s, 0.0 + 100 * i) for i, s in
                              enumerate([0.6, 0.95, 0.7, 0.9])])
    assert [c.match_id for c in out] == [1, 3]
    assert [c.rank for c in out] == [1, 2]


def test_near_duplicates_keep_the_best_of_each_place() -> None:
    sel = CandidateSelector(cfg(duplicate_window_s=2.0), session=1)
    matches = [m(10, 0.90, 50.0), m(11, 0.88, 51.0), m(12, 0.87, 52.5), m(20, 0.8, 200.0),
               m(30, 0.85, 51.0, session=2)]
    out = sel.select(1000.0, matches)
    # 11 is within 2 s of 10; 12 is 2.5 s from 10 but 1.5 s from 11, which was dropped: kept.
    assert [c.match_id for c in out] == [10, 12, 30]


def test_duplicate_radius_uses_poses() -> None:
    sel = CandidateSelector(cfg(duplicate_radius_m=1.0), session=1)
    matches = [m(1, 0.9, 0.0, pose=(0, 0, 0)), m(2, 0.85, 300.0, pose=(0.5, 0, 0)),
               m(3, 0.8, 600.0, pose=(5, 0, 0))]
    assert [c.match_id for c in sel.select(1000.0, matches)] == [1, 3]


def test_travelled_distance_exclusion() -> None:
    sel = CandidateSelector(cfg(exclude_recent_s=0.0, exclude_recent_m=10.0), session=1)
    for key, x in enumerate([0.0, 4.0, 8.0, 12.0, 16.0]):
        sel.observe(key, pose=(x, 0.0, 0.0))
    assert sel.travelled == pytest.approx(16.0)
    # The robot stands still at x=16 but turns: ids 3, 4 are within 10 m travelled, 0-1 not.
    matches = [m(k, 0.9 - 0.01 * k, float(k)) for k in range(5)]
    assert [c.match_id for c in sel.select(5.0, matches, query_pose=(16.0, 0, 0))] == [0, 1]
    # An unseen keyframe (an older session or a restart) is never excluded by distance.
    assert [c.match_id for c in sel.select(5.0, [m(99, 0.9, 1.0)])] == [99]


def test_temporal_consistency_needs_n_agreeing_queries() -> None:
    sel = CandidateSelector(cfg(match_consistency_frames=3, consistency_tolerance_s=3.0),
                            session=1)
    stream = [
        (100.0, [m(1, 0.9, 10.0)]),
        (101.0, [m(2, 0.9, 11.0)]),
        (102.0, [m(3, 0.9, 12.0)]),   # third agreeing query: accepted
        (103.0, [m(9, 0.9, 60.0)]),   # jumps elsewhere: chain broken
        (104.0, [m(4, 0.9, 13.0)]),   # previous query disagreed
        (105.0, [m(5, 0.9, 14.0)]),
        (106.0, [m(6, 0.9, 15.0)]),   # two agreeing predecessors again
    ]
    accepted = [[c.match_id for c in sel.select(t, ms)] for t, ms in stream]
    assert accepted == [[], [], [3], [], [], [], [6]]
    sel.reset()
    assert sel.select(107.0, [m(7, 0.9, 16.0)]) == []


def test_consistency_requires_same_session() -> None:
    sel = CandidateSelector(cfg(match_consistency_frames=2, consistency_tolerance_s=5.0),
                            session=3)
    sel.select(100.0, [m(1, 0.9, 10.0, session=1)])
    assert sel.select(101.0, [m(2, 0.9, 11.0, session=2)]) == []
    assert [c.match_id for c in sel.select(102.0, [m(3, 0.9, 12.0, session=2)])] == [3]


@pytest.mark.parametrize('field, value', [('min_score', 2.0), ('top_k', 0),
                                          ('match_consistency_frames', 0),
                                          ('exclude_recent_s', -1.0), ('exclude_scope', 'world'),
                                          ('duplicate_window_s', float('nan'))])
def test_bad_settings_raise_config_error(field, value) -> None:
    with pytest.raises(ConfigError, match=field):
        SelectorConfig(**{field: value})


def test_query_on_a_real_map_excludes_own_recent_frames(tmp_path) -> None:
    x = descriptors(100, seed=9)
    with DescriptorMap.open(tmp_path / 'map', dim=DIM) as dmap:
        sel = CandidateSelector(cfg(top_k=1, exclude_recent_s=20.0, min_score=0.0),
                                session=dmap.session)
        for i in range(60):
            key = dmap.add(x[i], float(i))
            sel.observe(key)
        # A revisit of keyframe 10 at t=80: its own recent frames (t>60) are not in the map,
        # frames within 20 s (t>=61) would be excluded; the old place wins.
        out = sel.query(dmap, x[10], 80.0, query_id=dmap.next_id())
        assert [c.match_id for c in out] == [11]
        # Right after keyframe 59 the best raw match is itself (t=59): excluded, the search
        # widens and returns an old-enough keyframe instead.
        out = sel.query(dmap, x[59], 59.5)
        assert out and out[0].match_stamp <= 39.5
        assert np.isclose(out[0].score, float(x[59] @ x[int(out[0].match_stamp)]), atol=1e-5)
