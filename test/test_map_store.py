"""DescriptorMap basics: create, add, search, reopen, sessions, filters, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.data.frame import Pose
from dad_ros.errors import MapError
from dad_ros.mapping import DescriptorMap, MapLockedError, MapMismatchError, MapOptions


@pytest.fixture
def path(tmp_path):
    return tmp_path / 'map'


def test_add_search_finds_self_with_metadata(path) -> None:
    x = descriptors(30)
    with DescriptorMap.open(path, dim=DIM, fingerprint='sha-a') as m:
        ids = [m.add(v, stamp=float(i), pose=(i, 2 * i, 0, 0, 0, 0, 1), frame_id='map')
               for i, v in enumerate(x)]
        assert ids == list(range(1, 31))
        assert len(m) == 30
        best = m.search(x[7], k=3)
        assert best[0].id == ids[7]
        assert best[0].score == pytest.approx(1.0, abs=1e-5)
        assert best[0].stamp == 7.0 and best[0].session == m.session
        assert best[0].frame_id == 'map'
        np.testing.assert_allclose(best[0].pose.position, [7, 14, 0])
        np.testing.assert_allclose(best[0].pose.orientation, [0, 0, 0, 1])
        assert [r.score for r in best] == sorted((r.score for r in best), reverse=True)


def test_pose_objects_and_no_pose(path) -> None:
    x = descriptors(2)
    with DescriptorMap.open(path, dim=DIM) as m:
        a = m.add(x[0], 1.0, pose=Pose(np.array([1.0, 2, 3]), np.array([0, 0, 1.0, 0])))
        b = m.add(x[1], 2.0)
        assert m.record(a).pose.position.tolist() == [1, 2, 3]
        assert m.record(b).pose is None
        assert m.search(x[1], 1)[0].pose is None


def test_descriptors_are_normalised_and_round_trip(path) -> None:
    x = descriptors(5)
    with DescriptorMap.open(path, dim=DIM) as m:
        key = m.add(3.0 * x[2], 0.0)
        np.testing.assert_allclose(m.descriptor(key), x[2], atol=1e-6)
        with pytest.raises(KeyError):
            m.descriptor(999)


def test_reopen_keeps_ids_and_starts_new_session(path) -> None:
    x = descriptors(20)
    with DescriptorMap.open(path, dim=DIM) as m:
        first = m.add_many(x[:10], np.arange(10.0))
        s1 = m.session
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.session > s1
        assert m.ids() == first
        second = m.add_many(x[10:], np.arange(10.0))
        assert min(second) > max(first)
        # Queries match across sessions.
        assert m.search(x[3], 1)[0].session == s1
        assert m.search(x[13], 1)[0].session == m.session
        assert m.sessions() == [s1, m.session]


def test_dim_mismatch_names_both(path) -> None:
    DescriptorMap.open(path, dim=DIM).close()
    with pytest.raises(MapMismatchError, match=rf'{DIM}-d.*model gives 16-d'):
        DescriptorMap.open(path, dim=16)
    with DescriptorMap.open(path, dim=DIM) as m:
        with pytest.raises(MapMismatchError, match='shape'):
            m.add(np.ones(16), 0.0)
        with pytest.raises(MapMismatchError, match='shape'):
            m.search(np.ones(16))


@pytest.mark.parametrize('stored, other', [
    ('sha-a', 'sha-b'),
    ({'base': 'aaa', 'dad': 'bbb'}, {'base': 'aaa', 'dad': 'ccc'}),
    ({'base': 'aaa'}, 'aaa'),
])
def test_fingerprint_mismatch_names_both(path, stored, other) -> None:
    DescriptorMap.open(path, dim=DIM, fingerprint=stored).close()
    with pytest.raises(MapMismatchError, match='fingerprint') as info:
        DescriptorMap.open(path, dim=DIM, fingerprint=other)
    text = str(info.value)
    for part in (json.dumps(stored) if isinstance(stored, str) else stored.values()):
        assert str(part).strip('"') in text
    # Same fingerprint in another key order is the same model; None skips the check.
    if isinstance(stored, dict):
        DescriptorMap.open(path, dim=DIM, fingerprint=dict(reversed(stored.items()))).close()
    DescriptorMap.open(path, dim=DIM).close()


def test_on_mismatch_new_moves_old_map_aside(path) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM, fingerprint='old') as m:
        m.add_many(x, [0, 1, 2])
    with DescriptorMap.open(path, dim=DIM, fingerprint='new',
                            options=MapOptions(on_mismatch='new')) as m:
        assert len(m) == 0 and m.fingerprint == {'model': 'new'}
        assert m.replaced is not None and m.replaced.exists()
        old = m.replaced
    with DescriptorMap.open_readonly(old) as m:
        assert len(m) == 3 and m.fingerprint == {'model': 'old'}


def test_preprocessing_is_stored_and_checked(path) -> None:
    pre = {'image_size': [322, 322], 'depth_norm': 'metric'}
    DescriptorMap.open(path, dim=DIM, preprocessing=pre).close()
    with DescriptorMap.open(path, dim=DIM, preprocessing=dict(pre)) as m:
        assert m.manifest.preprocessing == pre
    with pytest.raises(MapMismatchError, match='preprocessing'):
        DescriptorMap.open(path, dim=DIM, preprocessing={**pre, 'image_size': [224, 224]})


def test_create_needs_dim_and_readonly_needs_map(path) -> None:
    with pytest.raises(MapError, match='give the descriptor dim'):
        DescriptorMap.open(path)
    with pytest.raises(MapError, match='no map at'):
        DescriptorMap.open_readonly(path)
    assert not path.exists()


def test_refuses_non_map_directory(tmp_path) -> None:
    (tmp_path / 'stuff.txt').write_text('precious')
    with pytest.raises(MapError, match='non-empty directory'):
        DescriptorMap.open(tmp_path, dim=DIM)
    assert (tmp_path / 'stuff.txt').read_text() == 'precious'


def test_second_writer_is_locked_out_but_readers_are_not(path) -> None:
    x = descriptors(4)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(x, range(4))
        with pytest.raises(MapLockedError, match='another process'):
            DescriptorMap.open(path, dim=DIM)
        with DescriptorMap.open_readonly(path) as r:
            assert len(r) == 4 and r.session == -1
            with pytest.raises(MapError, match='read-only'):
                r.add(x[0], 0.0)
    DescriptorMap.open(path, dim=DIM).close()  # lock released on close


@pytest.mark.parametrize('bad, match', [
    (np.full(DIM, np.nan), 'NaN'),
    (np.zeros(DIM), 'zeros'),
])
def test_bad_descriptors_are_rejected(path, bad, match) -> None:
    with DescriptorMap.open(path, dim=DIM) as m:
        with pytest.raises(MapError, match=match):
            m.add(bad, 0.0)
        assert len(m) == 0


def test_bad_stamp_and_pose_are_rejected_atomically(path) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM) as m:
        with pytest.raises(MapError, match='stamp'):
            m.add(x[0], float('nan'))
        with pytest.raises(MapError, match='pose'):
            m.add_many(x[:2], [0, 1], poses=[None, (1, 2, 3)])
        assert len(m) == 0


def test_search_filters_widen_until_k_found(path) -> None:
    x = descriptors(60)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(x, np.arange(60.0))
        q = x[50]
        plain = m.search(q, 5)
        assert plain[0].id == ids[50]
        recent_out = m.search(q, 5, max_stamp=20.0)
        assert len(recent_out) == 5 and all(r.stamp <= 20.0 for r in recent_out)
        expected = sorted(range(21), key=lambda i: -float(x[i] @ q))[:5]
        assert [r.id for r in recent_out] == [ids[i] for i in expected]
        assert all(r.id != ids[50] for r in m.search(q, 3, exclude_ids=[ids[50]]))
        assert all(r.score >= 0.9 for r in m.search(q, 60, min_score=0.9))
        assert m.search(q, 3, exclude_session=m.session) == []
        odd = m.search(q, 4, where=lambda r: r.id % 2 == 1)
        assert len(odd) == 4 and all(r.id % 2 == 1 for r in odd)


def test_search_batch_matches_search(path) -> None:
    x = descriptors(40)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(x, np.arange(40.0))
        q = noisy(x[[3, 17, 30]])
        batch = m.search_batch(q, 3)
        for row, single in zip(batch, q, strict=True):
            assert [r.id for r in row] == [r.id for r in m.search(single, 3)]


def test_remove_reset_and_ids_never_reused(path) -> None:
    x = descriptors(10)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(x, np.arange(10.0))
        assert m.remove([ids[2], ids[3], 12345]) == 2
        assert ids[2] not in m and len(m) == 8
        assert all(r.id not in (ids[2], ids[3]) for r in m.search(x[2], 8))
        assert m.reset() == 8
        assert len(m) == 0 and m.search(x[0], 1) == []
        new = m.add(x[0], 0.0)
        assert new > max(ids)
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.ids() == [new]


def test_records_export_stats(path, tmp_path) -> None:
    x = descriptors(6)
    with DescriptorMap.open(path, dim=DIM, fingerprint={'base': 'b'}) as m:
        m.add_many(x, np.arange(6.0) / 2, poses=[(i, 0, 0, 0, 0, 0, 1) for i in range(6)],
                   frame_ids=['odom'] * 6)
        recs = list(m.records(descriptors=True))
        assert [r.id for r in recs] == m.ids()
        np.testing.assert_allclose(np.stack([r.descriptor for r in recs]), x, atol=1e-6)
        assert [r.id for r in m] == m.ids()
        out = m.export(tmp_path / 'out' / 'map.npz')
        stats = m.stats()
    data = np.load(out)
    np.testing.assert_allclose(data['descriptors'], x, atol=1e-6)
    assert data['ids'].tolist() == [r.id for r in recs]
    assert data['poses'][:, 0].tolist() == list(range(6))
    assert json.loads(str(data['manifest']))['dim'] == DIM
    assert stats['count'] == 6 and stats['dim'] == DIM and stats['sessions'] == 1
    assert stats['fingerprint'] == {'base': 'b'} and stats['index']['kind'] == 'exact'
    assert stats['disk_bytes'] > 6 * DIM * 4


def test_next_id_predicts_add(path) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM) as m:
        for v in x:
            expected = m.next_id()
            assert m.add(v, 0.0) == expected


def test_closed_map_refuses_work(path) -> None:
    m = DescriptorMap.open(path, dim=DIM)
    key = m.add(descriptors(1)[0], 0.0)
    m.close()
    m.close()
    calls = [lambda: m.search(descriptors(1)[0]), lambda: m.add(descriptors(1)[0], 0.0),
             lambda: m.record(key), lambda: list(m.records()), lambda: m.descriptor(key),
             lambda: m.sessions(), lambda: m.next_id(), lambda: m.stats(),
             lambda: m.attachment_names(), lambda: m.export(path.parent / 'out.npz')]
    for call in calls:
        with pytest.raises(MapError, match=f'map {path} is closed'):
            call()
    assert not (path.parent / 'out.npz').exists()


def test_add_takes_a_one_row_array_like_search(path) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = [m.add(x[0], 0.0), m.add(x[1][None], 1.0), m.add(x[2].tolist(), 2.0)]
        for key, v in zip(ids, x, strict=True):
            np.testing.assert_allclose(m.descriptor(key), v, atol=1e-6)
            assert m.search(v[None], 1)[0].id == key
        with pytest.raises(MapMismatchError, match=r'shape \(2, 48\)'):
            m.add(x[:2], 3.0)
        assert len(m) == 3


def test_descriptors_come_back_as_float32_rows(tmp_path) -> None:
    vecs = np.random.default_rng(1).standard_normal((3, 8)).astype(np.float32)
    with DescriptorMap.open(tmp_path / 'map', dim=8) as m:
        keys = [m.add(v, float(i)) for i, v in enumerate(vecs)]
    with DescriptorMap.open_readonly(tmp_path / 'map') as m:
        got = [m.descriptor(k) for k in keys]
    assert all(g.dtype == np.float32 and g.shape == (8,) for g in got)
    for g, v in zip(got, vecs, strict=True):
        np.testing.assert_allclose(g, v / np.linalg.norm(v), atol=1e-6)


def test_count_and_ids_after_a_mark_agree_with_the_sorted_ids(path) -> None:
    """The sync backlog's indexed count is the old sort-and-bisect, holes and all."""
    x = descriptors(60, seed=6)
    rng = np.random.default_rng(6)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(x[:40], np.arange(40.0))
        m.remove(rng.choice(m.ids(), 15, replace=False).tolist())  # holes below every mark
        m.remove([m.ids()[-1]])  # the highest id gone too: ids never come back
        m.add_many(x[40:], np.arange(40.0, 60.0))
        ids = m.ids()
        for mark in (-1, 0, ids[0], ids[3] + 1, ids[len(ids) // 2], ids[-1] - 1, ids[-1], 999):
            above = [k for k in ids if k > mark]
            assert m.count_after(mark) == len(above)
            assert m.ids_after(mark) == above
            assert m.ids_after(mark, 4) == above[:4]
            assert m.ids_after(mark, 0) == []
        with DescriptorMap.open_readonly(path) as seen:
            before = seen.ids()
            added = m.add(x[0], 99.0)  # a running writer's row, after the reader opened
            assert seen.ids_after(-1) == before  # record() of each works on this open
            assert seen.count_after(before[-1]) == 1 and added > before[-1]
    m.close()
    with pytest.raises(MapError, match='closed'):
        m.count_after(0)
