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
from dad_ros.mapping.store import KeyframeStore, NewKeyframe, _blob_problem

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
