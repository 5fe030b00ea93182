"""`dad_ros synth` and `dad_ros extract` end to end, including their one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dad_ros.cli import main
from dad_ros.data import open_frames

SYNTH = ['synth', '--frames', '5', '--size', '48x36', '--fps', '5', '--path-length', '60']


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_synth_bags_then_extract(tmp_path, capsys, storage) -> None:
    out = tmp_path / 'forest'
    assert main([*SYNTH, '--out', str(out), '--traversals', '2', '--storage', storage,
                 '--depth-encoding', '16UC1', '--seed', '3']) == 0
    manifest = json.loads((out / 'synth.json').read_text())
    assert manifest['seed'] == 3 and set(manifest['traversals']) == {'S-01', 'S-02'}
    assert manifest['traversals']['S-02']['kind'] == 'reverse'
    seq = tmp_path / 'S-02-seq'
    assert main(['extract', '--bag', str(out / 'S-02'), '--out', str(seq), '--every', '2']) == 0
    text = capsys.readouterr().out
    assert 'rgb: /camera/color/image_raw' in text and 'wrote 3 frames' in text
    frames = list(open_frames(seq))
    assert [f.index for f in frames] == [0, 1, 2]  # re-indexed in the new folder
    bag_frames = list(open_frames(out / 'S-02', every=2))
    for a, b in zip(frames, bag_frames, strict=True):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth, b.depth, atol=1e-6, equal_nan=True)
        np.testing.assert_allclose(a.pose.position, b.pose.position)


def test_synth_wildcross_and_refusals(tmp_path, capsys) -> None:
    out = tmp_path / 'wc'
    assert main([*SYNTH, '--out', str(out), '--traversals', '1', '--format', 'wildcross',
                 '--prefix', 'V']) == 0
    frames = list(open_frames(out / 'V-01'))
    assert len(frames) == 5 and frames[0].depth.dtype == np.float32
    capsys.readouterr()
    assert main([*SYNTH, '--out', str(out), '--traversals', '1', '--prefix', 'V']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'already holds V-01' in err
    assert main(['extract', '--bag', str(tmp_path / 'nope'), '--out', str(tmp_path / 'x')]) == 2
    assert 'does not exist' in capsys.readouterr().err


def test_extract_missing_topic_is_one_line(tmp_path, capsys) -> None:
    out = tmp_path / 'f'
    assert main([*SYNTH, '--out', str(out), '--traversals', '1']) == 0
    capsys.readouterr()
    code = main(['extract', '--bag', str(out / 'S-01'), '--out', str(tmp_path / 'seq'),
                 '--pose-topic', '/gps'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1
    assert "no topic '/gps' for poses; topics: /camera/color/camera_info" in err
    assert '/camera/color/image_raw [sensor_msgs/msg/Image]' in err
    assert not (tmp_path / 'seq').exists()


def test_synth_detail_is_recorded_and_textures_the_frames(tmp_path) -> None:
    plain, detail = tmp_path / 'plain', tmp_path / 'detail'
    assert main([*SYNTH, '--out', str(plain), '--traversals', '1', '--seed', '4']) == 0
    assert main([*SYNTH, '--out', str(detail), '--traversals', '1', '--seed', '4',
                 '--detail', '1.0']) == 0
    assert json.loads((plain / 'synth.json').read_text())['detail'] == 0.0
    assert json.loads((detail / 'synth.json').read_text())['detail'] == 1.0
    a = next(iter(open_frames(plain / 'S-01')))
    b = next(iter(open_frames(detail / 'S-01')))
    np.testing.assert_allclose(a.pose.position, b.pose.position)  # the same drive
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() > 1.0  # other texture
    assert main([*SYNTH, '--out', str(tmp_path / 'bad'), '--detail', '2']) == 2
