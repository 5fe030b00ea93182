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


def _line_tuples(n: int = 200, **kw: object):
    return mine_tuples(straight(n), np.arange(float(n)), **kw)


def test_negative_mask_is_strictly_beyond_the_negative_radius() -> None:
    t = _line_tuples(anchor_every=50)
    i = int(np.flatnonzero(t.anchors == 100)[0])
    x = np.arange(200.0)
    np.testing.assert_array_equal(t.negative_mask(i), np.abs(x - 100) > 50)
    assert not t.negative_mask(i)[50] and not t.negative_mask(i)[150]  # exactly 50 m
    cand = np.array([0, 49, 50, 150, 151, 199])
    np.testing.assert_array_equal(t.negative_mask(i, cand),
                                  [True, True, False, False, True, True])


def test_hard_negative_arguments_are_checked() -> None:
    t = _line_tuples(anchor_every=50)
    desc = np.ones((200, 2), np.float32)
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match='need 1 <= negatives <= negative pool, got 0 and 3'):
        hard_negatives(desc, t, 0, 3, rng)
    with pytest.raises(ConfigError, match='got 4 and 3'):
        hard_negatives(desc, t, 4, 3, rng)
    assert hard_negatives(desc, t, 3, 3, rng).shape == (len(t), 3)


def _similar_to_anchor_zero(order: list[int]) -> np.ndarray:
    """Descriptors: frames in `order` are ever less like frame 0, the rest unlike it."""
    desc = np.zeros((200, 3), np.float32)
    desc[:, 2] = 1.0
    desc[0] = [1.0, 0.0, 0.0]
    for rank, frame in enumerate(order):
        angle = 0.1 * (rank + 1)
        desc[frame] = [np.cos(angle), 0.0, np.sin(angle)]
    return desc


def test_hard_negatives_sample_without_replacement_from_the_pool_hardest() -> None:
    t = _line_tuples(anchor_every=50)
    i = int(np.flatnonzero(t.anchors == 0)[0])
    # 50 is exactly the negative radius away (not a negative) though most similar
    desc = _similar_to_anchor_zero([50, 120, 180, 60, 199])
    seen = set()
    for seed in range(30):
        negs = hard_negatives(desc, t, count=2, pool=3, rng=np.random.default_rng(seed))
        assert len(set(negs[i])) == 2  # no repeats while the pool has enough
        assert set(negs[i]) <= {120, 180, 60}
        seen |= set(negs[i].tolist())
    assert seen == {120, 180, 60}
    # the block only bounds memory: one anchor a block draws the same
    a = hard_negatives(desc, t, 2, 3, np.random.default_rng(5))
    b = hard_negatives(desc, t, 2, 3, np.random.default_rng(5), block=1)
    np.testing.assert_array_equal(a, b)
    # float64 descriptors are accepted
    c = hard_negatives(desc.astype(np.float64), t, 2, 3, np.random.default_rng(5))
    np.testing.assert_array_equal(a, c)


def test_hard_negatives_keep_to_candidates_and_repeat_when_too_few() -> None:
    t = _line_tuples(anchor_every=50)
    i = int(np.flatnonzero(t.anchors == 0)[0])
    desc = _similar_to_anchor_zero([120, 180, 60])
    cand = np.array([0, 10, 60, 199])  # negatives of frame 0 among them: 60, 199
    negs = hard_negatives(desc, t, count=3, pool=5, rng=np.random.default_rng(1),
                          candidates=cand)
    assert set(negs[i]) == {60, 199} and len(negs[i]) == 3  # one repeats
    for row, a in enumerate(t.anchors):
        assert set(negs[row]) <= set(cand.tolist())
        assert np.all(np.abs(negs[row] - a) > 50)


def _places(n: int, pool: int = 6):
    from dad_ros.train.pairs import Places

    return Places(np.arange(n, dtype=np.int64),
                  [np.arange(p * 100, p * 100 + pool, dtype=np.int64) for p in range(n)])


def test_place_batches_cover_every_place_once_with_distinct_views() -> None:
    places = _places(10)
    batches = place_batches(places, 4, 3, np.random.default_rng(7))
    assert [len(f) for f, _ in batches] == [12, 12, 6]
    labels = np.concatenate([lab for _, lab in batches])
    assert sorted(set(labels.tolist())) == list(range(10)) and len(labels) == 30
    assert labels.dtype == np.int64
    for frames, lab in batches:
        for p in np.unique(lab):
            got = frames[lab == p]
            assert len(set(got.tolist())) == 3  # without replacement: the pool has 6
            assert set(got.tolist()) <= set(places.members[p].tolist())
    orders = {tuple(np.concatenate([lab for _, lab in place_batches(
        places, 4, 3, np.random.default_rng(s))])[::3].tolist()) for s in range(5)}
    assert len(orders) > 1  # places are shuffled
    assert all(sorted(o) == list(range(10)) for o in orders)


