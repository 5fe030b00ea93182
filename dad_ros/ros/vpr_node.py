"""vpr_node: synchronised RGB-D in, verified loop closures out (the thin rclpy adapter).

Callbacks only pair messages, keep the latest CameraInfo, ask the recognizer's `KeyframeGate`
whether a frame is a keyframe, and put keyframes into a bounded latest-wins buffer. A worker
thread owns the model and the map: it decodes, has the `PlaceRecognizer` encode, query, verify
and pick the loop closure, publishes, then inserts. Everything that decides anything lives in
ROS-free modules (`dad_ros.pipeline.node_config`, `dad_ros.pipeline.recognizer`,
`dad_ros.verify`, `dad_ros.data`); this file only speaks ROS.

Run: `vpr_node --ros-args --params-file params/vpr_node.yaml` (or `ros2 run dad_ros vpr_node`,
or `python -m dad_ros.ros.vpr_node`).

Nothing here imports torch: the node sets the CPU thread policy (`num_threads`, the passive
OpenMP wait) from its parameters before the worker's recognizer imports torch, since OpenMP
reads the wait policy only when torch's pool starts.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import (
    IncompatibleTypeInfo,
    QoSRequestedIncompatibleQoSInfo,
    SubscriptionEventCallbacks,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import QoSPolicyKind, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from dad_ros.data.frame import Frame, Intrinsics, Pose
from dad_ros.data.sync import ApproximateTimeSynchronizer
from dad_ros.errors import ConfigError, DadRosError, ImageFormatError
from dad_ros.mapping.backend import is_uri
from dad_ros.pipeline.fleet import fleet_diagnostics
from dad_ros.pipeline.gate import KeyframeGate, Offer
from dad_ros.pipeline.node_config import (
    DEPRECATED_NAMES,
    NODE_NAME,
    PARAMETERS,
    SPECS,
    NodeConfig,
    ParamSpec,
    renamed,
)
from dad_ros.pipeline.recognizer import PlaceRecognizer, Query
from dad_ros.ros import messages, static_tf, watchdog
from dad_ros.ros.listener import NodeOptions
from dad_ros.ros.node_types import ImageMessage, RuntimeValue, StatsSnapshot
from dad_ros.ros.services import LATCHED, NodeServices
from dad_ros.ros.watchdog import InputWatchdog
from dad_ros.ros.worker import FrameBuffer, Worker
from dad_ros.util.ros_home import resolve_map_path
from dad_ros.util.stamps import stamp_to_ns, stamp_to_sec
from dad_ros.util.threads import ThreadPolicy, apply_thread_policy

if TYPE_CHECKING:
    from typing_extensions import Unpack

    from dad_ros.mapping.loop_closure import Candidate

#: Seconds between two warnings about bad messages on the same topic.
WARN_THROTTLE_S = 5.0

#: Python's GIL switch interval while the node runs. The worker's torch calls give the GIL back
#: and take it again around every op, while executor threads run Python callbacks; at the 5 ms
#: default each small op can wait that long (measured with the tiny model: 6.7 ms encoding alone,
#: 600 ms inside a node receiving 30 Hz RGB-D; 8.8 ms with 0.2 ms).
GIL_SWITCH_INTERVAL_S = 2e-4

RecognizerFactory = Callable[[NodeConfig], PlaceRecognizer]
#: What the subscription side hands the worker: RGB and depth messages, the gate's offer,
#: and when it was enqueued (perf_counter).
Item = tuple[ImageMessage, ImageMessage | None, Offer, float]
#: A subscription's message class (the generated classes share no base).
M = TypeVar('M')
#: `qos_reliability` -> the image subscriptions' ReliabilityPolicy.
RELIABILITY = {'best_effort': ReliabilityPolicy.BEST_EFFORT,
               'reliable': ReliabilityPolicy.RELIABLE}
#: Synchroniser inputs by index, as /diagnostics names them.
SYNC_INPUTS = ('rgb', 'depth')


def map_location(map_path: str, namespace: str) -> str:
    """`map_path` with `{ros_home}` / `{namespace}` expanded; a fleet map's URI is kept as is.

    A path would collapse the URI's `//` (`postgresql://host/db` -> `postgresql:/host/db`), and
    the node would then open an embedded map in a directory named `postgresql:`.
    """
    if is_uri(map_path):
        return map_path
    return str(resolve_map_path(map_path, namespace))


def input_qos(config: NodeConfig) -> QoSProfile:
    """The image (and CameraInfo) subscriptions' QoS: sensor data with the chosen reliability.

    Keep-last `qos_depth`, volatile; best effort by default. A reliable subscription asks the
    publisher to resend lost fragments (a best-effort publisher cannot match it).
    """
    return QoSProfile(depth=config.qos_depth, history=qos_profile_sensor_data.history,
                      reliability=RELIABILITY[config.qos_reliability],
                      durability=qos_profile_sensor_data.durability)


def message_type_name(msg_type: type) -> str:
    """`sensor_msgs/msg/Image` for the Image class (as `ros2 topic info` prints it)."""
    package = msg_type.__module__.split('.')[0]
    return f'{package}/msg/{msg_type.__name__}'


def same_session(located: list[tuple[Candidate, Pose]], session: int | None,
                 ) -> list[tuple[Candidate, Pose]]:
    """The matches whose stored pose is in the running odometry frame.

    Each session's odometry starts at zero again, so a pose stored by an older session drawn
    in today's odometry frame is in the wrong place: those matches are left out of
    ~/candidate_poses and ~/markers (they stay in ~/candidates and the loop outputs).
    """
    return [(c, p) for c, p in located if session is None or c.match_session == session]


def parameter_descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """Build the rclpy descriptor of one parameter: description, range, read-only flag."""
    descriptor = ParameterDescriptor(name=spec.name, description=spec.description,
                                     read_only=spec.read_only)
    if spec.low is not None and spec.high is not None:
        if spec.kind is float:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                   step=0.0)]
        elif spec.kind is int:
            descriptor.integer_range = [
                IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    if spec.choices:
        descriptor.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return descriptor


class BadMessage(Exception):
    """A message that cannot be used; `topic` says where it came from."""

    def __init__(self, topic: str, problem: str) -> None:
        super().__init__(f'{topic}: {problem}')
        self.topic = topic
        self.problem = problem


class Throttle:
    """At most one message per key (topic) every `period` seconds, counting the suppressed."""

    def __init__(self, period: float = WARN_THROTTLE_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str) -> int | None:
        """Return the number suppressed since the last pass, or None to stay quiet."""
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)


class Stats:
    """Counters the callbacks and the worker update and /diagnostics reports."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames = 0
        self.keyframes_offered = 0
        self.keyframes = 0
        self.dropped = 0
        self.bad = 0
        self.candidates = 0
        self.loop_closures = 0
        self.edges = 0
        self.map_size = 0
        self.last_score = float('nan')
        self.latency: deque[float] = deque(maxlen=1000)  # dequeue -> inserted (s)
        self.encode: deque[float] = deque(maxlen=1000)  # preprocessing + forward (s)
        self.wait: deque[float] = deque(maxlen=1000)  # time spent in the buffer (s)
        self.depth: deque[float] = deque(maxlen=1000)  # depth estimation, depth_source dav2 (s)
        self.teacher_frames = 0
        self.errors = 0
        #: Messages the subscriptions received, per input ('rgb', 'depth', 'camera_info').
        self.received: dict[str, int] = {}

    def count(self, kind: str) -> None:
        """One more message received on input `kind`."""
        with self.lock:
            self.received[kind] = self.received.get(kind, 0) + 1

    def snapshot(self) -> StatsSnapshot:
        """Return a consistent copy of every counter."""
        with self.lock:
            values = {k: v for k, v in vars(self).items() if k != 'lock'}
            values['latency'] = list(self.latency)
            values['encode'] = list(self.encode)
            values['wait'] = list(self.wait)
            values['depth'] = list(self.depth)
            values['received'] = dict(self.received)
        return cast(StatsSnapshot, values)


