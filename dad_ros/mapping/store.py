"""SQLite keyframe store: the durable source of truth of a map.

Records and descriptors live in one SQLite database in WAL mode. Metadata (stamp, session,
pose, frame id) and descriptors sit in two tables so that scanning metadata never touches the
large descriptor blobs. Every ``add`` is one committed transaction: with ``synchronous=FULL``
the WAL is fsynced before ``add`` returns (survives power loss); ``NORMAL`` in WAL mode skips
that fsync, which still survives a killed process (the data is in the OS page cache) but may
lose the last commits on a power cut or kernel crash.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dad_ros.mapping.errors import MapCorruptError, MapError

DB_NAME = 'keyframes.sqlite'
SCHEMA_VERSION = 1
SQLITE_MAGIC = b'SQLite format 3\x00'
SYNC_MODES = ('full', 'normal')

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    opened REAL NOT NULL,
    pid INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS keyframes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp REAL NOT NULL,
    session INTEGER NOT NULL,
    frame_id TEXT NOT NULL DEFAULT '',
    px REAL, py REAL, pz REAL, qx REAL, qy REAL, qz REAL, qw REAL
);
CREATE TABLE IF NOT EXISTS descriptors (id INTEGER PRIMARY KEY, vec BLOB NOT NULL);
"""

_META_COLUMNS = 'id, stamp, session, frame_id, px, py, pz, qx, qy, qz, qw'


@dataclass(frozen=True)
class Row:
    """One keyframe's metadata as stored; ``pose`` is 7 floats (xyz, quaternion xyzw) or None."""

    id: int
    stamp: float
    session: int
    frame_id: str
    pose: tuple[float, ...] | None


def _row(values: Sequence) -> Row:
    pose = values[4:11]
    return Row(int(values[0]), float(values[1]), int(values[2]), str(values[3]),
               None if pose[0] is None else tuple(float(v) for v in pose))


def check_sqlite_file(path: Path) -> None:
    """Cheap structural check before SQLite touches a file: magic bytes and truncation.

    SQLite happily treats an empty or foreign file as an empty database and would write into
    it; this refuses such files first, so a damaged map is never overwritten.
    """
    try:
        size = path.stat().st_size
        with open(path, 'rb') as handle:
            header = handle.read(100)
    except OSError as err:
        msg = f'map database {path} is unreadable: {err}'
        raise MapCorruptError(msg) from None
    if len(header) < 100 or not header.startswith(SQLITE_MAGIC):
        msg = f'map database {path} is not an SQLite database (truncated or overwritten)'
        raise MapCorruptError(msg)
    page_size = int.from_bytes(header[16:18], 'big')
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], 'big')
    change = int.from_bytes(header[24:28], 'big')
    valid_for = int.from_bytes(header[92:96], 'big')
    if pages and change == valid_for and size < pages * page_size:
        msg = (f'map database {path} is truncated: {size} bytes on disk, the header says '
               f'{pages * page_size}')
        raise MapCorruptError(msg)


