"""Offline first: upload a robot's embedded map to the fleet map, download the others' codes.

A forest has no network, so a robot writes its embedded map and syncs when it has a link. The
upload is idempotent and resumable: rows go up in id order, a batch per transaction, and
``ON CONFLICT (robot, local_id) DO NOTHING`` makes a repeated or interrupted sync add each
keyframe exactly once. The download keeps, per other robot's keyframe, its fleet code and
metadata (about 200 B + the code) in ``LOCAL.fleet.npz`` so cross-robot candidates can be found
while disconnected; full descriptors and features are fetched only for candidates.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np

from dad_ros.mapping.descriptor_map import DescriptorMap
from dad_ros.mapping.errors import MapMismatchError
from dad_ros.mapping.postgres import FleetKeyframe, PostgresMap
from dad_ros.mapping.records import pose_values
from dad_ros.util import atomic_path

__all__ = ['SyncReport', 'cache_path', 'resume_mark', 'sync_map', 'upload_keyframes']

#: Local keyframes at or below the fleet's resume mark compared with the fleet's copies.
RESUME_CHECK = 8


@dataclass(frozen=True)
class SyncReport:
    """What one sync did."""

    uploaded: int
    already: int
    downloaded: int
    cache: Path | None


def cache_path(local: str | os.PathLike[str]) -> Path:
    """Where the other robots' codes are kept, next to (never inside) the embedded map."""
    root = Path(local)
    return root.with_name(root.name + '.fleet.npz')


def sync_map(local: str | os.PathLike[str], uri: str, robot: str, *, batch: int = 64,
             limit: int | None = None, download: bool = True) -> SyncReport:
    """Upload ``local``'s keyframes as ``robot`` (at most ``limit``), then download the rest.

    The embedded map is opened read-only, so a running node may keep writing it.
    """
    with DescriptorMap.open_readonly(local) as src, \
            PostgresMap.open(uri, src.dim, src.fingerprint,
                             preprocessing=src.manifest.preprocessing, robot=robot,
                             session=False) as fleet:
        uploaded, already = upload_keyframes(src, fleet, batch, limit)
        cache = None
        downloaded = 0
        if download:
            cache = cache_path(local)
            downloaded = _download(fleet, cache)
    return SyncReport(uploaded, already, downloaded, cache)


def upload_keyframes(src: DescriptorMap, fleet: PostgresMap, batch: int,
                     limit: int | None) -> tuple[int, int]:
    """Send the keyframes after the last one the fleet holds; (new, already there)."""
    last = resume_mark(src, fleet)
    todo = src.ids_after(last, limit)  # indexed: no sort of every id on each upload round
    sessions: dict[int, int] = {}
    uploaded = already = 0
    for start in range(0, len(todo), batch):
        items = []
        for key in todo[start:start + batch]:
            rec = src.record(key, descriptor=True)
            if rec.session not in sessions:
                sessions[rec.session] = fleet.new_session(local_session=rec.session)
            names = src.attachment_names(key)
            blobs = {n: b for n in names if (b := src.attachment(key, n)) is not None}
            assert rec.descriptor is not None
            items.append(FleetKeyframe(rec.descriptor, rec.stamp, sessions[rec.session],
                                       pose_values(rec.pose), rec.frame_id, blobs, key))
        ids = fleet.insert(items)
        uploaded += sum(k is not None for k in ids)
        already += sum(k is None for k in ids)
    return uploaded, already


def resume_mark(src: DescriptorMap, fleet: PostgresMap) -> int:
    """The highest local id the fleet holds of this robot, once it is known to be ``src``'s.

    A robot whose embedded map was deleted and made anew counts from id 1 again: resuming
    after the old map's last id would skip the new keyframes for good, and ``ON CONFLICT``
    would drop those sharing an old id. So the newest local keyframes at or below the mark
    must be in the fleet with the same stamps; a map that shares none of them is refused too
    (rows a robot removed from the fleet are not uploaded again either way).
    """
    last = fleet.last_local_id()
    mine = src.ids_through(last, RESUME_CHECK) if last >= 0 else []
    if not mine:
        return last
    theirs = fleet.local_stamps(mine)
    for key in mine:
        here, there = src.record(key).stamp, theirs.get(key)
        if there is not None and there != here:
            _refuse_resume(src, fleet, last, f'its keyframe {key} is stamped {here:.6f} here '
                           f'and {there:.6f} there')
    if not theirs:
        _refuse_resume(src, fleet, last, f'none of its keyframes {mine[-1]}..{mine[0]} is there')
    return last


def _refuse_resume(src: DescriptorMap, fleet: PostgresMap, last: int, why: str) -> NoReturn:
    msg = (f'fleet map {fleet.location} holds keyframes of robot {fleet.robot!r} up to local '
           f'id {last} from another embedded map than {src.location} ({why}): sync this map '
           'as a new robot name, or remove the old rows from the fleet map first')
    raise MapMismatchError(msg)


def _download(fleet: PostgresMap, cache: Path) -> int:
    """Write every other readable robot's codes and metadata to ``cache`` (atomically)."""
    rows = fleet.codes(exclude_robot=fleet.robot)
    with atomic_path(cache) as tmp, open(tmp, 'wb') as handle:
        np.savez(handle, ids=rows['ids'], robots=rows['robots'], sessions=rows['sessions'],
                 stamps=rows['stamps'], poses=rows['poses'], codes=rows['codes'],
                 projection_version=rows['projection_version'])
    return int(len(rows['ids']))
