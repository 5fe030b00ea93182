"""Frame caches: every traversal preprocessed once into memory-mapped arrays.

Bags and sequence folders are decoded once per cache folder (reused on resume, and by every run
that shares a `--cache-dir`); training then reads network-ready tensors by index without
touching the sources again. A folder is named by the traversal's content signature and how it
is read (`traversal_key`) and holds the frames' RGB, poses and stamps, plus one file per depth
(source and normalisation); arrays are written frame by frame, so building one holds a frame
in memory, not the traversal, and concurrent builders take turns on the folder's lock.
Evaluation keys its own descriptor caches with the same `source_name` / `source_signature` /
`cache_key` and refuses unusable frames with the same `check_frame`, so both read a traversal
alike.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import struct
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, BinaryIO, Protocol

import numpy as np
import numpy.typing as npt

from dad_ros.data.frame import Frame
from dad_ros.data.source import BAG_SUFFIXES
from dad_ros.errors import BagDataError, ConfigError
from dad_ros.util import atomic_path

if TYPE_CHECKING:
    from dad_ros.model.preprocess import Preprocessor

#: Bumped whenever the cache layout changes, so stale caches are rebuilt (2: RGB and each
#: depth in files of their own, the RGB folder keyed without the depth settings).
CACHE_VERSION = 2
#: Version of the per-image DAv2 depth files (`CachedDepth`): unchanged by CACHE_VERSION 2, so
#: depth computed before it (the expensive network pass) is still found.
DEPTH_CACHE_VERSION = 1
#: Preprocessing settings the RGB arrays depend on (the rest only change depth).
RGB_SETTINGS = ('image_size', 'resize')
#: The lock file in a cache folder (held while arrays are built; no reader needs it).
LOCK_NAME = 'lock'
NPY_MAGIC = b'\x93NUMPY'
#: Bytes reserved for the header of an array written row by row (a multiple of 64, as the
#: format aligns data; room for a 4-dimensional shape with 19-digit sizes).
NPY_HEADER_BYTES = 192

#: Wraps the frame iterator in a progress bar: (frames, description) -> the same frames.
Progress = Callable[[Iterable[Frame], str], Iterable[Frame]]
#: float32 depth [H, W] of one frame, as a `DepthSource` gives it.
DepthImage = npt.NDArray[np.float32]
Topics = dict[str, str | None]


class DepthSource(Protocol):
    """Where a frame's depth comes from: the recorded image, or a depth model.

    `key` is part of the cache key ('sensor', or a depth model's fingerprint such as
    `dad_ros.depth.Dav2Depth`'s), so caches built from different depth never mix.
    """

    key: str

    def __call__(self, frame: Frame) -> DepthImage | None:
        """Depth [H, W] float32 for a frame (NaN or <= 0: no measurement), or None.

        Metres, or a relative model's inverse depth (normalised with depth_norm relative).
        """
        ...


class SensorDepth:
    """The depth image recorded with the frame."""

    key = 'sensor'

    def __call__(self, frame: Frame) -> DepthImage | None:
        """The frame's own depth, or None when the source recorded none."""
        return frame.depth


SENSOR_DEPTH = SensorDepth()


class CachedDepth:
    """A `DepthSource` that computes each frame's depth once and keeps it on disk.

    Depth from a model is a function of the image and the model alone, so one file per (model
    key, RGB digest) serves every later run: another image size or normalisation in training,
    another DAD checkpoint in evaluation. Only the costly part (the depth network) is saved;
    the frame caches still hold the preprocessed arrays. `computed` and `reused` count calls.

    Args:
        source: The depth model (its `key` names the folder and stays this source's key).
        root: Folder holding one subfolder per model key.

    """

    def __init__(self, source: DepthSource, root: Path) -> None:
        self.source = source
        self.key = source.key
        self.folder = Path(root) / f'depth-{cache_key([DEPTH_CACHE_VERSION, source.key])}'
        self.computed = 0
        self.reused = 0

    def path(self, rgb: npt.NDArray[np.uint8]) -> Path:
        """File of an image's depth: named by the sha256 of its shape and pixels."""
        pixels = np.ascontiguousarray(rgb)
        digest = hashlib.sha256(f'{pixels.shape}{pixels.dtype.str}'.encode())
        digest.update(pixels.tobytes())
        return self.folder / f'{digest.hexdigest()[:32]}.npy'

    def __call__(self, frame: Frame) -> DepthImage | None:
        """The stored depth of the frame's image, or the source's (then stored)."""
        path = self.path(frame.rgb)
        if path.is_file():
            try:
                depth = np.load(path, allow_pickle=False)
            except (OSError, ValueError):
                depth = None  # damaged: computed again and replaced
            if depth is not None and depth.shape == frame.rgb.shape[:2]:
                self.reused += 1
                return depth
        depth = self.source(frame)
        if depth is None:
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        _save(path, np.asarray(depth, dtype=np.float32))
        self.computed += 1
        return depth


def source_name(path: str | Path) -> str:
    """Name of a traversal: the folder name, or the file name without a bag suffix."""
    p = Path(path)
    name = p.name or p.resolve().name
    for suffix in BAG_SUFFIXES:
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def source_signature(path: str | Path) -> list[object]:
    """Paths, sizes and mtimes of everything under `path`: changes when the data changes."""
    p = Path(path)
    if not p.exists():
        msg = f'input {p} does not exist'
        raise BagDataError(msg)
    files = [p] if p.is_file() else sorted(q for q in p.rglob('*') if q.is_file())
    sig: list[object] = [str(p.resolve())]
    for q in files:
        st = q.stat()
        sig.append([str(q.relative_to(p)) if q != p else q.name, st.st_size, st.st_mtime_ns])
    return sig


def cache_key(parts: object) -> str:
    """Short stable hash of JSON-able parts."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


@dataclass
class Traversal:
    """One preprocessed traversal (a bag or a sequence folder)."""

    name: str
    path: str
    rgb: npt.NDArray[np.float32]  # [n, 3, h, w] (memory-mapped)
    depth: npt.NDArray[np.float32] | None  # [n, 1, h, w] or None
    positions: npt.NDArray[np.float64]  # [n, 3]
    stamps: npt.NDArray[np.float64]  # [n]
    #: The frame cache's key (`traversal_key`): changes with the data and how it is read.
    key: str = ''

    def __len__(self) -> int:
        return len(self.stamps)


class FrameStore:
    """Concatenation of traversals addressed by one global frame index."""

    def __init__(self, traversals: Sequence[Traversal]) -> None:
        if not traversals:
            msg = 'no traversals to train on'
            raise ConfigError(msg)
        self.traversals = list(traversals)
        sizes = [len(t) for t in self.traversals]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.positions = np.concatenate([t.positions for t in self.traversals])
        self.stamps = np.concatenate([t.stamps for t in self.traversals])
        self.sequence = np.repeat(np.arange(len(sizes)), sizes)
        self.has_depth = all(t.depth is not None for t in self.traversals)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def indices_of(self, traversal: int) -> npt.NDArray[np.int64]:
        """Global indices of one traversal's frames."""
        return np.arange(self.offsets[traversal], self.offsets[traversal + 1])

    def gather(self, indices: Iterable[int]
               ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32] | None]:
        """RGB [B, 3, h, w] and depth [B, 1, h, w] (None without depth) of global indices."""
        idx = np.asarray(list(indices), dtype=np.int64)
        seq = np.searchsorted(self.offsets, idx, side='right') - 1
        first = self.traversals[0]
        rgb = np.empty((len(idx), *first.rgb.shape[1:]), dtype=np.float32)
        depth = None
        if self.has_depth and first.depth is not None:
            depth = np.empty((len(idx), *first.depth.shape[1:]), dtype=np.float32)
        for s in np.unique(seq):
            rows = np.flatnonzero(seq == s)
            local = idx[rows] - self.offsets[s]
            trav = self.traversals[s]
            rgb[rows] = trav.rgb[local]
            if depth is not None and trav.depth is not None:
                depth[rows] = trav.depth[local]
        return rgb, depth


