"""The WildCross protocol on hand-made poses and descriptors with known answers."""

from __future__ import annotations

import math
import warnings

import faiss  # noqa: F401
import numpy as np
import pytest
import torch  # noqa: F401
from hypothesis import given, settings
from hypothesis import strategies as st

from dad_ros.errors import ConfigError
from dad_ros.eval.retrieval.wildcross import (
    Protocol,
    average_inter,
    average_intra,
    environment_of,
    group_environments,
    inter_pairs,
    inter_sequence,
    intra_sequence,
    parse_env_overrides,
    round2,
    subsample,
)

# torch and faiss are imported here, not only inside intra_sequence / inter_sequence, so that
# mutmut's fork server (which collects this module once) forks every mutant with them loaded:
# importing torch afresh took 6 s a mutant on the shared development machine.

SMALL = Protocol(stride=1, time_window=50.0, threshold=5.0, min_database=0, num_recalls=5)


def far_line(n: int) -> np.ndarray:
    """Positions 100 m apart along x: nothing is near anything."""
    return np.stack([np.arange(n) * 100.0, np.zeros(n), np.zeros(n)], 1)


def scalar_desc(values: list[float]) -> np.ndarray:
    """1-D descriptors: the descriptor distance is |a - b|, so rankings are easy to write."""
    return np.asarray(values, dtype=np.float32)[:, None]


def test_subsample_takes_every_stride_from_zero() -> None:
    assert subsample(12, 5).tolist() == [0, 5, 10]
    assert subsample(3, 1).tolist() == [0, 1, 2]


def test_intra_off_by_one_frame_inside_window_is_in_database() -> None:
    # Stamps 0, 10, ..., 60. Query 6 (t=60, window 50): frames 0 and 1 are at least 50 s
    # older; the reference adds the first frame newer than t_q - 50 = 10 s, frame 2 (t=20,
    # only 40 s old). So the database is {0, 1, 2}.
    stamps = np.arange(7) * 10.0
    pos = far_line(7)
    pos[2] = pos[6] + [1.0, 0, 0]  # only frame 2 (inside the window) is near the query
    desc = scalar_desc([5, 6, 0.1, 7, 8, 9, 0.0])
    res = intra_sequence(pos, stamps, desc, SMALL)
    assert res.queries == 1
    assert res.query_index.tolist() == [6]
    assert res.top1.tolist() == [2]
    assert res.at(1) == 100.0
    # Move the near frame one step later (frame 3): it is outside the database, no revisit.
    pos = far_line(7)
    pos[3] = pos[6] + [1.0, 0, 0]
    res = intra_sequence(pos, stamps, desc, SMALL)
    assert res.queries == 0
    assert res.summary() == {'R@1': None, 'R@5': None, 'queries': 0}


def test_intra_queries_need_time_since_start() -> None:
    stamps = np.arange(7) * 10.0
    pos = np.zeros((7, 3))  # everything at one spot
    desc = scalar_desc(list(range(7)))
    res = intra_sequence(pos, stamps, desc, SMALL)
    # t - t0 >= 50 for frames 5 (t=50) and 6 (t=60).
    assert res.query_index.tolist() == [5, 6]
    assert res.removed == 5
    # the time since the *first* frame, not since 0: the same with Unix-time-like stamps
    late = intra_sequence(pos, 1.7e9 + stamps, desc, SMALL)
    assert late.query_index.tolist() == [5, 6] and late.removed == 5


def test_intra_database_size_must_exceed_minimum() -> None:
    stamps = np.arange(7) * 10.0
    pos = np.zeros((7, 3))
    desc = scalar_desc(list(range(7)))
    # query 5: database = frames 0..1 (2 frames); query 6: frames 0..2 (3 frames)
    res = intra_sequence(pos, stamps, desc, Protocol(1, 50.0, 5.0, min_database=2,
                                                     num_recalls=5))
    assert res.query_index.tolist() == [6]
    res = intra_sequence(pos, stamps, desc, Protocol(1, 50.0, 5.0, min_database=3,
                                                     num_recalls=5))
    assert res.queries == 0


