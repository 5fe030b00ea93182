"""Node settings: one typed, validated object shared by the ROS node, its tests and its YAML.

Every vpr_node parameter is ONE field of `NodeConfig`: the annotation is its type, `param()`
gives its default and records its description, range, choices and whether it can change at run
time in the field metadata. `PARAMETERS` (the `ParamSpec` table) is derived from those fields;
the ROS adapter turns it into `declare_parameter` calls with descriptors, `NodeConfig` checks
the same ranges without ROS (testable anywhere), and `params/vpr_node.yaml` and the parameter
table of docs/node.md are generated from it (`make params`), so no default is written twice.

Adding a node parameter is one edit plus a regeneration:

1. Add a field to `NodeConfig` in the group it belongs to, e.g.::

       verify_min_inliers: int = param(12, 'inliers a candidate needs to be published; 0: off',
                                       low=0, high=10000)

   A float parameter needs a float default (`1.0`, not `1`: rclpy refuses an int for a double
   parameter, and the import fails if default and annotation disagree). A fixed-length list of
   doubles is `tuple[float, ...]` with a tuple of floats as default (a ROS double array; its
   length is the default's). Pass `read_only=True`
   for what is fixed once the node runs, `choices=(...)` for a string from a fixed set.
   Cross-field rules go into `NodeConfig.__post_init__`.
2. Run `make params` (`python -m dad_ros.params`) and commit the regenerated files;
   test/test_params.py fails while they differ from this table.

The node then declares, validates and (unless read-only) updates the parameter at run time
with no further edit; the code that uses it reads `config.verify_min_inliers`.

Renaming a parameter: rename the field and add `old: new` to `DEPRECATED_NAMES`, so users'
params files keep working for a release (a warning names the new name; `make params` lists
the old names under the docs table).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, cast

from dad_ros import defaults
from dad_ros.depth.names import KINDS as DEPTH_KINDS
from dad_ros.depth.settings import DEFAULT_INPUT_SIZE as DEFAULT_DEPTH_INPUT_SIZE
from dad_ros.depth.settings import NODE_SOURCES as NODE_DEPTH_SOURCES
from dad_ros.depth.settings import DepthSettings
from dad_ros.errors import ConfigError
from dad_ros.mapping.selector_config import SCOPES as SELECTOR_SCOPES
from dad_ros.mapping.selector_config import SelectorConfig
from dad_ros.pipeline.fleet_config import fleet_sync_problem
from dad_ros.util import topics
from dad_ros.util.device import CHOICES as DEVICE_CHOICES
from dad_ros.util.ros_home import DEFAULT_MAP_PATH, resolve_map_path
from dad_ros.verify.config import DEFAULT_CAMERA_TO_BASE, UNVERIFIABLE, StepConfig, VerifyConfig

#: The node name the params YAML is keyed by.
NODE_NAME = 'vpr_node'

Value = bool | int | float | str | tuple[float, ...]
V = TypeVar('V', bool, int, float, str, tuple[float, ...])
#: The annotation of a double-array parameter.
ARRAY_ANNOTATION = 'tuple[float, ...]'

#: `qos_reliability` values: the image subscriptions' ReliabilityPolicy.
QOS_RELIABILITIES = ('best_effort', 'reliable')

#: Field-metadata key under which `param()` stores a parameter's spec.
_SPEC_KEY = 'dad_ros.param'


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
        """The Python type of the value (bool, int, float, str, or tuple for double arrays)."""
        return type(self.default)

    @property
    def is_array(self) -> bool:
        """A fixed-length double array (ROS DOUBLE_ARRAY); its length is the default's."""
        return isinstance(self.default, tuple)

    def check(self, value: object) -> Value:
        """Return `value` coerced to this parameter's type, or raise ConfigError."""
        if self.is_array:
            return self._check_array(value)
        kind = self.kind
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not kind:
            msg = (f'parameter {self.name} must be {kind.__name__}, got {value!r} '
                   f'({type(value).__name__})')
            raise ConfigError(msg)
        checked = cast(Value, value)  # its type is `kind`, one of Value's
        if isinstance(checked, float) and not math.isfinite(checked):
            raise ConfigError(f'parameter {self.name} must be finite, got {checked!r}')
        if (self.low is not None and self.high is not None
                and isinstance(checked, int | float) and not self.low <= checked <= self.high):
            msg = f'parameter {self.name} = {checked!r} is out of range [{self.low}, {self.high}]'
            raise ConfigError(msg)
        if self.choices and checked not in self.choices:
            msg = f'parameter {self.name} = {checked!r} is not one of {", ".join(self.choices)}'
            raise ConfigError(msg)
        return checked

    def _check_array(self, value: object) -> tuple[float, ...]:
        """A list, tuple or array.array of numbers (rclpy gives either) as a tuple of floats."""
        assert isinstance(self.default, tuple)
        size = len(self.default)
        items = list(value) if isinstance(value, Iterable) and not isinstance(
            value, str | bytes | Mapping) else None
        if items is None or any(isinstance(v, bool) or not isinstance(v, int | float)
                                for v in items):
            msg = f'parameter {self.name} must be a list of {size} numbers, got {value!r}'
            raise ConfigError(msg)
        if len(items) != size:
            msg = f'parameter {self.name} needs {size} numbers, got {len(items)}'
            raise ConfigError(msg)
        out = tuple(float(v) for v in items)
        if not all(math.isfinite(v) for v in out):
            raise ConfigError(f'parameter {self.name} must be finite, got {list(out)}')
        return out


