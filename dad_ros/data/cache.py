"""Frame caches: every traversal preprocessed once into memory-mapped arrays.

Bags and sequence folders are decoded once per run (and reused on resume); training then reads
network-ready tensors by index without touching the sources again. Only one traversal is held in
memory while it is being decoded. Evaluation keys its own descriptor caches with the same
`source_name` / `source_signature` / `cache_key` and refuses unusable frames with the same
`check_frame`, so both read a traversal alike.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from dad_ros.data.frame import Frame
from dad_ros.data.source import BAG_SUFFIXES
from dad_ros.errors import BagDataError, ConfigError
from dad_ros.util import atomic_path

if TYPE_CHECKING:
    from dad_ros.model.preprocess import Preprocessor

#: Bumped whenever the cache layout changes, so stale caches are rebuilt.
CACHE_VERSION = 1

Progress = Callable[[Iterable[Any], str], Iterable[Any]]
Topics = dict[str, str | None]


class DepthSource(Protocol):
    """Where a frame's depth comes from: the recorded image, or a depth model.

    `key` is part of the cache key ('sensor', or a depth model's fingerprint such as
    `dad_ros.depth.Dav2Depth`'s), so caches built from different depth never mix.
    """

    key: str

    def __call__(self, frame: Frame) -> np.ndarray | None:
        """Depth [H, W] float32 for a frame (NaN or <= 0: no measurement), or None.

        Metres, or a relative model's inverse depth (normalised with depth_norm relative).
        """
        ...


class SensorDepth:
    """The depth image recorded with the frame."""

    key = 'sensor'

    def __call__(self, frame: Frame) -> np.ndarray | None:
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
        self.folder = Path(root) / f'depth-{cache_key([CACHE_VERSION, source.key])}'
        self.computed = 0
        self.reused = 0

    def path(self, rgb: np.ndarray) -> Path:
        """File of an image's depth: named by the sha256 of its shape and pixels."""
        pixels = np.ascontiguousarray(rgb)
        digest = hashlib.sha256(f'{pixels.shape}{pixels.dtype.str}'.encode())
        digest.update(pixels.tobytes())
        return self.folder / f'{digest.hexdigest()[:32]}.npy'

    def __call__(self, frame: Frame) -> np.ndarray | None:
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


def source_signature(path: str | Path) -> list[Any]:
    """Paths, sizes and mtimes of everything under `path`: changes when the data changes."""
    p = Path(path)
    if not p.exists():
        msg = f'input {p} does not exist'
        raise BagDataError(msg)
    files = [p] if p.is_file() else sorted(q for q in p.rglob('*') if q.is_file())
    sig: list[Any] = [str(p.resolve())]
    for q in files:
        st = q.stat()
        sig.append([str(q.relative_to(p)) if q != p else q.name, st.st_size, st.st_mtime_ns])
    return sig


def cache_key(parts: Any) -> str:
    """Short stable hash of JSON-able parts."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


@dataclass
class Traversal:
    """One preprocessed traversal (a bag or a sequence folder)."""

    name: str
    path: str
    rgb: np.ndarray  # [n, 3, h, w] float32 (memory-mapped)
    depth: np.ndarray | None  # [n, 1, h, w] float32 or None
    positions: np.ndarray  # [n, 3] float64
    stamps: np.ndarray  # [n] float64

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

    def indices_of(self, traversal: int) -> np.ndarray:
        """Global indices of one traversal's frames."""
        return np.arange(self.offsets[traversal], self.offsets[traversal + 1])

    def gather(self, indices: Iterable[int]) -> tuple[np.ndarray, np.ndarray | None]:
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


def load_traversal(path: str, cache_root: Path, preprocess: Preprocessor, topics: Topics,
                   every: int, need_depth: bool, progress: Progress | None = None,
                   frames: Callable[[str, Topics, int], Iterator[Frame]] = open_traversal,
                   depth_source: DepthSource = SENSOR_DEPTH) -> Traversal:
    """Decode, check and preprocess one traversal, or reuse its cache.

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

    Raises:
        BagDataError: a frame has no pose (no pose topic), no depth where depth is needed,
            or the traversal is empty.

    """
    name = source_name(path)
    key = cache_key([CACHE_VERSION, source_signature(path), topics, every,
                     preprocess.to_config(), depth_source.key if need_depth else None])
    folder = cache_root / f'{name}-{key}'
    meta_path = folder / 'meta.npz'
    if not meta_path.is_file():
        source = frames(path, topics, every)
        model = depth_source.key.split(':')[0] if need_depth else 'sensor'
        what = f'reading {name}' + (f' + {model} depth' if model != 'sensor' else '')
        it = progress(source, what) if progress else source
        _build_cache(path, it, folder, preprocess, need_depth, depth_source)
    meta = np.load(meta_path)
    rgb = np.load(folder / 'rgb.npy', mmap_mode='r')
    depth = np.load(folder / 'depth.npy', mmap_mode='r') if need_depth else None
    return Traversal(name, str(path), rgb, depth, meta['positions'], meta['stamps'])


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
                 need_depth: bool, depth_source: DepthSource) -> None:
    import torch

    rgbs: list[torch.Tensor] = []
    depths: list[torch.Tensor] = []
    positions: list[np.ndarray] = []
    stamps: list[float] = []
    for frame in frames:
        check_frame(frame, path, False, 'training')
        rgbs.append(preprocess.rgb(frame.rgb))
        if need_depth:
            depth = depth_source(frame)
            if depth is None:
                raise _no_depth(frame, path, 'training')
            depths.append(preprocess.depth(depth))
        assert frame.pose is not None  # check_frame refused frames without one
        positions.append(np.asarray(frame.pose.position, dtype=np.float64))
        stamps.append(float(frame.stamp))
    if not rgbs:
        msg = f'{path} yielded no frames (check the topics)'
        raise BagDataError(msg)
    folder.mkdir(parents=True, exist_ok=True)
    _save(folder / 'rgb.npy', torch.stack(rgbs).numpy())
    if need_depth:
        _save(folder / 'depth.npy', torch.stack(depths).numpy())
    # meta last: its presence marks a complete cache
    with atomic_path(folder / 'meta.npz') as tmp:
        np.savez(tmp, positions=np.stack(positions), stamps=np.asarray(stamps))


def _save(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, array)