def test_intra_revisit_is_strict_but_hit_is_inclusive() -> None:
    stamps = np.arange(7) * 10.0
    # Query 6 has database {0, 1, 2}.
    pos = far_line(7)
    pos[0] = pos[6] + [5.0, 0, 0]  # exactly at the threshold: not a revisit on its own
    res = intra_sequence(pos, stamps, scalar_desc([0, 1, 2, 3, 4, 5, 0]), SMALL)
    assert 6 not in res.query_index.tolist()
    pos[1] = pos[6] + [4.0, 0, 0]  # strictly closer: now a revisit
    res = intra_sequence(pos, stamps, scalar_desc([0, 9, 9, 9, 9, 9, 0]), SMALL)
    assert res.query_index.tolist()[-1] == 6
    # top-1 is frame 0 at exactly 5 m: counts as correct
    assert res.top1.tolist()[-1] == 0 and bool(res.top1_correct[-1])


def test_intra_recall_at_k_known_answer() -> None:
    # Database places are frames 0..9 (t = 0..9 s, 100 m apart, descriptors 0, 10, ..., 90).
    # Queries 10..13 (t = 105..108 s, window 100 s) revisit places 0..3 and find their true
    # place at rank 1, 2, 3 and never (within the top 5).
    stamps = np.concatenate([np.arange(10) * 1.0, 105 + np.arange(4) * 1.0])
    pos = far_line(14)
    desc = np.zeros((14, 1), dtype=np.float32)
    desc[:10, 0] = np.arange(10) * 10.0
    # offset from the true place's descriptor: +1 -> rank 1; +6 -> (p+10) closer -> rank 2;
    # +14 -> (p+10) and (p+20) closer -> rank 3; far away -> miss.
    offsets = {10: 1.0, 11: 6.0, 12: 14.0, 13: 1000.0}
    for q, off in offsets.items():
        pos[q] = pos[q - 10] + [1.0, 0, 0]
        desc[q, 0] = desc[q - 10, 0] + off
    proto = Protocol(1, 100.0, 5.0, min_database=0, num_recalls=5)
    res = intra_sequence(pos, stamps, desc, proto)
    assert res.query_index.tolist() == [10, 11, 12, 13]
    assert [res.at(k) for k in range(1, 6)] == [25.0, 50.0, 75.0, 75.0, 75.0]
    assert res.summary() == {'R@1': 25.0, 'R@5': 75.0, 'queries': 4}


def test_intra_gap_longer_than_window_puts_query_in_its_own_database() -> None:
    # The reference picks the first frame newer than t_q - window; after a recording gap that
    # frame is the query itself, which then retrieves itself. Kept for identical numbers.
    stamps = np.array([0.0, 1.0, 2.0, 500.0])
    pos = far_line(4)
    desc = scalar_desc([0, 1, 2, 3])
    res = intra_sequence(pos, stamps, desc, Protocol(1, 100.0, 5.0, 0, 5))
    assert res.query_index.tolist() == [3]
    assert res.top1.tolist() == [3] and res.at(1) == 100.0


def test_inter_removes_queries_without_positive_and_counts_inclusive() -> None:
    db_pos = far_line(5)
    db_desc = scalar_desc([0, 1, 2, 3, 4])
    q_pos = np.array([[0.0, 0, 0], [105.0, 0, 0], [50.0, 0, 0], [200.0, 5.0, 0]])
    q_desc = scalar_desc([0.1, 3.0, 2.0, 2.2])
    res = inter_sequence(q_pos, q_desc, db_pos, db_desc, SMALL)
    # query 2 (50 m from everything) is removed; query 3 is exactly 5 m from db 2: kept.
    assert res.query_index.tolist() == [0, 1, 3]
    assert res.removed == 1
    # q0 -> db0 correct; q1 -> db3, then db2/db4, then db1 (rank 4); q3 -> db2 correct.
    assert res.top1.tolist() == [0, 3, 2]
    assert res.top1_correct.tolist() == [True, False, True]
    assert res.at(1) == round2(200 / 3)
    assert res.at(5) == 100.0


def test_inter_with_fewer_database_frames_than_k() -> None:
    res = inter_sequence(np.zeros((1, 3)), scalar_desc([0]), np.zeros((2, 3)) + [1, 0, 0],
                         scalar_desc([5, 6]), Protocol())
    assert res.at(1) == 100.0 and res.queries == 1


def test_inter_rejects_mismatched_widths() -> None:
    with pytest.raises(ConfigError, match='width'):
        inter_sequence(np.zeros((1, 3)), np.zeros((1, 2)), np.zeros((1, 3)), np.zeros((1, 3)))


def test_intra_rejects_unsorted_stamps() -> None:
    with pytest.raises(ConfigError, match='time order'):
        intra_sequence(np.zeros((3, 3)), np.array([0.0, 2.0, 1.0]), np.zeros((3, 2)))