def open_traversal(path: str, topics: Topics, every: int) -> Iterator[Frame]:
    """Frames of a bag or sequence folder; a depth topic of '' reads no depth from either."""
    from dad_ros.data.source import open_frames, source_kind

    options = {}
    if topics.get('depth') == '' and source_kind(path) != 'bag':
        options['depth'] = False  # a sequence's depth files are not read either
    return iter(open_frames(path, rgb_topic=topics.get('rgb'), depth_topic=topics.get('depth'),
                            pose_topic=topics.get('pose'), every=every, **options))


def traversal_key(path: str, topics: Topics, every: int, preprocess: Preprocessor) -> str:
    """Key of a traversal's frames and RGB arrays: its content signature and what reads it.

    Depth settings are left out: each depth (source and normalisation) is a file of its own in
    the same folder, so runs with and without depth, or with another depth, share the RGB.
    """
    rgb = {k: v for k, v in preprocess.to_config().items() if k in RGB_SETTINGS}
    return cache_key([CACHE_VERSION, source_signature(path), topics, every, rgb])


def depth_key(preprocess: Preprocessor, depth_source: DepthSource) -> str:
    """Key of one depth array: the depth source and every preprocessing setting."""
    return cache_key([CACHE_VERSION, depth_source.key, preprocess.to_config()])


