"""Crash-safe file replacement: a reader sees the old file or the whole new one, never half.

The data goes to a temporary sibling whose name carries the process id and a random part (two
processes writing the same target never collide), is fsynced, renamed over the target, and the
directory is fsynced so the rename itself survives a power cut.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

PathLike = str | os.PathLike[str]


def fsync_directory(directory: PathLike) -> None:
    """Make a rename, mkdir or unlink in ``directory`` durable (POSIX needs it synced).

    ``atomic_path`` calls it for the files it replaces; callers that rename or create whole
    directories (a map moved aside, a staged output folder) call it themselves. A file system
    that cannot open or sync directories is left alone: the rename is done anyway.
    """
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some file systems do not open directories; the rename is done anyway
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temporary_sibling(path: PathLike) -> Path:
    """A fresh hidden name next to `path`, unique to this process and call.

    It ends in the target's suffix, so writers that pick a format by extension (np.save adds
    .npy, savefig reads .png) write the temporary in the target's format.
    """
    path = Path(path)
    return path.with_name(f'.{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}')


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path to write with any writer (torch.save, np.save, savefig...).

    On success it replaces `path` durably; on an exception it is removed and `path` is left
    untouched.

    Raises:
        OSError: the directory cannot be created or the rename fails.

    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_directory(path.parent)


def atomic_write(path: PathLike, data: bytes | str, encoding: str = 'utf-8') -> Path:
    """Replace `path` with `data` (text is encoded) so a crash never leaves a partial file."""
    payload = data.encode(encoding) if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)
    return Path(path)