def test_rounding_and_averages_follow_reference() -> None:
    assert round2(100 / 3) == 33.33
    assert round2(float('nan')) is None
    per_seq = {'V-01': {'R@1': 33.33, 'R@5': 50.0, 'queries': 3},
               'V-02': {'R@1': 66.67, 'R@5': 100.0, 'queries': 300},
               'K-01': {'R@1': None, 'R@5': None, 'queries': 0}}
    # unweighted by query count; a sequence without queries is left out
    assert average_intra(per_seq) == {'R@1': 50.0, 'R@5': 75.0}
    pairs = {'V-01/V-02': {'R@1': 57.0, 'R@5': 60.0}, 'V-02/V-01': {'R@1': 57.98, 'R@5': 68.98},
             'K-01/K-02': {'R@1': 41.27, 'R@5': 50.14}}
    envs = {'V-01/V-02': 'Venman', 'V-02/V-01': 'Venman', 'K-01/K-02': 'Karawatha'}
    out = average_inter(pairs, envs)
    assert out['Venman'] == {'R@1': 57.49, 'R@5': 64.49}
    # The DAD paper's baseline: (57.49 + 41.27) / 2 = 49.38, (64.49 + 50.14) / 2 -> 57.32
    assert out['average'] == {'R@1': 49.38, 'R@5': 57.32}


def test_environment_names() -> None:
    assert environment_of('V-03') == 'Venman'
    assert environment_of('K-01') == 'Karawatha'
    assert environment_of('forestA-2') == 'forestA'
    assert environment_of('plain') == 'plain'
    over = parse_env_overrides(['Mine=a,b', 'Other=c'])
    assert over == {'a': 'Mine', 'b': 'Mine', 'c': 'Other'}
    assert group_environments(['a', 'V-01', 'b', 'V-02'], over) == {
        'Mine': ['a', 'b'], 'Venman': ['V-01', 'V-02']}
    pairs = inter_pairs(['V-01', 'V-02', 'K-01', 'K-02', 'K-03'])
    assert len(pairs) == 2 + 6
    assert ('V-01', 'V-02', 'Venman') in pairs and ('V-01', 'V-01', 'Venman') not in pairs
    assert not any(q[0] == 'V' and d[0] == 'K' for q, d, _ in pairs)
    with pytest.raises(ConfigError, match='NAME=SEQ'):
        parse_env_overrides(['nothing'])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 100_000))
