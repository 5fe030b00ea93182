"""Crash safety and damaged files: kill -9 mid-stream, corrupt/truncated database and index."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from test_map_helpers import DIM, approx_config, approx_options, descriptors

from dad_ros.mapping import DescriptorMap, MapCorruptError, MapError, MapOptions
from dad_ros.mapping.index import INDEX_NAME
from dad_ros.mapping.manifest import MANIFEST_NAME
from dad_ros.mapping.store import DB_NAME

WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from dad_ros.mapping import DescriptorMap, IndexConfig, MapOptions

    path, dim, threshold = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    config = IndexConfig(approximate_above=threshold, pca_dim=8, rerank=20, train_size=32,
                         hnsw_m=8)
    m = DescriptorMap.open(path, dim=dim, options=MapOptions(index=config))
    print('session', m.session, flush=True)
    i = 0
    while True:
        vec = np.random.default_rng(i).standard_normal(dim)
        features = np.random.default_rng(10**6 + i).bytes(30000)
        key = m.add(vec, float(i), pose=(i, 0, 0, 0, 0, 0, 1),
                    attachments={'features': features, 'n': str(i).encode()})
        print(key, i, flush=True)
        i += 1
""")


def _expected(i: int) -> np.ndarray:
    vec = np.random.default_rng(i).standard_normal(DIM)
    return (vec / np.linalg.norm(vec)).astype(np.float32)


@pytest.mark.parametrize('threshold', [10**6, 40])
def test_sigkill_mid_stream_keeps_every_acknowledged_keyframe(tmp_path, threshold) -> None:
    """Each acknowledged keyframe comes back with its descriptor AND its attachments."""
    path = tmp_path / 'map'
    acked: dict[int, int] = {}
    for round_ in range(2):
        child = subprocess.Popen([sys.executable, '-c', WRITER, str(path), str(DIM),
                                  str(threshold)], stdout=subprocess.PIPE, text=True,
                                 env={**os.environ, 'OMP_NUM_THREADS': '1'})
        assert child.stdout.readline().startswith('session')
        target = len(acked) + 60 + 17 * round_
        while len(acked) < target:
            line = child.stdout.readline()
            assert line, 'writer died early'
            key, i = map(int, line.split())
            acked[key] = i
        os.kill(child.pid, signal.SIGKILL)  # mid-stream: it is adding as fast as it can
        child.wait(timeout=30)
        child.stdout.close()
    with DescriptorMap.open(path, dim=DIM, options=approx_options(threshold=threshold,
                                                                 pca_dim=8)) as m:
        assert set(acked) <= set(m.ids())
        assert len(m.sessions()) == 3
        for key, i in list(acked.items())[:: 7]:
            np.testing.assert_allclose(m.descriptor(key), _expected(i), atol=1e-6)
            assert m.record(key).stamp == float(i)
        for key, i in acked.items():
            assert m.attachment(key, 'features') == np.random.default_rng(10**6 + i).bytes(30000)
            assert m.attachment(key, 'n') == str(i).encode()
        # A keyframe that was committed but not yet acknowledged has both attachments too:
        # they share its transaction, so no keyframe exists without them.
        assert all(m.attachment_names(key) == ['features', 'n'] for key in m.ids())
        last = max(acked)
        assert m.search(_expected(acked[last]), 1)[0].id == last
        assert m.verify() == []
        if threshold < len(acked):
            assert m.index_kind == 'hnsw'


def _make_map(path, n=30, config=None):
    x = descriptors(n)
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        m.add_many(x, np.arange(float(n)))
    return x


def _snapshot(path):
    return {p.name: p.read_bytes() for p in path.iterdir() if p.is_file()}


def test_garbage_database_names_file_and_is_not_touched(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path)
    db = path / DB_NAME
    db.write_bytes(b'this is not sqlite' * 100)
    for name in ('-wal', '-shm'):
        (path / (DB_NAME + name)).unlink(missing_ok=True)
    before = _snapshot(path)
    with pytest.raises(MapCorruptError, match=str(db)):
        DescriptorMap.open(path, dim=DIM)
    with pytest.raises(MapCorruptError, match='not an SQLite database'):
        DescriptorMap.open_readonly(path)
    assert _snapshot(path) == {**before, 'lock': before.get('lock', b'')}


@pytest.mark.parametrize('keep', [0, 50, 0.5])
def test_truncated_database_is_refused(tmp_path, keep) -> None:
    path = tmp_path / 'map'
    _make_map(path, n=200)
    db = path / DB_NAME
    data = db.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep
    db.write_bytes(data[:cut])
    before = db.read_bytes()
    with pytest.raises(MapCorruptError, match=rf'{db}.*(truncated|not an SQLite)'):
        DescriptorMap.open(path, dim=DIM)
    assert db.read_bytes() == before


def test_corrupt_pages_inside_database_are_reported(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path, n=200)
    db = path / DB_NAME
    data = bytearray(db.read_bytes())
    page = int.from_bytes(data[16:18], 'big')
    for start in range(2 * page, len(data) - page, 3 * page):
        data[start:start + page] = b'\xff' * page  # wipe whole b-tree/overflow pages
    db.write_bytes(bytes(data))
    with pytest.raises(MapCorruptError, match=str(db)):
        with DescriptorMap.open_readonly(path) as m:
            list(m.records(descriptors=True))


