"""Node settings: one typed, validated object shared by the ROS node, its tests and its YAML.

`PARAMETERS` is the single table of every vpr_node parameter (default, range, description,
whether it can change at run time). The ROS adapter turns it into `declare_parameter` calls with
descriptors; `NodeConfig` checks the same ranges without ROS, so validation is testable anywhere
and `params/vpr_node.yaml` can be loaded by tools that never start a node.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dad_ros.errors import ConfigError

#: The node name the params YAML is keyed by.
NODE_NAME = 'vpr_node'

Value = bool | int | float | str


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: its default, allowed values and what it does."""

    name: str
    default: Value
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False

    @property
    def kind(self) -> type:
        """The Python type of the value (bool, int, float or str)."""
        return type(self.default)

    def check(self, value: Any) -> Value:
        """Return `value` coerced to this parameter's type, or raise ConfigError."""
        kind = self.kind
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not kind:
            msg = (f'parameter {self.name} must be {kind.__name__}, got {value!r} '
                   f'({type(value).__name__})')
            raise ConfigError(msg)
        if kind is float and not math.isfinite(value):
            raise ConfigError(f'parameter {self.name} must be finite, got {value!r}')
        if self.low is not None and self.high is not None and not self.low <= value <= self.high:
            msg = f'parameter {self.name} = {value!r} is out of range [{self.low}, {self.high}]'
            raise ConfigError(msg)
        if self.choices and value not in self.choices:
            msg = f'parameter {self.name} = {value!r} is not one of {", ".join(self.choices)}'
            raise ConfigError(msg)
        return value


def _p(name: str, default: Value, description: str, low: float | None = None,
       high: float | None = None, choices: tuple[str, ...] = (), read_only: bool = False,
       ) -> ParamSpec:
    return ParamSpec(name, default, description, low, high, choices, read_only)


