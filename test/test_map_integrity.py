"""What `map verify` and the store's reads report when the database is inconsistent.

A tool or a disk can leave rows no `DescriptorMap` would write (a keyframe without its
descriptor, a descriptor of the wrong length, an attachment whose keyframe is gone); these
tests write such rows with plain SQLite and check the counts, ids and sizes each report names,
and that deletes and reads of more ids than one SQL statement takes (500) miss none.
"""

from __future__ import annotations

import sqlite3
import zlib
from pathlib import Path

import numpy as np
import pytest

from dad_ros.mapping import MapCorruptError
from dad_ros.mapping.store import SCHEMA_VERSION, KeyframeStore, NewKeyframe, _blob_problem

DIM = 8


def _vec(i: int) -> np.ndarray:
    v = np.random.default_rng(i).standard_normal(DIM).astype(np.float32)
    return v / np.linalg.norm(v)


def _store(tmp_path: Path, n: int, attachments: bool = False) -> tuple[KeyframeStore,
                                                                        list[int]]:
    store = KeyframeStore(tmp_path / 'k.sqlite', DIM, create=True)
    session = store.new_session()
    ids = store.insert(NewKeyframe(_vec(i), float(i), session, 'map', None,
                                   {'f': bytes([i % 256]) * 4} if attachments else {})
                       for i in range(n))
    return store, ids


def _sql(store: KeyframeStore, statement: str, params: tuple = ()) -> None:
    db = sqlite3.connect(store.path, isolation_level=None)
    try:
        db.execute(statement, params)
    finally:
        db.close()


def test_delete_and_read_more_ids_than_one_statement_takes(tmp_path) -> None:
    store, ids = _store(tmp_path, 1203, attachments=True)
    wanted = ids[::-1]  # out of id order, over three 500-id statements
    got = store.vectors(wanted)
    np.testing.assert_array_equal(got, np.stack([_vec(k - 1) for k in wanted]))
    assert store.delete(ids[:1201]) == 1201  # every chunk counts, not only the last
    assert store.count() == 2 and store.attachment_names() == ['f']
    assert store.integrity_problems() == []  # descriptors and attachments went with them
    assert store.delete(ids[:1201]) == 0
    assert store.delete(None) == 2 and store.count() == 0
    store.close()


def test_missing_descriptors_are_named_by_id(tmp_path) -> None:
    store, ids = _store(tmp_path, 30)
    gone = [ids[25], ids[3]] + ids[10:20]
    for key in gone:
        _sql(store, 'DELETE FROM descriptors WHERE id = ?', (key,))
    with pytest.raises(MapCorruptError) as err:
        store.vectors(ids)
    first = sorted(gone)[:10]
    assert str(err.value) == f'map database {store.path} lacks descriptors for ids {first}'
    assert store.vectors(ids[:3]).shape == (3, DIM)
    store.close()


def test_integrity_problems_count_each_broken_invariant(tmp_path) -> None:
    store, ids = _store(tmp_path, 10)
    assert store.integrity_problems() == []
    for key in ids[:2]:
        _sql(store, 'DELETE FROM descriptors WHERE id = ?', (key,))
    for key in (101, 102, 103):
        _sql(store, 'INSERT INTO descriptors (id, vec) VALUES (?, ?)',
             (key, _vec(key).tobytes()))
    _sql(store, 'UPDATE descriptors SET vec = ? WHERE id = ?', (b'\x00' * 12, ids[5]))
    path = store.path
    assert store.integrity_problems() == [
        f'{path}: 2 keyframes have no descriptor',
        f'{path}: 3 descriptors have no keyframe record',
        f'{path}: 1 descriptors do not have {DIM} floats',
    ]
    with pytest.raises(MapCorruptError, match=f'descriptor {ids[5]} has 12 bytes, expected '
                                              f'{4 * DIM}'):
        store.vectors([ids[5]])
    store.close()


