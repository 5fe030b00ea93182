"""vpr_node's typed outputs and the services back ends and operators call.

Kept out of vpr_node.py so the node wires them in a few lines:

- `~/loop_closures` (dad_ros_interfaces/LoopClosureArray): every verified loop of a keyframe,
  with exact stamps; reliable and transient-local (depth TYPED_DEPTH), so a subscriber that
  joins late still gets the recent ones (REP 2003 treats map-like state this way);
- `~/get_loop_closures`: everything published since start-up, filtered by stamp or keyframe;
- `~/new_session`, `~/set_mode` (mapping / localisation = the insert_keyframes parameter);
- `~/pause`, `~/resume` (std_srvs/Trigger): drop incoming frames without unloading anything.

Without the interface package (a failed build), the typed topic and the typed services are
left out with one warning; the Float64MultiArray topics and pause/resume still work.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol, TypeVar

from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import CallbackGroup
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.service import Service
from std_srvs.srv import Trigger

from dad_ros.errors import ConfigError
from dad_ros.ros import loop_msgs
from dad_ros.util.stamps import sec_to_ns
from dad_ros.verify.loop_record import (
    STAMP_ATTACHMENT,
    LoopRecord,
    decode_stamp,
    encode_stamp,
)

if TYPE_CHECKING:
    from dad_ros_interfaces.srv import GetLoopClosures, NewSession, SetMode

    from dad_ros.pipeline.gate import KeyframeGate
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.recognizer import PlaceRecognizer, Query

R = TypeVar('R')
Request = TypeVar('Request')
Response = TypeVar('Response')

#: Arrays a late subscriber of `~/loop_closures` still receives (transient local).
TYPED_DEPTH = 100
#: QoS of the map-like outputs: reliable, transient local (REP 2003's "latched" map topics).
LATCHED = QoSProfile(depth=TYPED_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
MODES = ('mapping', 'localisation')


def robot_name(namespace: str) -> str:
    """The robot a node serves: its namespace without slashes ('' in the root namespace)."""
    return namespace.strip('/')


def start_session(recognizer: PlaceRecognizer) -> int:
    """Open a new map session and restart candidate selection in it (worker thread)."""
    from dad_ros.mapping.loop_closure import CandidateSelector
    from dad_ros.pipeline.assemble import selector_config

    dmap = recognizer.map
    if dmap is None:
        msg = 'the map is closed'
        raise RuntimeError(msg)
    session = dmap.new_session()
    recognizer.selector = CandidateSelector(selector_config(recognizer.config), session=session,
                                            robot=dmap.robot)
    return session


class WorkerCalls(Protocol):
    """The node's worker as the services use it: run a function there, wait for the result."""

    def call(self, fn: Callable[[], R], timeout: float | None = None) -> R:
        """`fn()` run on the worker thread."""
        ...


class ServiceHost(Protocol):
    """What NodeServices needs of its node (VprNode): rclpy's calls and the node's parts."""

    config: NodeConfig
    gate: KeyframeGate

    @property
    def worker(self) -> WorkerCalls:
        """The thread that owns the recognizer and the map."""
        ...

    def _recognizer(self) -> PlaceRecognizer:
        """The running recognizer (only on the worker thread)."""
        ...

    def get_namespace(self) -> str:
        """As rclpy's `Node.get_namespace`."""
        ...

    def get_logger(self) -> RcutilsLogger:
        """As rclpy's `Node.get_logger`."""
        ...

    def create_service(self, srv_type: type, srv_name: str,
                       callback: Callable[[Request, Response], Response], *,
                       callback_group: CallbackGroup | None = None) -> Service:
        """As rclpy's `Node.create_service`."""
        ...

    def create_publisher(self, msg_type: type, topic: str,
                         qos_profile: QoSProfile | int) -> Publisher:
        """As rclpy's `Node.create_publisher`."""
        ...

    def set_parameters(self, parameter_list: list[Parameter]) -> list[SetParametersResult]:
        """As rclpy's `Node.set_parameters`."""
        ...


