"""`dad_ros depth` end to end: image files, a bag copy, a sequence folder, and every refusal."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from dad_ros.cli import main
from dad_ros.data.bag import read_bag
from dad_ros.data.bagwrite import BagWriter
from dad_ros.data.errors import SequenceError
from dad_ros.data.frame import Frame, Pose
from dad_ros.data.sequence import read_sequence, write_sequence
from dad_ros.depth import DepthEstimator, load_dav2
from dad_ros.depth.model import random_state
from dad_ros.model import Preprocessor

SIZE = 28


@pytest.fixture(scope='module')
def files(tmp_path_factory) -> dict[str, object]:
    root = tmp_path_factory.mktemp('depth')
    ckpt = root / 'tiny.pth'
    torch.save(random_state('tiny', seed=2), ckpt)
    hypersim = root / 'depth_anything_v2_metric_hypersim_vits.pth'
    torch.save(random_state('tiny', seed=2), hypersim)
    rng = np.random.default_rng(4)
    images = []
    for i, shape in enumerate([(30, 40, 3), (25, 19, 3), (30, 40, 3)]):
        path = root / f'img{i}.png'
        cv2.imwrite(str(path), rng.integers(0, 256, shape, dtype=np.uint8))
        images.append(path)
    return {'root': root, 'ckpt': ckpt, 'hypersim': hypersim, 'images': images}


def run(capsys, *argv: object) -> tuple[int, str, str]:
    code = main(['depth', *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def estimator(files, kind: str = 'relative', max_depth: float | None = None):
    return DepthEstimator(load_dav2(files['ckpt'], kind, max_depth), SIZE)


def imread(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    assert image is not None, path
    return image


def rgb_of(path: Path) -> np.ndarray:
    return np.ascontiguousarray(imread(path, cv2.IMREAD_COLOR)[:, :, ::-1])


def test_images_write_depth_and_inputs(files, tmp_path: Path, capsys) -> None:
    out = tmp_path / 'out'
    code, stdout, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'metric',
                            '--max-depth', 12, '--input-size', SIZE, '--device', 'cpu',
                            '--save-input', '--out', out, *files['images'])
    assert code == 0, err
    assert 'wrote 3 depth maps (metres)' in stdout
    est = estimator(files, 'metric', 12.0)
    for path in files['images']:
        rgb = rgb_of(path)
        depth = np.load(out / f'{path.stem}.npy')
        assert depth.dtype == np.float32 and depth.shape == rgb.shape[:2]
        np.testing.assert_array_equal(depth, est.infer(rgb))
        np.testing.assert_array_equal(np.load(out / f'{path.stem}.input.npy'), est.prepare(rgb))
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f'img{i}.npy' for i in range(3)] + [f'img{i}.input.npy' for i in range(3)])
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                       '--input-size', SIZE, '--out', out, files['images'][0])
    assert code == 2 and 'already holds img0.npy' in err
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                       '--input-size', SIZE, '--out', out, '--overwrite', files['images'][0])
    assert code == 0, err
    np.testing.assert_array_equal(np.load(out / 'img0.npy'),
                                  estimator(files).infer(rgb_of(files['images'][0])))


def test_released_name_supplies_max_depth_and_notes_a_different_one(files, tmp_path,
                                                                    capsys) -> None:
    code, _, err = run(capsys, '--checkpoint', files['hypersim'], '--kind', 'metric',
                       '--input-size', SIZE, '--out', tmp_path / 'a', files['images'][0])
    assert code == 0 and err.count('note') == 0
    assert 0 < np.load(tmp_path / 'a' / 'img0.npy').max() < 20
    code, _, err = run(capsys, '--checkpoint', files['hypersim'], '--kind', 'metric',
                       '--max-depth', 10, '--input-size', SIZE, '--out', tmp_path / 'b',
                       files['images'][0])
    assert code == 0 and 'note:' in err and 'trained for 20 m' in err


# ------------------------------------------------------------------------------- bags


def frames(count: int = 4) -> list[Frame]:
    rng = np.random.default_rng(7)
    return [Frame(stamp=100.0 + 0.2 * i + 1e-9 * 37,
                  rgb=rng.integers(0, 256, (30, 40, 3), dtype=np.uint8),
                  depth=rng.uniform(0.5, 9.0, (30, 40)).astype(np.float32),
                  pose=Pose(np.array([i, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])),
                  frame_id='camera_optical', index=i) for i in range(count)]


def raw_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.highlevel import AnyReader

    from dad_ros.data.bagwrite import typestore

    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([path], default_typestore=typestore()) as reader:
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, bytes(raw)))
    return out


@pytest.mark.parametrize(('storage', 'encoding'), [('sqlite3', 'rgb8'), ('mcap', 'jpeg'),
                                                   ('ros1', 'bgr8')])
def test_bag_copy_adds_a_depth_topic(files, tmp_path: Path, capsys, storage, encoding) -> None:
    src = tmp_path / ('src.bag' if storage == 'ros1' else 'src')
    with BagWriter(src, storage=storage, rgb_encoding=encoding) as writer:
        for frame in frames():
            writer.write_frame(frame)
    dst = tmp_path / ('dst.bag' if storage == 'ros1' else 'dst')
    code, stdout, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                            '--input-size', SIZE, '--bag', src, '--out', dst)
    assert code == 0, err
    assert 'wrote' in stdout and '4 depth images' in stdout and '/dav2/depth' in stdout
    before, after = raw_messages(src), raw_messages(dst)
    assert set(after) == set(before) | {'/dav2/depth'}
    for topic, messages in before.items():
        assert after[topic] == messages  # every message copied byte for byte, same times
    rgb_times = [t for t, _ in before['/camera/color/image_raw']]
    assert [t for t, _ in after['/dav2/depth']] == rgb_times
    est = estimator(files)
    rgb_frames = list(read_bag(src, depth_topic='', pose_topic=''))
    copied = list(read_bag(dst, depth_topic='/dav2/depth', pose_topic=''))
    assert [f.stamp for f in copied] == [f.stamp for f in rgb_frames]
    for original, frame in zip(rgb_frames, copied, strict=True):
        assert frame.frame_id == 'camera_optical'
        expected = est.infer(original.rgb)
        expected[expected <= 0] = np.nan  # 32FC1 readers count <= 0 as no measurement
        np.testing.assert_array_equal(frame.depth, expected)


def test_bag_header_stamps_are_copied_exactly(files, tmp_path: Path, capsys) -> None:
    from rosbags.highlevel import AnyReader

    from dad_ros.data.bagwrite import typestore

    src = tmp_path / 'src'
    with BagWriter(src, depth_topic=None, pose_topic=None) as writer:
        for frame in frames(2):
            writer.write_frame(frame)
    dst = tmp_path / 'dst'
    assert run(capsys, '--checkpoint', files['ckpt'], '--kind', 'metric', '--max-depth', 5,
               '--input-size', SIZE, '--bag', src, '--out', dst, '--depth-topic',
               '/cam/depth')[0] == 0
    with AnyReader([dst], default_typestore=typestore()) as reader:
        headers: dict[str, list[tuple[int, int, str]]] = {}
        for conn, _, raw in reader.messages():
            msg: Any = reader.deserialize(raw, conn.msgtype)
            h = msg.header
            headers.setdefault(conn.topic, []).append((h.stamp.sec, h.stamp.nanosec, h.frame_id))
            if conn.topic == '/cam/depth':
                assert msg.encoding == '32FC1' and (msg.height, msg.width) == (30, 40)
    assert headers['/cam/depth'] == headers['/camera/color/image_raw']


# -------------------------------------------------------------------------- sequences


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob('*'))
            if p.is_file()}


def test_sequence_depth_goes_beside_recorded_depth(files, tmp_path: Path, capsys) -> None:
    seq = tmp_path / 'seq'
    write_sequence(frames(3), seq)
    recorded = tree(seq / 'depth')
    metric = ['--checkpoint', files['ckpt'], '--kind', 'metric', '--max-depth', 80,
              '--input-size', SIZE, '--sequence', seq]
    code, stdout, err = run(capsys, *metric)
    assert code == 0, err
    assert 'wrote depth PNGs (metres)' in stdout and str(seq / 'depth_dav2') in stdout
    est = estimator(files, 'metric', 80.0)
    for image in sorted((seq / 'images').iterdir()):
        png = imread(seq / 'depth_dav2' / image.name)
        depth = est.infer(rgb_of(image))
        assert png.dtype == np.uint16 and png.shape == depth.shape
        expected = np.rint(np.minimum(depth, 65.535) * 1000)
        np.testing.assert_array_equal(png, expected.astype(np.uint16))
    record = json.loads((seq / 'depth_dav2' / 'depth.json').read_text())
    assert record['kind'] == 'metric' and record['max_depth'] == 80.0
    assert record['depth_norm'] == 'metric' and record['fingerprint'] == est.fingerprint
    assert record['count'] == 3 and record['images'] == 'images'
    assert not list(seq.glob('.depth*')) and not (seq / 'depth.json').exists()
    # The recorded sensor depth is untouched and still what the reader gives by default...
    assert tree(seq / 'depth') == recorded
    sensor = read_sequence(seq)
    assert sensor.depth_dir == seq / 'depth' and sensor.depth_encoding.record is None
    for frame, original in zip(sensor, frames(3), strict=True):
        assert frame.depth is not None
        np.testing.assert_allclose(frame.depth, original.depth, atol=6e-4)
    # ...while depth_dir reads the DAv2 folder in metres.
    dav2 = read_sequence(seq, depth_dir='depth_dav2')
    assert dav2.depth_encoding.norm == 'metric'
    for frame in dav2:
        png = imread(seq / 'depth_dav2' / f'{frame.stamp:.6f}.png')
        assert frame.depth is not None
        np.testing.assert_array_equal(frame.depth[png > 0], png[png > 0] / np.float32(1000))
    # A second run needs --overwrite, and replaces the folder as a whole.
    written = tree(seq / 'depth_dav2')
    code, _, err = run(capsys, *metric)
    assert code == 2 and 'already holds depth images' in err and err.count('\n') == 1
    code, _, err = run(capsys, *metric[:5], 20, *metric[6:], '--overwrite')
    assert code == 0, err
    again = tree(seq / 'depth_dav2')
    assert again.keys() == written.keys() and again != written
    assert json.loads(again['depth.json'])['max_depth'] == 20.0
    assert tree(seq / 'depth') == recorded and not list(seq.glob('.depth*'))


def test_sequence_overwrite_keeps_old_depth_when_a_run_fails(files, tmp_path: Path,
                                                             capsys) -> None:
    seq = tmp_path / 'seq'
    write_sequence(frames(3), seq)
    args = ['--checkpoint', files['ckpt'], '--kind', 'relative', '--input-size', SIZE,
            '--sequence', seq, '--overwrite']
    assert run(capsys, *args)[0] == 0
    before = tree(seq)
    last = sorted((seq / 'images').iterdir())[-1]
    last.write_bytes(b'not a png any more')
    code, _, err = run(capsys, *args)
    assert code == 2 and 'cannot read image' in err and err.count('\n') == 1
    after = tree(seq)
    del before[f'images/{last.name}'], after[f'images/{last.name}']
    assert after == before and not list(seq.glob('.depth*'))
    # A depth_dav2 folder dad_ros did not write (no record) is never overwritten.
    (seq / 'depth_dav2' / 'depth.json').unlink()
    last.write_bytes((seq / 'images' / sorted(p.name for p in (seq / 'images').iterdir())[0])
                     .read_bytes())
    code, _, err = run(capsys, *args)
    assert code == 2 and 'has no depth.json' in err


def test_relative_sequence_reads_back_like_its_float_depth(files, tmp_path: Path,
                                                           capsys) -> None:
    seq = tmp_path / 'seq'
    write_sequence([Frame(f.stamp, f.rgb, None, f.pose) for f in frames(2)], seq)
    code, stdout, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                            '--input-size', SIZE, '--sequence', seq)
    assert code == 0, err
    assert 'relative inverse depth' in stdout
    record = json.loads((seq / 'depth_dav2' / 'depth.json').read_text())
    assert record['depth_norm'] == 'relative' and record['max_depth'] is None
    est = estimator(files)
    pre = Preprocessor(image_size=28, depth_norm='relative')
    reader = read_sequence(seq, depth_dir='depth_dav2')
    assert reader.depth_encoding.norm == 'relative'
    for frame in reader:
        png = imread(seq / 'depth_dav2' / f'{frame.stamp:.6f}.png')
        assert png.max() == 65535
        direct = pre.depth(est.infer(frame.rgb))
        assert frame.depth is not None and np.nanmax(frame.depth) == 1.0  # not millimetres
        np.testing.assert_allclose(pre.depth(frame.depth), direct, atol=2e-4)
    # Older dad_ros wrote relative PNGs into depth/ with depth.json beside it: read as relative.
    (seq / 'depth_dav2').rename(seq / 'depth')
    (seq / 'depth' / 'depth.json').rename(seq / 'depth.json')
    old = read_sequence(seq)
    assert old.depth_encoding.norm == 'relative' and old.depth_encoding.record == (
        seq / 'depth.json')
    assert all(np.nanmax(frame.depth) == 1.0 for frame in old)


def test_depth_records_are_checked(tmp_path: Path) -> None:
    seq = tmp_path / 'seq'
    write_sequence(frames(1), seq)
    with pytest.raises(SequenceError, match='depth folder .*depth_dav2 does not exist'):
        read_sequence(seq, depth_dir='depth_dav2')
    for text, message in (('{"depth_norm": "disparity"}', 'depth_norm must be one of'),
                          ('{"depth_scale": -1}', 'depth_scale must be a positive number'),
                          ('{"images": "images_shrunk"}', 'holds depth for images_shrunk/'),
                          ('{not json', 'cannot read depth record')):
        (seq / 'depth' / 'depth.json').write_text(text)
        with pytest.raises(SequenceError, match=message):
            read_sequence(seq)
    (seq / 'depth' / 'depth.json').write_text('{"depth_norm": "metric", "depth_scale": 0.0001}')
    frame = next(iter(read_sequence(seq)))
    assert frame.depth is not None
    np.testing.assert_allclose(frame.depth, frames(1)[0].depth / 10, atol=6e-5)


# ---------------------------------------------------------------------------- refusals


def refusals(files, tmp_path: Path) -> list[tuple[list[object], str]]:
    root = files['root']
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(b'\x00garbage')
    text = tmp_path / 'text.png'
    text.write_text('not an image')
    good = files['images'][0]
    truncated = tmp_path / 'truncated.png'
    truncated.write_bytes(good.read_bytes()[:60])
    out = tmp_path / 'out'
    base = ['--input-size', SIZE, '--device', 'cpu']
    ckpt = ['--checkpoint', files['ckpt']]
    return [
        (['--checkpoint', root / 'absent.pth', '--kind', 'relative', *base, '--out', out, good],
         'does not exist'),
        (['--checkpoint', junk, '--kind', 'relative', *base, '--out', out, good],
         'not a readable PyTorch checkpoint'),
        ([*ckpt, '--kind', 'relative', *base, '--out', out, good, root / 'nope.png'],
         'image file(s) not found'),
        ([*ckpt, '--kind', 'relative', *base, '--out', out, good, text],
         'not an image OpenCV can decode'),
        ([*ckpt, '--kind', 'relative', *base, '--out', out, good, truncated],
         'cannot read image'),
        (['--checkpoint', files['hypersim'], '--kind', 'relative', *base, '--out', out, good],
         'is a metric model'),
        ([*ckpt, '--kind', 'metric', *base, '--out', out, good], 'not stored in the file'),
        ([*ckpt, '--kind', 'relative', '--max-depth', 20, *base, '--out', out, good],
         'metric models only'),
        ([*ckpt, '--kind', 'relative', '--input-size', 10, '--out', out, good],
         'gives no 14-pixel patch'),
        ([*ckpt, '--kind', 'relative', *base, '--precision', 'bf16', '--device', 'cuda:7',
          '--out', out, good], 'cuda'),
        ([*ckpt, '--kind', 'relative', *base, good], 'IMAGE files need --out'),
        ([*ckpt, '--kind', 'relative', *base, '--out', out, '--bag', root, good],
         'exactly one of IMAGE files, --bag or --sequence'),
        ([*ckpt, '--kind', 'relative', *base, '--bag', root / 'nobag', '--out', out],
         'does not exist'),
        ([*ckpt, '--kind', 'relative', *base, '--sequence', root / 'noseq'], 'does not exist'),
        ([*ckpt, '--kind', 'relative', *base, '--sequence', root, '--out', out], 'drop --out'),
    ]


def test_bad_inputs_are_one_line_and_write_nothing(files, tmp_path: Path, capsys) -> None:
    for argv, message in refusals(files, tmp_path):
        code, stdout, err = run(capsys, *argv)
        assert code == 2, (argv, err)
        assert message in err, (message, err)
        assert err.count('\n') == 1 and 'Traceback' not in err, err
        assert not (tmp_path / 'out').exists(), argv
        assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')], argv


def test_failed_bag_copy_leaves_no_bag(files, tmp_path: Path, capsys) -> None:
    src = tmp_path / 'src'
    with BagWriter(src, depth_topic=None, pose_topic=None) as writer:
        writer.write_frame(frames(1)[0])
    dst = tmp_path / 'dst'
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                       '--input-size', SIZE, '--bag', src, '--out', dst, '--depth-topic',
                       '/camera/color/image_raw')
    assert code == 2 and 'already has a topic /camera/color/image_raw' in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['src']
    (tmp_path / 'dst').mkdir()
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], '--kind', 'relative',
                       '--input-size', SIZE, '--bag', src, '--out', dst)
    assert code == 2 and 'never overwritten' in err