def test_place_batches_drop_a_last_single_place_and_repeat_small_pools() -> None:
    batches = place_batches(_places(9), 4, 3, np.random.default_rng(0))
    assert [len(f) for f, _ in batches] == [12, 12]  # the ninth place alone is dropped
    small = place_batches(_places(2, pool=2), 2, 5, np.random.default_rng(0))
    frames, lab = small[0]
    assert len(frames) == 10 and set(frames[lab == 0].tolist()) <= {0, 1}
    assert place_batches(_places(2), 2, 2, np.random.default_rng(0))[0][0].shape == (4,)
    with pytest.raises(ConfigError, match='need >= 2 places per batch and >= 2 views, got 1, 4'):
        place_batches(_places(4), 1, 4, np.random.default_rng(0))
    with pytest.raises(ConfigError, match='got 2, 1'):
        place_batches(_places(4), 2, 1, np.random.default_rng(0))


def test_rule_boundaries() -> None:
    TupleRule(positive_radius=50.0, negative_radius=50.0)  # equal radii are allowed
    TupleRule(positive_heading_deg=180.0, exclude_radius=0.0)
    with pytest.raises(ConfigError, match=r'^need 0 <= exclude_radius < positive_radius <= '
                                          r'negative_radius, got 5.0, 5.0, 50.0$'):
        TupleRule(exclude_radius=5.0)
    with pytest.raises(ConfigError, match='got -0.1, 5.0, 50.0'):
        TupleRule(exclude_radius=-0.1)
    with pytest.raises(ConfigError, match=r'^positive_heading_deg must be in \(0, 180\] and '
                                          r'exclude_adjacent_s >= 0, got 10.0 and -1.0$'):
        TupleRule(exclude_adjacent_s=-1.0)
    with pytest.raises(ConfigError, match='got 181.0 and 0.0'):
        TupleRule(positive_heading_deg=181.0)


def test_every_frame_is_an_anchor_by_default_and_one_positive_is_enough() -> None:
    t = mine_tuples(straight(100), np.arange(100.0))
    # frame a has a negative when some frame is more than 50 m away: max(a, 99 - a) > 50
    assert t.anchors.tolist() == [a for a in range(100) if max(a, 99 - a) > 50]
    # frames 0 and 1 see only each other within 5 m (the rest start 60 m on)
    pos = np.concatenate([straight(2), straight(5) + [60.0, 0, 0]])
    t = mine_tuples(pos, np.arange(7.0), np.array([0, 0, 1, 1, 1, 1, 1]))
    assert t.anchors.tolist()[:2] == [0, 1] and t.positives(0).tolist() == [1]


def test_integer_positions_and_float_candidates_are_accepted() -> None:
    pos = straight(100).astype(np.int64)
    t = mine_tuples(pos, np.arange(100), candidates=np.arange(60, dtype=np.float64))
    assert t.positions.dtype == np.float64 and t.anchors.max() < 60
    # negatives come from the candidates too: frames 0-8 and 51-59 reach beyond 50 m
    assert t.anchors.tolist() == [a for a in range(60) if max(a, 59 - a) > 50]


def test_no_frames_give_no_tuples() -> None:
    t = mine_tuples(np.zeros((0, 3)), np.zeros(0))
    assert len(t) == 0 and t.pos_idx.dtype == np.int64 and t.pos_ptr.tolist() == [0]


@pytest.mark.parametrize(('shape', 'stamps', 'seq', 'shown'), [
    ((4, 2), 4, 4, '(4, 2), (4,), (4,)'),
    ((4, 3), 3, 4, '(4, 3), (3,), (4,)'),
    ((4, 3), 4, 5, '(4, 3), (4,), (5,)'),
])
def test_disagreeing_inputs_are_named(shape, stamps, seq, shown) -> None:
    with pytest.raises(ConfigError, match=r'^positions, stamps and sequence ids disagree: '
                       + shown.replace('(', r'\(').replace(')', r'\)') + '$'):
        mine_tuples(np.zeros(shape), np.zeros(stamps), np.zeros(seq, np.int64))


