"""DescriptorMap: a durable, multi-session store of keyframe descriptors with fast search.

This class only coordinates; each concern lives in its own module:

- ``layout``: the directory (which file is what), creating it, moving it aside, the lock;
- ``manifest``: what the descriptors mean (dim, model fingerprint, preprocessing);
- ``store``: the SQLite database, the source of truth (records, descriptors, attachments);
- ``lifecycle``: the search index kept in step with the database (exact or approximate);
- ``records``: input checks and the ``Match``/``Record`` result types;
- ``tools``: export, statistics and the deep consistency check.

``add`` returns only after its transaction is committed, so an acknowledged keyframe (and its
attachments) survives ``kill -9``. Three constructors say what an open is for: ``open``
(read and write, creating the map when absent), ``open_readonly`` (tools, evaluation: no lock,
no session, nothing written) and ``rebuild`` (maintenance: rebuild the index, add nothing).
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from dad_ros.mapping.errors import MapCorruptError, MapError, MapMismatchError
from dad_ros.mapping.index import IndexConfig
from dad_ros.mapping.layout import MapLayout, WriterLock
from dad_ros.mapping.lifecycle import SearchIndex, stored_index_stats
from dad_ros.mapping.manifest import (
    Fingerprint,
    Manifest,
    json_settings,
    normalize_fingerprint,
    read_manifest,
    write_manifest,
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
from dad_ros.mapping.store import SYNC_MODES, KeyframeStore, NewKeyframe, Row
from dad_ros.mapping.tools import export_npz, import_npz, map_problems, map_stats
from dad_ros.util.jsontypes import JsonDict

__all__ = ['DescriptorMap', 'MapOptions', 'Match', 'Record']

LOG = logging.getLogger(__name__)
MISMATCH_POLICIES = ('error', 'new')


@dataclass(frozen=True)
class MapOptions:
    """The rarely changed knobs of a writable open.

    Attributes:
        index: search settings (exact below ``approximate_above`` keyframes); None uses the
            settings stored with the map (defaults for a new one). Given settings are stored
            for the next open.
        synchronous: 'full' (fsync every add: survives power loss) or 'normal' (survives a
            killed process, faster).
        on_mismatch: 'error' raises MapMismatchError when dim, fingerprint or preprocessing
            differ; 'new' moves the old map aside to ``PATH.replaced-<time>`` (nothing is
            deleted) and starts an empty one.

    """

    index: IndexConfig | None = None
    synchronous: str = 'full'
    on_mismatch: str = 'error'

    def __post_init__(self) -> None:
        if self.synchronous not in SYNC_MODES:
            msg = f'synchronous must be one of {SYNC_MODES}, not {self.synchronous!r}'
            raise MapError(msg)
        if self.on_mismatch not in MISMATCH_POLICIES:
            msg = f'on_mismatch must be one of {MISMATCH_POLICIES}, not {self.on_mismatch!r}'
            raise MapError(msg)


class DescriptorMap:
    """Keyframe descriptors that survive crashes, refuse other models and search fast.

    Build one with ``open``, ``open_readonly`` or ``rebuild``; the instance is thread-safe
    (one lock around every call).
    """

    def __init__(self, layout: MapLayout, manifest: Manifest, store: KeyframeStore,
                 index: SearchIndex, lock: WriterLock | None) -> None:
        self._layout = layout
        self.manifest = manifest
        self._store = store
        self._search = index
        self._lock = lock
        self._mutex = threading.RLock()
        self._rows: dict[int, Row] = {r.id: r for r in store.rows()}
        self._index_ready = False
        self._closed = False
        self.replaced: Path | None = None
        self.session = -1

    # -- constructors ---------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike[str], dim: int | None = None,
             fingerprint: Fingerprint = None, *,
             preprocessing: Mapping[str, object] | None = None,
             options: MapOptions | None = None) -> DescriptorMap:
        """Open the map at ``path`` for reading and writing, creating it when absent.

        Starts a new session (keyframes added now carry its id) and takes the writer lock.

        Args:
            path: the map directory.
            dim: descriptor dimension the caller will add/search; checked against the map and
                required to create one.
            fingerprint: model fingerprint (a string or a dict such as ``{'base': sha,
                'dad': sha}``); None skips the check.
            preprocessing: preprocessing settings the descriptors depend on; stored on
                creation and compared on open when given.
            options: index settings, sync mode and mismatch policy (``MapOptions``).

        Raises:
            MapMismatchError: dim, fingerprint or preprocessing differ (names both sides).
            MapCorruptError: a map file is damaged; nothing is overwritten.
            MapLockedError: another process has the map open for writing.

        """
        options = options or MapOptions()
        layout = MapLayout(Path(path))
        manifest, replaced = _manifest_for_writing(layout, dim, fingerprint, preprocessing,
                                                   options)
        config = options.index or IndexConfig.from_dict(manifest.index)
        made = cls._assemble(layout, manifest, config, writable=True,
                             synchronous=options.synchronous, fresh_index=False, session=True)
        made.replaced = replaced
        return made

    @classmethod
    def open_readonly(cls, path: str | os.PathLike[str], dim: int | None = None,
                      fingerprint: Fingerprint = None, *,
                      index: IndexConfig | None = None) -> DescriptorMap:
        """Open an existing map without a lock or a session; nothing on disk changes.

        The search index is built (or loaded) on the first search, so tools that only read
        records (``info``, ``export``) stay cheap. A map written before attachments existed
        reads as having none.

        Args:
            path: the map directory.
            dim: expected descriptor dimension (None: any).
            fingerprint: expected model fingerprint (None: any).
            index: search settings for this open only (None: the map's stored settings).

        """
        layout = MapLayout(Path(path))
        if not layout.exists():
            msg = f'no map at {layout.root}'
            raise MapError(msg)
        manifest = read_manifest(layout.manifest)
        manifest.check(dim, fingerprint, layout.root)
        config = index or IndexConfig.from_dict(manifest.index)
        return cls._assemble(layout, manifest, config, writable=False, synchronous='full',
                             fresh_index=None, session=False)

    @classmethod
    def rebuild(cls, path: str | os.PathLike[str],
                index: IndexConfig | None = None) -> DescriptorMap:
        """Rebuild the search index of an existing map from its database (``map compact``).

        A stored index is ignored, even a damaged one; the approximate index refits its PCA
        on the current data. The map is returned open for searching, without a session
        (``add`` fails); ``index`` settings are stored for the next open.
        """
        layout = MapLayout(Path(path))
        if not layout.exists():
            msg = f'no map at {layout.root}'
            raise MapError(msg)
        manifest = read_manifest(layout.manifest)
        config = index or IndexConfig.from_dict(manifest.index)
        return cls._assemble(layout, manifest, config, writable=True, synchronous='full',
                             fresh_index=True, session=False)

    @classmethod
    def _assemble(cls, layout: MapLayout, manifest: Manifest, config: IndexConfig, *,
                  writable: bool, synchronous: str, fresh_index: bool | None,
                  session: bool) -> DescriptorMap:
        """Lock, open the database, bring the index in step, then (only then) write.

        ``fresh_index``: False loads or catches up the stored index, True rebuilds it, None
        defers it to the first search (read-only opens).
        """
        lock = WriterLock.acquire(layout) if writable else None
        try:
            create = not layout.database.exists()
            if create and (not writable or layout.index.exists()):
                msg = f'map database {layout.database} is missing'
                raise MapCorruptError(msg)
            store = KeyframeStore(layout.database, manifest.dim, readonly=not writable,
                                  synchronous=synchronous, create=create)
            try:
                made = cls(layout, manifest, store,
                           SearchIndex(store, config, layout.index, writable), lock)
                if fresh_index is not None:
                    made._search.load(made._rows, use_stored=not fresh_index)
                    made._index_ready = True
                # Only now, with the database opened and checked and the index built, does
                # opening write anything: the new index settings, then the session.
                if writable and manifest.index != config.to_dict():
                    made.manifest = replace(manifest, index=config.to_dict())
                    write_manifest(layout.manifest, made.manifest)
                if session:
                    made.session = store.new_session()
            except BaseException:
                store.close()
                raise
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        return made

    # -- properties -----------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The map directory."""
        return self._layout.root

    @property
    def location(self) -> str:
        """The map directory as text (``MapBackend``)."""
        return str(self._layout.root)

    @property
    def robot(self) -> str:
        """An embedded map belongs to one robot: always ''."""
        return ''

    @property
    def readonly(self) -> bool:
        """True for ``open_readonly`` maps."""
        return self._lock is None

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self.manifest.dim

    @property
    def fingerprint(self) -> JsonDict | None:
        """The model fingerprint the map was built with (normalised)."""
        return self.manifest.fingerprint

    @property
    def config(self) -> IndexConfig:
        """The search settings in use."""
        return self._search.config

    @property
    def index_kind(self) -> str:
        """'exact', 'pca-sq8', 'pca-flat' or 'hnsw' (builds a read-only map's index)."""
        with self._mutex:
            return self._searchable().kind

    def _check_open(self) -> None:
        if self._closed:
            msg = f'map {self.path} is closed'
            raise MapError(msg)

    def _searchable(self) -> SearchIndex:
        self._check_open()
        if not self._index_ready:
            self._search.load(self._rows)
            self._index_ready = True
        return self._search

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, key: object) -> bool:
        return key in self._rows

    def __enter__(self) -> DescriptorMap:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, '_closed', True):
            try:
                self.close()
            except Exception:  # noqa: BLE001 - never raise from a finaliser
                pass

    # -- writing --------------------------------------------------------------------------

    def _writable(self, adding: bool = False) -> None:
        self._check_open()
        if self.readonly:
            msg = f'map {self.path} is open read-only'
            raise MapError(msg)
        if adding and self.session < 0:
            msg = f'map {self.path} was opened without a session; it cannot take keyframes'
            raise MapError(msg)

    def add(self, descriptor: ArrayLike, stamp: float, pose: PoseInput = None,
            frame_id: str = '', *, attachments: Mapping[str, bytes] | None = None) -> int:
        """Store one keyframe; it is committed (durable) when this returns.

        Args:
            descriptor: [dim] (or [1, dim], as `search` takes) float descriptor, L2-normalised
                on the way in.
            stamp: time in seconds (sensor clock).
            pose: optional Pose-like object or 7 numbers (xyz, quaternion xyzw).
            frame_id: optional frame name of the pose.
            attachments: named blobs stored with the keyframe in the same transaction (for
                example its local features); the map never interprets the bytes.

        Returns:
            The keyframe id (ids only grow, across sessions and resets).

        """
        return self.add_many(one_row(descriptor, self.dim, self.path), [stamp], [pose],
                             [frame_id], attachments=[attachments])[0]

    def add_many(self, descriptors: ArrayLike, stamps: Sequence[float] | npt.NDArray[np.float64],
                 poses: Sequence[PoseInput] | None = None,
                 frame_ids: Sequence[str] | None = None, *,
                 attachments: Sequence[Mapping[str, bytes] | None] | None = None) -> list[int]:
        """Store several keyframes in one transaction (all or none); returns their ids.

        ``attachments`` holds one mapping (or None) per keyframe, as in ``add``.
        """
        vecs = descriptor_rows(descriptors, self.dim, self.path)
        count = len(vecs)
        poses = list(poses) if poses is not None else [None] * count
        frame_ids = list(frame_ids) if frame_ids is not None else [''] * count
        blobs = list(attachments) if attachments is not None else [None] * count
        if not len(stamps) == len(poses) == len(frame_ids) == len(blobs) == count:
            msg = ('descriptors, stamps, poses, frame ids and attachments must have the same '
                   'length')
            raise MapError(msg)
        # Every check before the lock and before anything is written.
        clean = [(stamp_value(stamps[i]), str(frame_ids[i]), pose_values(poses[i]),
                  attachment_values(blobs[i])) for i in range(count)]
        with self._mutex:
            self._writable(adding=True)
            items = [NewKeyframe(vecs[i], stamp, self.session, frame, pose, extra)
                     for i, (stamp, frame, pose, extra) in enumerate(clean)]
            ids = self._store.insert(items)
            for key, item in zip(ids, items, strict=True):
                self._rows[key] = Row(key, item.stamp, item.session, item.frame_id, item.pose)
            self._searchable().added(ids, vecs, self._rows)
        return ids

    def remove(self, ids: Iterable[int]) -> int:
        """Delete keyframes and their attachments by id (durable on return); how many existed."""
        wanted = {int(k) for k in ids}
        with self._mutex:
            self._writable()
            keys = sorted(wanted & set(self._rows))
            if not keys:
                return 0
            gone = self._store.delete(keys)
            for key in keys:
                del self._rows[key]
            self._searchable().removed(keys, self._rows)
            return gone

    def reset(self) -> int:
        """Delete every keyframe (sessions and the id counter are kept); returns how many."""
        with self._mutex:
            self._writable()
            gone = self._store.delete(None)
            self._rows.clear()
            self._search.cleared()
            self._index_ready = True
            return gone

    def save(self) -> None:
        """Write the approximate index (records are already durable) and checkpoint the WAL."""
        with self._mutex:
            if self._closed or self.readonly:
                return
            self._search.save()
            self._store.checkpoint()

    def compact(self) -> None:
        """Rebuild the search index from the database (refits the PCA on current data)."""
        with self._mutex:
            self._writable()
            self._search.rebuild(self._rows)
            self._index_ready = True
            self._store.checkpoint()

    def close(self) -> None:
        """Save the index, close the database and release the lock (safe to call twice)."""
        with self._mutex:
            if self._closed:
                return
            try:
                self.save()
                if not self.readonly:
                    self._store.checkpoint(truncate=True)
            finally:
                self._closed = True
                self._store.close()
                if self._lock is not None:
                    self._lock.release()

    # -- searching ------------------------------------------------------------------------

    def next_id(self) -> int:
        """Return the id the next ``add`` will get (to label a query before its insert)."""
        with self._mutex:
            self._check_open()
            return self._store.next_id()

    def _match(self, key: int, score: float) -> Match:
        row = self._rows[key]
        return Match(id=key, score=float(score), stamp=row.stamp, session=row.session,
                     pose=make_pose(row.pose), frame_id=row.frame_id)

    def search(self, descriptor: ArrayLike, k: int = 1, *, min_score: float | None = None,
               exclude_ids: Iterable[int] = (), max_stamp: float | None = None,
               session: int | None = None, exclude_session: int | None = None,
               where: Callable[[Match], bool] | None = None) -> list[Match]:
        """Find the ``k`` best matches of a descriptor, best first, after the filters.

        Filters are applied to exact scores; the search widens until ``k`` matches pass or the
        map is exhausted, so a filter never makes good matches disappear.

        Args:
            descriptor: [dim] query descriptor.
            k: how many matches to return.
            min_score: drop matches scoring below this cosine similarity.
            exclude_ids: ids never returned (e.g. the query's own keyframe).
            max_stamp: only keyframes with ``stamp <= max_stamp``.
            session: only keyframes of this session.
            exclude_session: no keyframes of this session.
            where: any further predicate on a Match.

        """
        query = query_vector(descriptor, self.dim, self.path)
        excluded = {int(k) for k in exclude_ids}

        def allow(key: int) -> bool:
            row = self._rows[key]
            return not (key in excluded
                        or (max_stamp is not None and row.stamp > max_stamp)
                        or (session is not None and row.session != session)
                        or (exclude_session is not None and row.session == exclude_session))

        with self._mutex:
            index = self._searchable()
            total = len(self._rows)
            if k < 1 or total == 0:
                return []
            n = min(total, k * 4 + len(excluded))
            while True:
                found: list[Match] = []
                ranked = index.ranked(query[None], n, self._rows, allow)[0]
                for key, score in ranked:
                    if min_score is not None and score < min_score:
                        break
                    match = self._match(key, score)
                    if where is None or where(match):
                        found.append(match)
                        if len(found) == k:
                            return found
                exhausted = (n >= total or (min_score is not None and bool(ranked)
                                            and ranked[-1][1] < min_score))
                if exhausted:
                    return found
                n = min(total, n * 4)

    def search_batch(self, descriptors: ArrayLike, k: int = 1) -> list[list[Match]]:
        """Unfiltered top-k for several descriptors [n, dim] at once (evaluation)."""
        vecs = descriptor_rows(descriptors, self.dim, self.path)
        with self._mutex:
            index = self._searchable()
            if not self._rows or k < 1:
                return [[] for _ in vecs]
            ranked = index.ranked(vecs, min(k, len(self._rows)), self._rows)
            return [[self._match(key, score) for key, score in row] for row in ranked]

    # -- reading --------------------------------------------------------------------------

    def _check_keyframe(self, key: int) -> None:
        self._check_open()
        if int(key) not in self._rows:
            raise KeyError(f'no keyframe {key} in map {self.path}')

    def descriptor(self, key: int) -> npt.NDArray[np.float32]:
        """Return the stored descriptor [dim] of keyframe ``key`` (KeyError when absent)."""
        with self._mutex:
            self._check_keyframe(key)
            return self._store.vectors([int(key)])[0].copy()

    def record(self, key: int, descriptor: bool = False) -> Record:
        """One keyframe's record (KeyError when absent)."""
        with self._mutex:
            self._check_keyframe(key)
            row = self._rows[int(key)]
            vec = self._store.vectors([row.id])[0].copy() if descriptor else None
        return Record(row.id, row.stamp, row.session, row.frame_id, make_pose(row.pose), vec)

    def attachment(self, key: int, name: str) -> bytes | None:
        """The blob ``name`` stored with keyframe ``key``, exactly as it was added.

        Returns None when the keyframe has no attachment of that name (for example a keyframe
        added before attachments existed, or by a caller that stored none).

        Raises:
            KeyError: there is no keyframe ``key``.
            MapCorruptError: the stored row is damaged (size or CRC-32 mismatch, unreadable
                pages); the message names the keyframe. Other keyframes stay readable.

        """
        with self._mutex:
            self._check_keyframe(key)
            return self._store.attachment(int(key), str(name))

    def has_attachment(self, key: int, name: str) -> bool:
        """Tell whether keyframe ``key`` has an attachment ``name`` without reading it.

        Raises:
            KeyError: there is no keyframe ``key``.

        """
        with self._mutex:
            self._check_keyframe(key)
            return self._store.has_attachment(int(key), str(name))

    def attachment_names(self, key: int | None = None) -> list[str]:
        """Sorted names of keyframe ``key``'s attachments, or every name in the map (None)."""
        with self._mutex:
            self._check_open()
            if key is not None:
                self._check_keyframe(key)
            return self._store.attachment_names(None if key is None else int(key))

    def ids(self) -> list[int]:
        """Every keyframe id, ascending."""
        with self._mutex:
            return sorted(self._rows)

    def count_after(self, after: int) -> int:
        """How many keyframes have an id above ``after`` (a sync's backlog past its mark).

        An indexed range count in the database: `ids` would sort every id under the lock.
        A read-only open counts what the database holds now, which a running writer may have
        grown since the open.
        """
        with self._mutex:
            self._check_open()
            return self._store.count_after(after)

    def ids_after(self, after: int, limit: int | None = None) -> list[int]:
        """The ids above ``after``, ascending, at most ``limit`` (indexed, as `count_after`).

        Only ids this open knows (`record` reads them): a read-only open does not see a running
        writer's later rows, which all lie above the ones it knows (ids only grow).
        """
        with self._mutex:
            self._check_open()
            return [k for k in self._store.ids_after(after, limit) if k in self._rows]

    def ids_through(self, mark: int, limit: int) -> list[int]:
        """The ``limit`` highest ids at or below ``mark``, descending (indexed, as `ids_after`)."""
        with self._mutex:
            self._check_open()
            return [k for k in self._store.ids_through(mark, limit) if k in self._rows]

    def records(self, descriptors: bool = False, batch: int = 1024) -> Iterator[Record]:
        """Every keyframe in id order; descriptors are read a batch at a time when asked."""
        with self._mutex:
            self._check_open()
            keys = sorted(self._rows)
        for start in range(0, len(keys), batch):
            chunk = keys[start:start + batch]
            with self._mutex:
                self._check_open()  # closed while iterating: an error, not a SQLite one
                rows = [self._rows[k] for k in chunk if k in self._rows]
                vecs = self._store.vectors([r.id for r in rows]) if descriptors else None
            for i, row in enumerate(rows):
                yield Record(row.id, row.stamp, row.session, row.frame_id, make_pose(row.pose),
                             None if vecs is None else vecs[i].copy())

    def __iter__(self) -> Iterator[Record]:
        return self.records()

    def sessions(self) -> list[int]:
        """Every session id ever opened on this map, ascending."""
        with self._mutex:
            self._check_open()
            return [s for s, _ in self._store.sessions()]

    def new_session(self) -> int:
        """Start a new session on a map opened for writing; keyframes added next carry its id.

        For a new run in the same process (vpr_node's `~/new_session`): the recency rules
        apply per session, so the new run matches the old one's places at once.
        """
        with self._mutex:
            self._check_open()
            if self.session < 0:
                msg = f'map {self.path} was opened without a session; it cannot start one'
                raise MapError(msg)
            self.session = self._store.new_session()
            return self.session

    # -- tools ----------------------------------------------------------------------------

    def export(self, out: str | os.PathLike[str]) -> Path:
        """Write every record and descriptor to one ``.npz`` (atomically; no attachments)."""
        with self._mutex:
            self._check_open()
            return export_npz(out, self.manifest, self.records(descriptors=True),
                              len(self._rows))

    def import_npz(self, source: str | os.PathLike[str]) -> int:
        """Add every record of an ``export`` file to the current session; how many."""
        return import_npz(self, source)

    def stats(self) -> MapStats:
        """Report counts, model, index, attachments and sizes as plain JSON-able values."""
        with self._mutex:
            self._check_open()
            if self._index_ready:
                index = self._search.stats()
            else:
                index = stored_index_stats(self._layout.index, self.dim, self.config,
                                           self._rows)
            return map_stats(self._layout, self.manifest, self._store, self._rows.values(),
                             index, self.session)

    def durability(self) -> tuple[str, str]:
        """(journal mode, synchronous level) the map's database connection runs with."""
        with self._mutex:
            self._check_open()
            return self._store.durability()

    def verify(self) -> list[str]:
        """Deep check that database, attachments, index and manifest agree; the problems."""
        with self._mutex:
            self.save()  # a writable map's unsaved index is not a problem: write it first
            return map_problems(self._store, self._searchable(), sorted(self._rows))


