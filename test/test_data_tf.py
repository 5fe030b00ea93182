"""Poses from /tf and /tf_static (`--pose-tf PARENT:CHILD`): chains, interpolation, errors."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.data import BagWriter, read_bag
from dad_ros.data.frame import Pose
from dad_ros.data.tf_tree import TfChainError, TfTree, parse_pose_tf
from dad_ros.util.se3 import make_transform, quat_to_matrix

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _yaw(deg: float) -> np.ndarray:
    h = np.radians(deg) / 2
    return np.array([0.0, 0.0, np.sin(h), np.cos(h)])


def _pose(xyz, quat=IDENTITY) -> Pose:
    return Pose(np.asarray(xyz, dtype=float), np.asarray(quat, dtype=float))


def test_parse_pose_tf() -> None:
    assert parse_pose_tf('odom:base_link') == ('odom', 'base_link')
    assert parse_pose_tf('/map:/base_link') == ('map', 'base_link')
    for bad in ('odom', 'odom:', ':base', 'a:b:c', 'odom:odom'):
        with pytest.raises(ValueError, match='--pose-tf'):
            parse_pose_tf(bad)


def test_chain_composes_static_and_dynamic_edges_and_interpolates() -> None:
    """map <- odom (static offset) <- base_link (moving) <- camera (static mount)."""
    tree = TfTree(max_gap=1.0)
    tree.add('map', 'odom', 0.0, _pose([10.0, 0.0, 0.0], _yaw(90)), static=True)
    tree.add('odom', 'base_link', 1.0, _pose([0.0, 0.0, 0.0]), static=False)
    tree.add('odom', 'base_link', 2.0, _pose([2.0, 0.0, 0.0], _yaw(90)), static=False)
    tree.add('base_link', 'camera', 0.0, _pose([0.5, 0.0, 0.0]), static=True)
    mid = tree.lookup('odom', 'base_link', 1.5)
    assert mid is not None
    np.testing.assert_allclose(mid.position, [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(mid.orientation), quat_to_matrix(_yaw(45)),
                               atol=1e-9)
    # map <- camera at t=2: map_T_odom @ odom_T_base @ base_T_camera
    camera = tree.lookup('map', 'camera', 2.0)
    assert camera is not None
    expected = (make_transform([10, 0, 0], _yaw(90)) @ make_transform([2, 0, 0], _yaw(90))
                @ make_transform([0.5, 0, 0], IDENTITY))
    np.testing.assert_allclose(camera.position, expected[:3, 3], atol=1e-9)
    # the inverse direction and sibling frames work through the common ancestor
    back = tree.lookup('camera', 'odom', 2.0)
    assert back is not None
    np.testing.assert_allclose(make_transform(back.position, back.orientation),
                               np.linalg.inv(make_transform([2, 0, 0], _yaw(90))
                                             @ make_transform([0.5, 0, 0], IDENTITY)),
                               atol=1e-9)
    assert tree.lookup('odom', 'base_link', 2.5) is None  # never extrapolated
    assert [t for t, _ in tree.samples('map', 'camera')] == [1.0, 2.0]


def test_broken_chain_errors_name_the_frames() -> None:
    tree = TfTree()
    tree.add('odom', 'base_link', 1.0, _pose([0, 0, 0]), static=False)
    tree.add('map', 'gps', 1.0, _pose([0, 0, 0]), static=False)
    with pytest.raises(TfChainError, match=r"no TF chain map <- base_link: base_link goes up "
                       r"to odom .*a transform between the two trees is missing"):
        tree.lookup('map', 'base_link', 1.0)
    with pytest.raises(TfChainError, match=r"no TF frame 'camera'.*frames: base_link, gps"):
        tree.lookup('odom', 'camera', 1.0)


def _tf_bag(path, n: int = 6, with_static: bool = True):
    """RGB at 1 Hz; odom <- base_link on /tf at 4 Hz driving +x at 1 m/s; camera on /tf_static."""
    rgb = np.zeros((24, 32, 3), np.uint8)
    with BagWriter(path, depth_topic=None, pose_topic=None) as writer:
        if with_static:
            writer.write_tf(99.0, [('base_link', 'camera', _pose([0.3, 0.0, 0.0]))],
                            static=True)
        for i in range(4 * n + 1):
            t = 99.5 + i * 0.25
            writer.write_tf(t, [('odom', 'base_link', _pose([t - 100.0, 0.0, 0.0]))])
        for i in range(n):
            writer.write_rgb(100.0 + i + 0.1, rgb, frame_id='camera')
    return path


def test_bag_poses_from_tf_interpolated_at_image_stamps(tmp_path) -> None:
    bag = _tf_bag(tmp_path / 'bag')
    frames = list(read_bag(bag, depth_topic='', pose_topic='tf:odom:camera'))
    assert len(frames) == 6
    for i, frame in enumerate(frames):
        assert frame.pose is not None
        # base at x = stamp - 100 (interpolated between 4 Hz samples), camera 0.3 m ahead
        np.testing.assert_allclose(frame.pose.position, [i + 0.1 + 0.3, 0.0, 0.0], atol=1e-6)


def test_bag_with_a_broken_chain_fails_with_one_line(tmp_path) -> None:
    bag = _tf_bag(tmp_path / 'bag', with_static=False)
    with pytest.raises(TfChainError, match=r"bag .*: no TF frame 'camera' in /tf or "
                       r"/tf_static; frames: base_link, odom"):
        list(read_bag(bag, depth_topic='', pose_topic='tf:odom:camera'))


def test_bag_without_tf_topics_is_refused(tmp_path) -> None:
    with BagWriter(tmp_path / 'bag', depth_topic=None, pose_topic=None) as writer:
        writer.write_rgb(100.0, np.zeros((8, 8, 3), np.uint8))
    from dad_ros.errors import BagDataError

    with pytest.raises(BagDataError, match=r'--pose-tf needs /tf or /tf_static'):
        read_bag(tmp_path / 'bag', depth_topic='', pose_topic='tf:odom:base_link')


def test_extract_cli_takes_pose_tf(tmp_path, capsys) -> None:
    """`dad_ros extract --pose-tf odom:camera` writes the TF poses; bad input: one line."""
    from dad_ros.cli import main

    bag = _tf_bag(tmp_path / 'bag')
    out = tmp_path / 'seq'
    code = main(['extract', '--bag', str(bag), '--out', str(out), '--depth-topic', '',
                 '--pose-tf', 'odom:camera'])
    assert code == 0, capsys.readouterr().err
    rows = (out / 'camera_poses.csv').read_text().splitlines()[1:]
    assert len(rows) == 6 and float(rows[2].split(',')[1]) == pytest.approx(2.4, abs=1e-6)
    code = main(['extract', '--bag', str(bag), '--out', str(tmp_path / 'x'),
                 '--pose-tf', 'odom:camera', '--pose-topic', '/odom'])
    assert code == 2 and 'give --pose-topic or --pose-tf, not both' in capsys.readouterr().err