def test_bad_mining_options_are_named() -> None:
    pos = straight(100)
    with pytest.raises(ConfigError, match='^poses contain NaN or infinite positions$'):
        mine_tuples(np.concatenate([pos, [[np.inf, 0, 0]]]), np.arange(101.0))
    with pytest.raises(ConfigError, match='^anchor_every and min_positives must be >= 1, '
                                          'got 0, 1$'):
        mine_tuples(pos, np.arange(100.0), anchor_every=0)
    with pytest.raises(ConfigError, match='got 1, 0$'):
        mine_tuples(pos, np.arange(100.0), min_positives=0)


def test_exclusion_radius_is_inclusive_and_180_degrees_takes_any_heading() -> None:
    pos = straight(100)
    t = mine_tuples(pos, np.arange(100.0), rule=TupleRule(exclude_radius=2.0))
    i = int(np.flatnonzero(t.anchors == 20)[0])
    assert t.positives(i).tolist() == [15, 16, 17, 23, 24, 25]  # 2 m away is excluded
    # the opposite traversal 1 m to the side counts once any heading is allowed
    both = np.concatenate([pos, straight(100, y=1.0, reverse=True)])
    seq = np.repeat([0, 1], 100)
    t = mine_tuples(both, np.tile(np.arange(100.0), 2), seq,
                    TupleRule(positive_heading_deg=180.0))
    i = int(np.flatnonzero(t.anchors == 20)[0])
    assert 179 in set(t.positives(i).tolist())  # the opposite frame at x = 20


def test_headings_of_integer_positions_are_float_unit_vectors() -> None:
    """Integer positions (a grid, a log in cm) are not truncated: a diagonal step stays 45 deg."""
    pos = np.array([[0, 0, 0], [1, 1, 0], [2, 2, 0]], dtype=np.int64)
    h = headings(pos)
    assert h.dtype == np.float64
    np.testing.assert_allclose(h, [[np.sqrt(0.5), np.sqrt(0.5), 0.0]] * 3)


def test_headings_skip_single_frame_and_still_traversals_but_not_the_ones_after() -> None:
    """A one-frame or never-moving traversal gets zeros; traversals after it still get headings,
    and the jump between two traversals is nobody's heading."""
    one = np.array([[5.0, 5.0, 0.0]])
    still = np.array([[7.0, 7.0, 0.0], [7.0, 7.0, 0.0]])
    up = np.array([[0.0, 10.0, 0.0], [0.0, 11.0, 0.0], [0.0, 12.0, 0.0]])
    pos = np.concatenate([straight(3), one, still, up])
    seq = np.array([0, 0, 0, 1, 2, 2, 3, 3, 3])
    h = headings(pos, seq)
    np.testing.assert_allclose(h[:3], [[1, 0, 0]] * 3)  # frame 2 does not point at frame 3
    np.testing.assert_allclose(h[3:6], np.zeros((3, 3)))
    np.testing.assert_allclose(h[6:], [[0, 1, 0]] * 3)
    # the same with the short and still traversals first (lowest ids)
    h = headings(pos, np.array([5, 5, 5, 0, 1, 1, 6, 6, 6]))
    np.testing.assert_allclose(h[:3], [[1, 0, 0]] * 3)
    np.testing.assert_allclose(h[6:], [[0, 1, 0]] * 3)


def test_still_frames_take_the_nearest_moving_heading_and_1e_9_m_is_still() -> None:
    """A robot that waits before it starts takes its first heading; one that stops keeps its last;
    a step of 1e-9 m (the threshold) is jitter, not a turn."""
    waits = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 2, 0]], dtype=float)
    np.testing.assert_allclose(headings(waits), [[1, 0, 0]] * 3 + [[0, 1, 0]] * 2)
    stops = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0]], dtype=float)
    np.testing.assert_allclose(headings(stops), [[0, 1, 0]] * 4)
    jitter = np.array([[0, 0, 0], [1, 0, 0], [1, 1e-9, 0], [2, 1e-9, 0]], dtype=float)
    np.testing.assert_allclose(headings(jitter), [[1, 0, 0]] * 4)