class NodeServices:
    """The typed publisher, the loop history and the services of one VprNode."""

    def __init__(self, node: ServiceHost, callback_group: CallbackGroup | None = None) -> None:
        self.node = node
        self.robot = robot_name(node.get_namespace())
        self.history = loop_msgs.LoopHistory()
        self._paused = threading.Event()
        self._inactive = threading.Event()  # lifecycle: not active
        self._inactive.set()
        self.pub_typed: Publisher | None = None
        group = {'callback_group': callback_group}
        node.create_service(Trigger, '~/pause', self._pause, **group)
        node.create_service(Trigger, '~/resume', self._resume, **group)
        try:
            self.types = loop_msgs.interfaces()
        except ConfigError as err:
            node.get_logger().warning(f'{err}; ~/loop_closures, ~/get_loop_closures, '
                                      '~/new_session and ~/set_mode are off')
            return
        from dad_ros_interfaces.srv import GetLoopClosures, NewSession, SetMode

        self.pub_typed = node.create_publisher(self.types.LoopClosureArray, '~/loop_closures',
                                               LATCHED)
        node.create_service(GetLoopClosures, '~/get_loop_closures', self._get, **group)
        node.create_service(NewSession, '~/new_session', self._new_session, **group)
        node.create_service(SetMode, '~/set_mode', self._set_mode, **group)

    @property
    def paused(self) -> bool:
        """True between ~/pause and ~/resume, or while not active: frames are dropped."""
        return self._paused.is_set() or self._inactive.is_set()

    def set_active(self, active: bool) -> None:
        """Lifecycle activate / deactivate (independent of ~/pause)."""
        if active:
            self._inactive.clear()
        else:
            self._inactive.set()

    # Publishing (worker thread) ------------------------------------------------------------

    def records(self, recognizer: PlaceRecognizer, query: Query,
                query_stamp_ns: int) -> list[LoopRecord]:
        """The query's verified edges with exact stamps, robots and sessions."""
        dmap = recognizer.map
        session = -1 if dmap is None else int(dmap.session)
        match_sessions = {c.match_id: int(c.match_session) for c in query.candidates}
        # a fleet map names the robot of each end (another robot's keyframe: an inter-robot
        # loop); the embedded map has one robot, this node's
        match_robots = {c.match_id: c.match_robot for c in query.candidates}
        query_robot = (dmap.robot if dmap is not None else '') or self.robot
        out = []
        for edge in query.edges:
            # stored exactly with the keyframe, or (maps written before) the map's seconds
            match_ns = None if dmap is None else decode_stamp(
                dmap.attachment(edge.match_id, STAMP_ATTACHMENT))
            out.append(LoopRecord.from_edge(
                edge, query_stamp_ns, sec_to_ns(edge.match_stamp) if match_ns is None
                else match_ns, query_robot=query_robot,
                match_robot=match_robots.get(edge.match_id) or query_robot,
                query_session=session, match_session=match_sessions.get(edge.match_id, -1)))
        return out

    def publish(self, records: Sequence[LoopRecord], frame_id: str) -> None:
        """Publish one LoopClosureArray and remember its loops for ~/get_loop_closures."""
        if not records or self.pub_typed is None:
            return
        self.pub_typed.publish(loop_msgs.loop_closure_array(records, frame_id))
        self.history.extend(records)

    @staticmethod
    def keep_stamp(query: Query, stamp_ns: int) -> None:
        """Have `commit` store the keyframe's exact stamp with it (a later loop names it)."""
        query.attachments[STAMP_ATTACHMENT] = encode_stamp(stamp_ns)

    def reset(self) -> None:
        """The map was emptied: its loops are gone."""
        self.history.clear()

    # Services ------------------------------------------------------------------------------

    def _pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        del request
        was = self._paused.is_set()
        self._paused.set()
        response.success = True
        response.message = 'already paused' if was else 'paused: incoming frames are dropped'
        if not was:
            self.node.get_logger().info('paused')
        return response

    def _resume(self, request: Trigger.Request, response: Trigger.Response,
                ) -> Trigger.Response:
        del request
        was = self._paused.is_set()
        self._paused.clear()
        response.success = True
        response.message = 'resumed' if was else 'not paused'
        if was:
            self.node.get_logger().info('resumed')
        return response

    def _get(self, request: GetLoopClosures.Request, response: GetLoopClosures.Response,
             ) -> GetLoopClosures.Response:
        records = self.history.select(request.since, int(request.keyframe_id))
        response.loop_closures = loop_msgs.loop_closure_array(records,
                                                              self.node.config.base_frame)
        response.success = True
        response.message = f'{len(records)} of {len(self.history)} loop closures'
        return response

    def _new_session(self, request: NewSession.Request, response: NewSession.Response,
                     ) -> NewSession.Response:
        del request
        try:
            response.session = int(self.node.worker.call(
                lambda: start_session(self.node._recognizer()), timeout=60))
        except Exception as err:  # noqa: BLE001 - reported to the caller
            response.success, response.session = False, -1
            response.message = f'new session failed: {err}'
            return response
        self.node.gate.reset()
        response.success = True
        response.message = f'session {response.session}'
        self.node.get_logger().info(f'new map session {response.session}')
        return response

    def _set_mode(self, request: SetMode.Request, response: SetMode.Response,
                  ) -> SetMode.Response:
        mode = str(request.mode)
        if mode not in MODES:
            response.success = False
            response.message = f'mode must be one of {", ".join(MODES)}, not {mode!r}'
        else:
            (result,) = self.node.set_parameters(
                [Parameter('insert_keyframes', Parameter.Type.BOOL, mode == 'mapping')])
            response.success = bool(result.successful)
            response.message = mode if result.successful else result.reason
        response.mode = MODES[0] if self.node.config.insert_keyframes else MODES[1]
        return response
