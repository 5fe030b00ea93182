"""vpr_node as a managed node: every transition through lifecycle_msgs services, real rclpy."""

from __future__ import annotations

import time

import pytest
from node_support import (
    feed_images,
    ros_context,
    spinning,
    tiny_checkpoints,
    tiny_node_overrides,
    wait_for,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'), dad=False)





def test_every_transition_through_the_lifecycle_services(checkpoints, tmp_path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from lifecycle_msgs.msg import State, Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from dad_ros.mapping import DescriptorMap, MapLockedError
    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        node = VprNode(context=context,
                       parameter_overrides=tiny_node_overrides(checkpoints, tmp_path,
                                                               autostart=False,
                                                               diagnostics_period_s=0.2))
        client = Node('manager', context=context)
        pub = client.create_publisher(Image, node.config.rgb_topic, 10)
        statuses: list[DiagnosticStatus] = []
        client.create_subscription(DiagnosticArray, '/diagnostics',
                                   lambda msg: statuses.extend(msg.status), 50)
        get = client.create_client(GetState, '/vpr_node/get_state')
        change = client.create_client(ChangeState, '/vpr_node/change_state')

        def state() -> int:
            return get.call(GetState.Request(), timeout_sec=10.0).current_state.id

        def go(transition: int) -> None:
            reply = change.call(ChangeState.Request(transition=Transition(id=transition)),
                                timeout_sec=60.0)
            assert reply is not None and reply.success, transition

        try:
            with spinning(context, node, client):
                assert get.wait_for_service(timeout_sec=10.0)
                assert state() == State.PRIMARY_STATE_UNCONFIGURED
                assert node.recognizer is None  # autostart false: nothing loaded yet
                go(Transition.TRANSITION_CONFIGURE)
                assert state() == State.PRIMARY_STATE_INACTIVE and node.recognizer is not None
                frames = node.stats.frames  # inactive: frames arrive and are dropped
                assert feed_images(pub, 50, lambda: node.stats.frames >= frames + 3)
                assert node.stats.keyframes == 0
                go(Transition.TRANSITION_ACTIVATE)
                assert state() == State.PRIMARY_STATE_ACTIVE
                assert feed_images(pub, 100, lambda: node.stats.keyframes >= 1)
                go(Transition.TRANSITION_DEACTIVATE)
                assert state() == State.PRIMARY_STATE_INACTIVE
                # keyframes taken before deactivate still finish; then nothing more is stored
                assert wait_for(lambda: len(node.buffer) == 0 and not node.worker.busy, 20.0)
                time.sleep(0.2)
                stored, frames = node.stats.keyframes, node.stats.frames
                assert feed_images(pub, 200, lambda: node.stats.frames >= frames + 3)
                time.sleep(0.3)
                assert node.stats.keyframes == stored  # paused, model still loaded
                assert node.recognizer is not None
                go(Transition.TRANSITION_CLEANUP)
                assert state() == State.PRIMARY_STATE_UNCONFIGURED and node.recognizer is None
                # a cleaned-up node is unconfigured on purpose: not an ERROR, not silent inputs
                statuses.clear()
                assert wait_for(lambda: len(statuses) >= 2, 10.0)
                latest = statuses[-1]
                assert latest.level == DiagnosticStatus.OK, latest.message
                assert latest.message.startswith('unconfigured'), latest.message
                # the map is closed: another writer may open it now
                with DescriptorMap.open(tmp_path / 'map') as other:
                    assert len(other) == stored
                go(Transition.TRANSITION_CONFIGURE)  # configure again: map reopened
                assert node.recognizer is not None and node.recognizer.map_size == stored
                statuses.clear()
                assert wait_for(lambda: len(statuses) >= 2, 10.0)
                assert not statuses[-1].message.startswith('unconfigured')
                with pytest.raises(MapLockedError):
                    DescriptorMap.open(tmp_path / 'map')
                go(Transition.TRANSITION_ACTIVATE)
                assert feed_images(pub, 300, lambda: node.stats.keyframes > stored)
                go(Transition.TRANSITION_ACTIVE_SHUTDOWN)
                assert state() == State.PRIMARY_STATE_FINALIZED
                assert not node.worker.is_alive()
        finally:
            node.close()
            node.destroy_node()


def test_autostart_makes_it_active_at_once(checkpoints, tmp_path) -> None:
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState
    from rclpy.node import Node

    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        overrides = tiny_node_overrides(checkpoints, tmp_path)
        node = VprNode(context=context, parameter_overrides=overrides)
        client = Node('manager', context=context)
        get = client.create_client(GetState, '/vpr_node/get_state')
        try:
            with spinning(context, node, client):
                assert get.wait_for_service(timeout_sec=10.0)
                reply = get.call(GetState.Request(), timeout_sec=10.0)
                assert reply.current_state.id == State.PRIMARY_STATE_ACTIVE
                assert node.get_parameter('autostart').value is True
        finally:
            node.close()
            node.destroy_node()