def load_traversal(path: str, cache_root: Path, preprocess: Preprocessor, topics: Topics,
                   every: int, need_depth: bool, progress: Progress | None = None,
                   frames: Callable[[str, Topics, int], Iterator[Frame]] = open_traversal,
                   depth_source: DepthSource = SENSOR_DEPTH,
                   on_wait: Callable[[str], None] | None = None) -> Traversal:
    """Decode, check and preprocess one traversal, or reuse its cache.

    The cache folder is content-addressed (`traversal_key`), so one `cache_root` can serve
    many runs at once: a run that finds an array missing takes the folder's lock, checks
    again and builds what is still missing while the others wait, then everyone reads the
    same files. A run needing depth that finds only the RGB decodes the traversal once more
    for the depth alone.

    Args:
        path: a bag (folder or file) or a sequence folder; which one is read from the disk.
        cache_root: folder holding one cache folder per traversal and settings.
        preprocess: turns a frame's RGB and depth into network input.
        topics: 'rgb', 'depth', 'pose' topic names for bags (None: auto-detect).
        every: keep every n-th frame.
        need_depth: whether depth is cached too (and a frame without it refused).
        progress: wraps the frame iterator in a progress bar (iterable, description).
        frames: opens the frames of `path` (tests substitute a counting reader).
        depth_source: where each frame's depth comes from.
        on_wait: told (one line) when another process is filling the same cache.

    Raises:
        BagDataError: a frame has no pose (no pose topic), no depth where depth is needed,
            the traversal is empty, or it no longer yields the frames its RGB cache holds.

    """
    name = source_name(path)
    key = traversal_key(path, topics, every, preprocess)
    folder = cache_root / f'{name}-{key}'
    meta_path = folder / 'meta.npz'
    depth_path = folder / f'depth-{depth_key(preprocess, depth_source)}.npy' if need_depth \
        else None
    if not _complete(meta_path, depth_path):
        with _locked(folder, on_wait):
            if not _complete(meta_path, depth_path):  # another run may have built it meanwhile
                _remove_leftovers(folder)
                source = frames(path, topics, every)
                model = depth_source.key.split(':')[0] if need_depth else 'sensor'
                what = f'reading {name}' + (f' + {model} depth' if model != 'sensor' else '')
                it = progress(source, what) if progress else source
                _build_cache(path, it, folder, preprocess, depth_path, depth_source)
    meta = np.load(meta_path)
    rgb = np.load(folder / 'rgb.npy', mmap_mode='r')
    depth = np.load(depth_path, mmap_mode='r') if depth_path is not None else None
    return Traversal(name, str(path), rgb, depth, meta['positions'], meta['stamps'], key)


def _remove_leftovers(folder: Path) -> None:
    """Delete the temporaries of a build that was killed (GBs of RGB otherwise left forever).

    Only the holder of the folder's lock writes in it, so any temporary found then is dead.
    """
    for leftover in folder.glob('.*.tmp*'):
        leftover.unlink(missing_ok=True)


def _complete(meta_path: Path, depth_path: Path | None) -> bool:
    return meta_path.is_file() and (depth_path is None or depth_path.is_file())


