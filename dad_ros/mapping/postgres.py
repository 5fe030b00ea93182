"""PostgresMap: the fleet map on PostgreSQL + pgvector, shared by several robots.

Every keyframe row carries its robot, its session (a server-wide id) and, when it came from a
robot's embedded map, the id it has there (``UNIQUE(robot, local_id)`` makes uploads
idempotent). Ids come from the server at insert, so several writers never race for one.

Search is two-stage, like the embedded map's approximate index: an HNSW scan over a fleet-wide
PCA code (at most 128-d) gives a shortlist, re-ranked exactly on the full descriptors in SQL.
pgvector 0.6.2 filters *after* its HNSW scan, so a selective filter can return a short
shortlist; a short one is detected and replaced by an exact scan of the filtered rows' codes,
re-ranked exactly. A filter therefore never hides a match. A robot holding a small share of a
large map gets its own partial HNSW graph, so a filter to that robot walks a graph too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.mapping.errors import MapCorruptError, MapError, MapMismatchError
from dad_ros.mapping.index import row_dots
from dad_ros.mapping.manifest import (
    Fingerprint,
    Manifest,
    fingerprint_text,
    normalize_fingerprint,
)
from dad_ros.mapping.records import (
    MapStats,
    Match,
    PoseInput,
    Record,
    attachment_values,
    descriptor_rows,
    make_pose,
    one_row,
    pose_values,
    query_vector,
    stamp_value,
)
from dad_ros.mapping.schema import (
    CODE_DIM,
    INDEX_SQL,
    PROJECTION_LOCK,
    ROBOT_INDEX_PREFIX,
    ROBOT_INDEX_SQL,
    as_vector,
    migrate,
    register_vector,
)
from dad_ros.mapping.tools import export_npz, import_npz
from dad_ros.util.jsontypes import JsonDict

if TYPE_CHECKING:
    import psycopg
    from psycopg.rows import TupleRow

    from dad_ros.data.frame import Pose

__all__ = ['CODE_DIM', 'FleetKeyframe', 'PostgresMap', 'grant_robot', 'robot_index_name']

#: Shortlist re-ranked exactly per query (at least; grows with k and the filters). At 100k x
#: 8448-d (bench/fleet.py, two runs, 2 loaded cores) re-ranking 30 with ef_search 300 took
#: 2.7-4.7 ms p50 against 11.9-12.4 ms for 100 with ef_search 1000, at 98-99 % top-1
#: agreement against 98-99.5 %: the graph walk, not the re-rank, was most of the time
#: (EXPLAIN ANALYZE at 20k: 7.8 of 9.6 ms).
RERANK = 30
#: hnsw.ef_search per shortlisted row: a wider graph search than the shortlist finds the
#: true neighbours on route-like (chained) descriptors, where greedy descent gets stuck
#: (10k x 8448-d: top-1 agreement 99 % at 4x, 100 % at 10x, +2 ms a query).
EF_FACTOR = 10
#: Shortlist of a robot- or session-filtered query (the 12.5 % filter at 100k: 100 % top-1
#: agreement re-ranking 100 to 300; 96.5 % at 60k re-ranking 100 through the graph's window).
FILTERED_RERANK = 150
#: Below this many keyframes the codes are scanned exactly instead of walking the HNSW graph:
#: at 10k x 8448-d the graph (ef_search 1000) agreed with exact top-1 on 98.5 % of queries, the
#: code scan on 100 %, 2.5 ms slower (the embedded map is exact below 10k for the same reason).
EXACT_CODES_BELOW = 50_000
#: A robot gets its own partial HNSW graph from this many keyframes: fewer are scanned
#: exactly in a few ms (EXPLAIN ANALYZE at 20k: 7.9 ms for 2500 rows), while at 100k the
#: exact scan of a 12.5 % robot's 12.5k rows took 15-28 ms p50, its own graph 6-9 ms (four
#: runs of bench/fleet.py; the graph's share is mostly the re-rank, so about constant).
ROBOT_INDEX_MIN_ROWS = 5000
#: ... when it holds at most this share of the map: a robot holding most of it keeps most of
#: the fleet graph's window through its filter, which the half-window check trusts (the
#: check needs half; 0.6 leaves a margin).
ROBOT_INDEX_MAX_SHARE = 0.6
#: Several robots are merged from their own graphs only while those hold less than this share
#: of a large map: above it the fleet graph's window keeps half its rows through the filter.
MERGE_BELOW_SHARE = 0.5
#: maintenance_work_mem per row of a 128-d code graph (m 16) while pgvector 0.6.2 builds it in
#: memory: its NOTICE said the graph outgrew 64 MB after 52,700 of 100k rows (1273 B a row)
#: and 16 MB after 13,669 of 20k (1227 B; 0, 1 or 2 workers alike). See docs/map.md.
GRAPH_BYTES_PER_ROW = 1300
#: ... plus this much whatever the size (a 900-row graph outgrew 1.46 MB after 852 rows, 1716
#: B a row: the build's first blocks).
GRAPH_MEMORY_BASE = 1 << 20
#: Headroom over that estimate (the allocator's share varies with the graph's levels).
GRAPH_MEMORY_MARGIN = 1.25
#: A build never asks for more than this share of the machine's RAM (shared_buffers, the
#: re-rank's descriptor reads and other backends need the rest; a parallel build keeps its
#: graph in shared memory, /dev/shm on Linux) ...
GRAPH_MEMORY_SHARE = 0.25
#: ... nor more than this (8 GB: about 5M rows in memory; larger maps build on disk).
GRAPH_MEMORY_MAX = 8 << 30
#: max_parallel_maintenance_workers of a graph build (PostgreSQL's default, set explicitly):
#: the 100k fleet graph on 2 loaded cores took 55.0 s serial, 46-55 s with 1 worker (three
#: builds), 42.7 s with 2 (a loaded machine gives more processes more of its cores); at load 3,
#: 26.6, 26.6 and 26.2 s: no different.
GRAPH_BUILD_WORKERS = 2
#: pgvector's largest hnsw.ef_search.
MAX_EF_SEARCH = 1000
DEFAULT_TEAM = 'default'
#: Up to this many rows are coded with the single-threaded kernel (see Projection.codes).
FEW_ROWS = 8

_COLUMNS = 'k.id, k.stamp, k.session, k.pose, k.frame_id, k.robot'


@dataclass(frozen=True)
class FleetKeyframe:
    """One row to insert: what the map stores, plus where it came from (sync)."""

    descriptor: NDArray[np.float32]
    stamp: float
    session: int
    pose: tuple[float, ...] | None = None
    frame_id: str = ''
    attachments: Mapping[str, bytes] | None = None
    local_id: int | None = None


class _StaleProjectionError(Exception):
    """A refit committed while an insert waited for the projection lock (rolls it back)."""


@dataclass(frozen=True)
class _Branch:
    """One part of a merged robot-filtered shortlist (merged_sql).

    ``own``: one robot's partial graph; ``exact``: the robots' codes scanned exactly (an
    ordering no index provides).
    """

    kind: str
    robots: tuple[str, ...]


@dataclass(frozen=True)
class _GraphWalk:
    """A robot filter served by the robots' own graphs: who has one, who not, the rest of it."""

    robots: tuple[str, ...]
    filters: str
    params: list[object]
    rest: tuple[str, ...] = ()


