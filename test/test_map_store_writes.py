"""The keyframe store's write path and connection set-up, read back from SQLite itself.

Insert stores every field and attachment as given (pose, stamp, session, frame id, the
little-endian float32 descriptor, each blob's size and CRC-32) in one transaction; the
connection runs with a 10 s busy timeout, records sessions with their process id, and names
the database in its errors.
"""

from __future__ import annotations

import os
import sqlite3
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from dad_ros.mapping.errors import MapCorruptError, MapError
from dad_ros.mapping.store import DB_NAME, KeyframeStore, NewKeyframe, _rowid

DIM = 4


def _store(tmp_path: Path, **kw: object) -> KeyframeStore:
    return KeyframeStore(tmp_path / DB_NAME, DIM, create=True, **kw)


def _item(vec: list[float], pose: tuple[float, ...] | None = None, stamp: float = 1.5,
          session: int = 1, frame_id: str = 'cam', attachments: dict | None = None) -> NewKeyframe:
    return NewKeyframe(np.asarray(vec, np.float32), stamp, session, frame_id, pose,
                       attachments or {})


def _raw(path: Path, sql: str) -> list[tuple]:
    db = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
    try:
        return db.execute(sql).fetchall()
    finally:
        db.close()


def test_insert_stores_every_field_and_blob_as_given(tmp_path) -> None:
    store = _store(tmp_path)
    pose = (1.0, -2.0, 3.5, 0.0, 0.0, 0.6, 0.8)
    ids = store.insert([
        _item([1, 0, 0, 0], pose=pose, stamp=12.25, session=3, frame_id='base',
              attachments={'rgb': b'abc', 'depth': b'\x00' * 10}),
        _item([0, 0.5, 0.5, 0], pose=None, stamp=13.0, frame_id=''),
    ])
    assert ids == [1, 2]
    first, second = store.row(1), store.row(2)
    assert (first.stamp, first.session, first.frame_id, first.pose) == (12.25, 3, 'base', pose)
    assert second.pose is None and second.frame_id == ''
    store.close()
    path = tmp_path / DB_NAME
    assert _raw(path, 'SELECT px, py, pz, qx, qy, qz, qw FROM keyframes WHERE id = 1') == [pose]
    assert _raw(path, 'SELECT px, qw FROM keyframes WHERE id = 2') == [(None, None)]
    (blob,), = _raw(path, 'SELECT vec FROM descriptors WHERE id = 2')
    assert struct.unpack('<4f', blob) == (0.0, 0.5, 0.5, 0.0)
    got = _raw(path, 'SELECT name, size, crc32, data FROM attachments ORDER BY name')
    assert got == [('depth', 10, zlib.crc32(b'\x00' * 10), b'\x00' * 10),
                   ('rgb', 3, zlib.crc32(b'abc'), b'abc')]


def test_insert_is_all_or_none(tmp_path) -> None:
    store = _store(tmp_path)

    def items():
        yield _item([1, 0, 0, 0])
        raise RuntimeError('source failed')

    with pytest.raises(RuntimeError, match='source failed'):
        store.insert(items())
    bad = _item([0, 1, 0, 0], stamp=object())  # type: ignore[arg-type]  # SQLite cannot bind it
    with pytest.raises(MapCorruptError, match=f'map database {tmp_path / DB_NAME} is corrupt'):
        store.insert([_item([1, 0, 0, 0]), bad])
    assert store.count() == 0
    assert _raw(tmp_path / DB_NAME, 'SELECT COUNT(*) FROM descriptors') == [(0,)]
    assert store.insert([_item([0, 0, 1, 0])]) != []  # the store still writes afterwards


def test_sessions_record_the_process_and_the_time(tmp_path) -> None:
    before = time.time()
    store = _store(tmp_path)
    first, second = store.new_session(), store.new_session()
    after = time.time()
    assert (first, second) == (1, 2)
    rows = _raw(tmp_path / DB_NAME, 'SELECT id, opened, pid FROM sessions ORDER BY id')
    assert [(r[0], r[2]) for r in rows] == [(1, os.getpid()), (2, os.getpid())]
    assert all(before <= r[1] <= after for r in rows)
    (created,), = _raw(tmp_path / DB_NAME, "SELECT value FROM meta WHERE key = 'created'")
    assert before <= float(created) <= after
    meta = dict(_raw(tmp_path / DB_NAME, 'SELECT key, value FROM meta'))
    assert (meta['schema'], meta['dim']) == ('2', str(DIM))


def test_the_connection_waits_ten_seconds_for_a_busy_database(tmp_path) -> None:
    store = _store(tmp_path)
    assert store._query('PRAGMA busy_timeout') == [(10000,)]
    reader = KeyframeStore(tmp_path / DB_NAME, DIM, readonly=True)
    assert reader._query('PRAGMA busy_timeout') == [(10000,)]


def test_a_read_only_store_refuses_writes_and_names_the_file(tmp_path) -> None:
    _store(tmp_path).close()
    reader = KeyframeStore(tmp_path / DB_NAME, DIM, readonly=True)
    with pytest.raises(MapCorruptError, match=str(tmp_path / DB_NAME)):
        reader.insert([_item([1, 0, 0, 0])])
    with pytest.raises(MapCorruptError, match='readonly'):
        reader.new_session()


def test_bad_sync_levels_and_a_database_without_wal_are_refused(tmp_path) -> None:
    with pytest.raises(MapError, match=r"synchronous must be one of \('full', 'normal'\), "
                                       r"not 'off'"):
        _store(tmp_path, synchronous='off')
    with pytest.raises(MapError, match=r':memory: cannot use WAL mode \(got memory\)'):
        KeyframeStore(Path(':memory:'), DIM, create=True)


def test_an_insert_without_a_row_id_is_an_error() -> None:
    class Cursor:
        lastrowid = None

    with pytest.raises(MapError, match='^SQLite reported no row id for an insert$'):
        _rowid(Cursor())  # type: ignore[arg-type]


def test_stores_can_be_used_from_another_thread(tmp_path) -> None:
    # callers serialise access with a lock but may call from any thread (the node's executor)
    import threading

    writer = _store(tmp_path)
    writer.insert([_item([1, 0, 0, 0])])
    reader = KeyframeStore(tmp_path / DB_NAME, DIM, readonly=True)
    got: list[object] = []

    def work() -> None:
        try:
            got.append(writer.insert([_item([0, 1, 0, 0])]))
            got.append(reader.count())
        except Exception as err:  # noqa: BLE001 - reported below
            got.append(err)

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert got == [[2], 2]


def test_an_unreadable_file_is_named_with_what_sqlite_said(tmp_path) -> None:
    path = tmp_path / DB_NAME
    path.write_bytes(b'not a database at all' * 300)
    with pytest.raises(MapCorruptError, match=f'map database {path} is corrupt or unreadable: '
                                              'file is not a database'):
        KeyframeStore(path, DIM, create=True)