#: Every node parameter, in the order the YAML and the docs list them.
PARAMETERS: tuple[ParamSpec, ...] = (
    # Model and map files: fixed for the life of the node.
    _p('base_checkpoint', '', 'SALAD checkpoint (official flat layout) the encoder is built from',
       read_only=True),
    _p('dad_checkpoint', '', 'DAD checkpoint (dad.pt) with the depth embedding; empty: RGB '
       'teacher descriptors only', read_only=True),
    _p('map_path', '~/.ros/dad_ros/map', 'descriptor map directory; reopened and extended on '
       'restart', read_only=True),
    _p('reset_map_on_start', False, 'delete every keyframe of the map at start-up',
       read_only=True),
    _p('insert_keyframes', True, 'add keyframes to the map after querying it (false: '
       'localise against a fixed map)'),
    # Inputs.
    _p('rgb_topic', '/camera/color/image_raw', 'RGB image topic', read_only=True),
    _p('depth_topic', '/camera/depth/image_raw', 'depth image topic; empty: RGB only (teacher '
       'descriptors)', read_only=True),
    _p('odom_topic', '/odom', 'nav_msgs/Odometry topic for keyframe poses and distance '
       'keyframing; empty: no odometry', read_only=True),
    _p('rgb_transport', 'auto', 'RGB message type: raw (Image), compressed (CompressedImage) '
       'or auto (compressed when the topic ends in /compressed)',
       choices=('auto', 'raw', 'compressed'), read_only=True),
    _p('depth_transport', 'auto', 'depth message type: raw (Image 16UC1/32FC1), '
       'compressedDepth, or auto (by the /compressedDepth topic suffix)',
       choices=('auto', 'raw', 'compressedDepth'), read_only=True),
    _p('qos_depth', 5, 'history depth of the sensor-data QoS image subscriptions', 1, 1000,
       read_only=True),
    _p('sync_slop_s', 0.05, 'largest RGB-depth header stamp difference paired by the '
       'synchroniser (s)', 0.0, 1.0, read_only=True),
    _p('sync_queue_size', 10, 'messages kept per input while waiting for a partner', 1, 1000,
       read_only=True),
    _p('odom_max_age_s', 0.25, 'largest stamp difference between a frame and the odometry '
       'message giving its pose (s)', 0.0, 10.0),
    _p('buffer_size', 1, 'frames waiting for the encoder; when full the oldest is dropped '
       '(1: latest wins)', 1, 1000, read_only=True),
    # Encoder.
    _p('device', 'auto', 'torch device: cpu, cuda, or auto (cuda when available)',
       choices=('cpu', 'cuda', 'auto'), read_only=True),
    _p('image_size', 322, 'side of the square encoder input (px, multiple of the patch size)',
       14, 2044, read_only=True),
    _p('num_threads', 0, 'torch CPU threads; 0 keeps torch\'s default', 0, 256, read_only=True),
    _p('max_depth_m', 60.0, 'depth clip and normalisation range (m); the DAD checkpoint\'s '
       'recorded value wins', 0.1, 1000.0, read_only=True),
    _p('depth_scale', 1.0, 'factor applied to decoded depth in metres (fixes cameras with '
       'odd units)', 1e-6, 1e6, read_only=True),
    _p('teacher_without_depth', False, 'use the RGB teacher descriptor for frames without '
       'valid depth instead of dropping them'),
    # Loop-closure candidates.
    _p('min_score', 0.6, 'smallest cosine similarity of an accepted candidate', -1.0, 1.0),
    _p('top_k', 5, 'candidates kept per keyframe', 1, 100),
    _p('exclude_recent_s', 30.0, 'keyframes of the running session newer than this before '
       'the query are never candidates (s)', 0.0, 1e7),
    _p('exclude_recent_m', 0.0, 'keyframes the robot passed within this travelled distance '
       'are never candidates (m, needs odometry); 0: off', 0.0, 1e6),
    _p('exclude_scope', 'session', 'session: the recency rules apply within the running '
       'session only (older sessions always match); all: the time window applies to every '
       'session', choices=('session', 'all')),
    _p('duplicate_window_s', 2.0, 'a match within this time of a better match of the same '
       'session is a near-duplicate and dropped (s); 0: off', 0.0, 1e6),
    _p('duplicate_radius_m', 0.0, 'a match whose pose lies within this distance of a better '
       'match\'s is a near-duplicate (m); 0: off', 0.0, 1e6),
    _p('consistency_frames', 1, 'consecutive keyframes that must agree on a match before it '
       'is published (1: off)', 1, 100),
    _p('consistency_tolerance_s', 5.0, 'map-time tolerance for consecutive matches to agree (s)',
       0.0, 1e6),
    _p('loop_closure_min_period_s', 1.0, 'smallest interval between ~/loop_closure messages '
       '(LIO-SAM consumes about 1 Hz) (s)', 0.0, 3600.0),
    # Keyframes.
    _p('keyframe_min_interval_s', 0.5, 'smallest stamp interval between keyframes (s)',
       0.0, 3600.0),
    _p('keyframe_min_distance_m', 0.0, 'smallest travelled distance between keyframes when '
       'poses are known (m); 0: time only', 0.0, 1e4),
    # Output.
    _p('map_frame', 'map', 'frame id of markers and candidate poses when odometry gives none',
       read_only=True),
    _p('diagnostics_period_s', 1.0, 'interval of /diagnostics messages (s)', 0.1, 60.0,
       read_only=True),
)

SPECS: dict[str, ParamSpec] = {spec.name: spec for spec in PARAMETERS}