def test_descriptors_equal_to_positions_give_perfect_recall(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    walk = np.cumsum(rng.normal(size=(n, 3)) * [4.0, 4.0, 0.2], axis=0)
    stamps = np.sort(rng.uniform(0, 300, size=n))
    proto = Protocol(1, 100.0, 10.0, min_database=3, num_recalls=5)
    res = intra_sequence(walk, stamps, walk.astype(np.float32), proto)
    if res.queries:
        assert res.at(1) == 100.0
    other = walk + rng.normal(size=walk.shape) * 3.0
    res = inter_sequence(other, other.astype(np.float32), walk, walk.astype(np.float32), proto)
    assert res.queries > 0 and res.at(1) == 100.0


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 100_000))
def test_recalls_are_monotone_percentages(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 80
    pos = np.cumsum(rng.normal(size=(n, 3)) * 3.0, axis=0)
    desc = rng.normal(size=(n, 6)).astype(np.float32)
    stamps = np.arange(n) * 5.0
    res = intra_sequence(pos, stamps, desc, Protocol(1, 100.0, 8.0, 5, 10), block=7)
    ref = intra_sequence(pos, stamps, desc, Protocol(1, 100.0, 8.0, 5, 10), block=512)
    np.testing.assert_array_equal(res.recalls, ref.recalls)
    if res.queries:
        assert np.all(np.diff(res.recalls) >= 0)
        assert 0 <= res.recalls[0] and res.recalls[-1] <= 100
        assert math.isclose(res.recalls[0], 100 * res.top1_correct.mean())


def test_environment_prefix_is_the_text_before_the_first_dash() -> None:
    assert environment_of('forestA-2-night') == 'forestA'
    assert environment_of('V-03-b') == 'Venman'


def test_env_overrides_reject_malformed_and_conflicting_specs() -> None:
    for bad in ('=a,b', 'Mine=', 'Mine= , ', ' =a'):
        with pytest.raises(ConfigError, match=r'--env expects NAME=SEQ,SEQ\[,\.\.\.\]'):
            parse_env_overrides([bad])
    # an '=' inside a sequence name stays in the name (split at the first '=' only)
    assert parse_env_overrides(['Mine=a=1,b']) == {'a=1': 'Mine', 'b': 'Mine'}
    # the same environment twice is fine; two different ones for a sequence are not
    assert parse_env_overrides(['Mine=a', 'Mine=a,b']) == {'a': 'Mine', 'b': 'Mine'}
    with pytest.raises(ConfigError, match="sequence 'a' is given two environments: Mine and"):
        parse_env_overrides(['Mine=a', 'Other=a'])


def test_inter_pairs_follow_the_overrides() -> None:
    pairs = inter_pairs(['a', 'b', 'V-01'], {'a': 'Venman', 'b': 'Venman'})
    assert sorted(pairs) == sorted(
        (q, d, 'Venman') for q in ('a', 'b', 'V-01') for d in ('a', 'b', 'V-01') if q != d)


def test_inter_without_a_protocol_uses_the_wildcross_defaults() -> None:
    db_pos, db_desc = far_line(5), scalar_desc([0, 1, 2, 3, 4])
    q_pos = np.array([[0.0, 0, 0], [101.0, 0, 0], [50.0, 0, 0]])
    q_desc = scalar_desc([0.1, 3.0, 2.0])
    default = inter_sequence(q_pos, q_desc, db_pos, db_desc)
    explicit = inter_sequence(q_pos, q_desc, db_pos, db_desc, Protocol())
    assert default.query_index.tolist() == explicit.query_index.tolist() == [0, 1]
    assert default.top1.tolist() == explicit.top1.tolist() == [0, 3]
    assert default.at(1) == explicit.at(1) == 50.0


@pytest.mark.parametrize('which, name', [(0, 'query positions'), (2, 'database positions')])
def test_inter_names_the_bad_positions(which: int, name: str) -> None:
    args = [np.zeros((2, 3)), np.zeros((2, 4)), np.zeros((2, 3)), np.zeros((2, 4))]
    args[which] = np.zeros((2, 2))
    with pytest.raises(ConfigError, match=f'^{name} must be N x 3 positions'):
        inter_sequence(*args)
    args[which] = np.full((2, 3), np.nan)
    with pytest.raises(ConfigError, match=f'^{name} contain NaN'):
        inter_sequence(*args)


def test_pairwise_distances_cover_every_block() -> None:
    from dad_ros.eval.retrieval.wildcross import _pairwise

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(10, 3)), rng.normal(size=(4, 3))
    expected = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    np.testing.assert_allclose(_pairwise(a, b, block=3), expected, rtol=1e-12)


@pytest.mark.parametrize('n_query, n_db', [(3, 0), (0, 4), (0, 0)])
def test_inter_with_an_empty_side_counts_no_query(n_query: int, n_db: int) -> None:
    res = inter_sequence(np.zeros((n_query, 3)), np.zeros((n_query, 2)), np.zeros((n_db, 3)),
                         np.zeros((n_db, 2)), SMALL)
    assert res.summary() == {'R@1': None, 'R@5': None, 'queries': 0}
    assert res.removed == n_query and len(res.recalls) == SMALL.num_recalls


def test_inter_against_a_one_frame_database() -> None:
    res = inter_sequence(np.array([[1.0, 0, 0], [300.0, 0, 0]]), scalar_desc([0.5, 0.2]),
                         np.zeros((1, 3)), scalar_desc([0.0]), SMALL)
    assert res.summary() == {'R@1': 100.0, 'R@5': 100.0, 'queries': 1} and res.removed == 1


def test_inter_names_bad_query_and_database_descriptors() -> None:
    with pytest.raises(ConfigError, match=r'^database descriptors must be 2 x D'):
        inter_sequence(np.zeros((2, 3)), np.zeros((2, 4)), np.zeros((2, 3)), np.zeros((3, 4)))
    with pytest.raises(ConfigError, match=r'^query descriptors must be 2 x D'):
        inter_sequence(np.zeros((2, 3)), np.zeros((4,)), np.zeros((2, 3)), np.zeros((2, 4)))


