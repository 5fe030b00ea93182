"""The MapBackend contract: the same tests against the embedded map and the fleet map."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from fleet_support import new_database
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.mapping import MapError, MapMismatchError
from dad_ros.mapping.backend import MapBackend, open_map

Opener = Callable[..., MapBackend]


@pytest.fixture(params=['embedded', 'fleet'])
def opener(request, tmp_path) -> Opener:
    """``opener(name='a', **kw)`` opens map ``name`` of the backend under test."""
    if request.param == 'embedded':
        return lambda name='a', **kw: open_map(tmp_path / name, **kw)
    server = request.getfixturevalue('fleet_server')
    uris: dict[str, str] = {}

    def open_fleet(name='a', **kw):
        if name not in uris:
            uris[name] = new_database(server)
        return open_map(uris[name], **kw)

    return open_fleet


def test_both_backends_satisfy_the_protocol(opener) -> None:
    with opener(dim=DIM) as m:
        assert isinstance(m, MapBackend)
        assert m.dim == DIM and m.session >= 0 and len(m) == 0


def test_add_with_attachments_reads_back_exactly(opener) -> None:
    x = descriptors(5)
    blob = bytes(range(256)) * 1200  # ~300 KB, like a keyframe's local features
    with opener(dim=DIM, fingerprint={'base': 'abc'}) as m:
        key = m.add(x[0], 12.5, pose=[1, 2, 3, 0, 0, 0, 1], frame_id='map',
                    attachments={'features': blob, 'note': b''})
        other = m.add(x[1], 13.0)
        rec = m.record(key, descriptor=True)
        assert (rec.stamp, rec.frame_id, rec.session) == (12.5, 'map', m.session)
        assert rec.pose is not None and rec.pose.position.tolist() == [1, 2, 3]
        assert np.array_equal(m.descriptor(key), rec.descriptor)
        assert np.allclose(rec.descriptor, x[0], atol=1e-6)
        assert m.attachment(key, 'features') == blob and m.attachment(key, 'note') == b''
        assert m.attachment(other, 'features') is None
        assert m.attachment_names(key) == ['features', 'note']
        assert m.attachment_names() == ['features', 'note']
        with pytest.raises(KeyError):
            m.record(10_000)


def test_add_many_is_all_or_none(opener) -> None:
    x = descriptors(3)
    with opener(dim=DIM) as m:
        with pytest.raises(MapError, match='pose'):
            m.add_many(x, [1.0, 2.0, 3.0], poses=[None, [1, 2], None])
        assert len(m) == 0
        ids = m.add_many(x, [1.0, 2.0, 3.0])
        assert len(set(ids)) == 3 and m.ids() == sorted(ids)


def test_search_filters_and_ranking(opener) -> None:
    x = descriptors(120)
    with opener(dim=DIM) as m:
        first = m.add_many(x[:60], np.arange(60.0))
    with opener(dim=DIM) as m:
        second = m.add_many(x[60:], np.arange(60.0, 120.0))
        q = noisy(x[70:71])[0]
        scores = x @ q
        best = m.search(q, 3)
        assert [r.id for r in best][0] == second[10]
        assert [r.score for r in best] == sorted((r.score for r in best), reverse=True)
        assert best[0].score == pytest.approx(float(np.sort(scores)[-1]), abs=1e-5)
        assert all(r.id != second[10] for r in m.search(q, 3, exclude_ids=[second[10]]))
        old = m.search(q, 5, exclude_session=m.session)
        assert len(old) == 5 and {r.id for r in old} <= set(first)
        mine = m.search(q, 5, session=m.session)
        assert {r.id for r in mine} <= set(second)
        assert all(r.stamp <= 30 for r in m.search(q, 4, max_stamp=30.0))
        assert all(r.id % 2 == 0 for r in m.search(q, 4, where=lambda r: r.id % 2 == 0))
        assert all(r.score >= 0.9 for r in m.search(q, 50, min_score=0.9))
        assert [b[0].id for b in m.search_batch(x[[0, 60]], 1)] == [first[0], second[0]]
        assert m.sessions() == sorted(m.sessions()) and len(m.sessions()) == 2


def test_fingerprint_and_dim_mismatch_are_refused_in_one_line(opener) -> None:
    with opener(dim=DIM, fingerprint={'base': 'abc'}) as m:
        m.add(descriptors(1)[0], 1.0)
    with pytest.raises(MapMismatchError, match='fingerprint') as err:
        opener(dim=DIM, fingerprint={'base': 'xyz'})
    assert '\n' not in str(err.value)
    with pytest.raises(MapMismatchError, match='64-d'):
        opener(dim=64)


def test_stats_verify_export_import(opener, tmp_path) -> None:
    x = descriptors(40)
    with opener(dim=DIM) as m:
        m.add_many(x, np.arange(40.0), frame_ids=['odom'] * 40,
                   attachments=[{'f': b'abc'}] * 40)
        assert m.stats()['count'] == 40
        assert m.stats()['attachments']['f'] == {'keyframes': 40, 'bytes': 120}
        assert m.verify() == []
        out = m.export(tmp_path / 'all.npz')
    with opener('b', dim=DIM) as copy:
        assert copy.import_npz(out) == 40
        recs = list(copy.records(descriptors=True))
        assert len(recs) == 40 and recs[3].frame_id == 'odom'
        assert np.allclose(np.stack([r.descriptor for r in recs]), x, atol=1e-6)
    with opener('b', readonly=True) as ro:
        assert len(ro) == 40 and ro.verify() == []
        with pytest.raises(MapError, match='read-only'):
            ro.add(x[0], 1.0)


def test_reset_deletes_the_keyframes(opener) -> None:
    with opener(dim=DIM) as m:
        m.add_many(descriptors(10), np.arange(10.0))
        assert m.reset() == 10 and len(m) == 0 and m.search(descriptors(1)[0], 3) == []
