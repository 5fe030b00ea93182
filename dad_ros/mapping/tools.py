"""Offline tools over an open map: export to .npz, statistics, and the deep consistency check.

They back ``dad_ros map export|info|verify`` and the matching ``DescriptorMap`` methods. Each
takes the map's parts explicitly (database, layout, index), reads only, and is called with the
map's lock held.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from dad_ros.mapping.errors import MapError
from dad_ros.mapping.layout import MapLayout
from dad_ros.mapping.lifecycle import SearchIndex
from dad_ros.mapping.manifest import Manifest
from dad_ros.mapping.records import IndexStats, MapStats, PoseInput, Record
from dad_ros.mapping.store import KeyframeStore, Row
from dad_ros.util import atomic_path


def export_npz(out: str | os.PathLike[str], manifest: Manifest,
               records: Iterable[Record], count: int) -> Path:
    """Write ``count`` records (with descriptors) and the manifest to one ``.npz``, atomically.

    Attachments are not exported: they are the producer's business, not part of the map's
    descriptor record.
    """
    vecs = np.empty((count, manifest.dim), dtype=np.float32)
    poses = np.full((count, 7), np.nan)
    stamps = np.empty(count)
    sessions = np.empty(count, dtype=np.int64)
    keys = np.empty(count, dtype=np.int64)
    frames = []
    for i, rec in enumerate(records):
        keys[i] = rec.id
        vecs[i] = rec.descriptor
        stamps[i] = rec.stamp
        sessions[i] = rec.session
        frames.append(rec.frame_id)
        if rec.pose is not None:
            poses[i] = np.concatenate([rec.pose.position, rec.pose.orientation])
    target = Path(out)
    try:
        with atomic_path(target) as tmp, open(tmp, 'wb') as handle:
            # A handle, not a name: np.savez would append '.npz' to a name without it.
            np.savez(handle, ids=keys, descriptors=vecs, stamps=stamps, sessions=sessions,
                     poses=poses, frame_ids=np.array(frames, dtype=str),
                     manifest=np.array(json.dumps(manifest.to_json())))
    except OSError as err:
        msg = f'cannot write {target}: {err}'
        raise MapError(msg) from None
    return target


class _Importer(Protocol):
    """What ``import_npz`` needs of a map (either backend)."""

    @property
    def dim(self) -> int: ...  # noqa: D102

    def add_many(self, descriptors: ArrayLike, stamps: Sequence[float] | npt.NDArray[np.float64],  # noqa: D102
                 poses: Sequence[PoseInput] | None = None,
                 frame_ids: Sequence[str] | None = None) -> list[int]: ...


def import_npz(target: _Importer, source: str | os.PathLike[str], batch: int = 512) -> int:
    """Add the records of an ``export`` file to ``target`` (any map), a batch per transaction.

    Ids are the target's own (a fleet map assigns them); stamps, poses and frame ids are kept.
    """
    try:
        data = np.load(Path(source), allow_pickle=False)
        vecs, stamps = data['descriptors'], data['stamps']
        poses, frames = data['poses'], data['frame_ids']
    except (OSError, KeyError, ValueError) as err:
        msg = f'cannot read map export {source}: {err}'
        raise MapError(msg) from None
    if vecs.ndim != 2 or vecs.shape[1] != target.dim:
        msg = f'{source} holds {vecs.shape[-1]}-d descriptors, the map {target.dim}-d'
        raise MapError(msg)
    total = 0
    for start in range(0, len(vecs), batch):
        end = start + batch
        pose_list = [None if np.isnan(p).any() else p for p in poses[start:end]]
        total += len(target.add_many(vecs[start:end], stamps[start:end], pose_list,
                                     [str(f) for f in frames[start:end]]))
    return total


def map_stats(layout: MapLayout, manifest: Manifest, store: KeyframeStore,
              rows: Iterable[Row], index: IndexStats, session: int) -> MapStats:
    """Counts, model, index, attachments and sizes as plain JSON-able values."""
    per_session: dict[int, int] = {}
    count = 0
    for row in rows:
        per_session[row.session] = per_session.get(row.session, 0) + 1
        count += 1
    disk = layout.files()
    return {
        'path': str(layout.root),
        'count': count,
        'dim': manifest.dim,
        'fingerprint': manifest.fingerprint,
        'preprocessing': manifest.preprocessing,
        'sessions': len(store.sessions()),
        'keyframes_per_session': {str(k): v for k, v in sorted(per_session.items())},
        'current_session': session,
        'index': index,
        'attachments': {name: {'keyframes': use.keyframes, 'bytes': use.bytes}
                        for name, use in store.attachment_usage().items()},
        'disk_bytes': sum(disk.values()),
        'files': disk,
        'next_id': store.next_id(),
    }


def map_problems(store: KeyframeStore, index: SearchIndex, ids: Sequence[int]) -> list[str]:
    """Deep check that database, attachments, index and manifest agree (reads every page)."""
    problems = store.integrity_problems()
    problems += index.file_problems(ids)
    rows = sorted(ids)
    sample = rows[:: max(1, len(rows) // 256)]
    if sample:
        vecs = store.vectors(sample)
        norms = np.linalg.norm(vecs, axis=1)
        if not np.all(np.isfinite(vecs)) or np.any(np.abs(norms - 1) > 1e-3):
            problems.append(f'{store.path}: stored descriptors are not finite unit vectors')
    return problems