def param(default: V, description: str, *, low: float | None = None,
          high: float | None = None, choices: tuple[str, ...] = (), read_only: bool = False,
          ) -> V:
    """Declare a `NodeConfig` field that is a node parameter (see the module docstring).

    Args:
        default: The value the node starts with; its type must be the field's annotation.
        description: What it does, with its unit; shown by `ros2 param describe`, `--help`,
            the generated YAML and docs/node.md.
        low: Smallest allowed value (numbers; give `high` too).
        high: Largest allowed value.
        choices: The allowed strings.
        read_only: Fixed once the node runs (paths, topics, device).

    """
    spec = {'description': description, 'low': low, 'high': high, 'choices': choices,
            'read_only': read_only}
    return field(default=default, metadata={_SPEC_KEY: spec})


@dataclass(frozen=True)
class NodeConfig:
    """Validated vpr_node settings; build with `from_mapping` or `from_yaml`."""

    # Model and map files: fixed for the life of the node.
    base_checkpoint: str = param('', 'SALAD checkpoint (official flat layout) the encoder is '
                                 'built from', read_only=True)
    dad_checkpoint: str = param('', 'DAD checkpoint (dad.pt) with the depth embedding; empty: '
                                'RGB teacher descriptors only', read_only=True)
    map_path: str = param(DEFAULT_MAP_PATH, 'descriptor map directory; reopened and extended '
                          'on restart; {ros_home} is $ROS_HOME (~/.ros when unset), {namespace} '
                          "the node's namespace (/robot1; empty at the root)", read_only=True)
    reset_map_on_start: bool = param(False, 'delete every keyframe of the map at start-up',
                                     read_only=True)
    insert_keyframes: bool = param(True, 'add keyframes to the map after querying it (false: '
                                   'localise against a fixed map)')
    # Fleet map sync (offline first): the embedded map_path is synced by a background thread.
    fleet_uri: str = param('', 'fleet map (postgresql:// URI) the embedded map is synced with '
                           'in the background: uploads the keyframes, downloads the other '
                           "robots' codes for cross-robot loops offline; empty: no sync",
                           read_only=True)
    fleet_robot: str = param('', 'robot name this node uploads as (needed with fleet_uri)',
                             read_only=True)
    fleet_sync_period_s: float = param(2.0, 'fleet sync interval, and the retry interval while '
                                       'the server is unreachable (s)', low=0.1, high=3600.0,
                                       read_only=True)
    # Inputs.
    rgb_topic: str = param('rgb/image', 'RGB image topic (relative: under the node namespace; '
                           'remap it onto the camera, e.g. rgb/image:=/camera/color/image_raw)',
                           read_only=True)
    depth_topic: str = param('depth/image', 'depth image topic, registered to the colour camera '
                             '(e.g. /camera/aligned_depth_to_color/image_raw); empty: RGB only '
                             '(teacher descriptors)', read_only=True)
    odom_topic: str = param('odom', 'nav_msgs/Odometry topic for keyframe poses and distance '
                            'keyframing; empty: no odometry', read_only=True)
    rgb_transport: str = param('auto', 'RGB transport as image_transport names it: raw (Image on '
                               'rgb_topic), compressed (CompressedImage on rgb_topic/compressed) '
                               'or auto (compressed when rgb_topic ends in /compressed)',
                               choices=('auto', 'raw', 'compressed'), read_only=True)
    depth_transport: str = param('auto', 'depth transport: raw (Image 16UC1/32FC1 on '
                                 'depth_topic), compressedDepth (on depth_topic/compressedDepth) '
                                 'or auto (compressedDepth when depth_topic ends in '
                                 '/compressedDepth)', choices=('auto', 'raw', 'compressedDepth'),
                                 read_only=True)
    depth_source: str = param('topic', "where the DAD student's depth comes from: topic "
                              '(depth_topic, synchronised with RGB) or dav2 (Depth Anything V2 '
                              'on each RGB keyframe, in the worker thread; no depth '
                              'subscription)', choices=NODE_DEPTH_SOURCES, read_only=True)
    depth_checkpoint: str = param('', 'Depth Anything V2 weights (.pth) for depth_source dav2',
                                  read_only=True)
    depth_kind: str = param('auto', "relative or metric DAv2 head; auto: the DAD checkpoint's "
                            'record, else the file name', choices=('auto', *DEPTH_KINDS),
                            read_only=True)
    depth_metric_range_m: float = param(
        0.0, "output range of a metric DAv2 head (m); 0: the DAD checkpoint's record, else the "
        'file name (hypersim 20, vkitti 80)', low=0.0, high=1000.0, read_only=True)
    depth_input_size: int = param(0, "short side of the DAv2 input (px); 0: the DAD "
                                  f"checkpoint's record, else {DEFAULT_DEPTH_INPUT_SIZE}",
                                  low=0, high=4096, read_only=True)
    allow_depth_mismatch: bool = param(False, 'start even when the depth differs from the '
                                       "DAD checkpoint's record of its training depth (a "
                                       'warning instead of an error)', read_only=True)
    qos_depth: int = param(5, 'history depth of the image subscriptions', low=1, high=1000,
                           read_only=True)
    qos_reliability: str = param('best_effort', 'reliability of the image and CameraInfo '
                                 'subscriptions: best_effort (sensor-data QoS; matches every '
                                 'publisher, a lost fragment loses the image) or reliable '
                                 '(lost fragments are sent again; matches reliable publishers '
                                 'only)', choices=QOS_RELIABILITIES, read_only=True)
    sync_slop_s: float = param(0.05, 'largest RGB-depth header stamp difference paired by the '
                               'synchroniser (s)', low=0.0, high=1.0, read_only=True)
    sync_queue_size: int = param(10, 'messages kept per input while waiting for a partner',
                                 low=1, high=1000, read_only=True)
    odom_max_age_s: float = param(0.25, 'largest stamp difference between a frame and the '
                                  'odometry message giving its pose (s)', low=0.0, high=10.0)
    buffer_size: int = param(1, 'frames waiting for the encoder; when full the oldest is '
                             'dropped (1: latest wins)', low=1, high=1000, read_only=True)
    camera_info_topic: str = param('', 'sensor_msgs/CameraInfo topic with the RGB camera\'s '
                                   'intrinsics (for verification); empty: next to rgb_topic '
                                   '(rgb/image -> rgb/camera_info, relative stays relative)',
                                   read_only=True)
    camera_intrinsics: tuple[float, ...] = param(
        (0.0, 0.0, 0.0, 0.0), 'fx, fy, cx, cy (px, OpenCV convention) of the RGB images as '
        'published, overriding CameraInfo; all 0: use CameraInfo')
    # Encoder.
    device: str = param('auto', 'torch device: cpu, cuda, cuda:N or auto (cuda when available)',
                        choices=DEVICE_CHOICES, read_only=True)
    image_size: int = param(defaults.IMAGE_SIZE, 'side of the square encoder input (px, '
                            'multiple of the patch size); the DAD checkpoint\'s recorded size '
                            'wins', low=14, high=2044, read_only=True)
    precision: str = param('auto', 'encoder number format: fp32, bf16, fp16 (only where the '
                           'device has fast fp16) or auto (bf16 on CPUs with AVX-512 BF16 or AMX '
                           'and on GPUs with bf16, else fp32), Depth Anything V2\'s too with '
                           'depth_source dav2; a map serves every precision',
                           choices=defaults.PRECISIONS, read_only=True)
    backend: str = param('auto', 'encoder runtime: torch, openvino (CPU only, the '
                         'dad_ros[openvino] extra), onnxruntime (the dad_ros[onnx] extra) or '
                         'auto (by CPU kind and load, docs/model.md: torch bf16 with bf16 '
                         'units, OpenVINO fp32 on AVX2 where installed, else torch)',
                         choices=defaults.BACKENDS, read_only=True)
    ort_providers: str = param('', 'onnxruntime execution providers in order, comma-separated '
                               '(e.g. TensorrtExecutionProvider,CUDAExecutionProvider); empty: '
                               'the best installed', read_only=True)
    num_threads: int = param(0, 'CPU threads of the encoder; 0: OMP_NUM_THREADS when set, else '
                             'every core the node may use. torch waits passively '
                             '(OMP_WAIT_POLICY=PASSIVE unless the environment names a policy), '
                             'so a busy core slows it down instead of stalling it', low=0,
                             high=256, read_only=True)
    depth_clip_m: float = param(defaults.MAX_DEPTH_M, 'depth the encoder input is clipped to '
                                'and normalised by (m); the DAD checkpoint\'s recorded value '
                                'wins', low=0.1, high=1000.0, read_only=True)
    depth_scale: float = param(1.0, 'factor applied to decoded depth in metres (fixes cameras '
                               'with odd units)', low=1e-6, high=1e6, read_only=True)
    teacher_without_depth: bool = param(False, 'use the RGB teacher descriptor for frames '
                                        'without valid depth instead of dropping them')
    # Loop-closure candidates: the map layer's SelectorConfig owns the defaults.
    min_score: float = param(
        SelectorConfig.min_score, 'smallest cosine similarity of an accepted candidate',
        low=-1.0, high=1.0)
    top_k: int = param(SelectorConfig.top_k, 'candidates kept per keyframe', low=1, high=100)
    exclude_recent_s: float = param(
        SelectorConfig.exclude_recent_s, 'keyframes of the running session newer than this '
        'before the query are never candidates (s)', low=0.0, high=1e7)
    exclude_recent_m: float = param(
        SelectorConfig.exclude_recent_m, 'keyframes the robot passed within this travelled '
        'distance are never candidates (m, needs odometry); 0: off', low=0.0, high=1e6)
    exclude_scope: str = param(
        SelectorConfig.exclude_scope, 'session: the recency rules apply within the running '
        'session only (older sessions always match); all: the time window applies to every '
        'session', choices=SELECTOR_SCOPES)
    duplicate_window_s: float = param(
        SelectorConfig.duplicate_window_s, 'a match within this time of a better match of the '
        'same session is a near-duplicate and dropped (s); 0: off', low=0.0, high=1e6)
    duplicate_radius_m: float = param(
        SelectorConfig.duplicate_radius_m, 'a match whose pose lies within this distance of a '
        "better match's is a near-duplicate (m); 0: off", low=0.0, high=1e6)
    match_consistency_frames: int = param(
        SelectorConfig.match_consistency_frames, 'consecutive keyframes whose retrieval matches '
        'must agree before a match is published (1: off)', low=1, high=100)
    consistency_tolerance_s: float = param(
        SelectorConfig.consistency_tolerance_s, 'map-time tolerance for consecutive matches '
        'to agree (s)', low=0.0, high=1e6)
    loop_closure_min_period_s: float = param(1.0, 'smallest interval between ~/loop_closure '
                                             'messages (LIO-SAM consumes about 1 Hz) (s)',
                                             low=0.0, high=3600.0)
    # Geometric verification of loop closures (dad_ros.verify; docs/verify.md).
    verify: str = param('auto', 'geometric verification of candidates against the features '
                        'stored with each keyframe (SIFT, PnP RANSAC): auto = on when the DAD '
                        'student reads depth_topic; on = also subscribe depth_topic for '
                        'verification alone (teacher or DAv2 descriptors); off = loops go out '
                        'unverified', choices=('auto', 'on', 'off'), read_only=True)
    verify_max_loops: int = param(
        StepConfig.max_loops, 'verified loops per keyframe: candidates are verified best '
        'score first until this many are accepted', low=1, high=100)
    verify_unverifiable: str = param(
        StepConfig.unverifiable, 'candidates that cannot be verified (a map keyframe without '
        'stored features, as in maps written before verification, or a query without depth or '
        'intrinsics): reject, or pass them to ~/loop_closure unverified (never as edges)',
        choices=UNVERIFIABLE)
    verify_min_inliers: int = param(VerifyConfig.min_inliers, 'PnP inliers a verified loop '
                                    'needs', low=4, high=100000)
    verify_reproj_px: float = param(VerifyConfig.reproj_px, 'PnP RANSAC inlier threshold (px)',
                                    low=0.1, high=100.0)
    verify_ratio: float = param(VerifyConfig.ratio, 'Lowe ratio test of the SIFT matches',
                                low=0.1, high=1.0)
    verify_min_spread: float = param(VerifyConfig.min_spread, 'smallest inlier spread (std of '
                                     'the inlier pixels / image size; uniform is 0.29)',
                                     low=0.0, high=0.5)
    verify_max_features: int = param(VerifyConfig.max_features, 'SIFT keypoints extracted per '
                                     'keyframe (where depth is valid)', low=8, high=100000)
    verify_consistency_frames: int = param(
        StepConfig.consistency_frames, 'consecutive keyframes whose verified transforms must '
        'agree, against map keyframes within consistency_tolerance_s, before their loops are '
        'published (1: off)', low=1, high=100)
    verify_consistency_m: float = param(
        StepConfig.consistency_m, 'largest translation between the loop transform of a '
        "keyframe and the one predicted from the previous keyframe's loop and odometry (m)",
        low=0.0, high=100.0)
    verify_consistency_deg: float = param(
        StepConfig.consistency_deg, 'the same for rotation (deg)', low=0.0, high=180.0)
    # Keyframes.
    keyframe_min_interval_s: float = param(0.5, 'smallest stamp interval between keyframes (s)',
                                           low=0.0, high=3600.0)
    keyframe_min_distance_m: float = param(0.0, 'smallest travelled distance between keyframes '
                                           'when poses are known (m); 0: time only', low=0.0,
                                           high=1e4)
    # Output.
    map_frame: str = param('map', 'frame id of markers and candidate poses when odometry gives '
                           'none', read_only=True)
    base_frame: str = param('base_link', 'robot base frame: verified loop edges are between '
                            'base frames; header frame of ~/loop_closure_pose', read_only=True)
    camera_to_base: tuple[float, ...] = param(
        DEFAULT_CAMERA_TO_BASE, 'pose of the RGB optical frame in base_frame: x, y, z (m), qx, '
        'qy, qz, qw; default: the REP 103 optical-to-body rotation, no offset', read_only=True)
    diagnostics_period_s: float = param(1.0, 'interval of /diagnostics messages (s)', low=0.1,
                                        high=60.0, read_only=True)
    silent_input_s: float = param(5.0, 'an input without messages this long is silent: a WARN '
                                  'naming it and its type every this many seconds, and '
                                  '/diagnostics WARN (s)', low=0.1, high=3600.0, read_only=True)
    # Not a parameter: names ROS adds (use_sim_time, qos_overrides.*) or non-strict extras.
    extra: dict[str, object] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for spec in PARAMETERS:
            value = spec.check(getattr(self, spec.name))
            object.__setattr__(self, spec.name, value)
        if not self.rgb_topic:
            raise ConfigError('parameter rgb_topic is empty: the node needs an RGB topic')
        if not self.map_path:
            raise ConfigError('parameter map_path is empty: give the map directory')
        try:
            resolve_map_path(self.map_path)
        except ValueError as err:
            raise ConfigError(f'parameter {err}') from None
        fleet_sync_problem(self.fleet_uri, self.fleet_robot, self.map_path)
        if (self.dad_checkpoint and self.depth_source == 'topic' and not self.depth_topic
                and not self.teacher_without_depth):
            msg = ('dad_checkpoint is set but depth_topic is empty: give a depth topic, set '
                   'depth_source to dav2, or set teacher_without_depth to run on RGB teacher '
                   'descriptors')
            raise ConfigError(msg)
        if self.verify == 'on' and not self.depth_topic:
            raise ConfigError('verify is on but depth_topic is empty: verification needs depth')
        k = self.camera_intrinsics
        if any(k) and not (k[0] > 0 and k[1] > 0):
            msg = (f'parameter camera_intrinsics = {list(k)}: fx and fy must be positive (all 0 '
                   'uses CameraInfo)')
            raise ConfigError(msg)
        if not math.hypot(*self.camera_to_base[3:]) > 0.5:
            msg = (f'parameter camera_to_base = {list(self.camera_to_base)}: qx, qy, qz, qw must '
                   'be a unit quaternion')
            raise ConfigError(msg)
        if self.depth_source == 'dav2' and self.dad_checkpoint:
            self.depth_settings()  # refuses a missing depth_checkpoint, an input size < 14

    @classmethod
    def from_mapping(cls, values: Mapping[str, object], *, strict: bool = True) -> NodeConfig:
        """Build from parameter values; unknown names raise unless `strict` is False.

        ROS adds `use_sim_time` (and callers may pass `qos_overrides.*`); those are kept in
        `extra` rather than rejected. A deprecated name (`DEPRECATED_NAMES`) still sets the
        parameter that replaced it, with a warning, unless the new name is given too.
        """
        # Any: each value is checked against its field's type by __post_init__ (ParamSpec.check)
        known: dict[str, Any] = {}
        extra: dict[str, object] = {}
        for name, value in renamed(values).items():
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

    def replace(self, **changes: Any) -> NodeConfig:  # Any: __post_init__ checks each value
        """Return a copy with some values changed, validated again."""
        return dataclasses.replace(self, **changes)

    @property
    def map_dir(self) -> Path:
        """`map_path` with `~`, `{ros_home}` and `{namespace}` (root: empty) expanded."""
        return resolve_map_path(self.map_path)

    @property
    def use_depth(self) -> bool:
        """Whether the student descriptor is computed (from subscribed or estimated depth)."""
        if self.depth_source == 'dav2':
            return bool(self.dad_checkpoint)
        return bool(self.depth_topic) and bool(self.dad_checkpoint)

    @property
    def subscribes_depth(self) -> bool:
        """Whether depth_topic is subscribed and synchronised with RGB.

        For the student's depth (depth_source topic), and with `verify: on` for verification
        alone (teacher descriptors, or DAv2 depth for the student: verification lifts its
        features with the sensor's metric depth, never with estimated depth).
        """
        student = self.use_depth and self.depth_source == 'topic'
        return student or (self.verify == 'on' and bool(self.depth_topic))

    @property
    def verifies(self) -> bool:
        """Whether loop closures are verified: `verify` on, or auto with depth_topic subscribed."""
        return self.verify == 'on' or (self.verify == 'auto' and self.use_depth
                                       and self.depth_source == 'topic')

    @property
    def camera_info(self) -> str:
        """The CameraInfo topic: `camera_info_topic`, or the one next to the RGB topic.

        Drivers publish `<namespace>/camera_info` beside `<namespace>/image_raw`; a transport
        suffix (`/compressed`) belongs to the image topic, not to the namespace.
        """
        return self.camera_info_topic or topics.camera_info_topic(self.rgb_topic)

    @property
    def default_camera_to_base(self) -> bool:
        """Whether `camera_to_base` is the default (start-up warns: a guess, not a calibration)."""
        return self.camera_to_base == DEFAULT_CAMERA_TO_BASE

    def depth_settings(self) -> DepthSettings:
        """The depth source as `dad_ros.depth.settings` names it (auto / 0: unset).

        Depth Anything V2 runs at the node's `precision`: the names and the auto rule are the
        package's (`resolve_precision`), so auto is bf16 on this kind of CPU too, where DAv2's
        bf16 output differs from fp32 by 1-2e-2 relative (docs/depth.md); set `precision:
        fp32` for fp32 depth.
        """
        if self.depth_source == 'topic':
            return DepthSettings('sensor')
        return DepthSettings('dav2', self.depth_checkpoint,
                             None if self.depth_kind == 'auto' else self.depth_kind,
                             self.depth_metric_range_m or None, self.depth_input_size or None,
                             self.precision)

    @property
    def rgb_compressed(self) -> bool:
        """Whether the RGB topic carries sensor_msgs/CompressedImage."""
        return topics.transport_of(self.rgb_subscription) == 'compressed'

    @property
    def depth_compressed(self) -> bool:
        """Whether the depth topic carries compressedDepth CompressedImage messages."""
        return topics.transport_of(self.depth_subscription) == 'compressedDepth'

    @property
    def rgb_subscription(self) -> str:
        """The RGB topic subscribed: `<rgb_topic>/compressed` with rgb_transport compressed."""
        return topics.subscription_topic(self.rgb_topic, self.rgb_transport)

    @property
    def depth_subscription(self) -> str:
        """The depth topic subscribed (`<depth_topic>/compressedDepth` for that transport)."""
        return topics.subscription_topic(self.depth_topic, self.depth_transport)