def test_adjacent_exclusion_below_a_second_is_strict() -> None:
    """exclude_adjacent_s = 0.5 drops same-traversal frames less than 0.5 s away, not 0.5 s."""
    pos = straight(100)
    stamps = np.arange(100) * 0.25  # exact in binary: frame 20 +- 2 is exactly 0.5 s away
    t = mine_tuples(pos, stamps, rule=TupleRule(exclude_adjacent_s=0.5))
    i = int(np.flatnonzero(t.anchors == 20)[0])
    assert t.positives(i).tolist() == [15, 16, 17, 18, 22, 23, 24, 25]


def test_empty_tuples_have_integer_empty_indices() -> None:
    """No anchor: every index array is an empty int64 array (they index positions)."""
    for t in (mine_tuples(np.zeros((0, 3)), np.zeros(0)),
              mine_tuples(straight(30), np.arange(30.0))):  # 29 m: no negatives
        assert len(t) == 0
        assert t.anchors.dtype == np.int64 and t.anchors.tolist() == []
        assert t.pos_idx.dtype == np.int64 and t.pos_idx.tolist() == []
        assert t.pos_ptr.tolist() == [0]
        assert t.positions[t.anchors].shape == (0, 3)


def test_hard_negatives_accept_integer_descriptors_and_float_candidates() -> None:
    """Binary (0/1 integer) descriptors rank like their float copy; float candidate ids index."""
    t = _line_tuples(anchor_every=50)
    i = int(np.flatnonzero(t.anchors == 0)[0])
    desc = np.zeros((200, 3), np.int64)
    desc[:, 2] = 1
    desc[[0, 120, 180]] = [1, 0, 0]
    negs = hard_negatives(desc, t, count=2, pool=2, rng=np.random.default_rng(0))
    assert set(negs[i].tolist()) == {120, 180}
    cand = np.array([0.0, 60.0, 120.0, 199.0])
    negs = hard_negatives(desc, t, count=1, pool=1, rng=np.random.default_rng(0),
                          candidates=cand)
    assert negs[i].tolist() == [120]


def test_hard_negatives_draw_each_of_exactly_count_negatives_once() -> None:
    """When the candidates hold exactly `count` negatives, each is drawn once (no repeats)."""
    t = _line_tuples(anchor_every=50)
    i = int(np.flatnonzero(t.anchors == 0)[0])
    desc = _similar_to_anchor_zero([60, 199])
    cand = np.array([0, 10, 60, 199])  # negatives of frame 0 among them: 60, 199
    for seed in range(10):
        negs = hard_negatives(desc, t, count=2, pool=4, rng=np.random.default_rng(seed),
                              candidates=cand)
        assert sorted(negs[i].tolist()) == [60, 199]


def test_hard_negative_pool_is_the_most_similar_negatives_by_brute_force() -> None:
    """With count == pool every pool member is drawn: it must be the pool most similar true
    negatives, found here by sorting every negative's similarity (400 frames: more than
    numpy sorts outright inside argpartition, so a wrong partition index shows)."""
    n = 400
    t = _line_tuples(n, anchor_every=40)
    desc = np.random.default_rng(3).normal(size=(n, 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    x = np.arange(n)
    for pool in (1, 5):
        negs = hard_negatives(desc, t, count=pool, pool=pool, rng=np.random.default_rng(0))
        for row, a in enumerate(t.anchors):
            neg = x[np.abs(x - a) > 50]
            sim = desc[neg] @ desc[a]
            want = set(neg[np.argsort(-sim)[:pool]].tolist())
            assert set(negs[row].tolist()) == want, (pool, a)


def test_a_pool_of_exactly_views_frames_gives_each_frame_once() -> None:
    """A place with as many frames as views shows each of them once (without replacement)."""
    places = _places(3, pool=4)
    for seed in range(5):
        for frames, lab in place_batches(places, 3, 4, np.random.default_rng(seed)):
            for p in np.unique(lab):
                assert sorted(frames[lab == p].tolist()) == places.members[p].tolist()


def test_headings_below_a_degree_are_allowed() -> None:
    """A heading limit in (0, 1] degrees is valid and mines: only exactly parallel frames."""
    assert TupleRule(positive_heading_deg=0.5).positive_heading_deg == 0.5
    assert TupleRule(positive_heading_deg=1.0).positive_heading_deg == 1.0
    pos = np.concatenate([straight(100), straight(100, y=1.0)])
    seq = np.repeat([0, 1], 100)
    t = mine_tuples(pos, np.tile(np.arange(100.0), 2), seq, TupleRule(positive_heading_deg=0.5))
    i = int(np.flatnonzero(t.anchors == 20)[0])
    assert 120 in set(t.positives(i).tolist())
