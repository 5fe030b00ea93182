"""Bag reading: every storage kind written with rosbags' Writer, poses, topics, broken bags."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from dad_ros.data import open_frames, read_bag
from dad_ros.data.bag import select_topics
from dad_ros.data.bagwrite import BagWriter
from dad_ros.data.frame import Pose, yaw_to_quaternion
from dad_ros.errors import BagDataError, ImageFormatError

T0 = 1_700_000_000.0
FPS = 10.0


def truth(t: float) -> Pose:
    """A robot moving at 1 m/s along x, 0.5 m/s along y, turning at 0.2 rad/s."""
    dt = t - T0
    return Pose([dt, 0.5 * dt, 0.1], yaw_to_quaternion(0.2 * dt))


def frame_arrays(k: int, h: int = 6, w: int = 8) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(k)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 20.0, (h, w)).astype(np.float32)
    depth[0, 0] = np.nan
    return rgb, np.round(depth, 3)


def write_bag(path: Path, n: int = 6, start: int = 0, pose_span: tuple[float, float] | None = None,
              **kwargs) -> list[float]:
    """Frames at FPS with depth 3 ms later and odometry at 3*FPS; returns the RGB stamps."""
    stamps = [T0 + (start + k) / FPS for k in range(n)]
    lo, hi = pose_span or (stamps[0] - 0.05, stamps[-1] + 0.05)
    pose_times = list(np.arange(lo, hi + 1e-9, 1 / (3 * FPS)))
    with BagWriter(path, **kwargs) as bag:
        events = [(t, 'frame', k) for k, t in enumerate(stamps)]
        events += [(t, 'pose', None) for t in pose_times]
        for t, kind, k in sorted(events, key=lambda e: e[0]):
            if kind == 'pose':
                if bag.topics['pose']:
                    bag.write_pose(t, truth(t))
            else:
                rgb, depth = frame_arrays(start + k)
                bag.write_rgb(t, rgb, 'camera_color_optical_frame')
                if bag.topics['depth']:
                    bag.write_depth(t + 0.003, depth, 'camera_color_optical_frame')
    return stamps


def bag_path(tmp_path: Path, storage: str, name: str = 'run') -> Path:
    return tmp_path / (f'{name}.bag' if storage == 'ros1' else name)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap', 'ros1'])
@pytest.mark.parametrize('depth_encoding', ['32FC1', '16UC1'])
def test_every_storage_round_trips_frames_and_poses(tmp_path, storage, depth_encoding) -> None:
    path = bag_path(tmp_path, storage)
    stamps = write_bag(path, storage=storage, depth_encoding=depth_encoding)
    reader = open_frames(path)
    frames = list(reader)
    assert [f.stamp for f in frames] == pytest.approx(stamps, abs=1e-9)
    assert reader.topics.rgb == '/camera/color/image_raw'
    for k, frame in enumerate(frames):
        rgb, depth = frame_arrays(k)
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_allclose(frame.depth, depth, atol=1e-6, equal_nan=True)
        want = truth(frame.stamp)
        np.testing.assert_allclose(frame.pose.position, want.position, atol=1e-6)
        assert abs(np.dot(frame.pose.orientation, want.orientation)) == pytest.approx(1, abs=1e-9)
        assert frame.frame_id == 'camera_color_optical_frame'
        assert frame.index == k
    stats = reader.stats
    assert stats.frames == 6 and stats.skipped_pose == 0 and stats.unreadable == 0
    assert stats.lost == {} and stats.read['/camera/color/image_raw'] == 6


@pytest.mark.parametrize('pose_type', ['pose', 'pose_cov'])
def test_pose_message_types_and_compressed_images(tmp_path, pose_type) -> None:
    path = tmp_path / 'c'
    write_bag(path, rgb_encoding='png', depth_encoding='compressedDepth', pose_type=pose_type,
              pose_topic='/robot/pose')
    frames = list(read_bag(path))
    assert len(frames) == 6
    rgb, depth = frame_arrays(3)
    np.testing.assert_array_equal(frames[3].rgb, rgb)
    valid = depth < 10.0  # compressedDepth drops depths beyond its 10 m default range
    np.testing.assert_allclose(frames[3].depth[valid], depth[valid], atol=1e-6)
    assert np.isnan(frames[3].depth[~valid]).all()
    np.testing.assert_allclose(frames[3].pose.position, truth(frames[3].stamp).position)


def test_frames_outside_pose_coverage_are_skipped_and_counted(tmp_path) -> None:
    path = tmp_path / 'partial'
    stamps = write_bag(path, n=8, pose_span=(T0 + 0.15, T0 + 0.55))
    reader = read_bag(path)
    frames = list(reader)
    assert [f.stamp for f in frames] == pytest.approx(stamps[2:6])
    assert reader.stats.skipped_pose == 4
    assert 'skipped (no pose)' in reader.stats.summary()


def test_several_bags_merge_by_time_and_every(tmp_path) -> None:
    a, b = tmp_path / 'a', tmp_path / 'b'
    sa = write_bag(a, n=4, start=0)
    sb = write_bag(b, n=4, start=10, storage='mcap')
    frames = list(read_bag([b, a]))
    assert [f.stamp for f in frames] == pytest.approx(sa + sb)
    every = list(read_bag([a, b], every=3))
    assert [f.index for f in every] == [0, 3, 6]


def test_topics_by_name_by_type_and_disabled(tmp_path) -> None:
    path = tmp_path / 'named'
    write_bag(path, rgb_topic='/front/rgb', depth_topic='/front/aligned_depth', pose_topic='/gt')
    reader = read_bag(path)
    assert (reader.topics.rgb, reader.topics.depth, reader.topics.pose) == (
        '/front/rgb', '/front/aligned_depth', '/gt')
    frames = list(read_bag(path, depth_topic='', pose_topic=''))
    assert frames[0].depth is None and frames[0].pose is None and len(frames) == 6
    with pytest.raises(BagDataError, match=r"no topic '/nope' for RGB; topics: /front/aligned"):
        read_bag(path, rgb_topic='/nope')
    with pytest.raises(BagDataError, match='has type nav_msgs/msg/Odometry, RGB needs'):
        read_bag(path, rgb_topic='/gt')


def test_ambiguous_topics_need_a_flag() -> None:
    class Conn:
        def __init__(self, topic, msgtype):
            self.topic, self.msgtype, self.msgcount = topic, msgtype, 1

    conns = [Conn('/left/image', 'sensor_msgs/msg/Image'),
             Conn('/right/image', 'sensor_msgs/msg/Image')]
    with pytest.raises(BagDataError, match='several RGB image topics.*--rgb-topic'):
        select_topics(conns)
    topics = select_topics(conns, rgb_topic='/left/image')
    assert topics.depth is None and topics.pose is None


def test_depth_only_bag_has_no_rgb(tmp_path) -> None:
    path = tmp_path / 'norgb'
    write_bag(path, rgb_topic='/camera/depth/only', depth_topic=None)
    with pytest.raises(BagDataError, match='no RGB image topic'):
        read_bag(path)


def test_wrong_encoding_names_bag_and_topic(tmp_path) -> None:
    path = tmp_path / 'swapped'
    write_bag(path)
    with pytest.raises(ImageFormatError, match="swapped.*expected a colour image.*'32FC1'.*"
                                               "/camera/depth/image_raw"):
        list(read_bag(path, rgb_topic='/camera/depth/image_raw',
                      depth_topic='/camera/color/image_raw'))
    reader = read_bag(path, rgb_topic='/camera/depth/image_raw',
                      depth_topic='/camera/color/image_raw', skip_bad=True)
    assert list(reader) == [] and reader.stats.unreadable == 6


def test_truncated_and_empty_bags(tmp_path) -> None:
    db = tmp_path / 'db'
    write_bag(db)
    db3 = next(db.glob('*.db3'))
    db3.write_bytes(db3.read_bytes()[: db3.stat().st_size // 2])
    with pytest.raises(BagDataError, match=r'cannot read bag .*db.*malformed'):
        read_bag(db)
    mc = tmp_path / 'mc'
    write_bag(mc, storage='mcap')
    mcap = next(mc.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[: int(mcap.stat().st_size * 0.9)])
    with pytest.raises(BagDataError, match=r'cannot read bag .*mc.*'):
        read_bag(mc)
    empty = tmp_path / 'empty'
    empty.mkdir()
    with pytest.raises(BagDataError, match='empty.*(no bag, no sequence)'):
        open_frames(empty)
    with pytest.raises(BagDataError, match='is empty'):
        read_bag(empty)
    with pytest.raises(BagDataError, match='does not exist'):
        read_bag(tmp_path / 'missing')
    ros1 = tmp_path / 'r.bag'
    write_bag(ros1, storage='ros1')
    ros1.write_bytes(ros1.read_bytes()[:200])
    with pytest.raises(BagDataError, match='cannot read bag'):
        read_bag(ros1)


def test_interrupted_recording_without_metadata(tmp_path) -> None:
    db = tmp_path / 'killed'
    write_bag(db)
    (db / 'metadata.yaml').unlink()
    with pytest.raises(BagDataError, match='has no metadata.yaml.*interrupted'):
        read_bag(db)
    mc = tmp_path / 'killed_mcap'
    write_bag(mc, storage='mcap')
    (mc / 'metadata.yaml').unlink()
    assert len(list(read_bag(mc))) == 6  # a bare .mcap carries its own index


def test_damaged_mcap_chunk_is_reported_not_silent(tmp_path, caplog) -> None:
    src = tmp_path / 'good'
    write_bag(src, n=12, storage='mcap')
    mcap = next(src.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    lost_somewhere = False
    for fraction in (0.3, 0.4, 0.5, 0.6):  # find a spot where rosbags drops records silently
        dst = tmp_path / f'bad{fraction}'
        shutil.copytree(src, dst)
        bad = bytearray(data)
        pos = int(len(bad) * fraction)
        bad[pos:pos + 64] = bytes(range(64))
        next(dst.glob('*.mcap')).write_bytes(bytes(bad))
        try:
            reader = read_bag(dst)
            with caplog.at_level(logging.WARNING, logger='dad_ros.data.bag'):
                frames = list(reader)
            assert len(frames) <= 12
        except (BagDataError, ImageFormatError):
            continue  # loud failures are fine too
        if reader.stats.lost:
            lost_somewhere = True
            assert 'messages missing' in caplog.text
            with pytest.raises(BagDataError, match='messages missing'):
                list(read_bag(dst, strict=True))
            break
    assert lost_somewhere
