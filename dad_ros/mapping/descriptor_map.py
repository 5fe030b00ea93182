"""DescriptorMap: a durable, multi-session store of keyframe descriptors with fast search.

A map is a directory::

    PATH/manifest.json      format version, dim, model fingerprint, preprocessing (atomic JSON)
    PATH/keyframes.sqlite   records + descriptors, WAL mode: the source of truth
    PATH/index.faiss        approximate index (large maps only), rebuilt whenever missing/stale
    PATH/lock               advisory lock: one writer process at a time

``add`` returns only after its transaction is committed, so an acknowledged keyframe survives
``kill -9``. The faiss index is written on ``save``/``close`` and after it is (re)built; after a
crash the records added since are appended to it on the next open (ids only grow, so the
index's largest id and count tell exactly which records it lacks).
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from dad_ros.mapping.errors import MapCorruptError, MapError, MapLockedError, MapMismatchError
from dad_ros.mapping.index import (
    INDEX_NAME,
    ApproximateIndex,
    ExactIndex,
    IndexConfig,
    row_dots,
    set_threads,
)
from dad_ros.mapping.manifest import (
    MANIFEST_NAME,
    Fingerprint,
    Manifest,
    normalize_fingerprint,
    read_manifest,
    write_manifest,
)
from dad_ros.mapping.store import DB_NAME, KeyframeStore, NewKeyframe, Row

LOG = logging.getLogger(__name__)
LOCK_NAME = 'lock'
MISMATCH_POLICIES = ('error', 'new')


@dataclass(frozen=True)
class Match:
    """One search result; ``score`` is the exact cosine similarity (descriptors are unit)."""

    id: int
    score: float
    stamp: float
    session: int
    pose: Any | None = None
    frame_id: str = ''


@dataclass(frozen=True)
class Record:
    """One stored keyframe; ``descriptor`` is only filled when asked for."""

    id: int
    stamp: float
    session: int
    frame_id: str
    pose: Any | None
    descriptor: np.ndarray | None = None


def make_pose(values: tuple[float, ...] | None) -> Any | None:
    """Turn 7 stored floats (xyz, quaternion xyzw) into the data layer's Pose."""
    if values is None:
        return None
    from dad_ros.data.frame import Pose

    return Pose(position=np.array(values[:3], dtype=np.float64),
                orientation=np.array(values[3:], dtype=np.float64))


def pose_values(pose: Any) -> tuple[float, ...] | None:
    """Accept a Pose-like object (``.position``, ``.orientation``) or 7 numbers."""
    if pose is None:
        return None
    if hasattr(pose, 'position') and hasattr(pose, 'orientation'):
        flat = np.concatenate([np.asarray(pose.position, dtype=np.float64).ravel(),
                               np.asarray(pose.orientation, dtype=np.float64).ravel()])
    else:
        flat = np.asarray(pose, dtype=np.float64).ravel()
    if flat.shape != (7,) or not np.all(np.isfinite(flat)):
        msg = ('keyframe pose must be finite position xyz + quaternion xyzw (7 numbers), '
               f'got {flat.tolist()}')
        raise MapError(msg)
    return tuple(float(v) for v in flat)


