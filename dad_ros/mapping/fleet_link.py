"""The node's fleet link: a background thread that syncs the embedded map with the fleet map.

A forest has no network, so the robot keeps writing its embedded map and never waits on the
server. `FleetLink` runs beside the node's worker: it uploads the keyframes the fleet lacks
(`upload_keyframes`: in id order, ``ON CONFLICT (robot, local_id) DO NOTHING``, so a retry
after a lost link adds each keyframe exactly once), downloads the other robots' codes and
metadata into memory and to ``LOCAL.fleet.npz``, and reconnects after failures. The worker
only reads what the thread last downloaded (`FleetCodes.search`, numpy in memory), so cross-
robot candidates are found while disconnected and encode -> publish never touches the network.
The node reads `state()` for /diagnostics: connected or unreachable since when, and the
upload backlog (local keyframes the fleet does not hold yet).
"""

from __future__ import annotations

import contextlib
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.mapping.descriptor_map import DescriptorMap
from dad_ros.mapping.errors import MapError, MapMismatchError
from dad_ros.mapping.index import row_dots
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.mapping.postgres import PostgresMap, Projection
from dad_ros.mapping.records import make_pose
from dad_ros.mapping.sync import cache_path, upload_keyframes
from dad_ros.util import atomic_path

__all__ = ['FleetCodes', 'FleetLink', 'LinkState']

#: Keyframes per upload transaction (and between two looks at the stop flag).
UPLOAD_BATCH = 32
#: Ids below the highest one held that are asked for again: a writer's id is taken at insert
#: but visible at commit, so a slower transaction's lower ids can appear after higher ones
#: (each writer has at most one batch, UPLOAD_BATCH rows, in flight: this covers 32 writers).
COMMIT_WINDOW = 1024
#: Shortest interval between two rewrites of the codes file (it holds the projection, MBs).
SAVE_PERIOD_S = 30.0

Log = Callable[[str], None]


@dataclass(frozen=True)
class LinkState:
    """What /diagnostics reports about the link (a snapshot; times are Unix seconds)."""

    connected: bool
    #: When the link last came up or went down (None: never tried yet).
    since: float | None
    #: Why the link is down (one line; '' while connected).
    error: str
    #: Local keyframes the fleet does not hold yet (-1: unknown, the fleet never answered).
    backlog: int
    #: Keyframes this link uploaded since the node started.
    uploaded: int
    #: Other robots' keyframes held for offline search.
    fleet_keyframes: int
    #: The fleet session of this node's current local session (-1: not known yet).
    session: int

    @property
    def link(self) -> str:
        """'connected', 'unreachable since <UTC time>' or 'not tried yet'."""
        if self.since is None:
            return 'not tried yet'
        if self.connected:
            return 'connected'
        return 'unreachable since ' + time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(self.since))


class FleetCodes:
    """The other robots' fleet codes in memory: cross-robot candidates without the network.

    Scores are cosines of the codes (projection of the descriptors), an approximation of the
    descriptors' own cosine: exact with the fleet PCA on descriptors of its span, noisier with
    the seeded projection a fresh fleet map uses before `dad_ros map compact URI`.
    """

    def __init__(self, projection: Projection, rows: dict[str, NDArray[np.generic[object]]],
                 unit: NDArray[np.float32] | None = None) -> None:
        self.projection = projection
        self.rows = rows
        #: The codes as float32 unit rows (what a query is scored against).
        self._unit = _unit_rows(rows['codes']) if unit is None else unit

    def __len__(self) -> int:
        return int(len(self.rows['ids']))

    @property
    def last_id(self) -> int:
        """The highest fleet id held (-1: none): where the next download resumes."""
        return int(self.rows['ids'].max()) if len(self) else -1

    def extended(self, rows: dict[str, NDArray[np.generic[object]]]) -> FleetCodes:
        """These codes plus newly downloaded rows of the same projection (kept in id order)."""
        if not len(rows['ids']):
            return self
        merged = {name: np.concatenate([self.rows[name], rows[name]])
                  for name in _ROW_FIELDS}
        unit = np.concatenate([self._unit, _unit_rows(rows['codes'])])
        order = np.argsort(merged['ids'], kind='stable')
        return FleetCodes(self.projection, {name: v[order] for name, v in merged.items()},
                          unit[order])

    def search(self, descriptor: ArrayLike, k: int, min_score: float, *, query_id: int,
               query_stamp: float, query_robot: str, query_session: int) -> list[Candidate]:
        """The ``k`` best other-robot keyframes scoring at least ``min_score``, best first.

        Each end is named by the id its own robot's map knows it by: ``query_id`` is this
        robot's embedded-map id, ``match_id`` the other robot's ``local_id`` when its keyframe
        came up by sync, else its fleet id (a robot writing straight to the fleet map).
        """
        if not len(self) or k <= 0:
            return []
        vec = np.asarray(descriptor, dtype=np.float32).ravel()
        vec = vec / max(float(np.linalg.norm(vec)), 1e-12)
        # faiss' single-threaded kernel, not BLAS: measured here, a BLAS matrix-vector product
        # on the loaded 2 cores cost 16-20 ms a keyframe in thread hand-offs (0.4 ms without)
        code = row_dots(self.projection.components, vec - self.projection.mean)
        code = code / max(float(np.linalg.norm(code)), 1e-12)
        scores = row_dots(self._unit, code)
        order = np.argsort(-scores, kind='stable')[:k]
        out: list[Candidate] = []
        for i in order:
            if float(scores[i]) < min_score:
                break
            out.append(self._candidate(int(i), float(scores[i]), len(out) + 1, query_id,
                                       query_stamp, query_robot, query_session))
        return out

    def _candidate(self, i: int, score: float, rank: int, query_id: int, query_stamp: float,
                   query_robot: str, query_session: int) -> Candidate:
        rows = self.rows
        local = int(rows['local_ids'][i])
        pose = rows['poses'][i]
        return Candidate(query_id=query_id, query_stamp=query_stamp,
                         match_id=local if local >= 0 else int(rows['ids'][i]),
                         match_stamp=float(rows['stamps'][i]),
                         match_session=int(rows['sessions'][i]), score=score, rank=rank,
                         match_pose=make_pose(pose) if np.all(np.isfinite(pose)) else None,
                         match_robot=str(rows['robots'][i]), query_robot=query_robot,
                         query_session=query_session)


