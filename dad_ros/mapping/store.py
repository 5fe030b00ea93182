"""SQLite keyframe store: the durable source of truth of a map.

Records and descriptors live in one SQLite database in WAL mode. Metadata (stamp, session,
pose, frame id) and descriptors sit in two tables so that scanning metadata never touches the
large descriptor blobs; named per-keyframe attachments (opaque bytes, such as the local
features geometric verification needs) sit in a third, written in the same transaction as
their keyframe. Every ``add`` is one committed transaction: with ``synchronous=FULL`` the WAL
is fsynced before ``add`` returns (survives power loss); ``NORMAL`` in WAL mode skips that
fsync, which still survives a killed process (the data is in the OS page cache) but may lose
the last commits on a power cut or kernel crash.

Schema versions: 1 had no attachments table; 2 adds it. A writable open upgrades a version-1
database in one transaction (nothing existing is rewritten); a read-only open reads it as is
and reports no attachments.
"""

from __future__ import annotations

import sqlite3
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dad_ros.mapping.errors import MapCorruptError, MapError

DB_NAME = 'keyframes.sqlite'
SCHEMA_VERSION = 2
SQLITE_MAGIC = b'SQLite format 3\x00'
SYNC_MODES = ('full', 'normal')
# PRAGMA synchronous reads back as a number.
_SYNC_LEVELS = {0: 'off', 1: 'normal', 2: 'full', 3: 'extra'}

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

# Version 2: attachments. ``data`` is the last column so reading size and checksum (info,
# has_attachment) never follows the blob's overflow pages; the (name, size) index answers
# ``map info`` and the name list without touching the table at all.
_ATTACHMENTS_SCHEMA = """
CREATE TABLE IF NOT EXISTS attachments (
    keyframe INTEGER NOT NULL,
    name TEXT NOT NULL,
    size INTEGER NOT NULL,
    crc32 INTEGER NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (keyframe, name)
);
CREATE INDEX IF NOT EXISTS attachments_by_name ON attachments (name, size);
"""

#: Statements that bring a database of schema version N to N + 1 (run in one transaction).
MIGRATIONS: dict[int, str] = {1: _ATTACHMENTS_SCHEMA}

_META_COLUMNS = 'id, stamp, session, frame_id, px, py, pz, qx, qy, qz, qw'


@dataclass(frozen=True)
class Row:
    """One keyframe's metadata as stored; ``pose`` is 7 floats (xyz, quaternion xyzw) or None."""

    id: int
    stamp: float
    session: int
    frame_id: str
    pose: tuple[float, ...] | None


@dataclass(frozen=True)
class NewKeyframe:
    """One keyframe to insert: a unit descriptor, its metadata and its named blobs."""

    vec: npt.NDArray[np.float32]
    stamp: float
    session: int
    frame_id: str
    pose: tuple[float, ...] | None
    attachments: Mapping[str, bytes]