@pytest.mark.parametrize('damage', ['truncate', 'garbage', 'empty'])
def test_corrupt_index_blocks_nothing_and_a_writable_open_repairs_it(tmp_path, damage,
                                                                      caplog) -> None:
    path = tmp_path / 'map'
    config = approx_config(threshold=20)
    x = _make_map(path, n=60, config=config)
    index = path / INDEX_NAME
    data = index.read_bytes()
    index.write_bytes({'truncate': data[: len(data) // 2], 'garbage': b'\x00garbage' * 64,
                       'empty': b''}[damage])
    before = _snapshot(path)
    # Read-only: info reports the file, search rebuilds in memory, verify names it; no writes.
    with DescriptorMap.open_readonly(path) as m:
        stats = m.stats()['index']
        assert stats['kind'] == 'corrupt' and str(index) in stats['problem']
        with caplog.at_level('WARNING', logger='dad_ros.mapping.lifecycle'):
            assert m.search(x[5], 1)[0].id == 6
        assert any(str(index) in r.getMessage() and 'in memory' in r.getMessage()
                   for r in caplog.records)
        problems = m.verify()
        assert len(problems) == 1 and str(index) in problems[0] and 'compact' in problems[0]
    after = _snapshot(path)  # (SQLite may add its -shm/-wal files for a reader)
    assert {name: after[name] for name in before} == before
    # A writable open rebuilds and saves a good index over the damaged one.
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.index_kind == 'hnsw' and m.search(x[5], 1)[0].id == 6
    with DescriptorMap.open_readonly(path) as m:
        assert m.stats()['index']['in_sync'] is True and m.verify() == []


def test_bad_manifest_is_refused(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path)
    manifest = path / MANIFEST_NAME
    manifest.write_text('{"format": "dad_ros.map", "version": 1, "dim": ')
    with pytest.raises(MapCorruptError, match=rf'{manifest}.*corrupt'):
        DescriptorMap.open(path, dim=DIM)
    manifest.write_text(json.dumps({'format': 'dad_ros.map', 'version': 99, 'dim': DIM}))
    with pytest.raises(MapCorruptError, match='version 99'):
        DescriptorMap.open(path, dim=DIM)
    manifest.unlink()
    with pytest.raises(MapCorruptError, match='missing'):
        DescriptorMap.open(path, dim=DIM)


def test_manifest_and_database_must_agree(tmp_path) -> None:
    a, b = tmp_path / 'a', tmp_path / 'b'
    _make_map(a)
    DescriptorMap.open(b, dim=16).close()
    (a / MANIFEST_NAME).write_bytes((b / MANIFEST_NAME).read_bytes())
    with pytest.raises(MapCorruptError, match='manifest says 16-d'):
        DescriptorMap.open_readonly(a)


def test_missing_database_with_index_is_an_error(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path, n=60, config=approx_config(threshold=20))
    for name in (DB_NAME, DB_NAME + '-wal', DB_NAME + '-shm'):
        (path / name).unlink(missing_ok=True)
    with pytest.raises(MapCorruptError, match='database .* is missing'):
        DescriptorMap.open(path, dim=DIM)


def test_stale_index_is_caught_up_or_rebuilt(tmp_path) -> None:
    path = tmp_path / 'map'
    config = approx_config(threshold=20)
    x = descriptors(90)
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        m.add_many(x[:60], np.arange(60.0))
    saved = (path / INDEX_NAME).read_bytes()
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        m.add_many(x[60:], np.arange(60.0, 90.0))
        m.remove([3])
    # Put the old index back: it lacks 30 records and still holds the removed one.
    (path / INDEX_NAME).write_bytes(saved)
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        assert m.verify() == []
        assert 3 not in {r.id for r in m.search(x[2], 10)}
        assert m.search(x[80], 1)[0].id == 81
    # An index that is only behind (a crash before save) is caught up: appended, not retrained.
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        behind = (path / INDEX_NAME).read_bytes()
        projection = m._search.structure._matrix.copy()
        m.add_many(x[:5], np.arange(100.0, 105.0))
    (path / INDEX_NAME).write_bytes(behind)
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(index=config)) as m:
        np.testing.assert_array_equal(m._search.structure._matrix, projection)
        assert m.verify() == []
        assert m.search(x[4], 1)[0].stamp in (4.0, 104.0)


def test_readonly_open_writes_nothing(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path, n=60, config=approx_config(threshold=20))
    (path / INDEX_NAME).unlink()
    before = _snapshot(path)
    with DescriptorMap.open_readonly(path) as m:
        assert m.index_kind == 'hnsw' and len(m) == 60
    after = _snapshot(path)
    assert INDEX_NAME not in after
    assert after[MANIFEST_NAME] == before[MANIFEST_NAME]


def test_unwritable_index_location_raises_map_error(tmp_path) -> None:
    path = tmp_path / 'map'
    _make_map(path, n=10)
    blocker = tmp_path / 'not-a-dir'
    blocker.write_bytes(b'a file where the directory should be')  # refused even for root
    with DescriptorMap.open(path, dim=DIM) as m:
        with pytest.raises(MapError, match=f'cannot write map index {blocker}'):
            from dad_ros.mapping.index import ApproximateIndex
            idx = ApproximateIndex.train(approx_config(), DIM, descriptors(40))
            idx.save(blocker / INDEX_NAME)
        assert len(m) == 10
    assert blocker.read_bytes() == b'a file where the directory should be'
