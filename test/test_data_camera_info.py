"""Intrinsics through the data layer: synthetic bags and WildCross folders, old data without."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.data import BagWriter, Intrinsics, open_frames
from dad_ros.sim.forest import Camera, Forest, write_traversal


@pytest.fixture(scope='module')
def forest():
    return Forest(2, path_length=60.0)


def test_synth_bag_carries_camera_info_and_frames_read_it(forest, tmp_path) -> None:
    from rosbags.highlevel import AnyReader

    bag = tmp_path / 'bag'
    write_traversal(forest, 0, bag, frames=3, size=(64, 48))
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics['/camera/color/camera_info'] == 'sensor_msgs/msg/CameraInfo'
        info = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                if c.topic == '/camera/color/camera_info']
    assert len(info) == 3 and info[0].header.frame_id == 'camera_color_optical_frame'
    expected = Camera(64, 48).intrinsics()
    assert Intrinsics.from_camera_info(info[0]) == expected
    assert expected.cx == pytest.approx(31.5)  # OpenCV pixel centres, not the render corner
    frames = list(open_frames(bag))
    assert len(frames) == 3 and all(f.intrinsics == expected for f in frames)


def test_bag_without_camera_info_still_reads(tmp_path) -> None:
    from dad_ros.data import Frame, Pose

    bag = tmp_path / 'old'
    rgb = np.zeros((12, 16, 3), np.uint8)
    with BagWriter(bag, camera_info_topic=None) as writer:
        for i in range(3):
            writer.write_frame(Frame(stamp=10.0 + i, rgb=rgb, depth=np.ones((12, 16), np.float32),
                                     pose=Pose(np.zeros(3), np.array([0, 0, 0, 1.0]))))
            writer.write_pose(10.5 + i, Pose(np.zeros(3), np.array([0, 0, 0, 1.0])))
    frames = list(open_frames(bag))
    assert len(frames) == 3 and all(f.intrinsics is None for f in frames)


def test_uncalibrated_camera_info_gives_none(tmp_path, caplog) -> None:
    from dad_ros.data import Frame

    bag = tmp_path / 'zero'
    rgb = np.zeros((12, 16, 3), np.uint8)
    good = Intrinsics(10, 10, 7.5, 5.5, 16, 12)
    with BagWriter(bag, depth_topic=None, pose_topic=None) as writer:
        writer.write_camera_info(0.5, good)
        writer.write_frame(Frame(stamp=1.0, rgb=rgb))
        zero = writer.factory.camera_info(good, 1.5, '')
        zero.k[:] = 0.0  # what a driver publishes before calibration
        writer._write('camera_info', zero, 1.5)
        writer.write_frame(Frame(stamp=2.0, rgb=rgb))
    frames = list(open_frames(bag))
    assert frames[0].intrinsics == good and frames[1].intrinsics is None
    assert 'no usable intrinsics' in caplog.text


def test_wildcross_folder_writes_and_reads_intrinsics(forest, tmp_path) -> None:
    import cv2

    from dad_ros.data.sequence import read_calibration

    seq = tmp_path / 'S-01'
    write_traversal(forest, 0, seq, frames=2, size=(64, 48), fmt='wildcross')
    expected = Camera(64, 48).intrinsics()
    assert (seq / 'params.yaml').exists()
    assert read_calibration(seq) == (expected.fx, expected.fy, expected.cx, expected.cy, 64, 48)
    frames = list(open_frames(seq))
    assert all(f.intrinsics == expected for f in frames)
    # a shrunk copy: the same calibration, scaled to the smaller images
    shrunk = seq / 'images_shrunk'
    shrunk.mkdir()
    for path in sorted((seq / 'images').glob('*.png')):
        cv2.imwrite(str(shrunk / path.name), cv2.imread(str(path))[::2, ::2])
    frames = list(open_frames(seq))
    assert frames[0].rgb.shape[:2] == (24, 32)
    assert frames[0].intrinsics == expected.scaled(32, 24)
    (seq / 'params.yaml').unlink()
    assert all(f.intrinsics is None for f in open_frames(seq))


def test_wildscenes_style_calibration_without_size(tmp_path) -> None:
    from dad_ros.data.sequence import read_calibration

    (tmp_path / 'p_calib.yaml').write_text(
        'centre-camera:\n  intrinsics:\n    K: [100.0, 101.0, 50.0, 40.0]\n'
        '    D: [0, 0, 0, 0, 0]\n  extrinsics:\n    translation: [0, 0, 0]\n'
        '    rotation: [0, 0, 0, 1]\n')
    assert read_calibration(tmp_path) == (100.0, 101.0, 50.0, 40.0, None, None)
    (tmp_path / 'p_calib.yaml').write_text('centre-camera:\n  intrinsics:\n    K: oops\n')
    from dad_ros.data.errors import SequenceError

    with pytest.raises(SequenceError, match=r'K must be \[fx, fy, cx, cy\]'):
        read_calibration(tmp_path)
