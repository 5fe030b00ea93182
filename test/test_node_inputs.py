"""vpr_node's input path and runtime over real rclpy: QoS, per-input counts, thread policy.

`qos_reliability: reliable` matches reliable publishers only; /diagnostics counts messages per
input, pairs and unpaired messages by input; the node sets OpenMP's wait policy and the thread
count before torch starts (checked in a child process, where nothing imported torch first);
the shipped Fast DDS profile parses.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from node_support import (
    IMAGE_SIZE,
    ROOT,
    Inbox,
    new_domain_id,
    rgbd_messages,
    ros_context,
    ros_env,
    spinning,
    tiny_checkpoints,
    wait_for,
)

pytestmark = pytest.mark.ros

PROFILE = ROOT / 'params' / 'fastdds_large_images.xml'


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


def _values(checkpoints, tmp_path: Path, **extra) -> dict:
    base, dad = checkpoints
    values = dict(rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
                  base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  keyframe_min_interval_s=0.0, buffer_size=50, odom_topic='', verify='off',
                  diagnostics_period_s=0.2, num_threads=1)
    values.update(extra)
    return values


def _node(context, checkpoints, tmp_path: Path, **extra):
    from rclpy.parameter import Parameter

    from dad_ros.ros.vpr_node import VprNode

    values = _values(checkpoints, tmp_path, **extra)
    return VprNode(context=context,
                   parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])



def _publishers(context, reliability):
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import Image

    node = Node('camera', context=context)
    qos = QoSProfile(depth=10, reliability=reliability)
    return node, (node.create_publisher(Image, '/camera/color/image_raw', qos),
                  node.create_publisher(Image, '/camera/depth/image_raw', qos))


def _last_diagnostics(inbox: Inbox) -> dict[str, str]:
    for msg in reversed(inbox['diagnostics']):
        for status in msg.status:
            if 'place recognition' in status.name:
                return {v.key: v.value for v in status.values}
    return {}


def test_reliable_subscriptions_match_reliable_publishers_only(checkpoints, tmp_path,
                                                               capfd) -> None:
    from rclpy.qos import ReliabilityPolicy

    with ros_context() as context:
        node = _node(context, checkpoints, tmp_path, qos_reliability='reliable')
        camera, (rgb_pub, depth_pub) = _publishers(context, ReliabilityPolicy.RELIABLE)
        lossy, (lossy_rgb, _) = _publishers(context, ReliabilityPolicy.BEST_EFFORT)
        try:
            with spinning(context, node, camera, lossy):
                assert wait_for(lambda: rgb_pub.get_subscription_count() == 1
                                and depth_pub.get_subscription_count() == 1, 10.0)
                time.sleep(0.5)
                # a best-effort publisher cannot serve a reliable subscription
                assert lossy_rgb.get_subscription_count() == 0
                for stamp in (100, 101, 102):
                    rgb, depth = rgbd_messages(stamp)
                    rgb_pub.publish(rgb)
                    depth_pub.publish(depth)
                    time.sleep(0.1)
                assert wait_for(lambda: node.stats.keyframes == 3, 20.0), node.stats.snapshot()
                assert wait_for(lambda: 'incompatible QoS' in capfd.readouterr().err, 5.0)
        finally:
            node.close()
            node.destroy_node()


def test_diagnostics_count_inputs_pairs_and_unpaired_messages(checkpoints, tmp_path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.node import Node
    from rclpy.qos import ReliabilityPolicy

    inbox = Inbox()
    with ros_context() as context:
        # reliable on both ends, so every message arrives and only the stamps decide
        node = _node(context, checkpoints, tmp_path, qos_reliability='reliable',
                     precision='fp32')
        camera, (rgb_pub, depth_pub) = _publishers(context, ReliabilityPolicy.RELIABLE)
        listener = Node('listener', context=context)
        listener.create_subscription(DiagnosticArray, '/diagnostics',
                                     inbox.callback('diagnostics'), 50)
        # a depth without its RGB partner at 101, an RGB without depth at 103
        sequence = [(100, 'rgb'), (100, 'depth'), (101, 'depth'), (102, 'rgb'), (102, 'depth'),
                    (103, 'rgb'), (104, 'rgb'), (104, 'depth')]
        try:
            with spinning(context, node, camera, listener):
                assert wait_for(lambda: rgb_pub.get_subscription_count() == 1
                                and depth_pub.get_subscription_count() == 1, 10.0)
                time.sleep(0.5)
                for stamp, kind in sequence:
                    rgb, depth = rgbd_messages(stamp)
                    (rgb_pub if kind == 'rgb' else depth_pub).publish(
                        rgb if kind == 'rgb' else depth)
                    time.sleep(0.15)
                expected = {'rgb_received': '4', 'depth_received': '4', 'pairs': '3',
                            'rgb_unpaired': '1', 'depth_unpaired': '1'}

                def settled() -> bool:
                    values = _last_diagnostics(inbox)
                    return all(values.get(k) == v for k, v in expected.items())

                assert wait_for(settled, 20.0), _last_diagnostics(inbox)
                assert node.stats.keyframes == 3
        finally:
            node.close()
            node.destroy_node()
    values = _last_diagnostics(inbox)
    assert values['precision'] == 'fp32' and values['backend'] == 'torch'
    assert values['torch_threads'] == '1' and values['omp_wait_policy']
    levels = [(s.level, s.message) for m in inbox['diagnostics'] for s in m.status]
    assert any(level == DiagnosticStatus.WARN and 'without a partner' in text
               for level, text in levels), levels


def _start_up_lines(checkpoints, tmp_path: Path, env: dict[str, str], **extra) -> list[str]:
    """Run vpr_node in a child until it is ready; its output lines."""
    params = tmp_path / 'params.yaml'
    values = _values(checkpoints, tmp_path, **extra)
    params.write_text('vpr_node:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {json.dumps(v)}\n' for k, v in values.items()))  # JSON values are YAML
    proc = subprocess.Popen([sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args',
                             '--params-file', str(params)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # a child that never gets ready is killed by the timeout
            lines.append(line)
            if 'ready:' in line:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    assert any('ready:' in line for line in lines), ''.join(lines)
    return lines


@pytest.mark.parametrize(('environ', 'threads', 'policy', 'torch_threads'), [
    ({}, 1, 'PASSIVE', 1),                                        # the node's default policy
    ({'OMP_WAIT_POLICY': 'ACTIVE', 'OMP_NUM_THREADS': '1'}, 0, 'ACTIVE', 1),  # the user's
])
def test_thread_policy_is_set_before_torch_starts(checkpoints, tmp_path, environ, threads,
                                                  policy, torch_threads) -> None:
    env = {k: v for k, v in ros_env(new_domain_id()).items()
           if k not in ('OMP_WAIT_POLICY', 'OMP_NUM_THREADS')}
    env.update(environ)
    lines = _start_up_lines(checkpoints, tmp_path, env, num_threads=threads)
    text = ''.join(lines)
    runtime = next(line for line in lines if 'encoder: torch' in line)
    # read in the worker after the recognizer imported torch: what torch really runs with
    assert f'torch runs {torch_threads} threads, OMP_WAIT_POLICY={policy}' in runtime, text
    assert f'OMP_WAIT_POLICY={policy}' in next(line for line in lines if 'threads:' in line)
    assert 'torch was imported before' not in text


def test_the_shipped_dds_profile_parses(tmp_path) -> None:
    probe = ('import rclpy; rclpy.init(); node = rclpy.create_node("probe"); '
             'print("participant ok"); node.destroy_node(); rclpy.shutdown()')

    def run(profile: Path) -> str:
        env = {**ros_env(new_domain_id()), 'FASTRTPS_DEFAULT_PROFILES_FILE': str(profile)}
        out = subprocess.run([sys.executable, '-c', probe], env=env, capture_output=True,
                             text=True, timeout=60, check=True)
        return out.stdout + out.stderr

    good = run(PROFILE)
    assert 'participant ok' in good and 'Error' not in good, good
    broken = tmp_path / 'broken.xml'
    broken.write_text(PROFILE.read_text().replace('segment_size>', 'segment_sise>'))
    assert 'XMLPARSER' in run(broken)  # Fast DDS does report a profile it cannot read
