"""Place recognition for one robot: frame -> descriptor -> map query -> candidates -> insert.

This is the whole pipeline the ROS node runs, without ROS, so tests, benchmarks and offline tools
drive exactly the same code. The order per keyframe matters: the map is queried *before* the
keyframe is inserted (a keyframe never matches itself), candidates are published by the caller
between `query` and `commit`, and `commit` makes the keyframe durable.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from dad_ros.config import NodeConfig
from dad_ros.errors import ImageFormatError

if TYPE_CHECKING:
    import torch

    from dad_ros.mapping.loop_closure import SelectorConfig

Log = Callable[[str], None]


@dataclass
class Query:
    """One keyframe's result: its descriptor, the accepted candidates and timings (s)."""

    stamp: float
    pose: Any
    frame_id: str
    descriptor: np.ndarray
    kind: str
    candidates: list[Any]
    match_poses: dict[int, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    keyframe_id: int | None = None


class KeyframePolicy:
    """Keeps a frame when enough time passed *and* enough path was travelled since the last.

    Distance is the path length summed over every offered frame with a position, so turning
    on the spot or driving a circle counts what was driven, not the straight-line offset.
    Without positions only the time rule applies.
    """

    def __init__(self, min_interval_s: float = 0.0, min_distance_m: float = 0.0) -> None:
        self.min_interval_s = min_interval_s
        self.min_distance_m = min_distance_m
        self.reset()

    def reset(self) -> None:
        """Forget the last keyframe: the next frame is always kept."""
        self._last_stamp: float | None = None
        self._last_position: np.ndarray | None = None
        self._travelled = 0.0

    def accept(self, stamp: float, position: Any = None) -> bool:
        """Decide on one frame (in stamp order); returns True if it becomes a keyframe."""
        if position is not None:
            position = np.asarray(position, dtype=np.float64)
            if not np.all(np.isfinite(position)):
                position = None
        if position is not None and self._last_position is not None:
            self._travelled += float(np.linalg.norm(position - self._last_position))
        if position is not None:
            self._last_position = position
        if self._last_stamp is not None:
            if stamp - self._last_stamp < self.min_interval_s:
                return False
            if (self.min_distance_m > 0 and position is not None
                    and self._travelled < self.min_distance_m):
                return False
        self._last_stamp = stamp
        self._travelled = 0.0
        return True


def selector_config(config: NodeConfig) -> SelectorConfig:
    """The map layer's candidate-selection settings from the node's parameters."""
    from dad_ros.mapping.loop_closure import SelectorConfig

    return SelectorConfig(
        min_score=config.min_score, top_k=config.top_k, exclude_recent_s=config.exclude_recent_s,
        exclude_recent_m=config.exclude_recent_m, exclude_scope=config.exclude_scope,
        duplicate_window_s=config.duplicate_window_s,
        duplicate_radius_m=config.duplicate_radius_m, consistency=config.consistency_frames,
        consistency_tolerance_s=config.consistency_tolerance_s)


def weights_fingerprint(model: Any) -> str:
    """sha256 of the depth embedding and alpha: what a DAD checkpoint adds to the base."""
    from dad_ros.model.checkpoint import fingerprint

    state = {f'depth_embed.{k}': v for k, v in model.depth_embed.state_dict().items()}
    state['alpha'] = model.alpha
    return fingerprint(state)


class PlaceRecognizer:
    """Encoder + descriptor map + candidate selector, driven one keyframe at a time.

    Build it with `from_config` (loads the checkpoints and opens the map) or inject the parts.
    Not thread-safe: one thread (the node's worker) owns an instance.
    """

    def __init__(self, model: Any, preprocessor: Any, descriptor_map: Any, config: NodeConfig,
                 device: str | torch.device = 'cpu', use_depth: bool | None = None) -> None:
        self.model = model
        self.preprocessor = preprocessor
        self.map = descriptor_map
        self.device = device
        self.use_depth = config.use_depth if use_depth is None else use_depth
        self.config = config
        self.selector = self._make_selector(config)

    # Construction ------------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: NodeConfig, log: Log | None = None) -> PlaceRecognizer:
        """Load the SALAD (+ DAD) weights, build the preprocessing and open the map.

        Raises:
            CheckpointError: a checkpoint is missing, unreadable or does not fit.
            MapError: the map is corrupt or was built by another model or preprocessing.
            ConfigError: settings that cannot work together (device, image size).

        """
        from dad_ros.errors import CheckpointError

        log = log or (lambda text: None)
        if not config.base_checkpoint:
            raise CheckpointError('base_checkpoint is not set: give the SALAD checkpoint path')
        # Check the files before the (slow) torch import so a typo fails at once.
        base_path = _existing(config.base_checkpoint, 'base_checkpoint')
        dad_path = _existing(config.dad_checkpoint, 'dad_checkpoint') \
            if config.dad_checkpoint else ''

        import torch

        from dad_ros import defaults
        from dad_ros.mapping import DescriptorMap
        from dad_ros.model import load_dad, load_salad, resolve_preprocessing
        from dad_ros.util import resolve_device

        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        device = resolve_device(config.device)
        model = load_salad(base_path, device=device)
        model.eval()
        fingerprint: dict[str, Any] = {'base': model.base_fingerprint, 'dad': None}
        recorded = load_dad(model, dad_path) if config.dad_checkpoint else None
        # A DAD checkpoint's recorded preprocessing wins; a base checkpoint runs as SALAD's own
        # evaluation did, at the node's image size and depth range.
        preprocessor = resolve_preprocessing(
            recorded, fallback={'image_size': config.image_size, 'resize': defaults.BASE_RESIZE,
                                'max_depth': config.max_depth_m},
            patch_size=model.config.patch_size, num_clusters=model.config.num_clusters)
        if recorded is not None:
            if preprocessor.image_size != (config.image_size, config.image_size):
                log(f'using the preprocessing recorded in {config.dad_checkpoint} '
                    f'({preprocessor}), not image_size={config.image_size}')
            fingerprint['dad'] = weights_fingerprint(model)
        use_depth = config.use_depth
        fingerprint['descriptor'] = 'student' if use_depth else 'teacher'
        preprocessing = preprocessor.to_config()
        descriptor_map = DescriptorMap.open(config.map_dir, dim=model.descriptor_dim,
                                            fingerprint=fingerprint,
                                            preprocessing=preprocessing)
        try:
            if config.reset_map_on_start and len(descriptor_map):
                removed = descriptor_map.reset()
                log(f'reset_map_on_start: removed {removed} keyframes')
            recognizer = cls(model, preprocessor, descriptor_map, config, device, use_depth)
        except BaseException:
            descriptor_map.close()
            raise
        log(f'map {config.map_dir}: {len(descriptor_map)} keyframes, session '
            f'{descriptor_map.session}')
        return recognizer

    def _make_selector(self, config: NodeConfig) -> Any:
        from dad_ros.mapping.loop_closure import CandidateSelector

        return CandidateSelector(selector_config(config), session=self.map.session)

    def update(self, config: NodeConfig) -> None:
        """Take new settings (the node's dynamic parameters)."""
        old, self.config = self.config, config
        if selector_config(config) == selector_config(old):
            return
        if config.consistency_frames == old.consistency_frames:
            self.selector.config = selector_config(config)  # keeps the travelled path
        else:
            self.selector = self._make_selector(config)

    # Per keyframe ------------------------------------------------------------------------

    def encode(self, frame: Any) -> tuple[np.ndarray, str]:
        """Descriptor of one frame and which one it is ('student' z_s or 'teacher' z_t).

        Raises:
            ImageFormatError: the frame cannot be used (no depth while depth is required,
                RGB and depth of different sizes, bad arrays).

        """
        import torch

        depth = frame.depth if self.use_depth else None
        if self.use_depth and depth is None and not self.config.teacher_without_depth:
            raise ImageFormatError(f'{self.config.depth_topic}: frame at {frame.stamp:.3f} has '
                                   'no depth')
        with torch.inference_mode():
            rgb = self.preprocessor.rgb(frame.rgb)[None].to(self.device)
            if depth is not None:
                d = self.preprocessor.depth(depth)[None].to(self.device)
                z = self.model.student(rgb, d)
                kind = 'student'
            else:
                z = self.model.teacher(rgb)
                kind = 'teacher'
        return z[0].float().cpu().numpy(), kind

    def query(self, frame: Any) -> Query:
        """Encode a frame and select loop-closure candidates among the stored keyframes."""
        t0 = time.perf_counter()
        descriptor, kind = self.encode(frame)
        t1 = time.perf_counter()
        # The query is labelled with the id its insert will get (-1 when nothing is inserted).
        query_id = self.map.next_id() if self.config.insert_keyframes else -1
        candidates = self.selector.query(self.map, descriptor, frame.stamp, query_id=query_id,
                                         query_pose=frame.pose)
        t2 = time.perf_counter()
        return Query(stamp=frame.stamp, pose=frame.pose, frame_id=frame.frame_id,
                     descriptor=descriptor, kind=kind, candidates=list(candidates),
                     match_poses={c.match_id: c.match_pose for c in candidates},
                     timings={'encode': t1 - t0, 'search': t2 - t1})

    def commit(self, query: Query) -> int | None:
        """Insert the keyframe (durable on return); None when insertion is switched off."""
        if not self.config.insert_keyframes:
            return None
        t0 = time.perf_counter()
        query.keyframe_id = self.map.add(query.descriptor, query.stamp, pose=query.pose,
                                         frame_id=query.frame_id)
        self.selector.observe(query.keyframe_id, query.pose)
        query.timings['insert'] = time.perf_counter() - t0
        return query.keyframe_id

    def process(self, frame: Any) -> Query:
        """`query` then `commit`, for callers that publish nothing in between."""
        query = self.query(frame)
        self.commit(query)
        return query

    def run(self, frames: Iterable[Any], policy: KeyframePolicy | None = None,
            ) -> Iterator[Query]:
        """Process a stream offline, keeping only the frames `policy` accepts."""
        for frame in frames:
            position = None if frame.pose is None else frame.pose.position
            if policy is None or policy.accept(frame.stamp, position):
                yield self.process(frame)

    # Map management ----------------------------------------------------------------------

    @property
    def map_size(self) -> int:
        """Keyframes in the map."""
        return len(self.map)

    def save_map(self) -> str:
        """Flush the map's index to disk (records are durable already); returns a summary."""
        flush = getattr(self.map, 'flush', None) or getattr(self.map, 'save', None)
        if flush is not None:
            flush()
        return f'{len(self.map)} keyframes in {self.config.map_dir}'

    def reset_map(self) -> int:
        """Delete every keyframe; returns how many were removed."""
        removed = self.map.reset()
        self.selector.reset()
        return int(removed) if removed is not None else 0

    def close(self) -> None:
        """Close the map (safe to call twice)."""
        if self.map is not None:
            self.map.close()
            self.map = None


def _existing(path: str, name: str) -> str:
    """`path` with ~ expanded, or a CheckpointError naming the parameter."""
    import os

    from dad_ros.errors import CheckpointError

    full = os.path.expanduser(path)
    if not os.path.isfile(full):
        raise CheckpointError(f'{name} {path} does not exist')
    return full