@dataclass
class Projection:
    """The fleet code ``components @ (x - mean)`` (version-stamped).

    Codes are not renormalised and the fitted projection is not centred (mean 0): the code's
    inner product then approximates the descriptors' own, which the shortlist ranks by.
    """

    version: int
    mean: NDArray[np.float32]
    components: NDArray[np.float32]

    def codes(self, vecs: NDArray[np.float32]) -> NDArray[np.float32]:
        """Codes [n, code_dim] of unit descriptors [n, dim].

        A few rows (a query, a node's add) go through faiss' single-threaded SIMD kernel, not
        BLAS: on the loaded 2 cores a BLAS product of one 8448-d row with the 128 x 8448
        projection cost about 5 ms in thread hand-offs (a profiled add), the kernel well
        under 1 ms. Bulk loads keep BLAS.
        """
        if len(vecs) <= FEW_ROWS:
            return np.stack([row_dots(self.components, v - self.mean) for v in vecs]
                            ).reshape(len(vecs), -1).astype(np.float32)
        return ((vecs - self.mean) @ self.components.T).astype(np.float32)


def random_projection(dim: int, code_dim: int, seed: int = 0) -> NDArray[np.float32]:
    """A seeded orthonormal projection: the code before the fleet PCA is fitted.

    Descriptors narrower than the code are copied and zero-padded (the schema fixes the width).
    """
    if code_dim >= dim:
        return np.eye(code_dim, dim, dtype=np.float32)
    gauss = np.random.default_rng(seed).standard_normal((dim, code_dim))
    basis, _ = np.linalg.qr(gauss)
    return basis.T.astype(np.float32)


def top_components(vecs: NDArray[np.float32], count: int, seed: int = 0) -> NDArray[np.float32]:
    """The ``count`` leading right singular vectors of ``vecs`` [n, dim], as rows.

    A randomised range finder with two power iterations: a full SVD of 20 000 x 8448 costs
    minutes on two cores, this seconds, and the code only needs the leading subspace.
    """
    rank = min(count, *vecs.shape)
    if rank == min(vecs.shape):
        return np.linalg.svd(vecs, full_matrices=False)[2][:rank].astype(np.float32)
    rng = np.random.default_rng(seed)
    x = vecs.astype(np.float32)
    basis = np.linalg.qr(x.T @ rng.standard_normal((x.shape[0], rank + 16)).astype(np.float32))[0]
    for _ in range(2):
        basis = np.linalg.qr(x.T @ (x @ basis))[0]
    _, _, vt = np.linalg.svd(x @ basis, full_matrices=False)
    return (vt[:rank] @ basis.T).astype(np.float32)


def connect(uri: str) -> psycopg.Connection[TupleRow]:
    """Open a connection, turning libpq's multi-line failures into one actionable line."""
    try:
        import psycopg
    except ImportError:
        msg = "a postgresql:// map needs psycopg: pip install 'dad_ros[fleet]'"
        raise MapError(msg) from None
    try:
        conn = psycopg.connect(uri, autocommit=True)
    except psycopg.ProgrammingError as err:
        msg = f'invalid fleet map URI {uri!r}: {str(err).splitlines()[0]}'
        raise MapError(msg) from None
    except psycopg.OperationalError as err:
        first = str(err).strip().splitlines()[-1] if str(err).strip() else 'no reason given'
        msg = (f'cannot reach the fleet map {uri}: {first} (is the server running? '
               'dad_ros map server start DIR)')
        raise MapError(msg) from None
    return conn


