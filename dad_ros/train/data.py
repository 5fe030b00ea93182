"""Training frames on disk: every traversal preprocessed once into memory-mapped arrays.

Bags and sequence folders are decoded once per run (and reused on resume); training then reads
network-ready tensors by index without touching the sources again. Only one traversal is held in
memory while it is being decoded.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dad_ros.errors import BagDataError, ConfigError

#: Bumped whenever the cache layout changes, so stale caches are rebuilt.
CACHE_VERSION = 1
BAG_SUFFIXES = ('.mcap', '.db3', '.bag')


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
        rgb = np.empty((len(idx), *self.traversals[0].rgb.shape[1:]), dtype=np.float32)
        depth = None
        if self.has_depth:
            depth = np.empty((len(idx), *self.traversals[0].depth.shape[1:]),  # type: ignore[union-attr]
                             dtype=np.float32)
        for s in np.unique(seq):
            rows = np.flatnonzero(seq == s)
            local = idx[rows] - self.offsets[s]
            trav = self.traversals[s]
            rgb[rows] = trav.rgb[local]
            if depth is not None:
                depth[rows] = trav.depth[local]  # type: ignore[index]
        return rgb, depth


def _frames(path: str, kind: str, topics: dict[str, str | None], every: int) -> Iterator[Any]:
    from dad_ros.data import open_frames

    del kind  # open_frames decides bag vs sequence from the path itself
    return open_frames(path, rgb_topic=topics.get('rgb'), depth_topic=topics.get('depth'),
                       pose_topic=topics.get('pose'), every=every)


def load_traversal(path: str, kind: str, cache_root: Path, preprocess: Any,
                   topics: dict[str, str | None], every: int, need_depth: bool,
                   progress: Callable[[Iterable[Any], str], Iterable[Any]] | None = None,
                   frames: Callable[..., Iterator[Any]] = _frames) -> Traversal:
    """Decode, check and preprocess one traversal, or reuse its cache.

    Raises:
        BagDataError: a frame has no pose (no pose topic), no depth where depth is needed,
            or the traversal is empty.

    """
    name = source_name(path)
    key = cache_key([CACHE_VERSION, source_signature(path), kind, topics, every,
                     preprocess.to_config(), need_depth])
    folder = cache_root / f'{name}-{key}'
    meta_path = folder / 'meta.npz'
    if not meta_path.is_file():
        _build_cache(path, kind, folder, preprocess, topics, every, need_depth, progress, frames)
    meta = np.load(meta_path)
    rgb = np.load(folder / 'rgb.npy', mmap_mode='r')
    depth = np.load(folder / 'depth.npy', mmap_mode='r') if need_depth else None
    return Traversal(name, str(path), rgb, depth, meta['positions'], meta['stamps'])


def check_frame(frame: Any, path: str, need_depth: bool, purpose: str) -> None:
    """Refuse a frame that training or evaluation cannot use, naming the source and the fix.

    Raises:
        BagDataError: the frame has no (finite) pose, or no depth where DAD needs it.

    """
    if frame.pose is None or not frame.pose.is_finite():
        msg = (f'{path}: frame at t={frame.stamp:.3f} has no pose; {purpose} needs poses '
               '(check --pose-topic, or the camera_poses.csv of the sequence)')
        raise BagDataError(msg)
    if need_depth and frame.depth is None:
        msg = (f'{path}: frame at t={frame.stamp:.3f} has no depth; DAD {purpose} needs '
               'depth (check --depth-topic)')
        raise BagDataError(msg)


def _build_cache(path: str, kind: str, folder: Path, preprocess: Any,
                 topics: dict[str, str | None], every: int, need_depth: bool,
                 progress: Callable[[Iterable[Any], str], Iterable[Any]] | None,
                 frames: Callable[..., Iterator[Any]]) -> None:
    import torch

    rgbs: list[torch.Tensor] = []
    depths: list[torch.Tensor] = []
    positions: list[np.ndarray] = []
    stamps: list[float] = []
    source = frames(path, kind, topics, every)
    it = progress(source, f'reading {source_name(path)}') if progress else source
    for frame in it:
        check_frame(frame, path, need_depth, 'training')
        rgbs.append(preprocess.rgb(frame.rgb))
        if need_depth:
            depths.append(preprocess.depth(frame.depth))
        positions.append(np.asarray(frame.pose.position, dtype=np.float64))
        stamps.append(float(frame.stamp))
    if not rgbs:
        msg = f'{path} yielded no frames (check the topics)'
        raise BagDataError(msg)
    folder.mkdir(parents=True, exist_ok=True)
    _save_atomic(folder / 'rgb.npy', torch.stack(rgbs).numpy())
    if need_depth:
        _save_atomic(folder / 'depth.npy', torch.stack(depths).numpy())
    # meta last: its presence marks a complete cache
    tmp = folder / f'.meta.{os.getpid()}.tmp.npz'
    np.savez(tmp, positions=np.stack(positions), stamps=np.asarray(stamps))
    os.replace(tmp, folder / 'meta.npz')


def _save_atomic(path: Path, array: np.ndarray) -> None:
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp.npy')
    np.save(tmp, array)
    os.replace(tmp, path)
