"""Per-keyframe attachments: same transaction as the keyframe, old maps, damaged rows."""

from __future__ import annotations

import json
import sqlite3
import threading
import zlib

import numpy as np
import pytest
from test_map_helpers import DIM, descriptors, table_dump, write_v1_map

from dad_ros.cli import main
from dad_ros.mapping import DescriptorMap, MapCorruptError, MapError
from dad_ros.mapping import store as store_module
from dad_ros.mapping.store import DB_NAME


def blob(i: int, size: int = 20000) -> bytes:
    """Distinct, incompressible bytes per keyframe (spans several SQLite overflow pages)."""
    return np.random.default_rng(1000 + i).integers(0, 256, size, dtype=np.uint8).tobytes()


@pytest.fixture
def path(tmp_path):
    return tmp_path / 'map'


def _sql(path, statement: str, params=()) -> list:
    db = sqlite3.connect(path / DB_NAME, isolation_level=None)
    try:
        return db.execute(statement, params).fetchall()
    finally:
        db.close()


def test_attachments_round_trip_and_survive_reopen(path) -> None:
    x = descriptors(6)
    with DescriptorMap.open(path, dim=DIM) as m:
        a = m.add(x[0], 0.0, attachments={'features': blob(0), 'meta': b'{"n": 3}'})
        b = m.add(x[1], 1.0)
        ids = m.add_many(x[2:5], [2.0, 3.0, 4.0],
                         attachments=[{'features': blob(2)}, None, {'features': bytearray(b'')}])
        assert m.attachment(a, 'features') == blob(0)
        assert m.attachment(a, 'meta') == b'{"n": 3}'
        assert m.attachment(b, 'features') is None
        assert m.attachment(ids[2], 'features') == b''  # empty is a value, not absence
        assert m.has_attachment(a, 'features') and not m.has_attachment(b, 'features')
        assert m.attachment_names(a) == ['features', 'meta'] and m.attachment_names(b) == []
        assert m.attachment_names() == ['features', 'meta']
        with pytest.raises(KeyError, match='no keyframe 999'):
            m.attachment(999, 'features')
        with pytest.raises(KeyError):
            m.has_attachment(999, 'features')
    with DescriptorMap.open_readonly(path) as m:
        assert m.attachment(a, 'features') == blob(0)
        assert m.attachment(ids[0], 'features') == blob(2)
        assert m.attachment(ids[1], 'features') is None
        stats = m.stats()['attachments']
    assert stats == {'features': {'keyframes': 3, 'bytes': 2 * 20000},
                     'meta': {'keyframes': 1, 'bytes': 8}}


@pytest.mark.parametrize('attachments, match', [
    ({'': b'x'}, 'non-empty strings'),
    ({3: b'x'}, 'non-empty strings'),
    ({'features': 'text'}, "'features' must be bytes, not str"),
    ({'features': np.zeros(3)}, 'must be bytes, not ndarray'),
    ([('features', b'x')], 'must be a mapping'),
])
def test_bad_attachments_are_refused_before_anything_is_written(path, attachments,
                                                                 match) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add(x[0], 0.0)
        before = m.next_id()
        with pytest.raises(MapError, match=match):
            m.add_many(x[1:], [1.0, 2.0], attachments=[{'ok': b'1'}, attachments])
        with pytest.raises(MapError, match='same length'):
            m.add_many(x[1:], [1.0, 2.0], attachments=[{'ok': b'1'}])
        assert len(m) == 1 and m.next_id() == before and m.attachment_names() == []


def test_failed_attachment_insert_rolls_back_its_keyframe(path) -> None:
    x = descriptors(4)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add(x[0], 0.0, attachments={'features': blob(0)})
    # A trigger makes the database refuse one attachment half-way through the transaction.
    _sql(path, "CREATE TRIGGER refuse BEFORE INSERT ON attachments WHEN NEW.name = 'boom' "
               "BEGIN SELECT RAISE(ABORT, 'refused by test'); END")
    with DescriptorMap.open(path, dim=DIM) as m:
        with pytest.raises(MapError, match='refused by test'):
            m.add_many(x[1:3], [1.0, 2.0], attachments=[{'features': blob(1)},
                                                        {'features': blob(2), 'boom': b'x'}])
        assert len(m) == 1 and [r.id for r in m.search(x[1], 4)] == [1]
        ok = m.add(x[3], 3.0, attachments={'features': blob(3)})
    dump = table_dump(path, 'keyframes', 'descriptors')
    assert [r[0] for r in dump['keyframes']] == [1, ok]
    assert [r[0] for r in dump['descriptors']] == [1, ok]
    assert _sql(path, 'SELECT keyframe, name FROM attachments ORDER BY keyframe') == [
        (1, 'features'), (ok, 'features')]