class PostgresMap:
    """A fleet map; the ``MapBackend`` the node uses when ``map_path`` is a postgresql:// URI.

    Thread-safe in the way the node needs: one connection, used by one thread at a time
    (psycopg serialises calls on a connection).
    """

    def __init__(self, conn: psycopg.Connection[TupleRow], uri: str, manifest: Manifest,
                 projection: Projection, robot: str, readonly: bool) -> None:
        self._conn = conn
        self._uri = uri
        self.manifest = manifest
        self._projection = projection
        self._robot = robot
        self.readonly = readonly
        self.session = -1
        self._closed = False
        #: Maps smaller than this (planner estimate) scan codes exactly, skipping the graph.
        self.exact_codes_below = EXACT_CODES_BELOW
        #: Rows re-ranked exactly per query (at least), and hnsw.ef_search per re-ranked row.
        self.rerank = RERANK
        self.ef_factor = EF_FACTOR
        #: Rows re-ranked when a filter forced the exact code scan (its code ranking is less
        #: sure: the filtered rows' best is often a poorer match than the fleet's).
        self.filtered_rerank = FILTERED_RERANK
        #: Robots with at least this many keyframes get a partial graph (build_robot_indexes).
        self.robot_index_min_rows = ROBOT_INDEX_MIN_ROWS
        #: A filter to several robots walks each one's own graph and merges (see _merged).
        self.merge_robot_graphs = True
        self._large = False  # the last search's map was past exact_codes_below (_graphs)
        self._graphed_share = 0.0  # and the share of its rows in the named robots' graphs

    # -- opening --------------------------------------------------------------------------

    @classmethod
    def open(cls, uri: str, dim: int | None = None, fingerprint: Fingerprint = None, *,
             preprocessing: Mapping[str, object] | None = None, readonly: bool = False,
             robot: str | None = None, session: bool = True) -> PostgresMap:
        """Connect, migrate the schema, check the model and (writable) start a session.

        Raises:
            MapError: the server is unreachable or the URI is wrong (one line each).
            MapMismatchError: the fleet map holds another model's descriptors.

        """
        conn = connect(uri)
        try:
            if _has_vector(conn):
                register_vector(conn)
            if not readonly:
                migrate(conn, uri)
                register_vector(conn)
            manifest = _manifest(conn, uri, dim, fingerprint, preprocessing, readonly)
            made = cls(conn, uri, manifest, _projection(conn), _robot(conn, robot, readonly),
                       readonly)
            if not readonly and session:
                made.session = made.new_session()
        except BaseException:
            conn.close()
            raise
        return made

    def new_session(self, local_session: int | None = None) -> int:
        """A server-wide session id for this robot (the local one's, when it was synced).

        Without `local_session` on a writable open, keyframes added next carry the new id (the
        node's `~/new_session`); `open` starts the first one this way.
        """
        with _refused(f'fleet map {self._uri} refused a session of robot {self._robot!r}'), \
                self._conn.transaction():
            if local_session is not None:
                row = self._conn.execute(
                    'SELECT id FROM sessions WHERE robot = %s AND local_session = %s',
                    (self._robot, local_session)).fetchone()
                if row is not None:
                    return int(row[0])
            row = self._conn.execute(
                'INSERT INTO sessions (robot, local_session) VALUES (%s, %s) RETURNING id',
                (self._robot, local_session)).fetchone()
        assert row is not None
        if local_session is None and self.session >= 0:  # a new run of this open: its keyframes
            self.session = int(row[0])
        return int(row[0])

    # -- properties -----------------------------------------------------------------------

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self.manifest.dim

    @property
    def robot(self) -> str:
        """The robot this open writes as."""
        return self._robot

    @property
    def fingerprint(self) -> JsonDict | None:
        """The fleet's model fingerprint."""
        return self.manifest.fingerprint

    @property
    def location(self) -> str:
        """The URI."""
        return self._uri

    @property
    def path(self) -> str:
        """The URI (where the embedded map has its directory)."""
        return self._uri

    def _check_open(self) -> None:
        if self._closed:
            msg = f'fleet map {self._uri} is closed'
            raise MapError(msg)

    def __len__(self) -> int:
        self._check_open()
        row = self._conn.execute('SELECT count(*) FROM keyframes').fetchone()
        return int(row[0]) if row else 0

    def __contains__(self, key: object) -> bool:
        if not isinstance(key, int):
            return False
        return self._conn.execute('SELECT 1 FROM keyframes WHERE id = %s',
                                  (key,)).fetchone() is not None

    def __enter__(self) -> PostgresMap:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection (safe to call twice)."""
        if not self._closed:
            self._closed = True
            self._conn.close()

    def save(self) -> None:
        """Nothing to flush: every add is committed, the index lives in the server."""

    def next_id(self) -> int | None:
        """Unknown before the insert: the server assigns ids (several writers)."""
        return None

    # -- writing --------------------------------------------------------------------------

    def _writable(self, adding: bool = False) -> None:
        self._check_open()
        if self.readonly:
            msg = f'fleet map {self._uri} is open read-only'
            raise MapError(msg)
        if adding and self.session < 0:
            msg = f'fleet map {self._uri} was opened without a session; it cannot take keyframes'
            raise MapError(msg)

    def add(self, descriptor: ArrayLike, stamp: float, pose: PoseInput = None,
            frame_id: str = '', *, attachments: Mapping[str, bytes] | None = None) -> int:
        """Store one keyframe and its attachments in one transaction; the server's id."""
        return self.add_many(one_row(descriptor, self.dim, self._uri), [stamp], [pose],
                             [frame_id], attachments=[attachments])[0]

    def add_many(self, descriptors: ArrayLike, stamps: Sequence[float] | NDArray[np.float64],
                 poses: Sequence[PoseInput] | None = None,
                 frame_ids: Sequence[str] | None = None, *,
                 attachments: Sequence[Mapping[str, bytes] | None] | None = None) -> list[int]:
        """Store several keyframes in one transaction (all or none); their server ids."""
        vecs = descriptor_rows(descriptors, self.dim, self._uri)
        count = len(vecs)
        poses = list(poses) if poses is not None else [None] * count
        frames = list(frame_ids) if frame_ids is not None else [''] * count
        blobs = list(attachments) if attachments is not None else [None] * count
        if not len(stamps) == len(poses) == len(frames) == len(blobs) == count:
            msg = ('descriptors, stamps, poses, frame ids and attachments must have the same '
                   'length')
            raise MapError(msg)
        self._writable(adding=True)
        items = [FleetKeyframe(vecs[i], stamp_value(stamps[i]), self.session,
                               pose_values(poses[i]), str(frames[i]),
                               attachment_values(blobs[i])) for i in range(count)]
        ids = self.insert(items)
        return [int(k) for k in ids if k is not None]

    def insert(self, items: Sequence[FleetKeyframe]) -> list[int | None]:
        """Insert rows in one transaction; a (robot, local_id) already there gives None.

        The projection lock is taken shared, so a refit (exclusive) never interleaves with
        codes computed from the old projection.
        """
        self._writable()
        with _refused(f'fleet map {self._uri} refused keyframes of robot {self._robot!r}'):
            return self._insert(items)

    def _insert(self, items: Sequence[FleetKeyframe]) -> list[int | None]:
        """_insert_once, again with the fresh projection when a refit committed meanwhile."""
        for _ in range(3):
            try:
                return self._insert_once(items)
            except _StaleProjectionError:
                self._projection = _projection(self._conn)
        msg = f'fleet map {self._uri}: the projection kept changing during an add; retry'
        raise MapError(msg)

    def _insert_once(self, items: Sequence[FleetKeyframe]) -> list[int | None]:
        """One statement per keyframe: its row and its attachments (a data-modifying CTE).

        Round trips are what a loaded machine makes slow (each one a wake-up of the client
        and of the backend), so the lock and the projection check share one, and a keyframe
        with its attachments takes one more; COMMIT is the transaction's one WAL flush.
        The version the lock's statement reads can be stale (its snapshot predates the wait
        for a refit's lock), so the first row's statement, planned after the lock, reads it
        again; a mismatch rolls the transaction back (_insert codes the rows anew).
        """
        ids: list[int | None] = []
        with self._conn.transaction():
            row = self._conn.execute(
                'SELECT projection_version FROM maps, pg_advisory_xact_lock_shared(%s)',
                (PROJECTION_LOCK,)).fetchone()
            if row is not None and int(row[0]) != self._projection.version:
                self._projection = _projection(self._conn)
            vecs = np.stack([item.descriptor for item in items]).astype(np.float32)
            codes = self._projection.codes(vecs)
            with self._conn.cursor() as cur:
                for item, vec, code in zip(items, vecs, codes, strict=True):
                    names = list(item.attachments or {})
                    blobs = [(item.attachments or {})[name] for name in names]
                    cur.execute(
                        'WITH ins AS (INSERT INTO keyframes (robot, local_id, session, stamp, '
                        'pose, frame_id, descriptor, code) VALUES (%s, %s, %s, %s, %s, %s, %b, '
                        '%b) ON CONFLICT (robot, local_id) DO NOTHING RETURNING id), '
                        'att AS (INSERT INTO attachments (keyframe, robot, name, data) '
                        'SELECT ins.id, %s, a.name, a.data FROM ins, '
                        'unnest(%s::text[], %b::bytea[]) AS a (name, data)) '
                        'SELECT (SELECT id FROM ins), (SELECT projection_version FROM maps)',
                        (self._robot, item.local_id, item.session, item.stamp,
                         None if item.pose is None else list(item.pose), item.frame_id,
                         as_vector(vec), as_vector(code), self._robot, names, blobs))
                    got = cur.fetchone()
                    if got is not None and int(got[1]) != self._projection.version:
                        raise _StaleProjectionError
                    ids.append(None if got is None or got[0] is None else int(got[0]))
        return ids

    def remove(self, ids: Iterable[int]) -> int:
        """Delete this robot's keyframes by id; how many existed."""
        self._writable()
        keys = [int(k) for k in ids]
        cur = self._conn.execute('DELETE FROM keyframes WHERE id = ANY(%s) AND robot = %s',
                                 (keys, self._robot))
        return cur.rowcount

    def reset(self) -> int:
        """Delete this robot's keyframes (never another robot's); how many."""
        self._writable()
        return self._conn.execute('DELETE FROM keyframes WHERE robot = %s',
                                  (self._robot,)).rowcount

    @contextlib.contextmanager
    def index_deferred(self) -> Iterator[None]:
        """Bulk loads: drop the HNSW index, add, then build it once.

        Building once is far faster than inserting into the graph row by row. Needs the table
        owner (the operator); searches meanwhile scan exactly.
        """
        self._writable()
        self._drop_code_indexes()
        try:
            yield
        finally:
            self._build_code_indexes()

    def _drop_code_indexes(self) -> None:
        """Drop the fleet graph and every robot's graph (a bulk load or a recode follows)."""
        from psycopg import sql

        names = robot_index_names(self._conn)
        for name in ['keyframes_code', *names]:
            self._conn.execute(sql.SQL('DROP INDEX IF EXISTS {}').format(sql.Identifier(name)))

    def _build_code_indexes(self) -> None:
        rows = self._conn.execute('SELECT count(*) FROM keyframes').fetchone()
        with self.graph_build(int(rows[0]) if rows else 0):
            self._conn.execute(INDEX_SQL)
        self.build_robot_indexes()

    @contextlib.contextmanager
    def graph_build(self, rows: int) -> Iterator[None]:
        """Graph builds of ``rows`` rows run with graph_build_settings, then the old values.

        Session settings, not SET LOCAL: CREATE INDEX CONCURRENTLY runs outside a transaction.
        """
        names = ('maintenance_work_mem', 'max_parallel_maintenance_workers')
        old = [self._conn.execute('SELECT current_setting(%s)', (n,)).fetchone() for n in names]
        have = self._conn.execute("SELECT setting::bigint * 1024 FROM pg_settings "
                                  "WHERE name = 'maintenance_work_mem'").fetchone()
        self._conn.execute('; '.join(graph_build_settings(rows, int(have[0]) if have else 0)))
        try:
            yield
        finally:
            for name, value in zip(names, old, strict=True):
                if value is not None:
                    self._conn.execute('SELECT set_config(%s, %s, false)', (name, value[0]))

    def build_robot_indexes(self, concurrently: bool = False) -> list[str]:
        """Build the partial HNSW graph of each robot that needs one; the robots that have one.

        A robot needs one when it holds at least ``robot_index_min_rows`` keyframes (fewer
        scan exactly in a few ms) and at most ROBOT_INDEX_MAX_SHARE of the map. Existing
        graphs are kept; a robot that grows later gets its own at the next build (until then
        its filter takes the exact fallback). Needs the table owner (the operator).
        ``concurrently``: writers go on during the build (a live map); an invalid graph a
        failed concurrent build left is dropped and built again.
        """
        from psycopg import sql

        self._writable()
        if concurrently:
            for (name,) in self._conn.execute(
                    'SELECT c.relname FROM pg_index i JOIN pg_class c ON c.oid = i.indexrelid '
                    "WHERE i.indrelid = 'keyframes'::regclass AND NOT i.indisvalid AND "
                    'starts_with(c.relname, %s)', (ROBOT_INDEX_PREFIX,)).fetchall():
                self._conn.execute(sql.SQL('DROP INDEX CONCURRENTLY IF EXISTS {}').format(
                    sql.Identifier(str(name))))
        counts = self._conn.execute('SELECT robot, count(*) FROM keyframes GROUP BY robot '
                                    'ORDER BY robot').fetchall()
        total = sum(int(c) for _, c in counts)
        wanted = [(str(r), int(c)) for r, c in counts
                  if self.robot_index_min_rows <= int(c) <= ROBOT_INDEX_MAX_SHARE * total]
        for robot, rows in wanted:
            with self.graph_build(rows):
                self._conn.execute(sql.SQL(ROBOT_INDEX_SQL).format(
                    concurrently=sql.SQL('CONCURRENTLY' if concurrently else ''),
                    name=sql.Identifier(robot_index_name(robot)), robot=sql.Literal(robot)))
        return [robot for robot, _ in wanted]

    def _fresh_projection(self) -> None:
        row = self._conn.execute('SELECT projection_version FROM maps').fetchone()
        if row is not None and int(row[0]) != self._projection.version:
            self._projection = _projection(self._conn)

    def refit_projection(self, sample: int = 20000, seed: int = 0,
                         phases: dict[str, float] | None = None) -> int:
        """Fit the fleet PCA on (a sample of) the stored descriptors and recode every row.

        Exclusive against inserts (advisory lock). The HNSW indexes are dropped for the recode
        (recoding through it would insert every row anew) and built after the commit and a
        VACUUM: built in the recoding transaction it also indexes the dead row versions and
        misses live ones (measured: top-1 agreement fell to 85 %). Returns the rows recoded;
        ``phases`` (when given) gets each phase's seconds (fit, recode, vacuum, graphs).
        """
        self._writable()
        clock = _Phases(phases)
        with self._conn.transaction():
            self._conn.execute('SELECT pg_advisory_xact_lock(%s)', (PROJECTION_LOCK,))
            rows = self._conn.execute(
                'SELECT descriptor FROM keyframes ORDER BY random() LIMIT %s',
                (sample,), binary=True).fetchall()
            if len(rows) < 2:
                return 0
            vecs = np.stack([r[0] for r in rows])
            mean = np.zeros(self.dim, dtype=np.float32)  # uncentred: keeps inner products
            code_dim = CODE_DIM
            vt = top_components(vecs, code_dim, seed)
            components = np.zeros((code_dim, self.dim), dtype=np.float32)
            components[:len(vt)] = vt
            version = self._projection.version + 1
            self._conn.execute(
                'UPDATE maps SET projection_version = %s, mean = %b, components = %s',
                (version, as_vector(mean), components.astype('<f4').tobytes()))
            self._projection = Projection(version, mean.astype(np.float32), components)
            self._drop_code_indexes()
            clock.lap('fit')
            done = self._recode()
        clock.lap('recode')  # the commit included
        self._conn.execute('VACUUM keyframes')
        clock.lap('vacuum')
        self._build_code_indexes()
        clock.lap('graphs')
        return done

    def _recode(self, batch: int = 1000) -> int:
        done, last = 0, 0
        while True:
            rows = self._conn.execute(
                'SELECT id, descriptor FROM keyframes WHERE id > %s ORDER BY id LIMIT %s',
                (last, batch), binary=True).fetchall()
            if not rows:
                return done
            codes = self._projection.codes(np.stack([r[1] for r in rows]))
            with self._conn.cursor() as cur:
                cur.executemany('UPDATE keyframes SET code = %b WHERE id = %s',
                                [(as_vector(c), int(r[0])) for c, r in zip(codes, rows,
                                                                             strict=True)])
            done += len(rows)
            last = int(rows[-1][0])

    # -- searching ------------------------------------------------------------------------

    def search(self, descriptor: ArrayLike, k: int = 1, *, min_score: float | None = None,
               exclude_ids: Iterable[int] = (), max_stamp: float | None = None,
               session: int | None = None, exclude_session: int | None = None,
               where: Callable[[Match], bool] | None = None,
               robots: Sequence[str] | None = None) -> list[Match]:
        """The ``k`` best matches after the filters, best first (exact scores).

        SQL filters (ids, stamp, session, robots) run in the server; ``where`` and
        ``min_score`` here, widening the search until ``k`` pass or nothing is left.
        """
        self._check_open()
        query = query_vector(descriptor, self.dim, self._uri)
        sql, params = _filters(exclude_ids, max_stamp, session, exclude_session, robots)
        if k < 1:
            return []
        excluded = params[0] if params else []  # _filters puts the excluded id list first
        n = k * 4 + (len(excluded) if isinstance(excluded, list) else 0)
        graph, graphed = self._graphs(robots)
        own = None
        if graphed and not (self._large and len(set(robots or ())) > 1
                            and self._graphed_share >= MERGE_BELOW_SHARE):
            # one robot's graph, or several robots' merged: the robot clause per branch
            rest = tuple(r for r in dict.fromkeys(robots or ()) if r not in graphed)
            other_sql, other_params = _filters(exclude_ids, max_stamp, session,
                                               exclude_session, None)
            own = _GraphWalk(graphed, other_sql, other_params, rest)
        # the recency rule (a session excluded, nothing selected): a count check suffices
        excluding = exclude_session is not None and robots is None and session is None \
            and max_stamp is None
        while True:
            ranked, exhausted = self._ranked(query, n, sql, params,
                                             robots is not None or session is not None,
                                             graph=graph, walk=own, excluding=excluding)
            found: list[Match] = []
            for match in ranked:
                if min_score is not None and match.score < min_score:
                    return found
                if where is None or where(match):
                    found.append(match)
                    if len(found) == k:
                        return found
            if exhausted:
                return found
            n *= 4

    def _ranked(self, query: NDArray[np.float32], n: int, sql: str, params: list[object],
                selective: bool = False, *, graph: bool = True,
                walk: _GraphWalk | None = None,
                excluding: bool = False) -> tuple[list[Match], bool]:
        """Up to ``n`` best filtered rows by exact score; True when no more rows pass.

        The HNSW shortlist is trusted only when the filter left it full. A short one means
        the filter discarded part of the graph scan; widening ``ef_search`` to 1000 was
        measured not to be enough (95 % top-1 agreement with a 12.5 % robot filter at 10k
        keyframes), so the fallback scans the filtered rows' codes exactly (no HNSW), which
        is cheap (128 floats a row, in the heap), and re-ranks that shortlist exactly.

        A robot or session filter re-ranks ``filtered_rerank`` rows: among the filtered rows
        the best is often a poorer match than the fleet's, where the code ranks less surely
        (measured: 96.5 % top-1 agreement at 60k re-ranking 100 of the 7500 filtered rows).

        ``graph``: walk an HNSW graph first; ``walk``: the robots filtered on that have their
        own partial graphs, walked branch by branch and merged (see _merged); ``excluding``:
        the only filter excludes a session, and a window holding a full shortlist of other
        rows is trusted (see _shortlist).
        """
        code = self._projection.codes(query[None])[0]
        base = max(self.rerank, 2 * n)
        ef = self.ef_factor * base
        shortlist = max(base, self.filtered_rerank) if selective else base
        if ef <= MAX_EF_SEARCH and graph:
            # robots without a graph beside ones with: the fleet graph first when the map is
            # large (one of them may be too big for a graph of its own, and keep its window)
            fleet_first = walk is None or (bool(walk.rest) and self._large)
            if fleet_first:
                rows, full = self._shortlist(query, code, n, shortlist, sql, params, ef,
                                             excluding=excluding)
                if full:
                    return rows, False
            if walk is not None:
                rows, full = self._merged(query, code, n, shortlist, ef, walk)
                if full:
                    return rows, False
        rows, full = self._shortlist(query, code, n, shortlist, sql, params, None)
        return rows, not full and len(rows) < n

    def _graphs(self, robots: Sequence[str] | None) -> tuple[bool, tuple[str, ...]]:
        """(walk a graph first, the robots filtered on that have their own graph): one trip.

        A large map (planner estimate, no count) walks the fleet graph; a filter to robots
        with partial graphs walks those at any map size (unless ``merge_robot_graphs`` is off
        and several robots are named: the fleet graph or the exact scan, as before merging).
        """
        named = list(dict.fromkeys(robots or ()))
        if len(named) > 1 and not self.merge_robot_graphs:
            named = []
        names = [robot_index_name(r) for r in named]
        row = self._conn.execute(
            "SELECT (SELECT reltuples FROM pg_class WHERE relname = 'keyframes' AND "
            "relkind = 'r'), ARRAY(SELECT u.robot FROM unnest(%s::text[], %s::text[]) "
            'WITH ORDINALITY AS u (robot, name, i) WHERE EXISTS (SELECT 1 FROM pg_index '
            'WHERE indexrelid = to_regclass(u.name) AND indisvalid) ORDER BY u.i), '
            '(SELECT sum(reltuples) FROM pg_class WHERE oid = ANY(ARRAY(SELECT to_regclass(u) '
            'FROM unnest(%s::text[]) AS u)))',
            (named, names, names)).fetchone()
        rows = float(row[0]) if row and row[0] is not None else 0.0
        graphed = tuple(str(r) for r in row[1]) if row and row[1] else ()
        self._large = rows >= self.exact_codes_below
        self._graphed_share = float(row[2]) / rows if row and row[2] and rows > 0 else 0.0
        return bool(graphed) or self._large, graphed

    def _merged(self, query: NDArray[np.float32], code: NDArray[np.float32], n: int,
                shortlist: int, ef: int, walk: _GraphWalk) -> tuple[list[Match], bool]:
        """Each filtered robot's own graph walked, the windows merged: (top n, was full).

        Robots named without a graph of their own join the merge by an exact scan of their
        codes. Each graph's window must pass the half-window check, else the caller scans
        exactly. The query (merged_sql) is sent unprepared and with sorting off: each branch
        names its robot, so the server plans it with that robot and proves the partial
        index's predicate (a prepared, generic plan cannot).
        """
        branches = [*(_Branch('own', (r,)) for r in walk.robots),
                    *([_Branch('exact', walk.rest)] if walk.rest else [])]
        window = max(ef, shortlist)
        with self._conn.transaction():
            self._conn.execute(graph_settings(ef, robot_graph=True))
            rows = self._conn.execute(
                merged_sql(walk.filters, branches),
                merged_params(query, code, walk.params, branches, window, shortlist, n),
                prepare=False).fetchall()
        passed = int(rows[0][-1]) if rows else 0
        needed = max(min(shortlist, ef), ef // 2)
        return [_match(r) for r in rows], passed >= needed

    def _shortlist(self, query: NDArray[np.float32], code: NDArray[np.float32], n: int,
                   shortlist: int, sql: str, params: list[object],
                   ef: int | None, *, excluding: bool = False) -> tuple[list[Match], bool]:
        """The best ``shortlist`` filtered rows by code, re-ranked exactly: (top n, was full).

        ``ef`` None scans the filtered rows' codes exactly instead of walking the fleet graph
        (the robots' own graphs: _merged).
        """
        with self._conn.transaction():
            if ef is None:
                self._conn.execute('SET LOCAL enable_indexscan = off')
            else:
                self._conn.execute(graph_settings(ef, robot_graph=False))
            window = shortlist if ef is None else max(ef, shortlist)
            rows = self._conn.execute(
                shortlist_sql(sql),
                shortlist_params(query, code, params, window, shortlist, n)).fetchall()
        passed = int(rows[0][-1]) if rows else 0
        # The graph's window is trusted only when the filter kept most of it: a selective
        # filter that still leaves a full shortlist is a biased one (measured: 89.5 % top-1
        # agreement with a 12.5 % filter at 60k when only the count was checked). Excluding
        # a session is not selecting: a query from the current session finds its own recent
        # rows first, the half-window check then failed and the exact scan of all other rows
        # took 105 ms p50 at 100k, where the count check (what a ``where`` filter gets)
        # agreed as often (bench/fleet_filters.py, recency).
        if excluding and ef is not None:
            return [_match(r) for r in rows], passed >= shortlist
        full = passed >= (shortlist if ef is None else max(min(shortlist, ef), ef // 2))
        return [_match(r) for r in rows], full

    def search_batch(self, descriptors: ArrayLike, k: int = 1) -> list[list[Match]]:
        """Unfiltered top-k for several descriptors (one query each)."""
        vecs = descriptor_rows(descriptors, self.dim, self._uri)
        return [self.search(v, k) for v in vecs]

    # -- reading --------------------------------------------------------------------------

    def descriptor(self, key: int) -> NDArray[np.float32]:
        """The stored descriptor, exactly as added (KeyError when absent or not readable)."""
        row = self._conn.execute('SELECT descriptor FROM keyframes WHERE id = %s',
                                 (int(key),), binary=True).fetchone()
        if row is None:
            raise KeyError(f'no keyframe {key} in fleet map {self._uri}')
        return np.asarray(row[0], dtype=np.float32)

    def record(self, key: int, descriptor: bool = False) -> Record:
        """One keyframe's record (KeyError when absent)."""
        found = self._records('WHERE k.id = %s', [int(key)], descriptor)
        if not found:
            raise KeyError(f'no keyframe {key} in fleet map {self._uri}')
        return found[0]

    def _records(self, sql: str, params: list[object], descriptors: bool) -> list[Record]:
        extra = ', k.descriptor' if descriptors else ''
        rows = self._conn.execute(f'SELECT {_COLUMNS}{extra} FROM keyframes k {sql}', params,
                                  binary=True).fetchall()
        return [Record(int(r[0]), float(r[1]), int(r[2]), str(r[4]), _pose(r[3]),
                       np.asarray(r[6], dtype=np.float32) if descriptors else None, str(r[5]))
                for r in rows]

    def records(self, descriptors: bool = False, batch: int = 1024) -> Iterator[Record]:
        """Every readable keyframe in id order, a page at a time (keyset pagination)."""
        self._check_open()
        last = 0
        while True:
            page = self._records('WHERE k.id > %s ORDER BY k.id LIMIT %s', [last, batch],
                                 descriptors)
            yield from page
            if len(page) < batch:
                return
            last = page[-1].id

    def __iter__(self) -> Iterator[Record]:
        return self.records()

    def ids(self) -> list[int]:
        """Every readable keyframe id, ascending."""
        return [int(r[0]) for r in self._conn.execute('SELECT id FROM keyframes ORDER BY id')]

    def attachment(self, key: int, name: str) -> bytes | None:
        """The blob ``name`` of keyframe ``key`` exactly as added (None: it has none)."""
        if int(key) not in self:
            raise KeyError(f'no keyframe {key} in fleet map {self._uri}')
        row = self._conn.execute('SELECT data FROM attachments WHERE keyframe = %s AND '
                                 'name = %s', (int(key), str(name))).fetchone()
        return None if row is None else bytes(row[0])

    def has_attachment(self, key: int, name: str) -> bool:
        """Whether keyframe ``key`` has an attachment ``name``."""
        return self.attachment(key, name) is not None

    def attachment_names(self, key: int | None = None) -> list[str]:
        """Sorted names of one keyframe's attachments, or of the whole map."""
        if key is None:
            rows = self._conn.execute('SELECT DISTINCT name FROM attachments ORDER BY name')
        else:
            if int(key) not in self:
                raise KeyError(f'no keyframe {key} in fleet map {self._uri}')
            rows = self._conn.execute('SELECT name FROM attachments WHERE keyframe = %s '
                                      'ORDER BY name', (int(key),))
        return [str(r[0]) for r in rows]

    def sessions(self) -> list[int]:
        """Every readable session id, ascending."""
        return [int(r[0]) for r in self._conn.execute('SELECT id FROM sessions ORDER BY id')]

    # -- sync -----------------------------------------------------------------------------

    def last_local_id(self) -> int:
        """The highest embedded-map id this robot has uploaded (-1: none): where to resume."""
        row = self._conn.execute('SELECT max(local_id) FROM keyframes WHERE robot = %s',
                                 (self._robot,)).fetchone()
        return -1 if row is None or row[0] is None else int(row[0])

    def local_stamps(self, local_ids: Sequence[int]) -> dict[int, float]:
        """Stamps of this robot's uploaded keyframes by embedded-map id (the ones held)."""
        rows = self._conn.execute(
            'SELECT local_id, stamp FROM keyframes WHERE robot = %s AND local_id = ANY(%s)',
            (self._robot, [int(k) for k in local_ids])).fetchall()
        return {int(r[0]): float(r[1]) for r in rows}

    @property
    def projection(self) -> Projection:
        """The fleet code's projection as of the last insert or open (a robot codes offline)."""
        return self._projection

    def codes(self, exclude_robot: str | None = None, after: int = -1,
              held: Sequence[int] = ()) -> dict[str, NDArray[np.generic[object]]]:
        """Fleet codes and metadata of the readable keyframes with id > ``after`` (offline).

        ``held``: ids above ``after`` the caller has already (not sent again). Ids are taken
        at insert but become visible at commit, so an incremental download re-asks a window
        below its highest id, where a slower writer's rows may still appear.
        """
        # under the projection lock (shared), so no refit commits between the version and
        # the codes: projection_version names the projection these codes were made with
        with self._conn.transaction():
            self._conn.execute('SELECT pg_advisory_xact_lock_shared(%s)', (PROJECTION_LOCK,))
            self._fresh_projection()
            rows = self._conn.execute(
                'SELECT id, robot, session, stamp, pose, code, local_id FROM keyframes '
                'WHERE robot IS DISTINCT FROM %s AND id > %s AND NOT id = ANY(%s) ORDER BY id',
                (exclude_robot, after, [int(k) for k in held]), binary=True).fetchall()
        code_dim = int(self._projection.components.shape[0])
        poses = np.full((len(rows), 7), np.nan)
        for i, r in enumerate(rows):
            if r[4] is not None:
                poses[i] = r[4]
        return {
            'ids': np.array([r[0] for r in rows], dtype=np.int64),
            'local_ids': np.array([-1 if r[6] is None else r[6] for r in rows], dtype=np.int64),
            'robots': np.array([r[1] for r in rows], dtype=str),
            'sessions': np.array([r[2] for r in rows], dtype=np.int64),
            'stamps': np.array([r[3] for r in rows], dtype=np.float64),
            'poses': poses,
            'codes': (np.stack([r[5] for r in rows]) if rows
                      else np.empty((0, code_dim))).astype(np.float16),
            'projection_version': np.array(self._projection.version),
        }

    # -- tools ----------------------------------------------------------------------------

    def export(self, out: str | os.PathLike[str]) -> Path:
        """Every readable record and descriptor to one ``.npz`` (the embedded map's format)."""
        return export_npz(out, self.manifest, self.records(descriptors=True), len(self))

    def import_npz(self, source: str | os.PathLike[str]) -> int:
        """Add an export file's records as this robot, in the current session; how many."""
        return import_npz(self, source)

    def stats(self) -> MapStats:
        """Counts per robot and session, model, schema, index and attachment sizes."""
        conn = self._conn
        per_robot: dict[str, int]
        per_session: dict[int, int]
        per_robot = dict(conn.execute('SELECT robot, count(*) FROM keyframes GROUP BY robot '
                                      'ORDER BY robot').fetchall())
        per_session = dict(conn.execute('SELECT session, count(*) FROM keyframes GROUP BY '
                                        'session ORDER BY session').fetchall())
        usage = conn.execute('SELECT name, count(*), sum(length(data)) FROM attachments '
                             'GROUP BY name ORDER BY name').fetchall()
        version = conn.execute('SELECT max(version) FROM schema_version').fetchone()
        graphs = set(robot_index_names(conn))
        return {
            'uri': self._uri,
            'count': sum(per_robot.values()),
            'dim': self.dim,
            'fingerprint': self.fingerprint,
            'preprocessing': self.manifest.preprocessing,
            'robot': self._robot,
            'sessions': len(self.sessions()),
            'keyframes_per_robot': {str(k): int(v) for k, v in per_robot.items()},
            'keyframes_per_session': {str(k): int(v) for k, v in per_session.items()},
            'current_session': self.session,
            'schema_version': int(version[0]) if version and version[0] is not None else 0,
            'index': {'kind': 'hnsw-pca', 'code_dim': int(self._projection.components.shape[0]),
                      'projection_version': self._projection.version,
                      'robot_indexes': sorted(str(r) for r in per_robot
                                              if robot_index_name(str(r)) in graphs)},
            'attachments': {str(n): {'keyframes': int(c), 'bytes': int(b or 0)}
                            for n, c, b in usage},
        }

    def verify(self) -> list[str]:
        """Check schema, descriptors, codes, attachments and the HNSW index; the problems."""
        problems: list[str] = []
        conn = self._conn
        checks = [
            ('SELECT count(*) FROM keyframes WHERE vector_dims(descriptor) <> %s', [self.dim],
             'keyframes whose descriptor is not {dim}-d'),
            ('SELECT count(*) FROM keyframes WHERE abs(vector_norm(descriptor) - 1) > 1e-3',
             [], 'keyframes whose descriptor is not a unit vector'),
            ('SELECT count(*) FROM keyframes WHERE vector_dims(code) <> %s',
             [int(self._projection.components.shape[0])], 'keyframes with a wrong-size code'),
            ('SELECT count(*) FROM keyframes k LEFT JOIN sessions s ON s.id = k.session '
             'WHERE s.id IS NULL', [], 'keyframes of an unknown session'),
            ('SELECT count(*) FROM attachments a JOIN keyframes k ON k.id = a.keyframe '
             'WHERE a.robot <> k.robot', [], 'attachments filed under another robot'),
            ("SELECT count(*) FROM pg_index i JOIN pg_class c ON c.oid = i.indexrelid "
             "WHERE c.relname LIKE 'keyframes%%' AND NOT (i.indisvalid AND i.indisready)", [],
             'invalid keyframe indexes (rebuild with REINDEX TABLE keyframes)'),
        ]
        for sql, params, text in checks:
            row = conn.execute(sql, params).fetchone()
            if row and int(row[0]):
                problems.append(f'{self._uri}: {int(row[0])} {text.format(dim=self.dim)}')
        return problems


class _Phases:
    """Seconds between laps, into a caller's dict (nothing when it gives none)."""

    def __init__(self, into: dict[str, float] | None) -> None:
        self._into, self._t = into, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        if self._into is not None:
            self._into[name] = now - self._t
        self._t = now


@contextlib.contextmanager
def _refused(what: str) -> Iterator[None]:
    """Row-level security and missing grants become one actionable line."""
    import psycopg

    try:
        yield
    except psycopg.errors.InsufficientPrivilege as err:
        msg = (f'{what}: {str(err).splitlines()[0]} (a robot role writes only as its own '
               'robot; dad_ros map grant registers it)')
        raise MapError(msg) from None


def graph_build_settings(rows: int, have: int = 0, ram: int | None = None,
                         workers: int | None = None) -> list[str]:
    """SET statements for an HNSW build of ``rows`` codes: the graph in memory, if it can be.

    pgvector builds in memory only while the graph fits in maintenance_work_mem and goes on
    far slower on disk after. ``have``: the server's own setting (bytes), never lowered;
    ``ram``: this machine's memory (the bundled server runs here; a base station's server
    usually does too), of which a build takes at most GRAPH_MEMORY_SHARE.
    """
    ram = _ram_bytes() if ram is None else ram
    want = GRAPH_MEMORY_BASE + int(GRAPH_MEMORY_MARGIN * GRAPH_BYTES_PER_ROW * rows)
    cap = min(GRAPH_MEMORY_MAX, int(GRAPH_MEMORY_SHARE * ram)) if ram else GRAPH_MEMORY_MAX
    size = max(have, min(want, cap))
    workers = GRAPH_BUILD_WORKERS if workers is None else workers
    return [f"SET maintenance_work_mem = '{max(size // 1024, 1024)}kB'",
            f'SET max_parallel_maintenance_workers = {int(workers)}']


def _ram_bytes() -> int:
    """This machine's physical memory in bytes (0 where the OS does not say)."""
    try:
        return int(os.sysconf('SC_PAGE_SIZE')) * int(os.sysconf('SC_PHYS_PAGES'))
    except (ValueError, OSError, AttributeError):
        return 0


def graph_settings(ef: int, robot_graph: bool) -> str:
    """SET LOCAL statements of a graph walk (no sort, for a robot's graph: see _shortlist)."""
    return f'SET LOCAL hnsw.ef_search = {int(ef)}' + (
        '; SET LOCAL enable_sort = off' if robot_graph else '')


def shortlist_sql(filters: str) -> str:
    """The two-stage query: a window of rows by code, its best re-ranked on descriptors.

    Parameters (shortlist_params): code, the filters', code, window, shortlist, query, n.
    The last column counts the window's rows that passed the filters.
    """
    return _reranked('SELECT id, descriptor, code <#> %b AS d FROM keyframes k '
                     f'WHERE true {filters} ORDER BY code <#> %b LIMIT %s', 'count(*)')


def _reranked(candidates: str, passed: str) -> str:
    """The second stage of both queries: the window's best by code, re-ranked exactly.

    Parameters after the candidates': shortlist, query, n. The last column is ``passed``
    over the window (how many rows the filters kept).
    """
    return (f'WITH cand AS ({candidates}), '
            'short AS (SELECT id, descriptor FROM cand ORDER BY d LIMIT %s) '
            f'SELECT {_COLUMNS}, -(s.descriptor <#> %b) AS score, '
            f'(SELECT {passed} FROM cand) FROM short s JOIN keyframes k USING (id) '
            'ORDER BY score DESC LIMIT %s')


def shortlist_params(query: NDArray[np.float32], code: NDArray[np.float32],
                     filters: Sequence[object], window: int, shortlist: int,
                     n: int) -> list[object]:
    """The parameters of shortlist_sql, in order."""
    return [as_vector(code), *filters, as_vector(code), window, shortlist, as_vector(query), n]


def merged_sql(filters: str, branches: Sequence[_Branch]) -> str:
    """shortlist_sql over a UNION ALL of branches, each with its own robot clause and LIMIT.

    A branch walking a graph orders by ``code <#> q`` (the graph's order); the exact branch
    by ``-inner_product`` (the same value, which no index provides, so the fleet graph cannot
    stand in for the scan). The last column is the smallest count a graph branch returned.
    """
    parts = []
    for i, branch in enumerate(branches):
        robot = 'k.robot = %s' if branch.kind == 'own' else 'k.robot = ANY(%s)'
        if branch.kind == 'exact':
            parts.append(f'(SELECT id, descriptor, -inner_product(code, %b) AS d, {i} AS src '
                         f'FROM keyframes k WHERE {robot} {filters} ORDER BY d LIMIT %s)')
        else:
            parts.append(f'(SELECT id, descriptor, code <#> %b AS d, {i} AS src FROM keyframes '
                         f'k WHERE {robot} {filters} ORDER BY code <#> %b LIMIT %s)')
    counts = ', '.join(f'count(*) FILTER (WHERE src = {i})' for i, b in enumerate(branches)
                       if b.kind != 'exact')
    return _reranked(' UNION ALL '.join(parts), f'least({counts})')


def merged_params(query: NDArray[np.float32], code: NDArray[np.float32],
                  filters: Sequence[object], branches: Sequence[_Branch], window: int,
                  shortlist: int, n: int) -> list[object]:
    """The parameters of merged_sql, in order (a graph's window, the exact scan's shortlist)."""
    out: list[object] = []
    for branch in branches:
        who: object = branch.robots[0] if branch.kind == 'own' else list(branch.robots)
        if branch.kind == 'exact':
            out += [as_vector(code), who, *filters, shortlist]
        else:
            out += [as_vector(code), who, *filters, as_vector(code), window]
    return [*out, shortlist, as_vector(query), n]


def robot_index_names(conn: psycopg.Connection[TupleRow]) -> list[str]:
    """The names of the robots' partial graphs that exist on the keyframes table."""
    return [str(r[0]) for r in conn.execute(
        "SELECT indexname FROM pg_indexes WHERE tablename = 'keyframes' AND "
        'starts_with(indexname, %s)', (ROBOT_INDEX_PREFIX,))]


def robot_index_name(robot: str) -> str:
    """The name of one robot's partial graph (a hash: robot names are free text)."""
    return ROBOT_INDEX_PREFIX + hashlib.blake2b(robot.encode(), digest_size=8).hexdigest()


def _has_vector(conn: psycopg.Connection[TupleRow]) -> bool:
    row = conn.execute("SELECT 1 FROM pg_type WHERE typname = 'vector'").fetchone()
    return row is not None


def _filters(exclude_ids: Iterable[int], max_stamp: float | None, session: int | None,
             exclude_session: int | None,
             robots: Sequence[str] | None) -> tuple[str, list[object]]:
    """SQL conditions and their parameters (the excluded ids first, for the sizing)."""
    excluded = [int(k) for k in exclude_ids]
    sql = ' AND NOT (k.id = ANY(%s))'
    params: list[object] = [excluded]
    if max_stamp is not None:
        sql += ' AND k.stamp <= %s'
        params.append(float(max_stamp))
    if session is not None:
        sql += ' AND k.session = %s'
        params.append(int(session))
    if exclude_session is not None:
        sql += ' AND k.session <> %s'
        params.append(int(exclude_session))
    if robots is not None:
        sql += ' AND k.robot = ANY(%s)'
        params.append(list(robots))
    return sql, params


def _pose(values: Sequence[float] | None) -> Pose | None:
    return None if values is None else make_pose(tuple(float(v) for v in values))


def _match(row: TupleRow) -> Match:
    return Match(id=int(row[0]), score=float(row[6]), stamp=float(row[1]),
                 session=int(row[2]), pose=_pose(row[3]), frame_id=str(row[4]),
                 robot=str(row[5]))


def _manifest(conn: psycopg.Connection[TupleRow], uri: str, dim: int | None,
              fingerprint: Fingerprint, preprocessing: Mapping[str, object] | None,
              readonly: bool) -> Manifest:
    """The map row, created on the first writable open; a different model is refused."""
    wanted = normalize_fingerprint(fingerprint)
    if not readonly:
        with _refused(f'no fleet map at {uri} yet, and this role may not create it: the '
                      'operator creates it first (dad_ros map sync or import as postgres)'), \
                conn.transaction():
            conn.execute('SELECT pg_advisory_xact_lock(%s)', (PROJECTION_LOCK,))
            if conn.execute('SELECT 1 FROM maps').fetchone() is None:
                _create_map(conn, uri, dim, wanted, preprocessing)
    try:
        row = conn.execute('SELECT dim, fingerprint, preprocessing FROM maps').fetchone()
    except Exception:  # noqa: BLE001 - no schema yet: name the cure, not the SQL
        row = None
    if row is None:
        msg = f'no fleet map at {uri}: open it writable once (a node or dad_ros map sync)'
        raise MapError(msg)
    manifest = Manifest(dim=int(row[0]), fingerprint=json.loads(row[1]),
                        preprocessing=json.loads(row[2]))
    if dim is not None and int(dim) != manifest.dim:
        msg = (f'fleet map {uri} holds {manifest.dim}-d descriptors but the model gives '
               f'{dim}-d; use another database for this model')
        raise MapMismatchError(msg)
    if fingerprint is not None and wanted != manifest.fingerprint:
        msg = (f'fleet map {uri} was built with model fingerprint '
               f'{fingerprint_text(manifest.fingerprint)} but the model has '
               f'{fingerprint_text(wanted)}; use another database for this model')
        raise MapMismatchError(msg)
    if preprocessing and manifest.preprocessing:
        given = json.loads(json.dumps(preprocessing, sort_keys=True))
        if given != manifest.preprocessing:
            msg = (f'fleet map {uri} was built with preprocessing '
                   f'{json.dumps(manifest.preprocessing)} but the model uses '
                   f'{json.dumps(given)}; use another database for this model')
            raise MapMismatchError(msg)
    return manifest


def _create_map(conn: psycopg.Connection[TupleRow], uri: str, dim: int | None,
                fingerprint: JsonDict | None,
                preprocessing: Mapping[str, object] | None) -> None:
    if dim is None or int(dim) < 1:
        msg = f'no fleet map at {uri} yet: give the descriptor dim to create it'
        raise MapError(msg)
    code_dim = CODE_DIM
    components = random_projection(int(dim), code_dim)
    conn.execute('INSERT INTO maps (dim, fingerprint, preprocessing, code_dim, mean, '
                 'components) VALUES (%s, %s, %s, %s, %b, %s)',
                 (int(dim), fingerprint_text(fingerprint),
                  json.dumps(preprocessing or {}, sort_keys=True), code_dim,
                  as_vector(np.zeros(int(dim), dtype=np.float32)),
                  components.astype('<f4').tobytes()))


def _projection(conn: psycopg.Connection[TupleRow]) -> Projection:
    row = conn.execute('SELECT projection_version, mean, components, dim, code_dim FROM maps',
                       binary=True).fetchone()
    if row is None:
        msg = 'the fleet map has no maps row; its schema is incomplete'
        raise MapCorruptError(msg)
    components = np.frombuffer(bytes(row[2]), dtype='<f4').reshape(int(row[4]), int(row[3]))
    return Projection(int(row[0]), np.asarray(row[1], dtype=np.float32),
                      components.astype(np.float32))


def _robot(conn: psycopg.Connection[TupleRow], robot: str | None, readonly: bool) -> str:
    """The robot to write as: the given one, else the role's robot, else the role's name.

    A superuser registers an unknown robot in the default team; a robot role must already
    be registered (``dad_ros map grant``).
    """
    row = conn.execute('SELECT current_user, (SELECT rolsuper FROM pg_roles WHERE rolname = '
                       'current_user)').fetchone()
    assert row is not None
    user, superuser = str(row[0]), bool(row[1])
    if robot is None:
        mine = conn.execute('SELECT name FROM robots WHERE role = current_user').fetchone() \
            if not readonly or _has_table(conn, 'robots') else None
        robot = str(mine[0]) if mine else user
    if readonly:
        return robot
    if conn.execute('SELECT 1 FROM robots WHERE name = %s', (robot,)).fetchone() is None:
        if not superuser:
            msg = (f'robot {robot!r} is not registered in the fleet map: run dad_ros map grant '
                   f'URI --robot {robot} --team TEAM as the operator')
            raise MapError(msg)
        with conn.transaction():
            conn.execute('INSERT INTO teams VALUES (%s) ON CONFLICT DO NOTHING', (DEFAULT_TEAM,))
            conn.execute('INSERT INTO robots (name, team) VALUES (%s, %s) ON CONFLICT DO '
                         'NOTHING', (robot, DEFAULT_TEAM))
    return robot


def _has_table(conn: psycopg.Connection[TupleRow], name: str) -> bool:
    row = conn.execute('SELECT to_regclass(%s) IS NOT NULL', (name,)).fetchone()
    return bool(row and row[0])


def grant_robot(uri: str, robot: str, team: str, *, role: str | None = None,
                operator: bool = False) -> str:
    """Register ``robot`` in ``team`` with its own login role (row-level security); the role.

    Run as the operator (a superuser). The role may insert only as ``robot`` and read only
    its team's rows; ``operator`` makes it a member of fleet_operator (reads every team).
    """
    from psycopg import sql

    name = role or f'robot_{robot}'
    conn = connect(uri)
    try:
        migrate(conn, uri)
        ident = sql.Identifier(name)
        with conn.transaction():
            exists = conn.execute('SELECT 1 FROM pg_roles WHERE rolname = %s', (name,))
            if exists.fetchone() is None:
                conn.execute(sql.SQL('CREATE ROLE {} LOGIN').format(ident))
            conn.execute('INSERT INTO teams VALUES (%s) ON CONFLICT DO NOTHING', (team,))
            conn.execute('INSERT INTO robots (name, team, role) VALUES (%s, %s, %s) '
                         'ON CONFLICT (name) DO UPDATE SET team = EXCLUDED.team, '
                         'role = EXCLUDED.role', (robot, team, name))
            for grant in ('GRANT SELECT ON maps, teams, robots, schema_version TO {}',
                          'GRANT SELECT, INSERT, DELETE ON keyframes, attachments TO {}',
                          'GRANT SELECT, INSERT ON sessions TO {}',
                          'GRANT USAGE ON SEQUENCE keyframes_id_seq, sessions_id_seq TO {}'):
                conn.execute(sql.SQL(grant).format(ident))
            if operator:
                conn.execute(sql.SQL('GRANT fleet_operator TO {}').format(ident))
    finally:
        conn.close()
    return name