def test_attachment_problems_count_every_row_and_list_five(tmp_path) -> None:
    store, ids = _store(tmp_path, 10, attachments=True)
    path = store.path
    for key in (77, 0):  # ids start at 1: keyframe 0 never exists
        _sql(store, "INSERT INTO attachments VALUES (?, 'f', 1, ?, x'00')",
             (key, zlib.crc32(b'\x00')))
    _sql(store, 'UPDATE attachments SET size = 9 WHERE keyframe IN (?, ?, ?)', tuple(ids[:3]))
    _sql(store, "UPDATE attachments SET data = x'ffffffff' WHERE keyframe IN (?, ?, ?)",
         tuple(ids[3:6]))
    _sql(store, "UPDATE attachments SET data = 'text' WHERE keyframe = ?", (ids[6],))
    problems = store.integrity_problems()
    assert len(problems) == 2
    assert problems[0] == (f'{path}: 2 attachments point at keyframes that do not exist '
                           '(first: keyframe 0)')
    listed = problems[1].split(' (', 1)[1].rstrip(')').split('; ')
    assert problems[1].startswith(f'{path}: 7 attachments are corrupt (')
    assert len(listed) == 5  # the count is of all 7, the list stops at 5
    assert f"keyframe {ids[0]} 'f': 4 bytes where 9 were written" in listed
    assert f"keyframe {ids[3]} 'f': CRC-32 mismatch (the bytes changed on disk)" in listed
    store.close()


def test_blob_problems_name_what_is_wrong() -> None:
    data = b'abcd'
    assert _blob_problem(4, zlib.crc32(data), data) == ''
    assert _blob_problem(4, zlib.crc32(data), 'abcd') == 'the blob is stored as str, not bytes'
    assert _blob_problem(5, zlib.crc32(data), data) == '4 bytes where 5 were written'
    assert _blob_problem(4, zlib.crc32(data) ^ 1, data) == (
        'CRC-32 mismatch (the bytes changed on disk)')


def test_missing_descriptors_are_found_in_every_500_id_statement(tmp_path) -> None:
    store, ids = _store(tmp_path, 1203)
    gone = [ids[3], ids[1100]]  # in the first and the last statement
    for key in gone:
        _sql(store, 'DELETE FROM descriptors WHERE id = ?', (key,))
    with pytest.raises(MapCorruptError, match=rf'lacks descriptors for ids \[{gone[0]}, '
                                              rf'{gone[1]}\]$'):
        store.vectors(ids)
    store.close()


class _FailingDb:
    """A connection whose statements matching `word` fail as a damaged file's would."""

    def __init__(self, db: sqlite3.Connection, word: str) -> None:
        self.db, self.word = db, word

    def execute(self, sql: str, params: tuple = ()) -> sqlite3.Cursor:
        if self.word in sql:
            raise sqlite3.DatabaseError('database disk image is malformed')
        return self.db.execute(sql, params)


@pytest.mark.parametrize('word', ['DELETE FROM keyframes', 'DELETE FROM descriptors'])
def test_sqlite_errors_while_deleting_name_the_file_and_the_cause(tmp_path, word) -> None:
    store, ids = _store(tmp_path, 5, attachments=True)
    real = store._db
    store._db = _FailingDb(real, word)  # type: ignore[assignment]
    for which in (ids[:2], None):
        with pytest.raises(MapCorruptError) as err:
            store.delete(which)
        assert str(err.value) == (f'map database {store.path} is corrupt or unreadable: '
                                  'database disk image is malformed')
    store._db = real
    assert store.count() == 5  # rolled back: nothing went
    store.close()


def test_sqlite_errors_while_checking_attachments_name_the_file(tmp_path) -> None:
    store, _ = _store(tmp_path, 3, attachments=True)
    real = store._db
    store._db = _FailingDb(real, 'crc32, data FROM attachments')  # type: ignore[assignment]
    with pytest.raises(MapCorruptError, match='disk image is malformed'):
        store.integrity_problems()
    store._db = real
    store.close()


def _closed_store(tmp_path: Path, n: int = 40) -> Path:
    store, _ = _store(tmp_path, n)
    store.checkpoint(truncate=True)  # every page in the main file, the WAL empty
    store.close()
    return store.path


def _pages(path: Path) -> tuple[int, int]:
    db = sqlite3.connect(path)
    try:
        return (db.execute('PRAGMA page_size').fetchone()[0],
                db.execute('PRAGMA page_count').fetchone()[0])
    finally:
        db.close()