def test_protocol_accepts_its_boundaries_and_names_what_it_refuses() -> None:
    """Stride 1, a zero window, a sub-metre radius, K = 5 and an empty minimum are valid."""
    edge = Protocol(stride=1, time_window=0.0, threshold=0.5, min_database=0, num_recalls=5)
    assert (edge.stride, edge.time_window, edge.threshold) == (1, 0.0, 0.5)
    with pytest.raises(ConfigError, match=r'^stride must be >= 1, got 0$'):
        Protocol(stride=0)
    with pytest.raises(ConfigError,
                       match=r'^time window \(-1\.0\) must be >= 0 and threshold \(25\.0\) > 0$'):
        Protocol(time_window=-1.0)
    with pytest.raises(ConfigError, match=r'^time window \(600\.0\) .* threshold \(0\.0\) > 0$'):
        Protocol(threshold=0.0)
    with pytest.raises(ConfigError,
                       match=r'^num_recalls must be >= 5 and min_database >= 0, got 25 and -1$'):
        Protocol(min_database=-1)
    with pytest.raises(ConfigError, match=r'^num_recalls must be >= 5 .* got 4 and 25$'):
        Protocol(num_recalls=4)


def test_inter_with_no_query_near_the_database_counts_none() -> None:
    """Every query removed (none within the radius): undefined recalls, K of them, all NaN."""
    res = inter_sequence(far_line(3) + [0, 50.0, 0], scalar_desc([0, 1, 2]), far_line(4),
                         scalar_desc([0, 1, 2, 3]), SMALL)
    assert res.summary() == {'R@1': None, 'R@5': None, 'queries': 0}
    assert res.removed == 3 and len(res.recalls) == SMALL.num_recalls
    assert np.isnan(res.recalls).all()


def test_a_database_frame_faiss_cannot_rank_is_never_retrieved() -> None:
    """A NaN descriptor is left out of faiss's list (label -1), which must not count as a hit.

    The query's only positive is the last database frame, the one a label of -1 would index.
    """
    db_pos = np.array([[300.0, 0, 0], [0.0, 0, 0]])
    db_desc = scalar_desc([0.0, float('nan')])
    res = inter_sequence(np.array([[1.0, 0, 0]]), scalar_desc([0.1]), db_pos, db_desc, SMALL)
    assert res.queries == 1 and res.top1.tolist() == [0]
    assert res.summary() == {'R@1': 0.0, 'R@5': 0.0, 'queries': 1}


def test_intra_names_what_is_wrong_with_its_inputs() -> None:
    """Each refusal names the input at fault; two frames out of order are refused too."""
    good_pos, good_stamps, good_desc = np.zeros((3, 3)), np.arange(3.0), np.zeros((3, 2))
    with pytest.raises(ConfigError,
                       match=r'^positions must be N x 3 positions, got shape \(3, 2\)$'):
        intra_sequence(np.zeros((3, 2)), good_stamps, good_desc)
    with pytest.raises(ConfigError, match=r'^stamps must have 3 entries, got shape \(2,\)$'):
        intra_sequence(good_pos, good_stamps[:2], good_desc)
    with pytest.raises(ConfigError, match=r'^descriptors must be 3 x D, got shape \(2, 2\)$'):
        intra_sequence(good_pos, good_stamps, good_desc[:2])
    with pytest.raises(ConfigError,
                       match=r'^stamps must be in time order for the intra-sequence protocol$'):
        intra_sequence(good_pos[:2], np.array([1.0, 0.0]), good_desc[:2])


def test_intra_accepts_repeated_stamps() -> None:
    """Non-decreasing is enough: two frames with one stamp (a duplicated message) are valid."""
    stamps = np.array([0.0, 0.0, 10.0, 20.0, 60.0, 60.0])
    pos = np.zeros((6, 3))
    res = intra_sequence(pos, stamps, scalar_desc([0, 1, 2, 3, 4, 5]), SMALL)
    # t - t0 >= 50 for frames 4 and 5; each has database {0, ..., 3} (3: first frame newer
    # than 60 - 50 = 10 s), whose closest descriptor is frame 3's
    assert res.query_index.tolist() == [4, 5]
    assert res.top1.tolist() == [3, 3] and res.at(1) == 100.0


def test_intra_single_precision_stamps_are_compared_in_double() -> None:
    """float32 stamps give what their exact float64 values give (the window in double).

    600.1 s and 0.1 s in float32 are 599.99998 s apart: no query in double, one if the
    difference were taken in float32 (it rounds to 600.0, exactly the window).
    """
    stamps32 = np.array([0.1, 300.0, 600.1], dtype=np.float32)
    pos = np.zeros((3, 3))
    desc = scalar_desc([0, 1, 2])
    proto = Protocol(1, 600.0, 5.0, min_database=0, num_recalls=5)
    single = intra_sequence(pos, stamps32, desc, proto)
    double = intra_sequence(pos, stamps32.astype(np.float64), desc, proto)
    assert double.queries == 0
    assert single.queries == double.queries and single.removed == double.removed == 3


