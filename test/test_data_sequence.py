"""WildCross sequence folders: write/read round trip, layout variants, errors."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.data import Frame, Pose, open_frames, read_sequence, write_sequence
from dad_ros.data.errors import SequenceError
from dad_ros.data.frame import yaw_to_quaternion


def frames(n: int = 5, with_pose: bool = True) -> list[Frame]:
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        depth = np.round(rng.uniform(0.3, 60.0, (4, 6)), 3).astype(np.float32)
        depth[1, 2] = np.nan
        pose = Pose([k * 1.5, -k, 0.25], yaw_to_quaternion(0.1 * k)) if with_pose else None
        out.append(Frame(stamp=1_624_000_000.123456 + k * 0.2, pose=pose, index=k, depth=depth,
                         rgb=rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)))
    return out


def test_round_trip(tmp_path) -> None:
    original = frames()
    assert write_sequence(original, tmp_path / 'V-01') == 5
    lines = (tmp_path / 'V-01' / 'camera_poses.csv').read_text().splitlines()
    assert lines[0] == '%time,x,y,z,qx,qy,qz,qw'
    assert lines[1].startswith('1624000000.123456,')
    assert (tmp_path / 'V-01' / 'images' / '1624000000.323456.png').exists()
    reader = open_frames(tmp_path / 'V-01')
    back = list(reader)
    assert len(back) == 5 and reader.stats.frames == 5
    for a, b in zip(original, back, strict=True):
        assert b.stamp == pytest.approx(a.stamp, abs=1e-6)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth, b.depth, atol=1e-6, equal_nan=True)
        np.testing.assert_allclose(a.pose.position, b.pose.position)
        np.testing.assert_allclose(a.pose.orientation, b.pose.orientation)
    assert [f.index for f in read_sequence(tmp_path / 'V-01', every=2)] == [0, 2, 4]


def test_missing_poses_are_nan_rows_and_none(tmp_path) -> None:
    write_sequence(frames(3, with_pose=False), tmp_path / 's')
    assert all(f.pose is None for f in read_sequence(tmp_path / 's'))


def test_shrunk_layout_is_preferred_and_pairs_by_sorted_order(tmp_path) -> None:
    seq = tmp_path / 'K-02'
    write_sequence(frames(3), seq, image_dir='images_shrunk')
    assert (seq / 'depth_shrunk').is_dir()
    reader = read_sequence(seq)
    assert reader.image_dir.name == 'images_shrunk'
    assert [f.pose.position[0] for f in reader] == [0.0, 1.5, 3.0]


def test_errors(tmp_path) -> None:
    seq = tmp_path / 'bad'
    write_sequence(frames(3), seq)
    with pytest.raises(SequenceError, match='not empty'):
        write_sequence(frames(1), seq)
    csv = seq / 'camera_poses.csv'
    csv.write_text('\n'.join(csv.read_text().splitlines()[:-1]) + '\n')
    with pytest.raises(SequenceError, match='has 2 rows but .* has 3 images'):
        read_sequence(seq)
    csv.write_text('%time,x,y\n1,2,3\n')
    with pytest.raises(SequenceError, match='missing columns z, qx'):
        read_sequence(seq)
    with pytest.raises(SequenceError, match='does not exist'):
        read_sequence(tmp_path / 'nope')
    (tmp_path / 'other').mkdir()
    (tmp_path / 'other' / 'notes.txt').write_text('x')
    with pytest.raises(Exception, match='neither a rosbag2 folder'):
        open_frames(tmp_path / 'other')
    broken = tmp_path / 'broken'
    write_sequence(frames(2, with_pose=False), broken)
    next((broken / 'images').glob('*.png')).write_bytes(b'junk')
    with pytest.raises(Exception, match='cannot read image'):
        list(read_sequence(broken))
    reader = read_sequence(broken, skip_bad=True)
    assert len(list(reader)) == 1 and reader.stats.unreadable == 1


def test_stamped_poses_pair_like_the_frames_without_decoding(tmp_path) -> None:
    frames = [Frame(stamp=10.0 + i, rgb=np.zeros((2, 2, 3), np.uint8),
                    pose=None if i == 2 else Pose(np.array([i, 0.0, 0.0]),
                                                  np.array([0.0, 0.0, 0.0, 1.0])))
              for i in range(5)]
    write_sequence(frames, tmp_path / 'seq')
    (tmp_path / 'seq' / 'images' / '14.000000.png').write_bytes(b'not decoded')
    pairs = read_sequence(tmp_path / 'seq', every=2).stamped_poses()
    assert [t for t, _ in pairs] == [10.0, 12.0, 14.0]
    assert pairs[1][1] is None and pairs[2][1] is not None
    np.testing.assert_array_equal(pairs[2][1].position, [4.0, 0.0, 0.0])