@contextlib.contextmanager
def _locked(folder: Path, on_wait: Callable[[str], None] | None) -> Iterator[None]:
    """Hold the cache folder's exclusive lock (an flock: the kernel drops it if we die)."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait(f'waiting for another process filling the frame cache {folder}')
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _no_depth(frame: Frame, path: str, purpose: str) -> BagDataError:
    return BagDataError(f'{path}: frame at t={frame.stamp:.3f} has no depth; DAD {purpose} '
                        'needs depth (check --depth-topic)')


def check_frame(frame: Frame, path: str, need_depth: bool, purpose: str) -> None:
    """Refuse a frame that training or evaluation cannot use, naming the source and the fix.

    Raises:
        BagDataError: the frame has no (finite) pose, or no depth where DAD needs it.

    """
    if frame.pose is None or not frame.pose.is_finite():
        msg = (f'{path}: frame at t={frame.stamp:.3f} has no pose; {purpose} needs poses '
               '(check --pose-topic, or the camera_poses.csv of the sequence)')
        raise BagDataError(msg)
    if need_depth and frame.depth is None:
        raise _no_depth(frame, path, purpose)


def _build_cache(path: str, frames: Iterable[Frame], folder: Path, preprocess: Preprocessor,
                 depth_path: Path | None, depth_source: DepthSource) -> None:
    """Write the missing arrays of a traversal, one frame at a time.

    Each preprocessed frame goes straight to its file (`_RowWriter`), so memory holds one
    frame, not the traversal (5000 frames at 322 px are 6 GB of RGB alone). With the RGB
    cached already only the depth is written, and the frames must be the cached ones.
    """
    meta_path = folder / 'meta.npz'
    known = np.load(meta_path)['stamps'] if meta_path.is_file() else None
    positions: list[npt.NDArray[np.float64]] = []
    stamps: list[float] = []
    with contextlib.ExitStack() as stack:
        rgb_out = None if known is not None else stack.enter_context(
            _RowWriter(folder / 'rgb.npy'))
        depth_out = None if depth_path is None else stack.enter_context(_RowWriter(depth_path))
        for frame in frames:
            check_frame(frame, path, False, 'training')
            if known is not None:
                _check_known(path, frame, known, len(stamps))
            if rgb_out is not None:
                rgb_out.append(preprocess.rgb(frame.rgb).numpy())
            if depth_out is not None:
                depth = depth_source(frame)
                if depth is None:
                    raise _no_depth(frame, path, 'training')
                depth_out.append(preprocess.depth(depth).numpy())
            assert frame.pose is not None  # check_frame refused frames without one
            positions.append(np.asarray(frame.pose.position, dtype=np.float64))
            stamps.append(float(frame.stamp))
        if not stamps:
            msg = f'{path} yielded no frames (check the topics)'
            raise BagDataError(msg)
        if known is not None and len(stamps) != len(known):
            msg = (f'{path} now yields {len(stamps)} frames, its frame cache {len(known)}; '
                   f'delete {folder} to rebuild it')
            raise BagDataError(msg)
    if known is None:
        # meta last: its presence marks a complete RGB cache
        with atomic_path(meta_path) as tmp:
            np.savez(tmp, positions=np.stack(positions), stamps=np.asarray(stamps))


def _check_known(path: str, frame: Frame, known: npt.NDArray[np.float64], i: int) -> None:
    if i >= len(known) or float(known[i]) != float(frame.stamp):
        msg = (f'{path}: frame {i} (t={frame.stamp:.3f}) is not the frame its cached RGB holds; '
               'the cache is stale (delete it to rebuild)')
        raise BagDataError(msg)


class _RowWriter:
    """Rows of one shape appended to a .npy file as they come; the count is written at the end.

    The file is written to a temporary sibling behind a fixed-size header that is filled in
    when the rows are done (the NPY format's header is a padded text dict, so a longer row
    count fits in the same bytes), then fsynced and renamed over the target
    (`dad_ros.util.atomic_path`): readers see a complete array or none. Rows are written
    with `write`, not through a memory map, so they do not stay resident.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stack = contextlib.ExitStack()
        self._file: BinaryIO | None = None
        self._shape: tuple[int, ...] | None = None
        self._dtype: np.dtype[np.float32] | None = None
        self.rows = 0

    def __enter__(self) -> _RowWriter:
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._file = self._stack.enter_context(open(tmp, 'wb'))
        self._file.write(b'\0' * NPY_HEADER_BYTES)
        return self

    def _out(self) -> BinaryIO:
        if self._file is None:
            msg = f'rows for {self.path} are written inside a with block'
            raise ValueError(msg)
        return self._file

    def append(self, row: npt.NDArray[np.float32]) -> None:
        """Write one row (every row must have the first one's shape and dtype)."""
        row = np.ascontiguousarray(row)
        if self._shape is None:
            self._shape, self._dtype = row.shape, row.dtype
        elif row.shape != self._shape or row.dtype != self._dtype:
            msg = f'row {self.rows} is {row.dtype}{row.shape}, expected {self._dtype}{self._shape}'
            raise ValueError(msg)
        self._out().write(row.tobytes())
        self.rows += 1

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        if kind is not None:  # the temporary file is removed, the target left alone
            self._stack.__exit__(kind, error, trace)
            return
        try:
            if self._shape is None or self._dtype is None:
                msg = f'no rows were written to {self.path}'
                raise ValueError(msg)
            out = self._out()
            out.seek(0)
            out.write(_npy_header((self.rows, *self._shape), self._dtype))
        except BaseException as err:
            self._stack.__exit__(type(err), err, err.__traceback__)
            raise
        self._stack.close()  # closes, fsyncs and renames over the target


def _npy_header(shape: tuple[int, ...], dtype: np.dtype[np.float32]) -> bytes:
    """NPY 1.0 magic, version and header dict, padded with spaces to NPY_HEADER_BYTES."""
    text = repr({'descr': np.lib.format.dtype_to_descr(dtype), 'fortran_order': False,
                 'shape': shape})
    prefix = len(NPY_MAGIC) + 2  # magic and version, then the uint16 header length
    body = text.ljust(NPY_HEADER_BYTES - prefix - 2 - 1) + '\n'
    if prefix + 2 + len(body) != NPY_HEADER_BYTES:
        msg = f'shape {shape} does not fit the reserved NPY header'
        raise ValueError(msg)
    return NPY_MAGIC + b'\x01\x00' + struct.pack('<H', len(body)) + body.encode('latin1')


def _save(path: Path, array: npt.NDArray[np.float32] | npt.NDArray[np.float64]) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, array)