def _manifest_for_writing(layout: MapLayout, dim: int | None, fingerprint: Fingerprint,
                          preprocessing: Mapping[str, object] | None,
                          options: MapOptions) -> tuple[Manifest, Path | None]:
    """The manifest of the map a writable open works on, and where a mismatch was moved."""
    root = layout.root
    replaced: Path | None = None
    if layout.exists():
        manifest = read_manifest(layout.manifest)
        try:
            manifest.check(dim, fingerprint, root, preprocessing)
            return manifest, None
        except MapMismatchError:
            if options.on_mismatch == 'error':
                raise
            _check_dim(root, dim)  # before anything moves: never leave no map at all
            replaced = layout.move_aside()
            LOG.warning('map %s did not match the model; moved it to %s', root, replaced)
    manifest = Manifest(dim=_check_dim(root, dim), fingerprint=normalize_fingerprint(fingerprint),
                        preprocessing=json_settings(preprocessing),
                        index=(options.index or IndexConfig()).to_dict())
    layout.create(manifest)
    return manifest, replaced


def _check_dim(root: Path, dim: int | None) -> int:
    if dim is None:
        msg = f'no map at {root}: give the descriptor dim to create one'
        raise MapError(msg)
    if int(dim) < 1:
        msg = f'descriptor dim must be positive, not {dim}'
        raise MapError(msg)
    return int(dim)