class VprNode(LifecycleNode):
    """The rclpy side of dad_ros place recognition; see the module docstring.

    A managed node: configure loads the model and opens the map (on the worker) and creates
    the outputs, services and subscriptions, activate takes frames, deactivate pauses without
    unloading, cleanup closes the map, shutdown stops. With `autostart` (default) the constructor
    configures and activates, so `ros2 run` and a plain executor just work; with
    `autostart:=false` a lifecycle manager (nav2's, or `~/change_state` calls) drives it.
    """

    def __init__(self, recognizer_factory: RecognizerFactory | None = None,
                 **node_kwargs: Unpack[NodeOptions]) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
        self.config = self._declare_parameters()
        # {ros_home}/{namespace} resolved here, where the namespace is known: two robots on
        # one host with one params file get two maps (and two map locks).
        self.config = self.config.replace(
            map_path=map_location(self.config.map_path, self.get_namespace()))
        # camera_to_base from /tf_static: the buffer (first configure) and whether to look
        self._tf_buffer: static_tf.TransformSource | None = None
        self._tf_pending = False
        # Before the worker imports torch: OpenMP reads its wait policy once, at start.
        self.thread_policy: ThreadPolicy = apply_thread_policy(self.config.num_threads)
        #: What the encoder runs (set by the worker once the recognizer is built).
        self.runtime: dict[str, RuntimeValue] = {}
        self._factory = recognizer_factory or PlaceRecognizer.from_config
        self.recognizer: PlaceRecognizer | None = None
        self.stats = Stats()
        self.gate = KeyframeGate(self.config)
        self.sync: ApproximateTimeSynchronizer | None = None
        self._throttle = Throttle()
        self._marker_id = 0
        self._diag_last = (time.monotonic(), 0, 0, 0, 0, 0)
        self._camera: Intrinsics | None = None  # the latest CameraInfo (callback thread)
        #: Resolved input topic -> the message type subscribed there ('sensor_msgs/msg/Image').
        self.input_types: dict[str, str] = {}
        self.watchdog = InputWatchdog({})
        self._warned_once: set[str] = set()
        self._camera_frame: str | None = None  # frame_id of the latest CameraInfo

        self._ros_side = False
        self._failure: BaseException | None = None
        self._cleaned_up = False  # after a lifecycle cleanup, until the next configure
        self._autostart = bool(self.declare_parameter('autostart', True, ParameterDescriptor(
            name='autostart', read_only=True, description='configure and activate at start-up '
            '(false: wait for lifecycle transitions, e.g. from a lifecycle manager)')).value)
        if self._autostart:  # a bad setup fails here with the real error, as before
            self.trigger_configure()
            if self._failure is not None:
                raise self._failure
            self.trigger_activate()

    # Lifecycle ----------------------------------------------------------------------------

    def _configure(self) -> None:
        """Build the recognizer on a new worker, then (once) the outputs and services."""
        # The worker builds the recognizer in its own thread and start-up waits for it, so a
        # missing checkpoint or an incompatible map fails here with the real error.
        self.buffer: FrameBuffer[Item] = FrameBuffer(self.config.buffer_size)
        self.worker: Worker[Item] = Worker(
            self.buffer, self._setup, self._handle, self._teardown, self._worker_error)
        self.worker.start_and_wait()
        if self._ros_side:
            # configure after cleanup looks camera_to_base up again: the TF publisher may have
            # started after the first try
            self._tf_pending = (self._tf_buffer is not None and self._verifying
                                and self.config.default_camera_to_base)
            return
        try:
            self._start_ros_side()
            self._ros_side = True
        except BaseException:
            self.worker.stop(timeout=60)  # closes the map before the error propagates
            raise

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load the model and open the map; a failure stays unconfigured, saying why."""
        self._failure = None
        self._cleaned_up = False
        try:
            self._configure()
        except Exception as err:  # noqa: BLE001 - autostart re-raises it, managed logs it
            self._failure = err
            if not self._autostart:
                self.get_logger().error(f'configure failed: {err}')
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Take frames (the subscriptions exist from configure on, so none is missed)."""
        self.loop_services.set_active(True)
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop incoming frames; model, map and outputs stay."""
        self.loop_services.set_active(False)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close the map and release the model (configure builds them again)."""
        self.worker.stop(timeout=60)
        self.recognizer = None
        self._cleaned_up = True  # /diagnostics says so; silence of inputs is expected now
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Finish the keyframe in progress and close the map."""
        if self._ros_side:
            self.loop_services.set_active(False)
        if hasattr(self, 'worker'):
            self.worker.stop(timeout=60)
        return TransitionCallbackReturn.SUCCESS

    def _start_ros_side(self) -> None:
        """Create publishers, services, subscriptions, timers and parameter callbacks."""
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_loop = self.create_publisher(Float64MultiArray, '~/loop_closure', reliable)
        # Deprecated: ~/loop_closures carries the same edges typed, with exact stamps.
        self.pub_edges = self.create_publisher(Float64MultiArray, '~/loop_closure_edges',
                                               reliable)
        self.pub_edge_pose = self.create_publisher(PoseWithCovarianceStamped,
                                                   '~/loop_closure_pose', reliable)
        self.pub_candidates = self.create_publisher(Float64MultiArray, '~/candidates', reliable)
        self.pub_poses = self.create_publisher(PoseArray, '~/candidate_poses', reliable)
        self.pub_markers = self.create_publisher(MarkerArray, '~/markers', LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', reliable)
        from dad_ros.ros.cross_robot import CrossRobotLoops

        self.cross_robot = CrossRobotLoops(self, reliable)  # inter-robot loops, typed

        self._group_inputs = MutuallyExclusiveCallbackGroup()
        self._group_services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, '~/save_map', self._save_map,
                            callback_group=self._group_services)
        self.create_service(Trigger, '~/reset_map', self._reset_map,
                            callback_group=self._group_services)
        # camera_to_base left at its default: looked up once from TF at the first image
        self._tf_pending = self._verifying and self.config.default_camera_to_base
        self._tf_buffer = static_tf.make_buffer(self) if self._tf_pending else None
        # ~/loop_closures, ~/get_loop_closures, ~/new_session, ~/set_mode, ~/pause, ~/resume
        self.loop_services = NodeServices(self, self._group_services)
        self._subscribe()  # frames are dropped until activate (NodeServices.paused)
        self.create_timer(self.config.diagnostics_period_s, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._log_runtime()
        self._log_verification()
        config = self.config
        kind = 'student (RGB-D)' if config.use_depth else 'teacher (RGB)'
        if config.use_depth and config.depth_source == 'dav2':
            kind = 'student (RGB + Depth Anything V2)'
        topic = self.resolve_topic_name
        self.get_logger().info(
            f'ready: {kind} descriptors, map {config.map_path} with '
            f'{self.stats.map_size} keyframes, rgb {topic(config.rgb_subscription)}'
            + (f', depth {topic(config.depth_subscription)}' if config.subscribes_depth else '')
            + (f', odom {topic(config.odom_topic)}' if config.odom_topic else '')
            + (f', verified loops (intrinsics from {self._intrinsics_source()})'
               if self._verifying else ', unverified loops'))

    @property
    def _verifying(self) -> bool:
        return self.recognizer is not None and self.recognizer.verifying

    def _intrinsics_source(self) -> str:
        return 'camera_intrinsics' if any(self.config.camera_intrinsics) \
            else self.config.camera_info

    def _log_verification(self) -> None:
        """Say at start-up how loops are checked, and warn about guessed settings."""
        config, log = self.config, self.get_logger()
        if not self._verifying:
            why = 'verify is off' if config.verify == 'off' else (
                'depth_topic is not subscribed (verify: auto needs a DAD checkpoint with '
                'depth_source topic; verify: on subscribes depth_topic for verification)')
            log.warning(f'loop closures are NOT geometrically verified: {why}; '
                        '~/loop_closure carries the best retrieval candidate, '
                        '~/loop_closure_edges stays silent')
            return
        if config.default_camera_to_base:
            log.warning('camera_to_base is the default (the REP 103 optical-to-body rotation '
                        f'with no offset): loop edges in {config.base_frame} are only right if '
                        'the base frame sits at the camera; set camera_to_base to the '
                        'calibrated extrinsic'
                        + (' (looking it up from /tf_static at the first image instead)'
                           if self._tf_buffer is not None else ''))

    def _log_runtime(self) -> None:
        """Say at start-up what the encoder runs on, with how many threads, and why."""
        log, policy = self.get_logger(), self.thread_policy
        log.info(f'threads: {policy.reason}')
        if not policy.applied_before_torch:
            log.warning('torch was imported before the node set its thread policy (node '
                        'started inside another program?): OMP_WAIT_POLICY may not apply')
        runtime = self.runtime
        if runtime.get('encoder'):
            log.info(f'{runtime["encoder"]}; torch runs {runtime["torch_threads"]} threads, '
                     f'OMP_WAIT_POLICY={runtime["omp_wait_policy"] or "(unset)"}')

    # Parameters ---------------------------------------------------------------------------

    def _declare_parameters(self) -> NodeConfig:
        # A former name in a params file still works: its value becomes the new parameter's
        # default, so the new name wins when both are given (`renamed` warns).
        defaults = renamed(self._deprecated_values())
        values: dict[str, object] = {}
        for spec in PARAMETERS:
            try:
                param = self.declare_parameter(spec.name, defaults.get(spec.name, spec.default),
                                               parameter_descriptor(spec))
            except (InvalidParameterValueException, InvalidParameterTypeException,
                    ParameterException) as err:
                detail = ' '.join(str(err).split())
                raise ConfigError(f'parameter {spec.name}: {detail}') from None
            values[spec.name] = param.value
        return NodeConfig.from_mapping(values)

    def _deprecated_values(self) -> dict[str, object]:
        """The deprecated parameter names the params file sets, with their values."""
        given: dict[str, object] = {}
        for old, new in DEPRECATED_NAMES.items():
            kind = rclpy.Parameter.Type.from_parameter_value(SPECS[new].default)
            try:  # declared with a type only: no value unless the file sets one
                value = self.declare_parameter(old, kind).value
            except (InvalidParameterValueException, InvalidParameterTypeException,
                    ParameterException) as err:
                detail = ' '.join(str(err).split())
                raise ConfigError(f'parameter {old}: {detail}') from None
            self.undeclare_parameter(old)
            if value is not None:
                given[old] = value
        return given

    def _check_parameters(self, params: Sequence[rclpy.Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in SPECS}
        try:
            self.config.replace(**changes)
        except (ConfigError, TypeError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: Sequence[rclpy.Parameter]) -> None:
        changes = {p.name: p.value for p in params if p.name in SPECS}
        if not changes:
            return
        self.config = self.config.replace(**changes)
        self.gate.update(self.config)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{k}={v!r}' for k, v in changes.items()))

    # Inputs -------------------------------------------------------------------------------

    def _subscribe(self) -> None:
        config = self.config
        qos = input_qos(config)
        rgb_type = CompressedImage if config.rgb_compressed else Image
        if self._verifying:
            self._input(CameraInfo, config.camera_info, self._on_camera_info, qos)
        # depth_source dav2: RGB only; the worker computes depth (PlaceRecognizer.frame_depth),
        # unless verify: on subscribes depth_topic for verification.
        if config.subscribes_depth:
            depth_type = CompressedImage if config.depth_compressed else Image
            self.sync = ApproximateTimeSynchronizer(2, config.sync_queue_size,
                                                    config.sync_slop_s)
            self.sync.registerCallback(self._on_frame)
            self._last_input = time.monotonic()
            self.create_timer(0.1, self._flush_quiet_sync, callback_group=self._group_inputs)
            self._input(rgb_type, config.rgb_subscription, lambda m: self._add_to_sync(m, 0),
                        qos)
            self._input(depth_type, config.depth_subscription,
                        lambda m: self._add_to_sync(m, 1), qos)
        else:
            self._input(rgb_type, config.rgb_subscription, self._on_rgb, qos)
        if config.odom_topic:
            # Odometry keeps best effort: it matches reliable and best-effort publishers alike.
            self._input(Odometry, config.odom_topic, self._on_odometry, qos_profile_sensor_data)
        self.watchdog = InputWatchdog(self.input_types, config.silent_input_s)
        self.create_timer(1.0, self._check_inputs, callback_group=self._group_inputs)

    def _input(self, msg_type: type[M], topic: str, callback: Callable[[M], None],
               qos: QoSProfile) -> None:
        """Subscribe `topic`, watched for silence and for incompatible QoS or type."""
        name = self.resolve_topic_name(topic)
        type_name = message_type_name(msg_type)
        self.input_types[name] = type_name
        events = SubscriptionEventCallbacks(
            incompatible_qos=lambda info: self._on_incompatible_qos(name, info),
            incompatible_type=lambda info: self._on_incompatible_type(name, type_name, info))

        def receive(msg: M) -> None:
            self.watchdog.seen(name)
            callback(msg)

        self.create_subscription(msg_type, topic, receive, qos,
                                 callback_group=self._group_inputs, event_callbacks=events)

    def _check_inputs(self) -> None:
        """Every `silent_input_s` while an input is silent: WARN naming each topic and type.

        A silent topic with a publisher of another type is reported as such from the graph:
        the incompatible-type event is not fired by every RMW (Fast DDS in Jazzy never does).
        """
        if self._cleaned_up:
            return
        text = self.watchdog.warning()
        if text is None:
            return
        self.get_logger().warning(text)
        for silent in self.watchdog.silent():
            self._report_wrong_type(silent.topic, silent.type_name)

    def _report_wrong_type(self, topic: str, type_name: str, events: int | None = None) -> bool:
        """WARN when `topic` has publishers of another type than the one subscribed."""
        offered = sorted({i.topic_type for i in self.get_publishers_info_by_topic(topic)
                          if i.topic_type != type_name})
        if not offered and events is None:
            return False
        so_far = f' ({events} so far)' if events is not None else ''
        self._warn(f'type:{topic}', f'{topic}: a publisher offers '
                   f'{", ".join(offered) or "another type"} but the node subscribes {type_name}'
                   f'{so_far}: it receives nothing from it; remap to the right topic or set '
                   'the transport parameter (rgb_transport, depth_transport)')
        return True

    def _on_incompatible_type(self, topic: str, type_name: str, info: IncompatibleTypeInfo,
                              ) -> None:
        """The RMW's incompatible-type event: a publisher DDS will never match with us."""
        self._report_wrong_type(topic, type_name, info.total_count)

    def _on_incompatible_qos(self, topic: str, info: QoSRequestedIncompatibleQoSInfo) -> None:
        """A publisher our subscription cannot match (a best-effort one, with `reliable`)."""
        try:
            policy = QoSPolicyKind(info.last_policy_kind).name.lower()
        except ValueError:
            policy = f'policy {info.last_policy_kind}'
        self._warn(f'qos:{topic}', f'{topic}: a publisher offers an incompatible QoS ({policy}; '
                   f'{info.total_count} so far): the node receives nothing from it; with '
                   f'qos_reliability {self.config.qos_reliability}, a best-effort publisher '
                   'needs qos_reliability best_effort')

    def _on_rgb(self, msg: ImageMessage) -> None:
        self.stats.count('rgb')
        self._on_frame(msg, None)

    def _add_to_sync(self, msg: ImageMessage, index: int) -> None:
        assert self.sync is not None
        self.stats.count(SYNC_INPUTS[index])
        self._last_input = time.monotonic()
        self.sync.add(msg, index)

    def _flush_quiet_sync(self) -> None:
        """Release the set the synchroniser holds back once the inputs went quiet.

        It waits for one later message to be sure no closer partner comes; at the end of a
        bag or when a camera stalls that message never arrives.
        """
        quiet = time.monotonic() - self._last_input > max(0.25, 2 * self.config.sync_slop_s)
        if quiet and self.sync is not None and all(self.sync.queued()):
            self.sync.flush()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self.stats.count('camera_info')
        self._camera_frame = msg.header.frame_id
        try:
            self._camera = Intrinsics.from_camera_info(msg)
        except ValueError as err:  # an uncalibrated driver publishes K = 0
            self._warn('camera_info', f'{self.config.camera_info} ignored: {err}')

    def _intrinsics(self, width: int, height: int) -> Intrinsics | None:
        """The RGB camera for an image of width x height: the override, else CameraInfo."""
        k = self.config.camera_intrinsics
        if any(k):
            return Intrinsics(k[0], k[1], k[2], k[3], width, height)
        camera = self._camera
        if camera is None:
            return None
        try:
            return camera.for_size(width, height)
        except ValueError as err:
            self._warn('camera_info', f'{self.config.camera_info} does not fit the RGB images: '
                       f'{err}')
            return None

    def _on_odometry(self, msg: Odometry) -> None:
        child, base = msg.child_frame_id, self.config.base_frame
        if child and child != base:
            self._warn_once('odom_child', f'{self.config.odom_topic}: child_frame_id {child!r} '
                            f'is not base_frame {base!r}: keyframe poses are of {child}, loop '
                            f'edges of {base}; set base_frame (and camera_to_base) to match')
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        pose = Pose(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))
        self.gate.add_odometry(stamp_to_sec(msg.header.stamp), pose, msg.header.frame_id)

    def _on_frame(self, rgb: ImageMessage, depth: ImageMessage | None) -> None:
        """Take a synchronised pair (or RGB alone): keyframe decision and enqueue only."""
        with self.stats.lock:
            self.stats.frames += 1
        if self.loop_services.paused:
            return
        offer = self.gate.offer(stamp_to_sec(rgb.header.stamp))
        if offer is None:
            return
        dropped = self.buffer.put((rgb, depth, offer, time.perf_counter()))
        with self.stats.lock:
            self.stats.keyframes_offered += 1
            self.stats.dropped = self.buffer.dropped
        if dropped:
            self._warn('frames', 'the encoder is slower than the keyframe rate: '
                       f'{self.buffer.dropped} keyframes dropped so far')

    def _warn_once(self, key: str, text: str) -> None:
        """WARN the first time only (a wiring fact that does not change while running)."""
        if key not in self._warned_once:
            self._warned_once.add(key)
            self.get_logger().warning(text)

    def _camera_to_base_from_tf(self, recognizer: PlaceRecognizer, camera_frame: str) -> None:
        """Once, in the worker: base_frame <- the image's frame from /tf_static if it can."""
        self._tf_pending = False
        found, why = static_tf.lookup(self._tf_buffer, self.config.base_frame, camera_frame)
        value, line = static_tf.choose(self.config.camera_to_base,
                                       self.config.default_camera_to_base, found, why)
        if found is None:
            self.get_logger().warning(line)
            return
        self.get_logger().info(line)
        self.config = self.config.replace(camera_to_base=value)
        recognizer.update(self.config)

    def _check_frames(self, rgb_msg: ImageMessage, depth_msg: ImageMessage | None) -> None:
        """Warn once when RGB, depth and CameraInfo name different frames (unregistered)."""
        rgb = rgb_msg.header.frame_id
        if depth_msg is not None and depth_msg.header.frame_id != rgb:
            self._warn_once('depth_frame', f'depth frame {depth_msg.header.frame_id!r} is not '
                            f'the RGB frame {rgb!r}: the node needs depth registered to colour '
                            '(e.g. aligned_depth_to_color/image_raw)')
        info = self._camera_frame
        if info is not None and info != rgb:
            self._warn_once('info_frame', f'{self.config.camera_info} frame {info!r} is not the '
                            f'RGB frame {rgb!r}: the intrinsics may belong to another camera')

    def _warn(self, key: str, text: str) -> None:
        suppressed = self._throttle(key)
        if suppressed is None:
            return
        more = f' ({suppressed} similar warnings suppressed)' if suppressed else ''
        self.get_logger().warning(text + more)

    # Worker thread ------------------------------------------------------------------------

    def _setup(self) -> None:
        import os

        # what OpenMP reads when the recognizer imports torch (unless something did before)
        wait_policy = os.environ.get('OMP_WAIT_POLICY', '')
        self.recognizer = self._factory(self.config)
        start_fleet = getattr(self.recognizer, 'start_fleet', None)  # fleet_uri: the sync thread
        if start_fleet is not None:
            start_fleet(self.get_logger().info)
        self.stats.map_size = self.recognizer.map_size
        self.runtime = self._describe_runtime(self.recognizer, wait_policy)
        for note in self.recognizer.notes:  # e.g. a depth source the DAD record does not name
            self.get_logger().warning(note)

    def _describe_runtime(self, recognizer: PlaceRecognizer, wait_policy: str,
                          ) -> dict[str, RuntimeValue]:
        """What the encoder runs, read in the worker (the thread that runs torch)."""
        runtime: dict[str, RuntimeValue] = {'omp_wait_policy': wait_policy,
                                   'thread_policy_before_torch':
                                       self.thread_policy.applied_before_torch}
        encoder = getattr(recognizer, 'encoder', None)
        if encoder is not None:
            import torch

            runtime.update(encoder=encoder.describe(), precision=encoder.precision,
                           backend=encoder.backend, torch_threads=torch.get_num_threads())
        return runtime

    def _teardown(self) -> None:
        if self.recognizer is not None:
            self.recognizer.close()

    def _worker_error(self, err: BaseException) -> None:
        with self.stats.lock:
            self.stats.errors += 1
        if isinstance(err, DadRosError):
            self.get_logger().error(f'keyframe dropped: {err}')
        else:
            self.get_logger().error(f'keyframe dropped: unexpected {type(err).__name__}: {err}')

    def _decode(self, recognizer: PlaceRecognizer, rgb_msg: ImageMessage,
                depth_msg: ImageMessage | None, offer: Offer) -> Frame:
        """Messages -> Frame; a bad message raises BadMessage naming its topic."""
        from dad_ros.data.images import image_to_depth, image_to_rgb

        self._check_frames(rgb_msg, depth_msg)
        if self._tf_pending:
            self._camera_to_base_from_tf(recognizer, rgb_msg.header.frame_id)
        config = self.config
        try:
            rgb = image_to_rgb(rgb_msg, topic=config.rgb_topic)
        except ImageFormatError as err:
            raise BadMessage(config.rgb_topic, str(err)) from None
        depth = None
        if depth_msg is not None:
            try:
                depth = recognizer.prepare_depth(
                    lambda: image_to_depth(depth_msg, topic=config.depth_topic), rgb.shape[:2])
            except ImageFormatError as err:
                raise BadMessage(config.depth_topic, str(err)) from None
        intrinsics = None
        if self._verifying:
            intrinsics = self._intrinsics(rgb.shape[1], rgb.shape[0])
            if intrinsics is None:
                self._warn('intrinsics', 'verification is on but no intrinsics have arrived on '
                           f'{config.camera_info} (publish CameraInfo there or set '
                           'camera_intrinsics): keyframes are stored without features and '
                           'their loops cannot be verified')
        return Frame(stamp=stamp_to_sec(rgb_msg.header.stamp), rgb=rgb, depth=depth,
                     pose=offer.pose, frame_id=rgb_msg.header.frame_id, intrinsics=intrinsics)

    def _handle(self, item: Item) -> None:
        started = time.perf_counter()
        rgb_msg, depth_msg, offer, enqueued = item
        recognizer = self.recognizer
        assert recognizer is not None
        if recognizer.config is not self.config:
            recognizer.update(self.config)
        try:
            frame = self._decode(recognizer, rgb_msg, depth_msg, offer)
        except BadMessage as err:
            with self.stats.lock:
                self.stats.bad += 1
            self._warn(f'bad:{err.topic}', f'bad message on {err.topic} skipped: {err.problem}')
            return
        query = recognizer.query(frame)
        pose_frame = offer.located[1] if offer.located else ''
        stamp_ns = stamp_to_ns(rgb_msg.header.stamp)
        self.loop_services.keep_stamp(query, stamp_ns)
        self._publish(recognizer, query, offer.epoch, pose_frame or self.config.map_frame,
                      stamp_ns)
        keyframe_id = recognizer.commit(query)
        latency = time.perf_counter() - started
        with self.stats.lock:
            self.stats.keyframes += 1
            self.stats.map_size = recognizer.map_size
            self.stats.latency.append(latency)
            self.stats.wait.append(started - enqueued)
            self.stats.encode.append(query.timings.get('encode', float('nan')))
            if 'depth' in query.timings:
                self.stats.depth.append(query.timings['depth'])
            if query.fallback:
                self.stats.teacher_frames += 1
        if keyframe_id is None and self.config.insert_keyframes:
            self.get_logger().debug(f'keyframe at {frame.stamp:.3f} not stored')

    def _publish(self, recognizer: PlaceRecognizer, query: Query, epoch: int,
                 frame_id: str, stamp_ns: int) -> None:
        if not query.candidates:
            recognizer.loop_closure(query, epoch)  # a new epoch still restarts the timeline
        try:
            # inter-robot loops on their own topic (LIO-SAM's pair cannot name a robot)
            self.cross_robot.publish(query, stamp_ns, self.config.base_frame)
            if not query.candidates:
                return
            self.pub_candidates.publish(messages.candidates_message(query.candidates))
            best = query.candidates[0]
            with self.stats.lock:
                self.stats.candidates += len(query.candidates)
                self.stats.last_score = float(best.score)
            edges = query.edges
            if edges:
                self.pub_edges.publish(messages.edges_message(edges))
                for edge in edges:
                    self.pub_edge_pose.publish(messages.edge_pose_message(
                        edge, self.config.base_frame))
                typed = self.loop_services
                typed.publish(typed.records(recognizer, query, stamp_ns), self.config.base_frame)
                with self.stats.lock:
                    self.stats.edges += len(edges)
            loop = recognizer.loop_closure(query, epoch)
            if loop is not None:
                self.pub_loop.publish(messages.loop_closure_message(query.stamp,
                                                                    loop.match_stamp))
                with self.stats.lock:
                    self.stats.loop_closures += 1
            located = same_session(query.located_matches(), recognizer.selector.session)
            poses = [pose for _, pose in located]
            if poses:
                self.pub_poses.publish(messages.candidate_poses_message(query.stamp, frame_id,
                                                                        poses))
            if query.pose is not None and poses:
                lines = [(pose.position, float(c.score)) for c, pose in located]
                self._marker_id += 1
                self.pub_markers.publish(messages.markers_message(
                    query.stamp, frame_id, self._marker_id, query.pose.position, lines))
        except Exception as err:  # noqa: BLE001 - shutting down: the insert must still happen
            if rclpy.ok(context=self.context):
                raise
            self.get_logger().debug(f'publish skipped during shutdown: {err}')

    # Services -----------------------------------------------------------------------------

    def _recognizer(self) -> PlaceRecognizer:
        """The worker's recognizer (services run on the worker after start-up built it)."""
        if self.recognizer is None:
            msg = 'the recognizer is not running'
            raise RuntimeError(msg)
        return self.recognizer

    def _save_map(self, request: Trigger.Request, response: Trigger.Response,
                  ) -> Trigger.Response:
        del request
        try:
            response.message = self.worker.call(lambda: self._recognizer().save_map(),
                                                timeout=60)
            response.success = True
        except Exception as err:  # noqa: BLE001 - reported to the caller
            response.success = False
            response.message = f'save failed: {err}'
        return response

    def _reset_map(self, request: Trigger.Request, response: Trigger.Response,
                   ) -> Trigger.Response:
        del request

        def reset() -> str:
            recognizer = self._recognizer()
            removed = recognizer.reset_map()
            self.gate.reset()
            self.loop_services.reset()
            with self.stats.lock:
                self.stats.map_size = recognizer.map_size
            return f'removed {removed} keyframes'

        try:
            response.message = self.worker.call(reset, timeout=60)
            response.success = True
            self.get_logger().info(f'map reset: {response.message}')
        except Exception as err:  # noqa: BLE001 - reported to the caller
            response.success = False
            response.message = f'reset failed: {err}'
        return response

    # Diagnostics --------------------------------------------------------------------------

    def _input_values(self, received: dict[str, int]) -> tuple[dict[str, int], int]:
        """Messages received per input and, with RGB-D, pairs and unpaired messages by input.

        Unpaired: never part of a pair (its partner was lost or too far in stamp: unmatched;
        the queue overflowed; an older stamp than one already paired; no header). The second
        value is the total of unpaired messages, for the status level.
        """
        inputs = list(SYNC_INPUTS if self.sync is not None else SYNC_INPUTS[:1])
        if self._verifying:
            inputs.append('camera_info')
        values = {f'{kind}_received': received.get(kind, 0) for kind in inputs}
        if self.sync is None:
            return values, 0
        stats = self.sync.stats
        values['pairs'] = stats.sets
        total = 0
        for index, kind in enumerate(SYNC_INPUTS):
            lost = (stats.unmatched[index] + stats.overflow[index] + stats.stale[index]
                    + stats.headerless[index])
            values[f'{kind}_unpaired'] = lost
            total += lost
        return values, total

    def _publish_diagnostics(self) -> None:
        s = self.stats.snapshot()
        now = time.monotonic()
        t0, frames0, keys0, bad0, drop0, unpaired0 = self._diag_last
        dt = max(now - t0, 1e-6)
        inputs, unpaired = self._input_values(s['received'])
        self._diag_last = (now, s['frames'], s['keyframes'], s['bad'], s['dropped'], unpaired)
        latency = float(np.mean(s['latency'][-50:]) * 1000) if s['latency'] else float('nan')
        encode = float(np.mean(s['encode'][-50:]) * 1000) if s['encode'] else float('nan')
        depth = float(np.mean(s['depth'][-50:]) * 1000) if s['depth'] else float('nan')
        values = {
            'input_rate_hz': (s['frames'] - frames0) / dt,
            'keyframe_rate_hz': (s['keyframes'] - keys0) / dt,
            'latency_ms': latency,
            'encode_ms': encode,
            'depth_ms': depth,
            'frames': s['frames'],
            'keyframes': s['keyframes'],
            'dropped_keyframes': s['dropped'],
            'bad_messages': s['bad'],
            'errors': s['errors'],
            'map_size': s['map_size'],
            'candidates': s['candidates'],
            'loop_closures': s['loop_closures'],
            'last_score': s['last_score'],
            'teacher_fallbacks': s['teacher_frames'],
            'worker_busy': self.worker.busy,
            'paused': self.loop_services.paused,
            'verification': 'on' if self._verifying else 'off',
            **inputs,
            **{k: v for k, v in self.runtime.items() if k != 'encoder'},
            **fleet_diagnostics(getattr(self.recognizer, 'fleet', None)),
        }
        no_camera = False
        if self._verifying and self.recognizer is not None \
                and self.recognizer.verifier is not None:
            values.update(self._verify_values(self.recognizer.verifier.stats.snapshot(),
                                              s['edges']))
            no_camera = self._camera is None and not any(self.config.camera_intrinsics)
        silent = self.watchdog.silent()
        values['silent_inputs'] = ', '.join(q.topic for q in silent)
        if self._cleaned_up:
            level, text = DiagnosticStatus.OK, ('unconfigured (lifecycle cleanup): configure to '
                                                'load the model and open the map')
        elif not self.worker.is_alive():
            level, text = DiagnosticStatus.ERROR, 'worker thread stopped'
        elif s['bad'] > bad0 or s['dropped'] > drop0:
            level, text = DiagnosticStatus.WARN, 'bad messages or dropped keyframes'
        elif no_camera:
            level, text = DiagnosticStatus.WARN, (f'no intrinsics on {self.config.camera_info}: '
                                                  'loops cannot be verified')
        elif silent:
            level, text = DiagnosticStatus.WARN, watchdog.reason(silent)
        elif unpaired > unpaired0:
            level, text = DiagnosticStatus.WARN, ('RGB or depth messages without a partner '
                                                  '(lost by DDS or stamps too far apart)')
        else:
            level, text = DiagnosticStatus.OK, 'running'
        try:
            self.pub_diag.publish(messages.diagnostics_message(
                self.get_clock().now().to_msg(), f'{self.get_name()}: place recognition',
                level, text, values, hardware_id=self.config.device))
        except Exception:  # noqa: BLE001 - context going down
            if rclpy.ok(context=self.context):
                raise

    # Any: verify/step.py's snapshot is an untyped dict today (its owner types it) and the
    # reason counts in it are read as dicts here; Mapping[str, Any] takes its TypedDict or
    # dict[str, object] unchanged once it has one.
    @staticmethod
    def _verify_values(v: Mapping[str, Any], edges: int) -> dict[str, int | float]:
        """The verification counters of /diagnostics (one key per rejection reason)."""
        values: dict[str, int | float] = {
            'verified_loops': v['verified'], 'loop_edges_published': edges,
            'held_for_agreement': v['held'], 'rejected_candidates': v['rejected'],
            'unverifiable_matches': v['unverifiable'],
            'passed_unverified': v['passed_unverified'],
            'keyframes_without_features': v['keyframes_without_features'],
            'verify_ms_p50': v['verify_ms_p50'], 'verify_ms_p95': v['verify_ms_p95'],
            'features_ms_p50': v['features_ms_p50'], 'features_ms_p95': v['features_ms_p95'],
        }
        for reason, count in sorted(v['rejected_by_reason'].items()):
            values[f'rejected: {reason}'] = count
        for reason, count in sorted(v['unverifiable_by_reason'].items()):
            values[f'unverifiable: {reason}'] = count
        return values

    # Shutdown -----------------------------------------------------------------------------

    def close(self) -> None:
        """Finish the keyframe in progress and close the map (it is durable after each add)."""
        if hasattr(self, 'worker'):
            self.worker.stop(timeout=60)


