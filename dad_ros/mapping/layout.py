"""The map directory: which file is what, creating one, moving one aside, the writer lock.

A map is a directory::

    PATH/manifest.json      format version, dim, model fingerprint, preprocessing (atomic JSON)
    PATH/keyframes.sqlite   records, descriptors, attachments; WAL mode: the source of truth
    PATH/index.faiss        approximate index (large maps only), rebuilt whenever missing/stale
    PATH/lock               advisory lock: one writer process at a time

Nothing here knows about descriptors or search; it only decides where things live and who may
write them.
"""

from __future__ import annotations

import fcntl
import os
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from dad_ros.mapping.errors import MapCorruptError, MapError, MapLockedError
from dad_ros.mapping.index import INDEX_NAME
from dad_ros.mapping.manifest import MANIFEST_NAME, Manifest, write_manifest
from dad_ros.mapping.store import DB_NAME
from dad_ros.util import fsync_directory

LOCK_NAME = 'lock'


@dataclass(frozen=True)
class MapLayout:
    """The paths of one map directory."""

    root: Path

    @property
    def manifest(self) -> Path:
        """``manifest.json``: what the descriptors mean."""
        return self.root / MANIFEST_NAME

    @property
    def database(self) -> Path:
        """``keyframes.sqlite``: the source of truth."""
        return self.root / DB_NAME

    @property
    def index(self) -> Path:
        """``index.faiss``: the approximate index, when the map is large enough for one."""
        return self.root / INDEX_NAME

    @property
    def lock(self) -> Path:
        """``lock``: the writer's advisory lock file."""
        return self.root / LOCK_NAME

    def exists(self) -> bool:
        """Tell whether a map (or the remains of one) lives here."""
        return self.manifest.exists() or self.database.exists()

    def files(self) -> dict[str, int]:
        """Size in bytes of every file in the directory, by name."""
        return {p.name: p.stat().st_size for p in self.root.iterdir() if p.is_file()}

    def create(self, manifest: Manifest) -> None:
        """Make an empty map directory holding only ``manifest``.

        The manifest is written first: a crash before the database exists leaves an empty,
        valid map. A non-empty directory without a manifest is refused (it is not ours).
        """
        root = self.root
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
        write_manifest(self.manifest, manifest)
        fsync_directory(root.parent)  # the new directory's entry itself

    def move_aside(self) -> Path:
        """Rename the map to ``PATH.replaced-<time>`` (nothing is deleted); return the new path.

        Holds the writer lock across the rename, so a map open for writing elsewhere is never
        moved under its writer.
        """
        stamp = time.strftime('%Y%m%dT%H%M%S')
        root = self.root
        target = root.with_name(f'{root.name}.replaced-{stamp}')
        suffix = 1
        while target.exists():
            target = root.with_name(f'{root.name}.replaced-{stamp}-{suffix}')
            suffix += 1
        with WriterLock.acquire(self):
            try:
                os.rename(root, target)
            except OSError as err:
                msg = f'cannot move the old map {root} aside: {err}'
                raise MapError(msg) from None
        fsync_directory(root.parent)
        return target


class WriterLock:
    """An exclusive, non-blocking ``flock`` on ``PATH/lock`` (the kernel drops it on kill -9)."""

    def __init__(self, fd: int) -> None:
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, layout: MapLayout) -> WriterLock:
        """Take the lock or raise MapLockedError at once (a second writer never waits)."""
        path = layout.lock
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            msg = f'cannot open map lock {path}: {err}'
            raise MapError(msg) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            msg = f'map {layout.root} is open for writing by another process'
            raise MapLockedError(msg) from None
        return cls(fd)

    def release(self) -> None:
        """Drop the lock (safe to call twice)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def __enter__(self) -> WriterLock:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.release()