@dataclass(frozen=True)
class AttachmentUsage:
    """How many keyframes hold an attachment of one name, and their bytes in total."""

    keyframes: int
    bytes: int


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
        self.schema = SCHEMA_VERSION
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

    def _execute_script(self, script: str) -> None:
        for statement in script.strip().split(';'):
            if statement.strip():
                self._db.execute(statement)

    def _create(self) -> None:
        with self._transaction():
            self._execute_script(_SCHEMA)
            self._execute_script(_ATTACHMENTS_SCHEMA)
            for key, value in (('schema', str(SCHEMA_VERSION)), ('dim', str(self.dim)),
                               ('created', repr(time.time()))):
                self._db.execute('INSERT OR IGNORE INTO meta VALUES (?, ?)', (key, value))

    def _check_meta(self) -> None:
        try:
            meta = dict(self._db.execute('SELECT key, value FROM meta').fetchall())
        except sqlite3.OperationalError as err:
            msg = f'map database {self.path} lacks the dad_ros tables ({err})'
            raise MapCorruptError(msg) from None
        known = [str(v) for v in range(1, SCHEMA_VERSION + 1)]
        if meta.get('schema') not in known:
            msg = (f'map database {self.path} has schema {meta.get("schema")!r}; this dad_ros '
                   f'reads schemas 1 to {SCHEMA_VERSION}')
            raise MapCorruptError(msg)
        if meta.get('dim') != str(self.dim):
            msg = (f'map database {self.path} holds {meta.get("dim")}-d descriptors but its '
                   f'manifest says {self.dim}-d')
            raise MapCorruptError(msg)
        self.schema = int(meta['schema'])
        if self.schema < SCHEMA_VERSION and not self.readonly:
            self._migrate()

    def _migrate(self) -> None:
        """Upgrade an older database in ONE transaction: on any failure nothing changes.

        Each step only adds tables and indexes; existing rows are never rewritten.
        """
        start = self.schema
        try:
            with self._transaction():
                for version in range(start, SCHEMA_VERSION):
                    self._execute_script(MIGRATIONS[version])
                self._db.execute("UPDATE meta SET value = ? WHERE key = 'schema'",
                                 (str(SCHEMA_VERSION),))
        except sqlite3.DatabaseError as err:
            msg = (f'cannot upgrade map database {self.path} from schema {start} to '
                   f'{SCHEMA_VERSION} (nothing was changed): {err}')
            raise MapCorruptError(msg) from None
        self.schema = SCHEMA_VERSION

    @property
    def has_attachments_table(self) -> bool:
        """False for a version-1 database opened read-only (it cannot be upgraded)."""
        return self.schema >= 2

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
        return _rowid(cur)

    def insert(self, items: Iterable[NewKeyframe]) -> list[int]:
        """Insert keyframes with their attachments in ONE transaction (all or none).

        The ids are valid, and every row durable, once this returns.
        """
        ids: list[int] = []
        try:
            with self._transaction():
                for item in items:
                    pose = item.pose if item.pose else (None,) * 7
                    cur = self._db.execute(
                        'INSERT INTO keyframes (stamp, session, frame_id, px, py, pz, qx, qy, '
                        'qz, qw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                        (item.stamp, item.session, item.frame_id, *pose))
                    key = _rowid(cur)
                    self._db.execute('INSERT INTO descriptors (id, vec) VALUES (?, ?)',
                                     (key, item.vec.astype('<f4', copy=False).tobytes()))
                    for name, data in item.attachments.items():
                        self._db.execute(
                            'INSERT INTO attachments (keyframe, name, size, crc32, data) '
                            'VALUES (?, ?, ?, ?, ?)', (key, name, len(data), zlib.crc32(data),
                                                       data))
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
                    self._db.execute('DELETE FROM attachments')
                else:
                    gone = 0
                    for chunk in _chunks(list(ids), 500):
                        marks = ','.join('?' * len(chunk))
                        gone += self._db.execute(
                            f'DELETE FROM keyframes WHERE id IN ({marks})', chunk).rowcount
                        self._db.execute(f'DELETE FROM descriptors WHERE id IN ({marks})', chunk)
                        self._db.execute(
                            f'DELETE FROM attachments WHERE keyframe IN ({marks})', chunk)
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

    def durability(self) -> tuple[str, str]:
        """(journal mode, synchronous level) of this connection, as SQLite reports them.

        Read back rather than remembered, so a test (or a user) sees what is in force.
        """
        journal = str(self._query('PRAGMA journal_mode')[0][0]).lower()
        level = int(self._query('PRAGMA synchronous')[0][0])
        return journal, _SYNC_LEVELS.get(level, str(level))

    def count(self) -> int:
        """Count the keyframes."""
        return int(self._query('SELECT count(*) FROM keyframes')[0][0])

    def count_after(self, after: int) -> int:
        """Count the keyframes with an id above ``after``: a range of the rowid B-tree.

        What a sync's backlog is (ids above the upload mark); costs the range, not the map.
        """
        return int(self._query('SELECT count(*) FROM keyframes WHERE id > ?',
                               (int(after),))[0][0])

    def ids_after(self, after: int, limit: int | None = None) -> list[int]:
        """The keyframe ids above ``after``, ascending, at most ``limit`` (a sync's next batch)."""
        return [int(r[0]) for r in self._query(
            'SELECT id FROM keyframes WHERE id > ? ORDER BY id LIMIT ?',
            (int(after), -1 if limit is None else int(limit)))]

    def ids_through(self, mark: int, limit: int) -> list[int]:
        """The ``limit`` highest keyframe ids at or below ``mark``, descending (a resume check)."""
        return [int(r[0]) for r in self._query(
            'SELECT id FROM keyframes WHERE id <= ? ORDER BY id DESC LIMIT ?',
            (int(mark), int(limit)))]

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

    def vectors(self, ids: Sequence[int]) -> npt.NDArray[np.float32]:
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

    def _decode(self, key: int, blob: bytes) -> npt.NDArray[np.float32]:
        if len(blob) != 4 * self.dim:
            msg = (f'map database {self.path}: descriptor {key} has {len(blob)} bytes, '
                   f'expected {4 * self.dim}')
            raise MapCorruptError(msg)
        return np.frombuffer(blob, dtype='<f4')

    def iter_vectors(self, batch: int = 1024, after: int = 0) -> Iterator[tuple[
            npt.NDArray[np.int64], npt.NDArray[np.float32]]]:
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

    def attachment(self, key: int, name: str) -> bytes | None:
        """The blob ``name`` of keyframe ``key``, checked against its size and CRC-32.

        Returns None when the keyframe has no attachment of that name (always on a version-1
        database opened read-only).

        Raises:
            MapCorruptError: the row or its pages are damaged; the message names the keyframe.

        """
        if not self.has_attachments_table:
            return None
        where = f'map database {self.path}: attachment {name!r} of keyframe {key}'
        try:
            found = self._db.execute('SELECT size, crc32, data FROM attachments '
                                     'WHERE keyframe = ? AND name = ?',
                                     (int(key), name)).fetchall()
        except sqlite3.DatabaseError as err:
            msg = f'{where} is unreadable: {err}'
            raise MapCorruptError(msg) from None
        if not found:
            return None
        size, crc, data = found[0]
        problem = _blob_problem(size, crc, data)
        if problem:
            msg = f'{where} is corrupt: {problem}'
            raise MapCorruptError(msg)
        return bytes(data)

    def has_attachment(self, key: int, name: str) -> bool:
        """Tell whether keyframe ``key`` has an attachment ``name`` (reads no blob)."""
        if not self.has_attachments_table:
            return False
        return bool(self._query('SELECT 1 FROM attachments WHERE keyframe = ? AND name = ?',
                                (int(key), name)))

    def attachment_names(self, key: int | None = None) -> list[str]:
        """Sorted attachment names of one keyframe, or of the whole map when ``key`` is None."""
        if not self.has_attachments_table:
            return []
        if key is None:
            rows = self._query('SELECT DISTINCT name FROM attachments ORDER BY name')
        else:
            rows = self._query('SELECT name FROM attachments WHERE keyframe = ? ORDER BY name',
                               (int(key),))
        return [str(r[0]) for r in rows]

    def attachment_usage(self) -> dict[str, AttachmentUsage]:
        """Per name: keyframes holding it and their total bytes (from the index, no blobs)."""
        if not self.has_attachments_table:
            return {}
        rows = self._query('SELECT name, count(*), sum(size) FROM attachments GROUP BY name '
                           'ORDER BY name')
        return {str(n): AttachmentUsage(int(c), int(b)) for n, c, b in rows}

    def _attachment_problems(self) -> list[str]:
        """Attachments that point at no keyframe, and blobs whose size or CRC-32 is wrong."""
        if not self.has_attachments_table:
            return []
        problems = []
        orphans = self._query('SELECT count(*), min(a.keyframe) FROM attachments a '
                              'LEFT JOIN keyframes k ON k.id = a.keyframe WHERE k.id IS NULL')
        if orphans[0][0]:
            problems.append(f'{self.path}: {orphans[0][0]} attachments point at keyframes that '
                            f'do not exist (first: keyframe {orphans[0][1]})')
        bad: list[str] = []
        count = 0
        try:
            # One row at a time: a map's attachments can be far larger than memory.
            for key, name, size, crc, data in self._db.execute(
                    'SELECT keyframe, name, size, crc32, data FROM attachments'):
                problem = _blob_problem(size, crc, data)
                if problem:
                    count += 1
                    if len(bad) < 5:
                        bad.append(f'keyframe {key} {name!r}: {problem}')
        except sqlite3.DatabaseError as err:
            raise self.corrupt(err) from None
        if count:
            problems.append(f'{self.path}: {count} attachments are corrupt ({"; ".join(bad)})')
        return problems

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
        return problems + self._attachment_problems()


def _blob_problem(size: object, crc: object, data: object) -> str:
    """What is wrong with a stored attachment ('' when its size and CRC-32 match)."""
    if not isinstance(data, bytes):
        return f'the blob is stored as {type(data).__name__}, not bytes'
    if size != len(data):
        return f'{len(data)} bytes where {size} were written'
    if crc != zlib.crc32(data):
        return 'CRC-32 mismatch (the bytes changed on disk)'
    return ''


def _rowid(cur: sqlite3.Cursor) -> int:
    if cur.lastrowid is None:  # only for statements that insert nothing
        msg = 'SQLite reported no row id for an insert'
        raise MapError(msg)
    return int(cur.lastrowid)


def _chunks(items: list, size: int) -> Iterator[list]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def _pid() -> int:
    import os

    return os.getpid()