def test_a_truncated_file_is_refused_with_both_sizes(tmp_path) -> None:
    from dad_ros.mapping.store import check_sqlite_file

    path = _closed_store(tmp_path)
    page_size, pages = _pages(path)  # SQLite's own figures, not the header parse under test
    check_sqlite_file(path)
    whole = path.read_bytes()
    path.write_bytes(whole[:-page_size])
    with pytest.raises(MapCorruptError) as err:
        check_sqlite_file(path)
    assert str(err.value) == (f'map database {path} is truncated: {len(whole) - page_size} '
                              f'bytes on disk, the header says {pages * page_size}')
    # a header whose page count is stale (version-valid-for differs) is not trusted
    stale = bytearray(whole[:-page_size])
    stale[92:96] = (int.from_bytes(stale[24:28], 'big') + 1).to_bytes(4, 'big')
    path.write_bytes(bytes(stale))
    check_sqlite_file(path)


def test_the_largest_page_size_is_read_from_its_header_code(tmp_path) -> None:
    from dad_ros.mapping.store import check_sqlite_file

    path = tmp_path / 'big.sqlite'
    db = sqlite3.connect(path)
    db.execute('PRAGMA page_size = 65536')  # stored as 1 in the header
    db.execute('CREATE TABLE t (x BLOB)')
    db.execute('INSERT INTO t VALUES (?)', (b'\x01' * 200000,))
    db.commit()
    db.close()
    page_size, pages = _pages(path)
    assert page_size == 65536 and path.read_bytes()[16:18] == b'\x00\x01'
    whole = path.read_bytes()
    path.write_bytes(whole[:-1000])
    with pytest.raises(MapCorruptError, match=f'the header says {pages * 65536}$'):
        check_sqlite_file(path)


def test_foreign_short_and_unreadable_files_are_refused(tmp_path) -> None:
    from dad_ros.mapping.store import check_sqlite_file

    path = tmp_path / 'x.sqlite'
    for content in (b'SQLite format 3\x00' + b'\x00' * 50, b'not a database' * 10):
        path.write_bytes(content)
        with pytest.raises(MapCorruptError) as err:
            check_sqlite_file(path)
        assert str(err.value) == (f'map database {path} is not an SQLite database (truncated '
                                  'or overwritten)')
    with pytest.raises(MapCorruptError, match=f'map database {tmp_path} is unreadable: .+'):
        check_sqlite_file(tmp_path)  # a directory


def test_a_store_refuses_another_dim_and_a_database_without_its_tables(tmp_path) -> None:
    path = _closed_store(tmp_path)
    with pytest.raises(MapCorruptError) as err:
        KeyframeStore(path, 16)
    assert str(err.value) == (f'map database {path} holds {DIM}-d descriptors but its '
                              'manifest says 16-d')
    other = tmp_path / 'other.sqlite'
    db = sqlite3.connect(other)
    db.execute('CREATE TABLE t (x)')
    db.commit()
    db.close()
    with pytest.raises(MapCorruptError) as err:
        KeyframeStore(other, DIM)
    assert str(err.value) == (f'map database {other} lacks the dad_ros tables (no such '
                              'table: meta)')


def test_checkpoint_is_passive_unless_asked_to_truncate(tmp_path) -> None:
    store, _ = _store(tmp_path, 30)
    wal = Path(f'{store.path}-wal')
    assert wal.stat().st_size > 0
    store.checkpoint()
    assert wal.stat().st_size > 0  # copied into the main file, the WAL kept for reuse
    store.checkpoint(truncate=True)
    assert wal.stat().st_size == 0
    store.close()


def test_iter_vectors_walks_every_row_in_id_order_a_batch_at_a_time(tmp_path) -> None:
    store, ids = _store(tmp_path, 2100)
    batches = list(store.iter_vectors())
    assert [len(b[0]) for b in batches] == [1024, 1024, 52]
    got_ids = np.concatenate([b[0] for b in batches])
    assert got_ids.dtype == np.int64 and got_ids.tolist() == ids
    vecs = np.concatenate([b[1] for b in batches])
    assert vecs.dtype == np.float32
    np.testing.assert_array_equal(vecs[[0, 1500, 2099]], np.stack([_vec(0), _vec(1500),
                                                                   _vec(2099)]))
    tail = list(store.iter_vectors(batch=7, after=ids[-10]))
    assert [b[0].tolist() for b in tail] == [ids[-9:-2], ids[-2:]]
    store.close()


