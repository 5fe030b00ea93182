"""vpr_node with `depth_source: dav2` over real rclpy: a camera-only robot runs DAD.

The node subscribes to RGB (and odometry) only and computes Depth Anything V2 depth on its
worker thread; the DAD checkpoint's record of its training depth is checked at start-up.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from depth_support import dad_with_record, dav2_record, tiny_dav2
from node_support import (
    IMAGE_SIZE,
    new_domain_id,
    revisit_frames,
    ros_context,
    ros_env,
    spinning,
    wait_for,
    write_bag,
)

pytestmark = pytest.mark.ros


class Dav2Model(NamedTuple):
    base: Path
    dad: Path
    dav2: Path
    min_score: float


def _rgb_only(frames: list[Any]) -> list[Any]:
    for frame in frames:
        frame.depth = None
    return frames


@pytest.fixture(scope='module')
def model(tmp_path_factory: pytest.TempPathFactory) -> Dav2Model:
    """A DAD checkpoint trained (by its record) on tiny DAv2 depth, and a min_score for it.

    The threshold lies halfway between the best score of two different places and the worst
    score of a place and its revisit, both with DAv2 depth computed from the RGB images.
    """
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.recognizer import PlaceRecognizer

    root = tmp_path_factory.mktemp('dav2node')
    dav2 = tiny_dav2(root)
    base, dad = dad_with_record(root, dav2_record(dav2), IMAGE_SIZE, 'relative')
    frames = _rgb_only(revisit_frames(n_new=6, n_revisit=3))
    config = NodeConfig(base_checkpoint=str(base), dad_checkpoint=str(dad), device='cpu',
                        map_path=str(root / 'scores'), image_size=IMAGE_SIZE,
                        depth_source='dav2', depth_checkpoint=str(dav2))
    recognizer = PlaceRecognizer.from_config(config)
    try:
        z = np.stack([recognizer.encode(frame)[0] for frame in frames])
    finally:
        recognizer.close()
    sim = z @ z.T
    same, other = [], []
    for a, b in itertools.combinations(range(len(frames)), 2):
        (same if a % 6 == b % 6 else other).append(float(sim[a, b]))
    assert max(other) < min(same)
    return Dav2Model(base, dad, dav2, (max(other) + min(same)) / 2)


def _overrides(model: Dav2Model, tmp_path: Path, **extra: Any) -> list[Any]:
    from rclpy.parameter import Parameter

    values: dict[str, Any] = dict(
        rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
        base_checkpoint=str(model.base), dad_checkpoint=str(model.dad),
        map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
        min_score=model.min_score, top_k=3, exclude_recent_s=2.5, duplicate_window_s=0.5,
        keyframe_min_interval_s=0.0, buffer_size=50, odom_topic='/odom',
        diagnostics_period_s=0.2, num_threads=1, depth_source='dav2',
        depth_checkpoint=str(model.dav2))  # depth_topic keeps its default: never subscribed
    values.update(extra)
    return [Parameter(k, value=v) for k, v in values.items()]


def test_camera_only_robot_gets_loop_closures(model: Dav2Model, tmp_path: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from dad_ros.mapping import DescriptorMap
    from dad_ros.ros.play import BagPlayer
    from dad_ros.ros.vpr_node import VprNode

    frames = _rgb_only(revisit_frames(n_new=6, n_revisit=3, period=1.0))
    bag = write_bag(tmp_path / 'bag', frames, depth_topic=None)  # RGB and odometry only
    loops: list[Any] = []
    diagnostics: list[Any] = []
    with ros_context() as context:
        node = VprNode(context=context, parameter_overrides=_overrides(model, tmp_path))
        listener = Node('listener', context=context)
        listener.create_subscription(Float64MultiArray, '/vpr_node/loop_closure',
                                     loops.append, 50)
        listener.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 50)
        player = BagPlayer(Node('player', context=context), [bag], rate=5.0)
        try:
            assert node.count_subscribers('/camera/depth/image_raw') == 0
            assert node.count_subscribers('/camera/color/image_raw') == 1
            with spinning(context, node, listener):
                assert player.wait_for_subscribers(10.0)
                time.sleep(0.5)  # let the node's subscriptions match the publishers
                player.play()
                assert wait_for(lambda: node.stats.keyframes == len(frames), 20.0), \
                    node.stats.snapshot()
                assert wait_for(lambda: len(loops) == 3, 5.0)
                assert wait_for(lambda: any(
                    kv.key == 'depth_ms' and math.isfinite(float(kv.value))
                    for d in list(diagnostics) for kv in d.status[0].values), 5.0)
        finally:
            node.close()
            node.destroy_node()
    stats = node.stats.snapshot()
    assert stats['bad'] == 0 and stats['teacher_frames'] == 0 and stats['map_size'] == 9
    assert len(stats['depth']) == len(frames)
    pairs = [list(m.data) for m in loops]
    np.testing.assert_allclose(pairs, [[frames[6 + i].stamp, frames[i].stamp]
                                       for i in range(3)], atol=1e-6)
    with DescriptorMap.open_readonly(tmp_path / 'map') as dmap:
        fingerprint = dmap.fingerprint
    assert fingerprint is not None and fingerprint['depth'].startswith('dav2:')


def test_depth_record_is_checked_at_start_up(model: Dav2Model, tmp_path: Path,
                                             capfd: pytest.CaptureFixture[str]) -> None:
    from dad_ros.errors import CheckpointError
    from dad_ros.ros.vpr_node import VprNode

    _, sensor = dad_with_record(tmp_path / 'sensor', {'source': 'sensor',
                                                      'depth_norm': 'relative'},
                                IMAGE_SIZE, 'relative')
    _, old = dad_with_record(tmp_path / 'old', None, IMAGE_SIZE, 'relative')
    with ros_context() as context:
        with pytest.raises(CheckpointError, match='trained on sensor depth.*allow_depth_mismatch'):
            VprNode(context=context, parameter_overrides=_overrides(
                model, tmp_path, dad_checkpoint=str(sensor), depth_kind='relative'))
        for dad, needle in ((sensor, 'running anyway'), (old, 'records no depth source')):
            node = VprNode(context=context, parameter_overrides=_overrides(
                model, tmp_path, dad_checkpoint=str(dad), depth_kind='relative',
                allow_depth_mismatch=True, map_path=str(tmp_path / f'map_{dad.parent.name}')))
            node.close()
            node.destroy_node()
            err = capfd.readouterr().err
            assert any('WARN' in line and needle in line for line in err.splitlines()), err


def test_unloadable_depth_checkpoint_stops_start_up_with_one_line(model: Dav2Model,
                                                                  tmp_path: Path) -> None:
    broken = tmp_path / 'broken.pth'
    broken.write_bytes(b'not a checkpoint')
    params = tmp_path / 'params.yaml'
    values = {'base_checkpoint': str(model.base), 'dad_checkpoint': str(model.dad),
              'map_path': str(tmp_path / 'map'), 'device': 'cpu', 'image_size': IMAGE_SIZE,
              'depth_source': 'dav2', 'depth_checkpoint': str(broken)}
    params.write_text('vpr_node:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {v!r}\n' for k, v in values.items()))
    result = subprocess.run([sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args',
                             '--params-file', str(params)], env=ros_env(new_domain_id()),
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith('vpr_node: error:'), result.stderr
    assert str(broken) in lines[0]
    assert not (tmp_path / 'map').exists()
