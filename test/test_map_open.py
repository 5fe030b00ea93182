"""The three ways to open a map: open (read-write), open_readonly, rebuild; MapOptions."""

from __future__ import annotations

import numpy as np
import pytest
from test_map_helpers import DIM, approx_options, descriptors

from dad_ros.mapping import (
    DescriptorMap,
    IndexConfig,
    MapCorruptError,
    MapError,
    MapMismatchError,
    MapOptions,
)
from dad_ros.mapping.index import INDEX_NAME
from dad_ros.mapping.manifest import MANIFEST_NAME, read_manifest


def _built(path, n=60, options=None):
    x = descriptors(n)
    with DescriptorMap.open(path, dim=DIM, fingerprint='fp',
                            options=options or approx_options(threshold=20)) as m:
        m.add_many(x, np.arange(float(n)))
    return x


def test_readonly_reads_records_without_touching_a_broken_index(tmp_path) -> None:
    path = tmp_path / 'map'
    x = _built(path)
    (path / INDEX_NAME).write_bytes(b'\x00broken' * 20)
    with DescriptorMap.open_readonly(path) as m:
        # Records, descriptors and export need no search index, so they work...
        assert len(m) == 60 and m.ids()[:3] == [1, 2, 3]
        np.testing.assert_allclose(m.descriptor(7), x[6], atol=1e-6)
        m.export(tmp_path / 'out.npz')
        # ...and the index is only read when a search needs it: then it is rebuilt in memory.
        assert m.search(x[0], 1)[0].id == 1
    assert np.load(tmp_path / 'out.npz')['ids'].shape == (60,)
    assert (path / INDEX_NAME).read_bytes() == b'\x00broken' * 20


def test_readonly_checks_what_it_is_given(tmp_path) -> None:
    path = tmp_path / 'map'
    _built(path, options=MapOptions())
    with pytest.raises(MapError, match='no map at'):
        DescriptorMap.open_readonly(tmp_path / 'absent')
    with pytest.raises(MapMismatchError, match='model gives 16-d'):
        DescriptorMap.open_readonly(path, dim=16)
    with pytest.raises(MapMismatchError, match='fingerprint'):
        DescriptorMap.open_readonly(path, fingerprint='other')
    with DescriptorMap.open_readonly(path, dim=DIM, fingerprint='fp') as m:
        assert m.readonly and m.session == -1 and m.search(descriptors(60)[9], 1)[0].id == 10
        with pytest.raises(MapError, match='read-only'):
            m.add(descriptors(1)[0], 0.0)
    assert not (tmp_path / 'absent').exists()


def test_readonly_index_settings_apply_to_this_open_only(tmp_path) -> None:
    path = tmp_path / 'map'
    _built(path)
    stored = read_manifest(path / MANIFEST_NAME).index
    with DescriptorMap.open_readonly(path, index=IndexConfig(approximate_above=None)) as m:
        assert m.index_kind == 'exact'
    assert read_manifest(path / MANIFEST_NAME).index == stored
    with DescriptorMap.open_readonly(path) as m:
        assert m.index_kind == 'hnsw'


def test_rebuild_repairs_the_index_and_starts_no_session(tmp_path) -> None:
    path = tmp_path / 'map'
    x = _built(path)
    (path / INDEX_NAME).write_bytes(b'')
    flat = approx_options('pca-flat', threshold=20, pca_dim=8).index
    with DescriptorMap.rebuild(path, index=flat) as m:
        assert m.index_kind == 'pca-flat' and m.search(x[3], 1)[0].id == 4
        with pytest.raises(MapError, match='without a session'):
            m.add(x[0], 0.0)
    assert read_manifest(path / MANIFEST_NAME).index['method'] == 'pca-flat'
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.sessions() == [1, 2] and m.index_kind == 'pca-flat'
    with pytest.raises(MapError, match='no map at'):
        DescriptorMap.rebuild(tmp_path / 'absent')


def test_a_failed_rebuild_or_open_leaves_the_manifest_as_it_was(tmp_path) -> None:
    from dad_ros.mapping.store import DB_NAME

    path = tmp_path / 'map'
    _built(path)
    before = (path / MANIFEST_NAME).read_bytes()
    (path / DB_NAME).write_bytes(b'not a database' * 100)
    flat = approx_options('pca-flat', threshold=5, pca_dim=8).index
    with pytest.raises(MapCorruptError, match=DB_NAME):
        DescriptorMap.rebuild(path, index=flat)
    with pytest.raises(MapCorruptError, match=DB_NAME):
        DescriptorMap.open(path, dim=DIM, options=MapOptions(index=flat))
    assert (path / MANIFEST_NAME).read_bytes() == before


@pytest.mark.parametrize('options, match', [
    (dict(synchronous='sometimes'), 'synchronous must be one of'),
    (dict(on_mismatch='overwrite'), 'on_mismatch must be one of'),
])
def test_bad_options_are_refused(options, match) -> None:
    with pytest.raises(MapError, match=match):
        MapOptions(**options)


def test_mismatch_without_dim_moves_nothing_aside(tmp_path) -> None:
    path = tmp_path / 'map'
    _built(path, options=MapOptions())
    # A new map could not be created without dim, so the old one must stay where it is.
    with pytest.raises(MapError, match='give the descriptor dim'):
        DescriptorMap.open(path, fingerprint='other', options=MapOptions(on_mismatch='new'))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']
    with DescriptorMap.open(path, fingerprint='fp') as m:
        assert len(m) == 60


def test_build_info_and_removal_switch_at_the_same_count(tmp_path) -> None:
    path = tmp_path / 'map'
    x = descriptors(20)
    with DescriptorMap.open(path, dim=DIM, fingerprint='fp',
                            options=approx_options(threshold=20)) as m:
        m.add_many(x[:19], np.arange(19.0))
        assert m.index_kind == 'exact'
    with DescriptorMap.open_readonly(path) as m:
        assert m.stats()['index']['kind'] == 'exact'  # info, without building anything
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add(x[19], 19.0)  # the 20th keyframe
        assert m.index_kind == 'hnsw' and (path / INDEX_NAME).exists()
    (path / INDEX_NAME).unlink()
    with DescriptorMap.open_readonly(path) as m:
        assert m.stats()['index']['kind'] == 'missing'  # info knows an index is due
        assert m.index_kind == 'hnsw'
    with DescriptorMap.open(path, dim=DIM) as m:
        m.remove([1])  # back to 19
        assert m.index_kind == 'exact' and not (path / INDEX_NAME).exists()
    assert not IndexConfig(approximate_above=None).wants_approximate(10**9)