def test_remove_and_reset_delete_attachments(path) -> None:
    x = descriptors(5)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(x, np.arange(5.0), attachments=[{'f': blob(i, 100)} for i in range(5)])
        assert m.remove(ids[:2]) == 2
        assert m.stats()['attachments'] == {'f': {'keyframes': 3, 'bytes': 300}}
    assert [r[0] for r in _sql(path, 'SELECT keyframe FROM attachments')] == ids[2:]
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.reset() == 3
        assert m.attachment_names() == [] and m.stats()['attachments'] == {}
        new = m.add(x[0], 9.0, attachments={'f': b'new'})
        assert m.attachment(new, 'f') == b'new'
    assert _sql(path, 'SELECT count(*) FROM attachments') == [(1,)]


def _damage_inside_blob(path, data: bytes, page_header: bool = False) -> None:
    """Change bytes of ``data`` where it lies in the database file (after a full checkpoint).

    ``page_header`` overwrites the overflow page's next-page pointer instead, so SQLite itself
    finds the page chain broken; otherwise one byte of content changes (silent bit rot).
    """
    db = path / DB_NAME
    raw = bytearray(db.read_bytes())
    page = int.from_bytes(raw[16:18], 'big')
    for offset in range(8000, len(data) - 64, 997):
        at = raw.find(data[offset:offset + 64])
        if at >= 0:
            break
    else:
        raise AssertionError('blob not found in the database file')
    if page_header:
        start = at - at % page
        raw[start:start + 4] = (2**31 - 1).to_bytes(4, 'big')
    else:
        raw[at + 10] ^= 0xFF
    db.write_bytes(bytes(raw))


@pytest.mark.parametrize('page_header', [False, True])
def test_damaged_blob_names_its_keyframe_and_spares_search(path, page_header) -> None:
    x = descriptors(8)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(x, np.arange(8.0), attachments=[{'features': blob(i)}
                                                         for i in range(8)])
    _damage_inside_blob(path, blob(5), page_header)
    with DescriptorMap.open_readonly(path) as m:
        expected = 'unreadable' if page_header else 'CRC-32'
        with pytest.raises(MapCorruptError, match=rf"'features' of keyframe {ids[5]} .*"
                                                  f'{expected}'):
            m.attachment(ids[5], 'features')
        assert m.search(x[5], 1)[0].id == ids[5]  # search never reads attachments
        assert m.attachment(ids[2], 'features') == blob(2)
        assert m.has_attachment(ids[5], 'features')
        assert m.verify() != []


def test_corrupt_attachment_rows_are_map_corrupt_errors(path) -> None:
    x = descriptors(3)
    with DescriptorMap.open(path, dim=DIM) as m:
        ids = m.add_many(x, np.arange(3.0), attachments=[{'f': blob(i, 500)} for i in range(3)])
    _sql(path, "UPDATE attachments SET data = 'text now' WHERE keyframe = ?", (ids[0],))
    _sql(path, 'UPDATE attachments SET size = 7 WHERE keyframe = ?', (ids[1],))
    with DescriptorMap.open_readonly(path) as m:
        with pytest.raises(MapCorruptError, match=f'keyframe {ids[0]} is corrupt.*str'):
            m.attachment(ids[0], 'f')
        with pytest.raises(MapCorruptError, match=f'keyframe {ids[1]} is corrupt.*500 bytes'):
            m.attachment(ids[1], 'f')
        assert m.attachment(ids[2], 'f') == blob(2, 500)
        problems = m.verify()
    assert len(problems) == 1 and '2 attachments are corrupt' in problems[0]
    assert f'keyframe {ids[0]}' in problems[0] and f'keyframe {ids[1]}' in problems[0]


