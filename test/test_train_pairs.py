"""Tuple mining on hand-made poses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dad_ros.errors import ConfigError
from dad_ros.train.pairs import (
    TupleRule,
    hard_negatives,
    headings,
    make_places,
    mine_tuples,
    place_batches,
)


def straight(n: int, step: float = 1.0, y: float = 0.0, reverse: bool = False) -> np.ndarray:
    x = np.arange(n, dtype=float) * step
    if reverse:
        x = x[::-1]
    return np.stack([x, np.full(n, y), np.zeros(n)], axis=1)


def test_headings_follow_travel_and_copy_last() -> None:
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0], [1, 3, 0]], dtype=float)
    h = headings(pos)
    np.testing.assert_allclose(h[0], [1, 0, 0])
    np.testing.assert_allclose(h[1], [0, 1, 0])
    # frame 2 does not move (2 -> 3 is zero): keeps the previous heading
    np.testing.assert_allclose(h[2], [0, 1, 0])
    np.testing.assert_allclose(h[3], [0, 1, 0])
    np.testing.assert_allclose(h[4], h[3])


def test_headings_are_per_traversal() -> None:
    pos = np.concatenate([straight(3), straight(3, reverse=True)])
    seq = np.array([0, 0, 0, 1, 1, 1])
    h = headings(pos, seq)
    np.testing.assert_allclose(h[:3], [[1, 0, 0]] * 3)
    np.testing.assert_allclose(h[3:], [[-1, 0, 0]] * 3)


def test_positives_need_distance_and_heading() -> None:
    # Traversal 0 goes +x, traversal 1 the same way 2 m to the side, traversal 2 the opposite way.
    a = straight(100)
    b = straight(100, y=2.0)
    c = straight(100, y=1.0, reverse=True)
    pos = np.concatenate([a, b, c])
    seq = np.repeat([0, 1, 2], 100)
    stamps = np.tile(np.arange(100, dtype=float), 3)
    tuples = mine_tuples(pos, stamps, seq, TupleRule(5.0, 10.0, 50.0))
    i = int(np.flatnonzero(tuples.anchors == 50)[0])
    got = set(tuples.positives(i).tolist())
    # Same traversal within 5 m (excluding the anchor) and traversal 1 within sqrt(25 - 4).
    same = {j for j in range(45, 56) if j != 50}
    side = {100 + j for j in range(100) if (j - 50) ** 2 + 4 <= 25}
    assert got == same | side
    # The opposite traversal is close but faces the other way: never a positive.
    assert not any(200 <= j for j in got)


def test_heading_threshold_boundary() -> None:
    # A second traversal at 9 and 11 degrees from the first.
    base = straight(80)
    def rotated(deg: float) -> np.ndarray:
        r = np.deg2rad(deg)
        x = np.arange(80, dtype=float)
        return np.stack([x * np.cos(r), x * np.sin(r), np.zeros(80)], 1) + [0, 0.5, 0]
    for deg, expect in ((9.0, True), (11.0, False)):
        pos = np.concatenate([base, rotated(deg)])
        seq = np.repeat([0, 1], 80)
        tuples = mine_tuples(pos, np.tile(np.arange(80.0), 2), seq, TupleRule())
        i = int(np.flatnonzero(tuples.anchors == 0)[0])
        assert (80 in tuples.positives(i)) is expect


def test_adjacent_exclusion_and_exclude_radius() -> None:
    pos = np.concatenate([straight(100), straight(100, y=1.0)])
    seq = np.repeat([0, 1], 100)
    stamps = np.concatenate([np.arange(100.0), np.arange(100.0)])
    rule = TupleRule(exclude_adjacent_s=10.0)
    tuples = mine_tuples(pos, stamps, seq, rule)
    i = int(np.flatnonzero(tuples.anchors == 50)[0])
    got = tuples.positives(i)
    assert all(j >= 100 for j in got), 'same-traversal frames within 10 s must be excluded'
    rule = TupleRule(exclude_radius=1.5)
    got = mine_tuples(pos, stamps, seq, rule).positives(i)
    assert 51 not in got and 52 in got and 151 not in got and 152 in got


def test_anchors_need_negatives_and_min_positives() -> None:
    pos = straight(30)  # only 29 m long: nothing is beyond 50 m
    tuples = mine_tuples(pos, np.arange(30.0), rule=TupleRule())
    assert len(tuples) == 0
    pos = straight(100)
    t = mine_tuples(pos, np.arange(100.0), anchor_every=5, min_positives=8)
    # interior anchors have 10 positives (+-5 m), the ends fewer
    # anchor 0 has only 5 positives; anchor 50 has no frame beyond 50 m (0 and 99 are 50, 49 m)
    assert t.anchors.tolist() == [a for a in range(5, 96, 5) if a != 50]


def test_candidates_keep_frames_out() -> None:
    pos = np.concatenate([straight(100), straight(100, y=1.0)])
    seq = np.repeat([0, 1], 100)
    train = np.arange(100)
    t = mine_tuples(pos, np.tile(np.arange(100.0), 2), seq, candidates=train)
    assert t.anchors.max() < 100 and t.pos_idx.max() < 100


def test_bad_rules_are_rejected() -> None:
    with pytest.raises(ConfigError, match='positive_radius'):
        TupleRule(positive_radius=60.0, negative_radius=50.0)
    with pytest.raises(ConfigError, match='heading'):
        TupleRule(positive_heading_deg=0.0)
    with pytest.raises(ConfigError, match='NaN'):
        mine_tuples(np.full((3, 3), np.nan), np.arange(3.0))


def test_hard_negatives_pick_the_most_similar_true_negatives() -> None:
    pos = straight(200)
    t = mine_tuples(pos, np.arange(200.0), anchor_every=50)
    rng = np.random.default_rng(0)
    desc = np.zeros((200, 4), dtype=np.float32)
    desc[:, 0] = 1.0
    # frame 150 looks exactly like the anchor at 0, frame 20 too (but is not a negative).
    desc[0] = desc[150] = desc[20] = [0, 1, 0, 0]
    negs = hard_negatives(desc, t, count=1, pool=1, rng=rng)
    i = int(np.flatnonzero(t.anchors == 0)[0])
    assert negs[i, 0] == 150
    for row, a in enumerate(t.anchors):
        assert np.all(np.abs(negs[row] - a) > 50)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_mined_tuples_respect_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(120, 3)) * [1.0, 1.0, 0.1] + [1.0, 0, 0]
    pos = np.cumsum(steps, axis=0)
    pos = np.concatenate([pos, pos + rng.normal(size=pos.shape) * 0.5])
    seq = np.repeat([0, 1], 120)
    stamps = np.tile(np.arange(120.0), 2)
    rule = TupleRule()
    t = mine_tuples(pos, stamps, seq, rule)
    head = headings(pos, seq)
    for i, a in enumerate(t.anchors):
        p = t.positives(i)
        assert len(p) >= 1 and a not in p
        d = np.linalg.norm(pos[p] - pos[a], axis=1)
        assert np.all(d <= rule.positive_radius)
        cos = head[p] @ head[a]
        assert np.all(cos >= np.cos(np.deg2rad(rule.positive_heading_deg)) - 1e-9)
        assert t.negative_mask(i).any()
    negs = hard_negatives(rng.normal(size=(240, 8)).astype(np.float32), t, 2, 5, rng)
    for i, a in enumerate(t.anchors):
        assert np.all(np.linalg.norm(pos[negs[i]] - pos[a], axis=1) > rule.negative_radius)


def test_place_batches_are_places_times_views() -> None:
    pos = np.concatenate([straight(200), straight(200, y=1.0)])
    seq = np.repeat([0, 1], 200)
    t = mine_tuples(pos, np.tile(np.arange(200.0), 2), seq, anchor_every=5, min_positives=4)
    places = make_places(t)
    rng = np.random.default_rng(2024)
    batches = place_batches(places, places_per_batch=8, views=4, rng=rng)
    chunks = [min(8, len(places) - s) for s in range(0, len(places), 8)]
    assert len(batches) == sum(c >= 2 for c in chunks)
    for frames, labels in batches:
        assert len(frames) == len(labels) and len(frames) % 4 == 0
        for lab in np.unique(labels):
            assert (labels == lab).sum() == 4
            assert set(frames[labels == lab]) <= set(places.members[lab].tolist())
    with pytest.raises(ConfigError, match='views'):
        place_batches(places, 8, 1, rng)