def parameter_table(cls: type) -> tuple[ParamSpec, ...]:
    """The `ParamSpec` of every `param()` field of a dataclass, in field order.

    Raises:
        TypeError: a default whose type is not the field's annotation, or a half-given range
            (a programming error, so the import fails at once).

    """
    specs = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_SPEC_KEY)
        if meta is None:
            continue
        spec = ParamSpec(f.name, f.default, **meta)  # type: ignore[arg-type]
        expected = ARRAY_ANNOTATION if spec.is_array else spec.kind.__name__
        if expected != f.type:
            msg = (f'{cls.__name__}.{f.name} is annotated {f.type} but its default '
                   f'{f.default!r} is {expected}')
            raise TypeError(msg)
        if isinstance(spec.default, tuple) and not (
                spec.default and all(type(v) is float for v in spec.default)):
            msg = (f'{cls.__name__}.{f.name}: a double array needs a non-empty tuple of floats '
                   f'as default, got {f.default!r}')
            raise TypeError(msg)
        if (spec.low is None) != (spec.high is None):
            raise TypeError(f'{cls.__name__}.{f.name}: give both low and high, or neither')
        specs.append(spec)
    return tuple(specs)


#: Every node parameter, in the order the YAML and the docs list them (NodeConfig's fields).
PARAMETERS: tuple[ParamSpec, ...] = parameter_table(NodeConfig)