def test_verify_and_info_report_attachments(path, capsys) -> None:
    x = descriptors(4)
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(x, np.arange(4.0), attachments=[{'sift': blob(i, 300)} for i in range(4)])
    assert main(['map', 'info', str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['attachments'] == {'sift': {'keyframes': 4, 'bytes': 1200}}
    assert main(['map', 'verify', str(path)]) == 0
    capsys.readouterr()
    # An attachment row whose keyframe is gone (written by a buggy tool) is a problem.
    _sql(path, "INSERT INTO attachments VALUES (77, 'sift', 1, ?, x'00')", (zlib.crc32(b'\x00'),))
    assert main(['map', 'verify', str(path)]) == 1
    captured = capsys.readouterr()
    assert 'point at keyframes that do not exist (first: keyframe 77)' in captured.err


def test_old_map_opens_read_only_without_attachments(path) -> None:
    x = descriptors(10)
    write_v1_map(path, x)
    files = ('manifest.json', DB_NAME)  # SQLite readers may add -wal/-shm files; no content
    before = {name: (path / name).read_bytes() for name in files}
    with DescriptorMap.open_readonly(path) as m:
        assert len(m) == 10 and m.search(x[4], 1)[0].id == 5
        assert m.attachment(5, 'features') is None and not m.has_attachment(5, 'features')
        assert m.attachment_names() == [] and m.attachment_names(5) == []
        assert m.stats()['attachments'] == {}
        assert m.verify() == []
    assert {name: (path / name).read_bytes() for name in files} == before
    assert table_dump(path, 'meta')['meta'][0] == ('schema', '1')


def test_old_map_is_upgraded_on_writable_open_keeping_every_row(path) -> None:
    x = descriptors(12)
    write_v1_map(path, x[:10])
    old = table_dump(path, 'keyframes', 'descriptors', 'sessions')
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.attachment(3, 'features') is None
        new = m.add(x[10], 10.0, attachments={'features': blob(10)})
        m.add(x[11], 11.0)
    after = table_dump(path, 'keyframes', 'descriptors', 'sessions', 'meta')
    for table in ('keyframes', 'descriptors'):
        assert after[table][:10] == old[table]
    assert after['sessions'][0] == old['sessions'][0] and len(after['sessions']) == 2
    assert ('schema', '2') in after['meta']
    with DescriptorMap.open_readonly(path) as m:
        assert m.attachment(new, 'features') == blob(10)
        assert [m.has_attachment(k, 'features') for k in m.ids()] == [False] * 10 + [True, False]
        assert m.search(x[2], 1)[0].id == 3 and m.verify() == []


def test_failed_upgrade_changes_nothing(path, monkeypatch) -> None:
    x = descriptors(5)
    write_v1_map(path, x)
    old = table_dump(path, 'keyframes', 'descriptors', 'sessions', 'meta')
    # The last statement of the upgrade fails after the table was already created.
    broken = store_module.MIGRATIONS[1] + ';\nCREATE TABLE meta (key TEXT)'
    monkeypatch.setitem(store_module.MIGRATIONS, 1, broken)
    with pytest.raises(MapCorruptError, match='cannot upgrade .* from schema 1 to 2 .*nothing'):
        DescriptorMap.open(path, dim=DIM)
    assert table_dump(path, 'keyframes', 'descriptors', 'sessions', 'meta') == old
    tables = _sql(path, "SELECT name FROM sqlite_master WHERE type = 'table'")
    assert ('attachments',) not in tables
    monkeypatch.undo()
    with DescriptorMap.open(path, dim=DIM) as m:
        key = m.add(x[0], 5.0, attachments={'f': b'after'})
        assert len(m) == 6 and m.attachment(key, 'f') == b'after'


def test_newer_schema_is_refused(path) -> None:
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add(descriptors(1)[0], 0.0)
    _sql(path, "UPDATE meta SET value = '3' WHERE key = 'schema'")
    with pytest.raises(MapCorruptError, match="schema '3'; this dad_ros reads schemas 1 to 2"):
        DescriptorMap.open_readonly(path)


def test_attachments_are_thread_safe(path) -> None:
    x = descriptors(40)
    errors: list[BaseException] = []
    with DescriptorMap.open(path, dim=DIM) as m:
        first = m.add(x[0], 0.0, attachments={'f': blob(0, 4000)})

        def writer(offset: int) -> None:
            try:
                for i in range(offset, 40, 2):
                    key = m.add(x[i], float(i), attachments={'f': blob(i, 4000)})
                    assert m.attachment(key, 'f') == blob(i, 4000)
            except BaseException as err:  # noqa: BLE001 - reported by the main thread
                errors.append(err)

        def reader() -> None:
            try:
                for _ in range(60):
                    assert m.attachment(first, 'f') == blob(0, 4000)
                    m.search(x[5], 3)
            except BaseException as err:  # noqa: BLE001
                errors.append(err)

        threads = [threading.Thread(target=writer, args=(1,)),
                   threading.Thread(target=writer, args=(2,)), threading.Thread(target=reader)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert len(m) == 40 and m.stats()['attachments']['f']['keyframes'] == 40