@dataclass(frozen=True)
class NodeConfig:
    """Validated vpr_node settings; build with `from_mapping` or `from_yaml`."""

    base_checkpoint: str = ''
    dad_checkpoint: str = ''
    map_path: str = '~/.ros/dad_ros/map'
    reset_map_on_start: bool = False
    insert_keyframes: bool = True
    rgb_topic: str = '/camera/color/image_raw'
    depth_topic: str = '/camera/depth/image_raw'
    odom_topic: str = '/odom'
    rgb_transport: str = 'auto'
    depth_transport: str = 'auto'
    qos_depth: int = 5
    sync_slop_s: float = 0.05
    sync_queue_size: int = 10
    odom_max_age_s: float = 0.25
    buffer_size: int = 1
    device: str = 'auto'
    image_size: int = 322
    num_threads: int = 0
    max_depth_m: float = 60.0
    depth_scale: float = 1.0
    teacher_without_depth: bool = False
    min_score: float = 0.6
    top_k: int = 5
    exclude_recent_s: float = 30.0
    exclude_recent_m: float = 0.0
    exclude_scope: str = 'session'
    duplicate_window_s: float = 2.0
    duplicate_radius_m: float = 0.0
    consistency_frames: int = 1
    consistency_tolerance_s: float = 5.0
    loop_closure_min_period_s: float = 1.0
    keyframe_min_interval_s: float = 0.5
    keyframe_min_distance_m: float = 0.0
    map_frame: str = 'map'
    diagnostics_period_s: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for spec in PARAMETERS:
            value = spec.check(getattr(self, spec.name))
            object.__setattr__(self, spec.name, value)
        if not self.rgb_topic:
            raise ConfigError('parameter rgb_topic is empty: the node needs an RGB topic')
        if not self.map_path:
            raise ConfigError('parameter map_path is empty: give the map directory')
        if self.dad_checkpoint and not self.depth_topic and not self.teacher_without_depth:
            msg = ('dad_checkpoint is set but depth_topic is empty: give a depth topic, or set '
                   'teacher_without_depth to run on RGB teacher descriptors')
            raise ConfigError(msg)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, strict: bool = True) -> NodeConfig:
        """Build from parameter values; unknown names raise unless `strict` is False.

        ROS adds `use_sim_time` (and callers may pass `qos_overrides.*`); those are kept in
        `extra` rather than rejected.
        """
        known: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        for name, value in values.items():
            if name in SPECS:
                known[name] = value
            elif name == 'use_sim_time' or name.startswith('qos_overrides') or not strict:
                extra[name] = value
            else:
                close = [s for s in SPECS if s.split('_')[0] == name.split('_')[0]]
                hint = f' (did you mean {", ".join(close)}?)' if close else ''
                raise ConfigError(f'unknown parameter {name}{hint}')
        return cls(**known, extra=extra)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str], node_name: str = NODE_NAME) -> NodeConfig:
        """Load a ROS params file shaped `vpr_node: ros__parameters: {...}` (or `/**:`)."""
        return cls.from_mapping(load_params_yaml(path, node_name))

    def to_mapping(self) -> dict[str, Value]:
        """Return the parameter values by name, in `PARAMETERS` order."""
        return {spec.name: getattr(self, spec.name) for spec in PARAMETERS}

    def replace(self, **changes: Any) -> NodeConfig:
        """Return a copy with some values changed, validated again."""
        return dataclasses.replace(self, **changes)

    def selector_config(self) -> Any:
        """Build the map layer's SelectorConfig from these candidate settings."""
        from dad_ros.mapping.loop_closure import SelectorConfig

        return SelectorConfig(
            min_score=self.min_score, top_k=self.top_k, exclude_recent_s=self.exclude_recent_s,
            exclude_recent_m=self.exclude_recent_m, exclude_scope=self.exclude_scope,
            duplicate_window_s=self.duplicate_window_s,
            duplicate_radius_m=self.duplicate_radius_m, consistency=self.consistency_frames,
            consistency_tolerance_s=self.consistency_tolerance_s)

    @property
    def map_dir(self) -> Path:
        """`map_path` with `~` expanded."""
        return Path(os.path.expanduser(self.map_path))

    @property
    def use_depth(self) -> bool:
        """Whether depth is subscribed (and the student descriptor computed)."""
        return bool(self.depth_topic) and bool(self.dad_checkpoint)

    @property
    def rgb_compressed(self) -> bool:
        """Whether the RGB topic carries sensor_msgs/CompressedImage."""
        if self.rgb_transport == 'auto':
            return self.rgb_topic.rstrip('/').endswith('/compressed')
        return self.rgb_transport == 'compressed'

    @property
    def depth_compressed(self) -> bool:
        """Whether the depth topic carries compressedDepth CompressedImage messages."""
        if self.depth_transport == 'auto':
            return self.depth_topic.rstrip('/').endswith('/compressedDepth')
        return self.depth_transport == 'compressedDepth'


def load_params_yaml(path: str | os.PathLike[str], node_name: str = NODE_NAME,
                     ) -> dict[str, Any]:
    """Read the `ros__parameters` block for `node_name` from a ROS 2 params file.

    Blocks under `/**` apply to every node and are overridden by the node's own block, as rcl
    does. Nested dictionaries become dotted names.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except FileNotFoundError:
        raise ConfigError(f'params file {path} does not exist') from None
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f'cannot read params file {path}: {err}') from None
    if not isinstance(data, dict):
        raise ConfigError(f'params file {path} is not a mapping of node names')
    values: dict[str, Any] = {}
    found = False
    for key in ('/**', node_name, f'/{node_name}'):
        block = data.get(key)
        if block is None:
            continue
        params = block.get('ros__parameters') if isinstance(block, dict) else None
        if not isinstance(params, dict):
            raise ConfigError(f'params file {path}: {key} has no ros__parameters mapping')
        values.update(_flatten(params))
        found = True
    if not found:
        raise ConfigError(f'params file {path} has no {node_name}: ros__parameters: block')
    return values


def _flatten(params: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, f'{name}.'))
        else:
            out[name] = value
    return out