USAGE = """usage: vpr_node [--help] --ros-args --params-file PARAMS.yaml [-p NAME:=VALUE ...]

Loop-closure candidates for SLAM from RGB-D place recognition (dad_ros).
Parameters (name, default, description):
"""


def _print_help() -> None:
    lines = [USAGE]
    for spec in PARAMETERS:
        rng = f' [{spec.low:g}, {spec.high:g}]' if spec.low is not None else ''
        ro = ' (read-only)' if spec.read_only else ''
        default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        lines.append(f'  {spec.name} = {default!r}{rng}{ro}\n      {spec.description}')
    lines.append('  autostart = True (read-only)\n      configure and activate at start-up '
                 '(false: a lifecycle manager drives ~/change_state)')
    print('\n'.join(lines))


def main(args: Sequence[str] | None = None) -> int:
    """Start the node, spin until SIGINT/SIGTERM, close the map; exit code 2 on a bad setup."""
    argv = list(sys.argv if args is None else args)
    user_args = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in user_args or '--help' in user_args:
        _print_help()
        return 0
    rclpy.init(args=argv)
    node: VprNode | None = None
    code = 0
    executor = MultiThreadedExecutor(num_threads=3)
    try:
        node = VprNode()
        executor.add_node(node)
        executor.spin()
    except DadRosError as err:
        print(f'vpr_node: error: {err}', file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # SIGINT can land anywhere, even during start-up: stop cleanly all the same
    except Exception:
        if rclpy.ok():
            raise
        # SIGTERM shut the context down between start-up and spin (rcl refuses a wait set).
    finally:
        executor.shutdown()
        if node is not None:
            node.close()
            node.destroy_node()
            # The signal already shut the context down, so /rosout is gone: plain stderr.
            print(f'[vpr_node] stopped; map closed ({node.stats.keyframes} keyframes this run)',
                  file=sys.stderr)
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
