"""Hypothesis properties of the map: self-match, stable ids across reopen, growing sessions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dad_ros.mapping import DescriptorMap, MapMismatchError

DIM = 12
finite = st.floats(-10, 10, allow_nan=False, width=32)
vectors = arrays(np.float32, (DIM,), elements=finite).filter(
    lambda v: float(np.linalg.norm(v)) > 1e-2)
batches = st.lists(vectors, min_size=1, max_size=12)
FAST = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


# Two directions 3e-4 rad apart: float32 search may rank either first (a near-tie, once seen
# failing the old descriptor check at random).
_NEAR = np.array([1.0] + [0.0] * (DIM - 1), dtype=np.float32)
_TILTED = np.array([1.0, 3e-4] + [0.0] * (DIM - 2), dtype=np.float32)


@FAST
@given(batch=batches, stamps=st.lists(st.floats(-1e9, 1e9), min_size=12, max_size=12))
@example(batch=[_NEAR, _TILTED, _NEAR * 3], stamps=[float(i) for i in range(12)])
def test_add_then_search_finds_an_identical_vector_with_score_one(tmp_path_factory, batch,
                                                                   stamps) -> None:
    path = tmp_path_factory.mktemp('m') / 'map'
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = [m.add(v, stamps[i]) for i, v in enumerate(batch)]
        stored = {key: m.descriptor(key).astype(np.float64) for key in ids}
        for key, vec in zip(ids, batch, strict=True):
            unit = vec.astype(np.float64) / np.linalg.norm(vec.astype(np.float64))
            np.testing.assert_allclose(stored[key], unit, atol=1e-6)  # stored as given
            top = m.search(vec, 1)[0]
            assert top.score == pytest.approx(1.0, abs=1e-4)
            # A tie or near-tie (another stored direction within float32 rounding of this
            # one) may come first; never a worse match than the vector itself.
            assert float(stored[top.id] @ unit) >= float(stored[key] @ unit) - 1e-5
            assert m.record(key).stamp == stamps[ids.index(key)]


@FAST
@given(first=batches, second=batches, reopen_times=st.integers(1, 3))
def test_ids_and_records_are_stable_across_reopen(tmp_path_factory, first, second,
                                                  reopen_times) -> None:
    path = tmp_path_factory.mktemp('m') / 'map'
    sessions = []
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(np.stack(first), np.arange(len(first), dtype=float))
        sessions.append(m.session)
        before = {r.id: (r.stamp, r.session, m.descriptor(r.id).tobytes()) for r in m}
    for _ in range(reopen_times):
        with DescriptorMap.open(path, dim=DIM) as m:
            sessions.append(m.session)
            assert m.ids() == ids
            assert {r.id: (r.stamp, r.session, m.descriptor(r.id).tobytes())
                    for r in m} == before
    with DescriptorMap.open(path, dim=DIM) as m:
        more = m.add_many(np.stack(second), np.zeros(len(second)))
        sessions.append(m.session)
    assert min(more) > max(ids)
    assert sessions == sorted(sessions) and len(set(sessions)) == len(sessions)


@FAST
@given(batch=batches, drop=st.sets(st.integers(0, 11)))
def test_removed_ids_never_come_back(tmp_path_factory, batch, drop) -> None:
    path = tmp_path_factory.mktemp('m') / 'map'
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(np.stack(batch), np.zeros(len(batch)))
        gone = {ids[i] for i in drop if i < len(ids)}
        assert m.remove(gone) == len(gone)
    with DescriptorMap.open(path, dim=DIM) as m:
        assert set(m.ids()) == set(ids) - gone
        for vec in batch:
            assert not {r.id for r in m.search(vec, len(batch))} & gone


@FAST
@given(dim=st.integers(1, 64).filter(lambda d: d != DIM))
def test_any_other_dim_is_refused(tmp_path_factory, dim) -> None:
    path = tmp_path_factory.mktemp('m') / 'map'
    DescriptorMap.open(path, dim=DIM).close()
    with pytest.raises(MapMismatchError, match=f'{DIM}-d.*{dim}-d'):
        DescriptorMap.open(path, dim=dim)


@FAST
@given(batch=batches, k=st.integers(1, 15))
def test_search_returns_sorted_exact_scores(tmp_path_factory, batch, k) -> None:
    path = tmp_path_factory.mktemp('m') / 'map'
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(np.stack(batch), np.zeros(len(batch)))
        q = batch[0]
        found = m.search(q, k)
        assert len(found) == min(k, len(batch))
        unit = q / np.linalg.norm(q)
        for match in found:
            assert match.score == pytest.approx(float(m.descriptor(match.id) @ unit), abs=1e-4)
        assert all(a.score >= b.score - 1e-6 for a, b in zip(found, found[1:], strict=False))