def _unit_rows(codes: ArrayLike) -> NDArray[np.float32]:
    """Float32 unit rows of downloaded (float16) codes; an all-zero row stays zero."""
    x = np.asarray(codes, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


_ROW_FIELDS = ('ids', 'local_ids', 'robots', 'sessions', 'stamps', 'poses', 'codes')


def save_codes(path: Path, codes: FleetCodes, uploaded_through: int) -> None:
    """Write the codes, their projection and the upload mark atomically (read at restart)."""
    arrays = {name: codes.rows[name] for name in _ROW_FIELDS}
    arrays.update(projection_version=np.array(codes.projection.version),
                  mean=codes.projection.mean, components=codes.projection.components,
                  uploaded_through=np.array(uploaded_through))
    with atomic_path(path) as tmp, open(tmp, 'wb') as handle:
        np.savez(handle, allow_pickle=False, **arrays)


def load_codes(path: Path) -> tuple[FleetCodes | None, int]:
    """The codes a previous run saved and its upload mark; (None, -1) when unusable.

    A cache written by ``dad_ros map sync`` holds no projection, so it cannot be searched:
    the link replaces it at its first contact.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            if 'components' not in data or 'local_ids' not in data:
                return None, -1
            projection = Projection(int(data['projection_version']), data['mean'],
                                    data['components'])
            rows = {name: data[name] for name in _ROW_FIELDS}
            return FleetCodes(projection, rows), int(data['uploaded_through'])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None, -1  # damaged or foreign: the first contact downloads the codes again


class FleetLink:
    """The sync thread: start it, `notify` it after each insert, read `state`/`codes`, stop it.

    Every call the worker makes returns at once: `notify` sets an event, `codes` and `state`
    read what the thread last stored. Only the thread talks to the server.
    """

    def __init__(self, local: DescriptorMap, uri: str, robot: str, *, period: float = 2.0,
                 log: Log | None = None, cache: Path | None = None) -> None:
        if not robot:
            msg = 'the fleet link needs a robot name (fleet_robot)'
            raise ValueError(msg)
        self.local = local
        self.uri = uri
        self.robot = robot
        self.period = period
        self._log = log or (lambda text: None)
        self._cache = cache_path(local.location) if cache is None else cache
        self._codes, self._uploaded_through = load_codes(self._cache)
        if self._codes is not None and self._codes.projection.components.shape[1] != local.dim:
            self._codes, self._uploaded_through = None, -1  # another model's codes
        #: Whether the upload mark is known (from the fleet, or saved by an earlier run).
        self._mark_known = self._codes is not None
        self._saved_at = -np.inf
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fleet: PostgresMap | None = None
        self._connected = False
        self._since: float | None = None
        self._error = ''
        self._uploaded = 0
        self._session = -1

    # -- what the node calls -------------------------------------------------------------

    def start(self) -> None:
        """Start the thread (a daemon: a hung server never blocks the process' exit)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name='fleet-link', daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the thread to finish its transaction and disconnect; wait up to ``timeout``."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def notify(self) -> None:
        """A keyframe was inserted: upload soon (returns at once)."""
        self._wake.set()

    @property
    def session(self) -> int:
        """The fleet session of the local map's current session (-1: not known yet)."""
        return self._session

    @property
    def codes(self) -> FleetCodes | None:
        """The other robots' codes as last downloaded (or loaded at start), or None."""
        return self._codes

    def state(self) -> LinkState:
        """A snapshot for /diagnostics (counts the local map's backlog: no network)."""
        with self._lock:
            mark, known = self._uploaded_through, self._mark_known
            connected, since, error = self._connected, self._since, self._error
            uploaded, session = self._uploaded, self._session
        try:
            backlog = self._backlog(mark) if known else -1
        except MapError:  # the map was closed under a late /diagnostics call
            backlog = -1
        codes = self._codes
        return LinkState(connected, since, error, backlog, uploaded,
                         0 if codes is None else len(codes), session)

    # -- the thread ----------------------------------------------------------------------

    def _backlog(self, mark: int) -> int:
        """Local keyframes above the upload mark: an indexed count, not a sort of every id.

        Called on every /diagnostics tick and every upload round, beside the worker's inserts.
        """
        return self.local.count_after(mark)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.clear()
                try:
                    self._cycle()
                except Exception as err:  # noqa: BLE001 - any failure is a lost link: retry
                    self._down(err)
                    # retry every period, not at each insert: no reconnect churn while offline
                    self._stop.wait(self.period)
                    continue
                self._wake.wait(self.period)
        finally:
            self._disconnect()
            codes = self._codes
            if codes is not None and self._mark_known:
                with contextlib.suppress(OSError):
                    save_codes(self._cache, codes, self._uploaded_through)

    def _cycle(self) -> None:
        """Connect when needed, upload the backlog, then download the new codes."""
        fleet = self._connect()
        while not self._stop.is_set():
            uploaded, _ = upload_keyframes(self.local, fleet, UPLOAD_BATCH, UPLOAD_BATCH)
            mark = fleet.last_local_id()
            with self._lock:
                self._uploaded += uploaded
                self._uploaded_through, self._mark_known = mark, True
            if self._backlog(mark) == 0:
                break
        self._session = fleet.new_session(local_session=self.local.session)
        self._download(fleet)

    def _connect(self) -> PostgresMap:
        if self._fleet is not None:
            return self._fleet
        local = self.local
        fleet = PostgresMap.open(self.uri, local.dim, local.fingerprint,
                                 preprocessing=local.manifest.preprocessing, robot=self.robot,
                                 session=False)
        self._fleet = fleet
        with self._lock:
            self._connected, self._since, self._error = True, time.time(), ''
        self._log(f'fleet map {self.uri}: connected as robot {self.robot}')
        return fleet

    def _download(self, fleet: PostgresMap) -> None:
        """Fetch the other robots' rows after the last one held (all after a refit)."""
        codes = self._codes
        after, held = -1, np.empty(0, dtype=np.int64)
        if codes is not None:  # re-ask a window below the top: later commits of lower ids
            after = codes.last_id - COMMIT_WINDOW
            ids = np.asarray(codes.rows['ids'], dtype=np.int64)  # int64 already (codes())
            held = ids[ids > after]
        rows = fleet.codes(exclude_robot=self.robot, after=after, held=held.tolist())
        version = int(rows['projection_version'])
        if codes is not None and codes.projection.version != version:
            codes = None  # refitted since: every code changed, fetch them all
            rows = fleet.codes(exclude_robot=self.robot)
            version = int(rows['projection_version'])
        if version != fleet.projection.version:
            return  # refitted between the two reads: the next cycle downloads everything
        fresh = codes is None
        updated = FleetCodes(fleet.projection, rows) if codes is None else codes.extended(rows)
        self._codes = updated
        # the file only serves a restart without a link: rewritten at most every SAVE_PERIOD_S
        now = time.monotonic()
        if updated is not codes and (fresh or now - self._saved_at >= SAVE_PERIOD_S):
            save_codes(self._cache, updated, self._uploaded_through)
            self._saved_at = now

    def _down(self, err: Exception) -> None:
        """Record a lost link once (the first failure's time and reason) and disconnect."""
        self._disconnect()
        line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if isinstance(err, MapMismatchError):
            line = f'refused: {line}'
        with self._lock:
            was_up = self._connected or self._since is None
            self._connected = False
            if was_up:
                self._since = time.time()
            self._error = line
        if was_up:
            self._log(f'fleet map {self.uri} unreachable ({line}): mapping goes on locally, '
                      'the backlog is uploaded when it is back')

    def _disconnect(self) -> None:
        fleet, self._fleet = self._fleet, None
        if fleet is not None:
            with contextlib.suppress(Exception):
                fleet.close()