class DescriptorMap:
    """Keyframe descriptors that survive crashes, refuse other models and search fast.

    Use ``DescriptorMap.open``; the instance is thread-safe (one lock around every call).
    """

    def __init__(self, path: Path, manifest: Manifest, store: KeyframeStore, config: IndexConfig,
                 readonly: bool, lock_fd: int | None) -> None:
        self.path = path
        self.manifest = manifest
        self.config = config
        self.readonly = readonly
        self._store = store
        self._lock_fd = lock_fd
        self._mutex = threading.RLock()
        self._rows: dict[int, Row] = {r.id: r for r in store.rows()}
        self._index: ExactIndex | ApproximateIndex | None = ExactIndex(manifest.dim)
        self._dirty = False
        self._closed = False
        self.replaced: Path | None = None
        self.session = -1

    # -- opening --------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike[str], dim: int | None = None,
             fingerprint: Fingerprint = None, *, preprocessing: dict[str, Any] | None = None,
             on_mismatch: str = 'error', readonly: bool = False,
             index: IndexConfig | None = None, synchronous: str = 'full',
             rebuild_index: bool = False, build_index: bool = True,
             start_session: bool = True) -> DescriptorMap:
        """Open the map at ``path``, creating it when absent (``dim`` is then required).

        Args:
            path: the map directory.
            dim: descriptor dimension the caller will add/search; checked against the map.
            fingerprint: model fingerprint (a string or a dict such as ``{'base': sha,
                'dad': sha}``); None skips the check.
            preprocessing: preprocessing settings the descriptors depend on; stored on
                creation and compared on open when given.
            on_mismatch: 'error' raises MapMismatchError; 'new' moves the old map aside to
                ``PATH.replaced-<time>`` (nothing is deleted) and starts an empty one.
            readonly: no session, no writes, no lock (for tools and evaluation).
            index: search settings (exact below ``approximate_above`` keyframes); None uses
                the settings stored with the map (defaults for a new one). Given settings are
                stored for the next open when the map is writable.
            synchronous: 'full' (fsync every add: survives power loss) or 'normal' (survives
                a killed process, faster).
            rebuild_index: ignore any stored index and rebuild it from the database.
            build_index: False opens records only (info/export tools); searching then fails.
            start_session: False for maintenance opens that add nothing (``add`` then fails).

        Raises:
            MapMismatchError: dim, fingerprint or preprocessing differ (names both sides).
            MapCorruptError: a map file is damaged; nothing is overwritten.
            MapLockedError: another process has the map open for writing.

        """
        if on_mismatch not in MISMATCH_POLICIES:
            msg = f'on_mismatch must be one of {MISMATCH_POLICIES}, not {on_mismatch!r}'
            raise MapError(msg)
        if not build_index and not readonly:
            msg = 'build_index=False is only for read-only opens'
            raise MapError(msg)
        root = Path(path)
        wanted_fp = normalize_fingerprint(fingerprint)
        replaced: Path | None = None
        if _is_map(root):
            manifest = read_manifest(root / MANIFEST_NAME)
            try:
                manifest.check(dim, fingerprint, root)
                _check_preprocessing(manifest, preprocessing, root)
            except MapMismatchError:
                if on_mismatch == 'error' or readonly:
                    raise
                replaced = _move_aside(root)
                LOG.warning('map %s did not match the model; moved it to %s', root, replaced)
                manifest = cls._create(root, dim, wanted_fp, preprocessing,
                                       index or IndexConfig())
        else:
            if readonly:
                msg = f'no map at {root}'
                raise MapError(msg)
            manifest = cls._create(root, dim, wanted_fp, preprocessing,
                                   index or IndexConfig())
        config = index or IndexConfig.from_dict(manifest.index)
        set_threads(config.threads)
        lock_fd = None if readonly else _lock(root)
        try:
            if not readonly and manifest.index != config.to_dict():
                manifest = replace(manifest, index=config.to_dict())
                write_manifest(root / MANIFEST_NAME, manifest)
            db_path = root / DB_NAME
            create = not db_path.exists()
            if create and (readonly or (root / INDEX_NAME).exists()):
                msg = f'map database {db_path} is missing'
                raise MapCorruptError(msg)
            store = KeyframeStore(db_path, manifest.dim, readonly=readonly,
                                  synchronous=synchronous, create=create)
            try:
                made = cls(root, manifest, store, config, readonly, lock_fd)
                if build_index:
                    made._build_index(use_stored=not rebuild_index)
                else:
                    made._index = None
                # Only now, with everything checked, does opening write anything.
                if not readonly and start_session:
                    made.session = store.new_session()
            except BaseException:
                store.close()
                raise
        except BaseException:
            _unlock(lock_fd)
            raise
        made.replaced = replaced
        return made

    @staticmethod
    def _create(root: Path, dim: int | None, fingerprint: dict[str, Any] | None,
                preprocessing: dict[str, Any] | None, config: IndexConfig) -> Manifest:
        if dim is None:
            msg = f'no map at {root}: give the descriptor dim to create one'
            raise MapError(msg)
        if int(dim) < 1:
            msg = f'descriptor dim must be positive, not {dim}'
            raise MapError(msg)
        if root.exists() and not root.is_dir():
            msg = f'map path {root} exists and is not a directory'
            raise MapError(msg)
        if root.is_dir() and any(root.iterdir()):
            msg = (f'{root} is a non-empty directory without a map manifest; refusing to '
                   'create a map in it')
            raise MapCorruptError(msg)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            msg = f'cannot create map directory {root}: {err}'
            raise MapError(msg) from None
        manifest = Manifest(dim=int(dim), fingerprint=fingerprint,
                            preprocessing=dict(preprocessing or {}), index=config.to_dict())
        # Manifest first: a crash before the database exists leaves an empty, valid map.
        write_manifest(root / MANIFEST_NAME, manifest)
        return manifest

    def _build_index(self, use_stored: bool) -> None:
        """Load the stored index if it agrees with the database, else rebuild it."""
        index_path = self.path / INDEX_NAME
        threshold = self.config.approximate_above
        if threshold is None or len(self._rows) < threshold:
            self._fill_exact()
            if index_path.exists() and not self.readonly:
                index_path.unlink()
            return
        if use_stored and index_path.exists():
            stored = ApproximateIndex.load(index_path, self.manifest.dim)
            if stored.matches(self.config) and self._catch_up(stored):
                return
            LOG.info('map index %s is stale or built with other settings; rebuilding',
                     index_path)
        self._train_approximate()

    def _fill_exact(self) -> None:
        exact = ExactIndex(self.manifest.dim)
        for ids, vecs in self._store.iter_vectors():
            exact.add(ids, vecs)
        if len(exact) != len(self._rows):
            msg = (f'map database {self._store.path} has {len(self._rows)} keyframes but '
                   f'{len(exact)} descriptors')
            raise MapCorruptError(msg)
        self._index = exact

    def _catch_up(self, stored: ApproximateIndex) -> bool:
        """Append records newer than the stored index; False when it is not a prefix."""
        held = stored.ids()
        newest = int(held.max()) if len(held) else 0
        older = [k for k in self._rows if k <= newest]
        if len(older) != len(held) or not np.array_equal(np.sort(held), np.sort(older)):
            return False
        missing = sorted(k for k in self._rows if k > newest)
        if missing:
            stored.add(np.array(missing, dtype=np.int64), self._store.vectors(missing))
            self._dirty = True
        self._index = stored
        if self._dirty:
            self._save_index()
        return True

    def _train_approximate(self) -> None:
        """Fit the PCA on a sample of stored descriptors and insert every one."""
        started = time.perf_counter()
        ids = np.array(sorted(self._rows), dtype=np.int64)
        rng = np.random.default_rng(0)
        take = min(len(ids), self.config.train_size)
        sample_ids = np.sort(rng.choice(ids, size=take, replace=False))
        index = ApproximateIndex.train(self.config, self.manifest.dim,
                                       self._store.vectors(sample_ids.tolist()))
        # Project everything first (n x reduced floats, ~50 MB at 100k) and insert in one
        # shuffled batch: HNSW graphs built in trajectory order are poor.
        id_parts, code_parts = [], []
        for batch_ids, vecs in self._store.iter_vectors(batch=4096):
            id_parts.append(batch_ids)
            code_parts.append(index.project(vecs))
        count = sum(len(p) for p in id_parts)
        if count:
            index.add_codes(np.concatenate(id_parts), np.concatenate(code_parts), shuffle=True)
        if count != len(self._rows):
            msg = (f'map database {self._store.path} has {len(self._rows)} keyframes but '
                   f'{count} descriptors')
            raise MapCorruptError(msg)
        self._index = index
        self._dirty = True
        self._save_index()
        LOG.info('built %s index of %d keyframes in %.1f s', index.kind, count,
                 time.perf_counter() - started)

    def _save_index(self) -> None:
        if self.readonly or not isinstance(self._index, ApproximateIndex) or not self._dirty:
            return
        self._index.save(self.path / INDEX_NAME)
        self._dirty = False

    # -- properties -----------------------------------------------------------------------

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self.manifest.dim

    @property
    def fingerprint(self) -> dict[str, Any] | None:
        """The model fingerprint the map was built with (normalised)."""
        return self.manifest.fingerprint

    @property
    def index_kind(self) -> str:
        """'exact', 'pca-sq8', 'pca-flat', 'hnsw', or 'none' (``build_index=False``)."""
        return 'none' if self._index is None else self._index.kind

    def _searchable(self) -> ExactIndex | ApproximateIndex:
        if self._closed:
            msg = f'map {self.path} is closed'
            raise MapError(msg)
        if self._index is None:
            msg = f'map {self.path} was opened without its search index'
            raise MapError(msg)
        return self._index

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

    def _vector(self, descriptor: Any) -> np.ndarray:
        vec = np.asarray(descriptor, dtype=np.float32)
        if vec.ndim == 2 and vec.shape[0] == 1:
            vec = vec[0]
        if vec.shape != (self.dim,):
            msg = (f'descriptor has shape {tuple(np.shape(descriptor))} but map {self.path} '
                   f'holds {self.dim}-d descriptors')
            raise MapMismatchError(msg)
        return self._unit(vec[None])[0]

    def _unit(self, vecs: np.ndarray) -> np.ndarray:
        if not np.all(np.isfinite(vecs)):
            msg = 'descriptor contains NaN or infinite values'
            raise MapError(msg)
        norms = np.linalg.norm(vecs.astype(np.float64), axis=1, keepdims=True)
        if np.any(norms <= 1e-12):
            msg = 'descriptor is all zeros and cannot be normalised'
            raise MapError(msg)
        return (vecs / norms).astype(np.float32)

    def _writable(self, adding: bool = False) -> None:
        if self._closed:
            msg = f'map {self.path} is closed'
            raise MapError(msg)
        if self.readonly:
            msg = f'map {self.path} is open read-only'
            raise MapError(msg)
        if adding and self.session < 0:
            msg = f'map {self.path} was opened without a session; it cannot take keyframes'
            raise MapError(msg)

    def add(self, descriptor: Any, stamp: float, pose: Any = None, frame_id: str = '', *,
            attachments: Mapping[str, bytes] | None = None) -> int:
        """Store one keyframe; it is committed (durable) when this returns.

        Args:
            descriptor: [dim] float descriptor (L2-normalised on the way in).
            stamp: time in seconds (sensor clock).
            pose: optional Pose-like object or 7 numbers (xyz, quaternion xyzw).
            frame_id: optional frame name of the pose.
            attachments: named blobs stored with the keyframe in the same transaction (for
                example its local features); the map never interprets the bytes.

        Returns:
            The keyframe id (ids only grow, across sessions and resets).

        """
        return self.add_many([descriptor], [stamp], [pose], [frame_id],
                             attachments=[attachments])[0]

    def add_many(self, descriptors: Any, stamps: Sequence[float],
                 poses: Sequence[Any] | None = None,
                 frame_ids: Sequence[str] | None = None, *,
                 attachments: Sequence[Mapping[str, bytes] | None] | None = None) -> list[int]:
        """Store several keyframes in one transaction (all or none); returns their ids.

        ``attachments`` holds one mapping (or None) per keyframe, as in ``add``.
        """
        vecs = np.asarray(descriptors, dtype=np.float32)
        if vecs.ndim != 2 or vecs.shape[1] != self.dim:
            msg = (f'descriptors have shape {vecs.shape} but map {self.path} holds '
                   f'{self.dim}-d descriptors')
            raise MapMismatchError(msg)
        count = len(vecs)
        poses = list(poses) if poses is not None else [None] * count
        frame_ids = list(frame_ids) if frame_ids is not None else [''] * count
        blobs = list(attachments) if attachments is not None else [None] * count
        if not len(stamps) == len(poses) == len(frame_ids) == len(blobs) == count:
            msg = ('descriptors, stamps, poses, frame ids and attachments must have the same '
                   'length')
            raise MapError(msg)
        vecs = self._unit(vecs)
        clean_stamps = [_stamp(s) for s in stamps]
        clean_poses = [pose_values(p) for p in poses]
        clean_blobs = [attachment_values(b) for b in blobs]
        with self._mutex:
            self._writable(adding=True)
            ids = self._store.insert(
                NewKeyframe(vecs[i], clean_stamps[i], self.session, str(frame_ids[i]),
                            clean_poses[i], clean_blobs[i])
                for i in range(count))
            for i, key in enumerate(ids):
                self._rows[key] = Row(key, clean_stamps[i], self.session, str(frame_ids[i]),
                                      clean_poses[i])
            self._index.add(np.array(ids, dtype=np.int64), vecs)
            self._dirty = True
            threshold = self.config.approximate_above
            if isinstance(self._index, ExactIndex) and threshold is not None \
                    and len(self._rows) >= threshold:
                self._train_approximate()
        return ids

    def remove(self, ids: Iterable[int]) -> int:
        """Delete keyframes by id (durable on return); returns how many existed."""
        wanted = {int(k) for k in ids}
        with self._mutex:
            self._writable()
            keys = sorted(wanted & set(self._rows))
            if not keys:
                return 0
            gone = self._store.delete(keys)
            for key in keys:
                del self._rows[key]
            threshold = self.config.approximate_above
            if isinstance(self._index, ApproximateIndex) and (
                    threshold is None or len(self._rows) < threshold):
                self._fill_exact()
                (self.path / INDEX_NAME).unlink(missing_ok=True)
            elif isinstance(self._index, ApproximateIndex) and not self._index.removable:
                self._train_approximate()
            else:
                self._index.remove(np.array(keys, dtype=np.int64))
                self._dirty = True
                self._save_index()  # removals are rare: keep the file in step at once
            return gone

    def reset(self) -> int:
        """Delete every keyframe (sessions and the id counter are kept); returns how many."""
        with self._mutex:
            self._writable()
            gone = self._store.delete(None)
            self._rows.clear()
            self._index = ExactIndex(self.dim)
            (self.path / INDEX_NAME).unlink(missing_ok=True)
            self._dirty = False
            return gone

    def save(self) -> None:
        """Write the approximate index (records are already durable) and checkpoint the WAL."""
        with self._mutex:
            if self._closed or self.readonly:
                return
            self._save_index()
            self._store.checkpoint()

    def compact(self) -> None:
        """Rebuild the search index from the database (refits the PCA on current data)."""
        with self._mutex:
            self._writable()
            threshold = self.config.approximate_above
            if threshold is not None and len(self._rows) >= threshold:
                self._train_approximate()
            else:
                self._fill_exact()
                (self.path / INDEX_NAME).unlink(missing_ok=True)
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
                _unlock(self._lock_fd)
                self._lock_fd = None

    # -- reading --------------------------------------------------------------------------

    def next_id(self) -> int:
        """Return the id the next ``add`` will get (to label a query before its insert)."""
        with self._mutex:
            return self._store.next_id()

    def _match(self, key: int, score: float) -> Match:
        row = self._rows[key]
        return Match(id=key, score=float(score), stamp=row.stamp, session=row.session,
                     pose=make_pose(row.pose), frame_id=row.frame_id)

    def _ranked(self, queries: np.ndarray, n: int,
                allow: Callable[[int], bool] | None = None) -> list[list[tuple[int, float]]]:
        """Exact top-n (id, score) per query, best first, among ids ``allow`` accepts.

        ``allow`` looks at metadata only, so the approximate path drops ineligible ids before
        it reads their descriptors for the re-rank.
        """
        index = self._searchable()
        if isinstance(index, ExactIndex):
            scores, ids = index.search(queries, n)
            return [[(int(k), float(s)) for k, s in zip(row_ids, row_scores, strict=True)
                     if k >= 0 and (allow is None or allow(int(k)))]
                    for row_ids, row_scores in zip(ids, scores, strict=True)]
        short = index.shortlist(queries, max(n, self.config.rerank), self.config.ef_search)
        out = []
        for query, row_ids in zip(queries, short, strict=True):
            keys = [int(k) for k in row_ids if k >= 0 and int(k) in self._rows
                    and (allow is None or allow(int(k)))]
            if not keys:
                out.append([])
                continue
            exact = row_dots(self._store.vectors(keys), query)
            order = np.argsort(-exact, kind='stable')[:n]
            out.append([(keys[i], float(exact[i])) for i in order])
        return out

    def search(self, descriptor: Any, k: int = 1, *, min_score: float | None = None,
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
        query = self._vector(descriptor)
        excluded = {int(k) for k in exclude_ids}

        def allow(key: int) -> bool:
            row = self._rows[key]
            return not (key in excluded
                        or (max_stamp is not None and row.stamp > max_stamp)
                        or (session is not None and row.session != session)
                        or (exclude_session is not None and row.session == exclude_session))

        with self._mutex:
            self._searchable()
            total = len(self._rows)
            if k < 1 or total == 0:
                return []
            n = min(total, max(k, 1) * 4 + len(excluded))
            while True:
                found: list[Match] = []
                ranked = self._ranked(query[None], n, allow)[0]
                for key, score in ranked:
                    if min_score is not None and score < min_score:
                        break
                    match = self._match(key, score)
                    if where is None or where(match):
                        found.append(match)
                        if len(found) == k:
                            return found
                exhausted = (n >= total or (min_score is not None and ranked
                                            and ranked[-1][1] < min_score))
                if exhausted:
                    return found
                n = min(total, n * 4)

    def search_batch(self, descriptors: Any, k: int = 1) -> list[list[Match]]:
        """Unfiltered top-k for several descriptors [n, dim] at once (evaluation)."""
        vecs = np.asarray(descriptors, dtype=np.float32)
        if vecs.ndim != 2 or vecs.shape[1] != self.dim:
            msg = f'descriptors have shape {vecs.shape}; this map is {self.dim}-d'
            raise MapMismatchError(msg)
        vecs = self._unit(vecs)
        with self._mutex:
            if not self._rows or k < 1:
                return [[] for _ in vecs]
            ranked = self._ranked(vecs, min(k, len(self._rows)))
            return [[self._match(key, score) for key, score in row] for row in ranked]

    def descriptor(self, key: int) -> np.ndarray:
        """Return the stored descriptor [dim] of keyframe ``key`` (KeyError when absent)."""
        with self._mutex:
            if int(key) not in self._rows:
                raise KeyError(f'no keyframe {key} in map {self.path}')
            return self._store.vectors([int(key)])[0].copy()

    def record(self, key: int, descriptor: bool = False) -> Record:
        """One keyframe's record (KeyError when absent)."""
        with self._mutex:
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
            if key is not None:
                self._check_keyframe(key)
            return self._store.attachment_names(None if key is None else int(key))

    def _check_keyframe(self, key: int) -> None:
        if self._closed:
            msg = f'map {self.path} is closed'
            raise MapError(msg)
        if int(key) not in self._rows:
            raise KeyError(f'no keyframe {key} in map {self.path}')

    def ids(self) -> list[int]:
        """Every keyframe id, ascending."""
        with self._mutex:
            return sorted(self._rows)

    def records(self, descriptors: bool = False, batch: int = 1024) -> Iterator[Record]:
        """Every keyframe in id order; descriptors are read a batch at a time when asked."""
        keys = self.ids()
        for start in range(0, len(keys), batch):
            chunk = keys[start:start + batch]
            with self._mutex:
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
            return [s for s, _ in self._store.sessions()]

    def export(self, out: str | os.PathLike[str]) -> Path:
        """Write every record and descriptor to one ``.npz`` (written atomically)."""
        import json
        import tempfile

        keys = self.ids()
        vecs = np.empty((len(keys), self.dim), dtype=np.float32)
        poses = np.full((len(keys), 7), np.nan)
        stamps = np.empty(len(keys))
        sessions = np.empty(len(keys), dtype=np.int64)
        frames = []
        for i, rec in enumerate(self.records(descriptors=True)):
            vecs[i] = rec.descriptor
            stamps[i] = rec.stamp
            sessions[i] = rec.session
            frames.append(rec.frame_id)
            if rec.pose is not None:
                poses[i] = np.concatenate([rec.pose.position, rec.pose.orientation])
        target = Path(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        handle, tmp = tempfile.mkstemp(dir=target.parent, suffix='.npz.tmp')
        os.close(handle)
        try:
            with open(tmp, 'wb') as handle:  # a handle: np.savez would append '.npz' to a name
                np.savez(handle, ids=np.array(keys, dtype=np.int64), descriptors=vecs,
                         stamps=stamps, sessions=sessions, poses=poses,
                         frame_ids=np.array(frames, dtype=str),
                         manifest=np.array(json.dumps(self.manifest.to_json())))
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, target)
        except OSError as err:
            Path(tmp).unlink(missing_ok=True)
            msg = f'cannot write {target}: {err}'
            raise MapError(msg) from None
        return target

    def stats(self) -> dict[str, Any]:
        """Report counts, model, index and sizes as plain JSON-able values."""
        with self._mutex:
            sessions = self._store.sessions()
            disk = {p.name: p.stat().st_size for p in self.path.iterdir() if p.is_file()}
            per_session: dict[int, int] = {}
            for row in self._rows.values():
                per_session[row.session] = per_session.get(row.session, 0) + 1
            return {
                'path': str(self.path),
                'count': len(self._rows),
                'dim': self.dim,
                'fingerprint': self.fingerprint,
                'preprocessing': self.manifest.preprocessing,
                'sessions': len(sessions),
                'keyframes_per_session': {str(k): v for k, v in sorted(per_session.items())},
                'current_session': self.session,
                'index': self._index_stats(),
                'attachments': {name: {'keyframes': use.keyframes, 'bytes': use.bytes}
                                for name, use in self._store.attachment_usage().items()},
                'disk_bytes': sum(disk.values()),
                'files': disk,
                'next_id': self._store.next_id(),
            }

    def _index_stats(self) -> dict[str, Any]:
        settings = self.config.to_dict()
        if self._index is not None:
            return {'kind': self._index.kind, 'entries': len(self._index),
                    'memory_bytes': self._index.nbytes(), 'settings': settings}
        index_path = self.path / INDEX_NAME
        if index_path.exists():
            stored = ApproximateIndex.load(index_path, self.dim)
            return {'kind': stored.kind, 'entries': len(stored),
                    'in_sync': bool(np.array_equal(np.sort(stored.ids()),
                                                   np.array(sorted(self._rows)))),
                    'settings': settings}
        threshold = self.config.approximate_above
        exact = threshold is None or len(self._rows) < threshold
        return {'kind': 'exact' if exact else 'missing', 'entries': len(self._rows) if exact
                else 0, 'settings': settings}

    def verify(self) -> list[str]:
        """Deep check that database, index and manifest agree; returns the problems found."""
        with self._mutex:
            self.save()  # a writable map's unsaved index is not a problem: write it first
            problems = self._store.integrity_problems()
            index_path = self.path / INDEX_NAME
            held = np.sort(self._searchable().ids())
            rows = np.array(sorted(self._rows), dtype=np.int64)
            if not np.array_equal(held, rows):
                problems.append(f'search index holds {len(held)} ids but the database has '
                                f'{len(rows)} keyframes')
            if isinstance(self._index, ApproximateIndex) and index_path.exists():
                stored = ApproximateIndex.load(index_path, self.dim)
                if not np.array_equal(np.sort(stored.ids()), rows):
                    problems.append(f'{index_path} is stale: {len(stored)} entries for '
                                    f'{len(rows)} keyframes (run `dad_ros map compact`)')
            elif index_path.exists() and self.readonly:
                problems.append(f'{index_path} exists but the map is below the approximate '
                                'threshold (run `dad_ros map compact`)')
            sample = rows[:: max(1, len(rows) // 256)].tolist()
            if sample:
                vecs = self._store.vectors(sample)
                norms = np.linalg.norm(vecs, axis=1)
                if not np.all(np.isfinite(vecs)) or np.any(np.abs(norms - 1) > 1e-3):
                    problems.append(f'{self._store.path}: stored descriptors are not finite '
                                    'unit vectors')
            return problems


def _is_map(root: Path) -> bool:
    return (root / MANIFEST_NAME).exists() or (root / DB_NAME).exists()


def _check_preprocessing(manifest: Manifest, preprocessing: dict[str, Any] | None,
                         root: Path) -> None:
    if not preprocessing or not manifest.preprocessing:
        return
    import json

    wanted = json.loads(json.dumps(preprocessing, sort_keys=True))
    if wanted != manifest.preprocessing:
        msg = (f'map {root} was built with preprocessing {json.dumps(manifest.preprocessing)} '
               f'but the model uses {json.dumps(wanted)}; open it with on_mismatch="new" to '
               'start a new map')
        raise MapMismatchError(msg)


def _move_aside(root: Path) -> Path:
    stamp = time.strftime('%Y%m%dT%H%M%S')
    target = root.with_name(f'{root.name}.replaced-{stamp}')
    suffix = 1
    while target.exists():
        target = root.with_name(f'{root.name}.replaced-{stamp}-{suffix}')
        suffix += 1
    fd = _lock(root)
    try:
        os.rename(root, target)
    except OSError as err:
        msg = f'cannot move the old map {root} aside: {err}'
        raise MapError(msg) from None
    finally:
        _unlock(fd)
    return target


def _lock(root: Path) -> int:
    path = root / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        msg = f'cannot open map lock {path}: {err}'
        raise MapError(msg) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        msg = f'map {root} is open for writing by another process'
        raise MapLockedError(msg) from None
    return fd


def _unlock(fd: int | None) -> None:
    if fd is None:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def attachment_values(attachments: Mapping[str, bytes] | None) -> dict[str, bytes]:
    """Check one keyframe's attachments before anything is written; bytes-likes become bytes."""
    if attachments is None:
        return {}
    if not isinstance(attachments, Mapping):
        msg = f'attachments must be a mapping of names to bytes, not {type(attachments).__name__}'
        raise MapError(msg)
    clean = {}
    for name, data in attachments.items():
        if not isinstance(name, str) or not name:
            msg = f'attachment names must be non-empty strings, not {name!r}'
            raise MapError(msg)
        if not isinstance(data, (bytes, bytearray, memoryview)):
            msg = f'attachment {name!r} must be bytes, not {type(data).__name__}'
            raise MapError(msg)
        clean[name] = bytes(data)
    return clean


def _stamp(value: Any) -> float:
    try:
        stamp = float(value)
    except (TypeError, ValueError):
        msg = f'keyframe stamp must be a number of seconds, not {value!r}'
        raise MapError(msg) from None
    if not math.isfinite(stamp):
        msg = f'keyframe stamp must be finite, not {stamp}'
        raise MapError(msg)
    return stamp
