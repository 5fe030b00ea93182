"""vpr_node with a fleet sync thread, against the real server killed and restarted by pid.

The node writes its embedded map; the thread uploads it and downloads another robot's codes.
With the server down the node keeps publishing its own loops on ~/loop_closure, finds the
other robot's keyframes from the codes it holds (~/cross_robot_loops, both robots named),
and /diagnostics says the link is down and how many keyframes wait; after the restart every
queued keyframe is in the fleet exactly once.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from fleet_support import new_database
from node_support import (
    Inbox,
    revisit_frames,
    ros_context,
    spinning,
    tiny_model,
    wait_for,
    write_bag,
)

from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.postgres import PostgresMap

pytestmark = pytest.mark.ros

#: Generous for a loaded 2-core machine; a working node needs a fraction of it.
TIMEOUT = 30.0


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_model(tmp_path_factory.mktemp('ckpt'))


def _overrides(checkpoints, tmp_path, uri):
    from rclpy.parameter import Parameter

    base, dad, min_score = checkpoints
    values = dict(rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
                  base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=126,
                  min_score=min_score, top_k=3, exclude_recent_s=2.5, duplicate_window_s=0.5,
                  keyframe_min_interval_s=0.0, buffer_size=50, odom_topic='/odom',
                  diagnostics_period_s=0.2, num_threads=1, verify='off', fleet_uri=uri,
                  fleet_robot='b', fleet_sync_period_s=0.1)
    return [Parameter(k, value=v) for k, v in values.items()]


def _listen(context, inbox: Inbox):
    from dad_ros_interfaces.msg import LoopClosureArray
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    node = Node('listener', context=context)
    node.create_subscription(Float64MultiArray, '/vpr_node/loop_closure',
                             inbox.callback('loop_closure'), 50)
    node.create_subscription(LoopClosureArray, '/vpr_node/cross_robot_loops',
                             inbox.callback('cross'), 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', inbox.callback('diagnostics'), 50)
    return node


def _latest_fleet_values(inbox: Inbox) -> dict[str, str]:
    for msg in reversed(inbox['diagnostics']):
        values = {kv.key: kv.value for kv in msg.status[0].values}
        if 'fleet_link' in values:
            return values
    return {}


def _diagnosed(inbox: Inbox, **want: str):
    def check() -> bool:
        values = _latest_fleet_values(inbox)
        return all(values.get(k, '').startswith(v) for k, v in want.items())
    return check


def _play(context, bag, node_ready) -> None:
    from rclpy.node import Node

    from dad_ros.ros.play import BagPlayer

    player = BagPlayer(Node('player', context=context), [bag], rate=5.0)
    assert player.wait_for_subscribers(10.0)
    time.sleep(0.3)
    player.play()
    assert wait_for(node_ready, TIMEOUT)


def _rows_per_local_id(uri: str, robot: str) -> dict[int, int]:
    with PostgresMap.open(uri, readonly=True) as fleet:
        rows = fleet._conn.execute('SELECT local_id, count(*) FROM keyframes WHERE robot = %s '
                                   'GROUP BY local_id', (robot,)).fetchall()
    return {int(r[0]): int(r[1]) for r in rows}


def _robot_a_saw(uri: str, map_dir, ids: list[int]) -> None:
    """Robot a mapped the same places (copies of b's descriptors), straight into the fleet."""
    with DescriptorMap.open_readonly(map_dir) as mine:
        x = np.stack([mine.descriptor(k) for k in ids])
    with PostgresMap.open(uri, x.shape[1], robot='a') as fleet:
        fleet.add_many(x, [500.0 + i for i in range(len(ids))])


def test_node_keeps_mapping_offline_and_uploads_the_backlog_once(checkpoints, tmp_path,
                                                                 fleet_server) -> None:
    from dad_ros.ros.vpr_node import VprNode

    uri = new_database(fleet_server)
    frames = revisit_frames(n_new=6, n_revisit=3, period=1.0)
    first, revisits = write_bag(tmp_path / 'bag1', frames[:6]), write_bag(tmp_path / 'bag2',
                                                                           frames[6:])
    inbox = Inbox()
    with ros_context() as context:
        node = VprNode(context=context, parameter_overrides=_overrides(checkpoints, tmp_path,
                                                                       uri))
        listener = _listen(context, inbox)
        restarted = False
        try:
            with spinning(context, node, listener):
                _play(context, first, lambda: node.stats.keyframes == 6)
                assert wait_for(_diagnosed(inbox, fleet_link='connected',
                                           fleet_upload_backlog='0'), TIMEOUT)
                _robot_a_saw(uri, tmp_path / 'map', node.recognizer.map.ids()[:3])
                link = node.recognizer.fleet
                assert wait_for(lambda: link.codes is not None and len(link.codes) == 3,
                                TIMEOUT)
                assert fleet_server.kill()  # postmaster and backends, by pid
                _play(context, revisits, lambda: node.stats.keyframes == 9)
                assert wait_for(lambda: len(inbox['loop_closure']) == 3, TIMEOUT)
                assert wait_for(_diagnosed(inbox, fleet_link='unreachable since',
                                           fleet_upload_backlog='3'), TIMEOUT)
                down_cross = len(inbox['cross'])
                fleet_server.start()
                restarted = True
                assert wait_for(_diagnosed(inbox, fleet_link='connected',
                                           fleet_upload_backlog='0'), TIMEOUT)
        finally:
            if not restarted:
                fleet_server.start()
            node.close()
            node.destroy_node()
    # local loops went on while the server was down: LIO-SAM pairs of this robot only
    pairs = [list(m.data) for m in inbox['loop_closure']]
    np.testing.assert_allclose(pairs, [[frames[6 + i].stamp, frames[i].stamp]
                                       for i in range(3)], atol=1e-6)
    # the revisits also matched robot a's copies, from the codes held offline
    assert down_cross == 3
    for msg, frame in zip(inbox['cross'], frames[6:], strict=True):
        best = msg.loop_closures[0]
        assert (best.query_robot, best.match_robot) == ('b', 'a')
        assert best.query_session >= 0 and best.match_session >= 0
        assert best.inliers == 0 and best.t_match_query.covariance[0] == -1.0
        assert best.query_stamp.sec == int(frame.stamp)
    assert node.stats.snapshot()['dropped'] == 0
    counts = _rows_per_local_id(uri, 'b')
    assert len(counts) == 9 and set(counts.values()) == {1}