def test_inter_results_index_and_mask_the_inputs() -> None:
    """query_index / top1 are integer indices and top1_correct a boolean mask, as declared.

    A caller picks the counted queries and their matches with them (float indices or a
    float mask would raise); same setup as the inter known-answer test above.
    """
    db_pos = far_line(5)
    q_pos = np.array([[0.0, 0, 0], [105.0, 0, 0], [50.0, 0, 0], [200.0, 5.0, 0]])
    res = inter_sequence(q_pos, scalar_desc([0.1, 3.0, 2.0, 2.2]), db_pos,
                         scalar_desc([0, 1, 2, 3, 4]), SMALL)
    np.testing.assert_array_equal(q_pos[res.query_index], q_pos[[0, 1, 3]])
    np.testing.assert_array_equal(db_pos[res.top1], db_pos[[0, 3, 2]])
    assert res.query_index[res.top1_correct].tolist() == [0, 3]
    assert res.query_index[~res.top1_correct].tolist() == [1]


def test_intra_of_an_empty_or_one_frame_sequence_counts_no_query() -> None:
    """No frame: nothing counted or removed; one frame: it is removed (no time since start)."""
    empty = intra_sequence(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), SMALL)
    assert empty.summary() == {'R@1': None, 'R@5': None, 'queries': 0} and empty.removed == 0
    assert len(empty.recalls) == SMALL.num_recalls and np.isnan(empty.recalls).all()
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # undefined recalls are NaN without a 0 / 0 warning
        one = intra_sequence(np.zeros((1, 3)), np.zeros(1), np.zeros((1, 2)), SMALL)
    assert one.summary() == {'R@1': None, 'R@5': None, 'queries': 0} and one.removed == 1


def test_intra_results_index_and_mask_the_inputs_even_when_empty() -> None:
    """query_index / top1 stay integer indices and top1_correct a mask with no query too."""
    stamps = np.arange(7) * 10.0
    pos = far_line(7)
    pos[2] = pos[6] + [1.0, 0, 0]  # the off-by-one setup above: query 6 matches frame 2
    desc = scalar_desc([5, 6, 0.1, 7, 8, 9, 0.0])
    res = intra_sequence(pos, stamps, desc, SMALL)
    np.testing.assert_array_equal(pos[res.top1], pos[[2]])
    assert res.query_index[res.top1_correct].tolist() == [6]
    none = intra_sequence(far_line(7), stamps, desc, SMALL)  # nothing revisited
    assert none.queries == 0
    assert pos[none.query_index].shape == pos[none.top1].shape == (0, 3)
    assert none.query_index[none.top1_correct].tolist() == []


def test_a_zero_window_makes_every_frame_a_query_the_first_included() -> None:
    """Window 0: each frame's database ends at the first frame newer than itself."""
    stamps = np.array([0.0, 10.0, 20.0])
    res = intra_sequence(far_line(3), stamps, scalar_desc([0, 1, 2]),
                         Protocol(1, 0.0, 5.0, min_database=0, num_recalls=5))
    # frame 0: database {0, 1}; frame 1: {0, 1, 2}; frame 2: {0, 1, 2}; each finds itself
    assert res.query_index.tolist() == [0, 1, 2] and res.removed == 0
    assert res.top1.tolist() == [0, 1, 2] and res.at(1) == 100.0
    # frame 2's database is the whole sequence, three frames, not more than three
    res = intra_sequence(far_line(3), stamps, scalar_desc([0, 1, 2]),
                         Protocol(1, 0.0, 5.0, min_database=3, num_recalls=5))
    assert res.queries == 0 and res.removed == 3


def test_integer_positions_and_descriptors_give_what_their_float_values_give() -> None:
    """Whole metres and quantised descriptors as Python ints (cdist needs floats inside)."""
    stamps = np.arange(7) * 10.0
    pos = far_line(7)
    pos[2] = pos[6] + [1.0, 0, 0]
    desc = [[5], [6], [0], [7], [8], [9], [0]]
    as_int = intra_sequence(pos.astype(int).tolist(), stamps, desc, SMALL)
    as_float = intra_sequence(pos, stamps, np.asarray(desc, dtype=np.float32), SMALL)
    assert as_int.query_index.tolist() == as_float.query_index.tolist() == [6]
    assert as_int.top1.tolist() == as_float.top1.tolist() == [2]
    assert as_int.summary() == as_float.summary() == {'R@1': 100.0, 'R@5': 100.0, 'queries': 1}