SPECS: dict[str, ParamSpec] = {spec.name: spec for spec in PARAMETERS}

#: Former parameter names -> the parameters that replaced them (renamed so each says what it
#: is). Users' params files may still carry them: they keep working, with a warning, for one
#: release.
DEPRECATED_NAMES: dict[str, str] = {
    'consistency_frames': 'match_consistency_frames',
    'depth_max_m': 'depth_metric_range_m',
    'max_depth_m': 'depth_clip_m',
}
assert all(new in SPECS and old not in SPECS for old, new in DEPRECATED_NAMES.items())

T = TypeVar('T')


def renamed(values: Mapping[str, T]) -> dict[str, T]:
    """`values` with each deprecated name replaced by its new one; the new name wins if both.

    Warns (FutureWarning, once per name and process) so users fix their params files.
    """
    out: dict[str, T] = {}
    for name, value in values.items():
        new = DEPRECATED_NAMES.get(name)
        if new is None:
            out[name] = value
            continue
        both = new in values
        warnings.warn(f'parameter {name} is deprecated: use {new}'
                      + (f' (both are given: {new} wins)' if both else ''),
                      FutureWarning, stacklevel=2)
        if not both:
            out[new] = value
    return out


def load_params_yaml(path: str | os.PathLike[str], node_name: str = NODE_NAME,
                     ) -> dict[str, object]:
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
    values: dict[str, object] = {}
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


def _flatten(params: Mapping[str, object], prefix: str = '') -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in params.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, f'{name}.'))
        else:
            out[name] = value
    return out
