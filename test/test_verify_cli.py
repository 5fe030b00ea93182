"""`dad_ros verify` on files: the pairs form, the one-pair form, bad lines, exit codes."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from dad_ros.cli import main
from dad_ros.sim.pairs import plan_pairs, render_all, write_pairs

OUT_FIELDS = ['id', 'accepted', 'T_match_query', 'covariance', 'inliers', 'matches', 'reason']


@pytest.fixture(scope='module')
def pair_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp('pairs')
    specs = plan_pairs(3, 'forest', n_true=2, n_false=1, size=(320, 240), max_distance=0.8,
                       max_yaw_deg=8)
    write_pairs(render_all(specs), folder)
    return folder


def _lines(path):
    return [json.loads(t) for t in path.read_text().splitlines()]


def test_pairs_file_with_good_and_bad_lines(pair_dir, tmp_path, capsys) -> None:
    folder = tmp_path / 'in'
    shutil.copytree(pair_dir, folder)
    good = _lines(folder / 'pairs.jsonl')
    first = good[0]
    # a float32 metre depth file (.npy) and an .npy RGB for the same pair
    depth_mm = cv2.imread(str(folder / first['query_depth']), cv2.IMREAD_UNCHANGED)
    metres = np.where(depth_mm > 0, depth_mm / 1000.0, np.nan).astype(np.float32)
    np.save(folder / 'q_depth.npy', metres)
    rgb = cv2.imread(str(folder / first['query_rgb']))[:, :, ::-1]
    np.save(folder / 'q_rgb.npy', np.ascontiguousarray(rgb))
    as_npy = {**first, 'id': 'npy', 'query_depth': 'q_depth.npy', 'query_rgb': 'q_rgb.npy'}
    cv2.imwrite(str(folder / 'small.png'), np.zeros((60, 80), np.uint16))
    cv2.imwrite(str(folder / 'empty.png'), np.zeros((240, 320), np.uint16))
    bad = [
        ({k: v for k, v in first.items() if k != 'fx'}, 'missing field fx'),
        ({**first, 'query_rgb': 'nope.png'}, 'does not exist'),
        ({**first, 'match_depth': 'small.png'}, 'size mismatch'),
        ({**first, 'query_depth': 'empty.png', 'match_depth': 'empty.png'},
         'no valid depth in the match image'),
        ({**first, 'fx': 'wide'}, "field 'fx' must be a finite number"),
    ]
    text = [json.dumps(first), json.dumps(as_npy)]
    text += [json.dumps(line) for line, _ in bad] + ['{not json', json.dumps(good[2])]
    pairs = folder / 'mixed.jsonl'
    pairs.write_text('\n'.join(text) + '\n\n')
    out = tmp_path / 'results.jsonl'
    assert main(['verify', '--pairs', str(pairs), '--out', str(out), '--no-progress']) == 0
    assert '9 pairs' in capsys.readouterr().err
    results = _lines(out)
    assert [r['id'] for r in results] == [first['id'], 'npy', *[first['id']] * 5, None,
                                          good[2]['id']]
    assert all(list(r) == OUT_FIELDS for r in results)
    head = results[0]
    assert head['accepted'] and head['reason'] is None
    t = np.array(head['T_match_query'])
    assert t.shape == (4, 4) and np.allclose(t[3], [0, 0, 0, 1])
    assert len(head['covariance']) == 36 and head['inliers'] >= 12
    assert results[1]['accepted']  # .npy inputs read as RGB and metres
    np.testing.assert_allclose(results[1]['T_match_query'], head['T_match_query'], atol=0.05)
    for result, (_, why) in zip(results[2:7], bad, strict=True):
        assert not result['accepted'] and why in result['reason'], result['reason']
        assert result['T_match_query'] is None and result['covariance'] is None
    assert 'not a JSON line' in results[7]['reason']
    assert results[8]['accepted'] is False  # the far pair: a false pair is rejected
    truth = [json.loads(t) for t in (folder / 'truth.jsonl').read_text().splitlines()]
    err = np.abs(np.array(head['T_match_query'])[:3, 3] - np.array(truth[0]['T_match_query'])[
        :3, 3])
    assert err.max() < 0.2


def test_one_pair_form_prints_json(pair_dir, capsys, monkeypatch) -> None:
    line = _lines(pair_dir / 'pairs.jsonl')[1]
    monkeypatch.chdir(pair_dir)
    args = ['verify', '--id', 'cli', '--query-rgb', line['query_rgb'], '--query-depth',
            line['query_depth'], '--match-rgb', line['match_rgb'], '--match-depth',
            line['match_depth'], '--fx', str(line['fx']), '--fy', str(line['fy']), '--cx',
            str(line['cx']), '--cy', str(line['cy'])]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert list(result) == OUT_FIELDS and result['id'] == 'cli' and result['accepted']
    assert main([*args[:4], 'missing.png', *args[5:]]) == 0
    result = json.loads(capsys.readouterr().out)
    assert not result['accepted'] and 'does not exist' in result['reason']


def test_command_errors_are_one_line(tmp_path, capsys) -> None:
    out = tmp_path / 'r.jsonl'
    assert main(['verify', '--pairs', str(tmp_path / 'none.jsonl'), '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'cannot read pairs file' in err and not out.exists()
    (tmp_path / 'binary.jsonl').write_bytes(b'\xff\xfe\x00junk')
    assert main(['verify', '--pairs', str(tmp_path / 'binary.jsonl'), '--out', str(out)]) == 2
    assert 'cannot read pairs file' in capsys.readouterr().err
    assert main(['verify', '--fx', '100']) == 2
    assert 'give --pairs, or one pair with --query-rgb' in capsys.readouterr().err
    (tmp_path / 'cfg.yaml').write_text('min_inlier: 3\n')
    assert main(['verify', '--config', str(tmp_path / 'cfg.yaml'), '--pairs', 'x']) == 2
    assert 'unknown verify settings: min_inlier' in capsys.readouterr().err