def test_header_fields_of_16_m_or_more_are_read_with_their_top_byte(tmp_path) -> None:
    """The page count, change counter and version-valid-for are 4-byte big-endian fields: a
    value of 2**24 or more (a non-zero top byte) is not read as its low three bytes."""
    from dad_ros.mapping.store import check_sqlite_file

    path = _closed_store(tmp_path)
    page_size, pages = _pages(path)
    whole = path.read_bytes()
    assert whole[24] == whole[28] == whole[92] == 0  # small map: every top byte is zero
    # 2**24 more pages than the file holds
    big = bytearray(whole)
    big[28:32] = (pages + 2**24).to_bytes(4, 'big')
    path.write_bytes(bytes(big))
    with pytest.raises(MapCorruptError) as err:
        check_sqlite_file(path)
    assert str(err.value) == (f'map database {path} is truncated: {len(whole)} bytes on disk, '
                              f'the header says {(pages + 2**24) * page_size}')
    # a change counter equal to version-valid-for above 2**24: the page count is trusted
    cut = bytearray(whole[:-page_size])
    trusted = bytearray(cut)
    counter = (int.from_bytes(cut[24:28], 'big') + 2**24).to_bytes(4, 'big')
    trusted[24:28] = trusted[92:96] = counter
    path.write_bytes(bytes(trusted))
    with pytest.raises(MapCorruptError, match=f'the header says {pages * page_size}$'):
        check_sqlite_file(path)
    # counters that differ only in their top byte: the page count is stale, not trusted
    for at in (24, 92):
        stale = bytearray(cut)
        stale[at] = 1
        path.write_bytes(bytes(stale))
        check_sqlite_file(path)


def test_a_schema_below_one_is_refused(tmp_path) -> None:
    """Schemas start at 1: a meta row saying 0 is not a map this dad_ros wrote."""
    path = _closed_store(tmp_path)
    db = sqlite3.connect(path, isolation_level=None)
    db.execute("UPDATE meta SET value = '0' WHERE key = 'schema'")
    db.close()
    for readonly in (False, True):
        with pytest.raises(MapCorruptError) as err:
            KeyframeStore(path, DIM, readonly=readonly)
        assert str(err.value) == (f"map database {path} has schema '0'; this dad_ros reads "
                                  f'schemas 1 to {SCHEMA_VERSION}')


def test_sqlite_errors_while_checkpointing_name_the_file_and_the_cause(tmp_path) -> None:
    store, _ = _store(tmp_path, 3)
    real = store._db
    store._db = _FailingDb(real, 'wal_checkpoint')  # type: ignore[assignment]
    for truncate in (False, True):
        with pytest.raises(MapCorruptError) as err:
            store.checkpoint(truncate=truncate)
        assert str(err.value) == (f'map database {store.path} is corrupt or unreadable: '
                                  'database disk image is malformed')
    store._db = real
    store.close()


def test_iter_vectors_names_the_keyframe_of_a_short_descriptor(tmp_path) -> None:
    store, ids = _store(tmp_path, 10)
    _sql(store, 'UPDATE descriptors SET vec = ? WHERE id = ?', (b'\x00' * 4, ids[6]))
    with pytest.raises(MapCorruptError) as err:
        list(store.iter_vectors(batch=4))
    assert str(err.value) == (f'map database {store.path}: descriptor {ids[6]} has 4 bytes, '
                              f'expected {4 * DIM}')
    store.close()


def test_opening_a_current_map_for_writing_does_not_wait_for_another_writer(tmp_path) -> None:
    """Only an older schema is migrated (a write transaction): a current map opens for
    writing at once while another connection (the node) holds the write lock, instead of
    waiting out the 10 s busy timeout and failing."""
    path = _closed_store(tmp_path)
    other = sqlite3.connect(path, isolation_level=None)
    try:
        other.execute('BEGIN IMMEDIATE')
        store = KeyframeStore(path, DIM)
        assert store.count() == 40 and store.schema == SCHEMA_VERSION
        store.close()
        other.execute('ROLLBACK')
    finally:
        other.close()