class KeyframeStore:
    """Thin typed wrapper over the SQLite database (callers serialise access with a lock)."""

    def __init__(self, path: Path, dim: int, *, readonly: bool = False,
                 synchronous: str = 'full', create: bool = False) -> None:
        if synchronous not in SYNC_MODES:
            msg = f'synchronous must be one of {SYNC_MODES}, not {synchronous!r}'
            raise MapError(msg)
        self.path = path
        self.dim = dim
        self.readonly = readonly
        if not create:
            check_sqlite_file(path)
        try:
            if readonly:
                uri = f'file:{path}?mode=ro'
                self._db = sqlite3.connect(uri, uri=True, isolation_level=None,
                                           check_same_thread=False)
            else:
                self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            self._db.execute('PRAGMA busy_timeout = 10000')
            if not readonly:
                mode = self._db.execute('PRAGMA journal_mode = WAL').fetchone()[0]
                if str(mode).lower() != 'wal':
                    msg = f'map database {path} cannot use WAL mode (got {mode})'
                    raise MapError(msg)
                self._db.execute(f'PRAGMA synchronous = {synchronous.upper()}')
            if create:
                self._create()
            self._check_meta()
        except sqlite3.DatabaseError as err:
            self._db.close()
            raise self.corrupt(err) from None

    def corrupt(self, err: Exception) -> MapCorruptError:
        """Build the error for any SQLite failure; it names the database file."""
        return MapCorruptError(f'map database {self.path} is corrupt or unreadable: {err}')

    @contextmanager
    def _transaction(self) -> Iterator[None]:
        """One write transaction: committed on success, rolled back on any exception."""
        self._db.execute('BEGIN IMMEDIATE')
        try:
            yield
            self._db.execute('COMMIT')
        except BaseException:
            self._db.execute('ROLLBACK')
            raise

    def _create(self) -> None:
        with self._transaction():
            for statement in _SCHEMA.strip().split(';'):
                if statement.strip():
                    self._db.execute(statement)
            for key, value in (('schema', str(SCHEMA_VERSION)), ('dim', str(self.dim)),
                               ('created', repr(time.time()))):
                self._db.execute('INSERT OR IGNORE INTO meta VALUES (?, ?)', (key, value))

    def _check_meta(self) -> None:
        try:
            meta = dict(self._db.execute('SELECT key, value FROM meta').fetchall())
        except sqlite3.OperationalError as err:
            msg = f'map database {self.path} lacks the dad_ros tables ({err})'
            raise MapCorruptError(msg) from None
        if meta.get('schema') != str(SCHEMA_VERSION):
            msg = (f'map database {self.path} has schema {meta.get("schema")!r}, '
                   f'expected {SCHEMA_VERSION}')
            raise MapCorruptError(msg)
        if meta.get('dim') != str(self.dim):
            msg = (f'map database {self.path} holds {meta.get("dim")}-d descriptors but its '
                   f'manifest says {self.dim}-d')
            raise MapCorruptError(msg)

    def close(self) -> None:
        """Close the connection; WAL content is checkpointed by SQLite when possible."""
        self._db.close()

    # -- writes ---------------------------------------------------------------------------

    def new_session(self) -> int:
        """Record a new session and return its id (ids only grow)."""
        try:
            cur = self._db.execute('INSERT INTO sessions (opened, pid) VALUES (?, ?)',
                                   (time.time(), _pid()))
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None
        return int(cur.lastrowid)

    def insert(self, items: Iterable[tuple[np.ndarray, float, int, str,
                                         tuple[float, ...] | None]]) -> list[int]:
        """Insert records in ONE transaction; the ids are valid once this returns."""
        ids: list[int] = []
        try:
            with self._transaction():
                for vec, stamp, session, frame_id, pose in items:
                    values = (stamp, session, frame_id, *(pose if pose else (None,) * 7))
                    cur = self._db.execute(
                        'INSERT INTO keyframes (stamp, session, frame_id, px, py, pz, qx, qy, '
                        'qz, qw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)', values)
                    key = int(cur.lastrowid)
                    self._db.execute('INSERT INTO descriptors (id, vec) VALUES (?, ?)',
                                     (key, vec.astype('<f4', copy=False).tobytes()))
                    ids.append(key)
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None
        return ids

    def delete(self, ids: Sequence[int] | None) -> int:
        """Delete the given ids (all when None) in one transaction; returns how many went."""
        try:
            with self._transaction():
                if ids is None:
                    gone = self._db.execute('DELETE FROM keyframes').rowcount
                    self._db.execute('DELETE FROM descriptors')
                else:
                    gone = 0
                    for chunk in _chunks(list(ids), 500):
                        marks = ','.join('?' * len(chunk))
                        gone += self._db.execute(
                            f'DELETE FROM keyframes WHERE id IN ({marks})', chunk).rowcount
                        self._db.execute(f'DELETE FROM descriptors WHERE id IN ({marks})', chunk)
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None
        return int(gone)

    def checkpoint(self, truncate: bool = False) -> None:
        """Copy WAL content into the main file when no reader blocks it (keeps the WAL small)."""
        if self.readonly:
            return
        try:
            mode = 'TRUNCATE' if truncate else 'PASSIVE'
            self._db.execute(f'PRAGMA wal_checkpoint({mode})')
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None

    # -- reads ----------------------------------------------------------------------------

    def _query(self, sql: str, params: Sequence = ()) -> list[tuple]:
        try:
            return self._db.execute(sql, params).fetchall()
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None

    def count(self) -> int:
        """Count the keyframes."""
        return int(self._query('SELECT count(*) FROM keyframes')[0][0])

    def next_id(self) -> int:
        """Return the id the next insert will get (AUTOINCREMENT never reuses ids)."""
        rows = self._query("SELECT seq FROM sqlite_sequence WHERE name = 'keyframes'")
        return int(rows[0][0]) + 1 if rows else 1

    def sessions(self) -> list[tuple[int, float]]:
        """All sessions as (id, opened wall time)."""
        return [(int(a), float(b)) for a, b in self._query('SELECT id, opened FROM sessions '
                                                           'ORDER BY id')]

    def rows(self) -> list[Row]:
        """Metadata of every keyframe in id order (no descriptors: they stay on disk)."""
        return [_row(r) for r in self._query(f'SELECT {_META_COLUMNS} FROM keyframes '
                                             'ORDER BY id')]

    def row(self, key: int) -> Row | None:
        """Metadata of one keyframe, or None."""
        found = self._query(f'SELECT {_META_COLUMNS} FROM keyframes WHERE id = ?', (int(key),))
        return _row(found[0]) if found else None

    def vectors(self, ids: Sequence[int]) -> np.ndarray:
        """Descriptors for ``ids`` in that order as float32 [len(ids), dim]."""
        out = np.empty((len(ids), self.dim), dtype=np.float32)
        position = {int(k): i for i, k in enumerate(ids)}
        seen = 0
        for chunk in _chunks(list(position), 500):
            marks = ','.join('?' * len(chunk))
            for key, blob in self._query(f'SELECT id, vec FROM descriptors WHERE id IN ({marks})',
                                         chunk):
                out[position[int(key)]] = self._decode(key, blob)
                seen += 1
        if seen != len(position):
            missing = sorted(set(position) - set(self._ids_with_vectors(list(position))))
            msg = f'map database {self.path} lacks descriptors for ids {missing[:10]}'
            raise MapCorruptError(msg)
        return out

    def _ids_with_vectors(self, ids: list[int]) -> list[int]:
        found: list[int] = []
        for chunk in _chunks(ids, 500):
            marks = ','.join('?' * len(chunk))
            found += [int(r[0]) for r in self._query(
                f'SELECT id FROM descriptors WHERE id IN ({marks})', chunk)]
        return found

    def _decode(self, key: int, blob: bytes) -> np.ndarray:
        if len(blob) != 4 * self.dim:
            msg = (f'map database {self.path}: descriptor {key} has {len(blob)} bytes, '
                   f'expected {4 * self.dim}')
            raise MapCorruptError(msg)
        return np.frombuffer(blob, dtype='<f4')

    def iter_vectors(self, batch: int = 1024, after: int = 0) -> Iterator[tuple[np.ndarray,
                                                                              np.ndarray]]:
        """Yield (ids [n], descriptors [n, dim]) in id order, a batch at a time."""
        last = after
        while True:
            found = self._query('SELECT id, vec FROM descriptors WHERE id > ? ORDER BY id '
                                'LIMIT ?', (last, batch))
            if not found:
                return
            ids = np.array([int(r[0]) for r in found], dtype=np.int64)
            vecs = np.stack([self._decode(k, b) for k, b in found]).astype(np.float32)
            last = int(ids[-1])
            yield ids, vecs

    def integrity_problems(self) -> list[str]:
        """Full SQLite integrity check plus the dad_ros invariants (slow: reads every page)."""
        problems = [f'{self.path}: {r[0]}' for r in self._query('PRAGMA integrity_check')
                    if r[0] != 'ok']
        if problems:
            return problems
        orphans = self._query('SELECT count(*) FROM keyframes k LEFT JOIN descriptors d '
                              'ON k.id = d.id WHERE d.id IS NULL')[0][0]
        if orphans:
            problems.append(f'{self.path}: {orphans} keyframes have no descriptor')
        extra = self._query('SELECT count(*) FROM descriptors d LEFT JOIN keyframes k '
                            'ON k.id = d.id WHERE k.id IS NULL')[0][0]
        if extra:
            problems.append(f'{self.path}: {extra} descriptors have no keyframe record')
        bad = self._query('SELECT count(*) FROM descriptors WHERE length(vec) != ?',
                          (4 * self.dim,))[0][0]
        if bad:
            problems.append(f'{self.path}: {bad} descriptors do not have {self.dim} floats')
        return problems


def _chunks(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def _pid() -> int:
    import os

    return os.getpid()
