"""The paper's setting from RGB alone: train, eval and embed with `--depth-source dav2`.

Bags with RGB and odometry only (no depth topic); a tiny random DAv2 model in the released key
layout computes the depth, once per frame and model, into the run's (or the evaluation's)
cache; the DAD checkpoint records which depth it was trained on, and eval / embed check it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from depth_support import DAV2_INPUT, tiny_dav2
from train_eval_data import loop_frames

from dad_ros.cli import main
from dad_ros.data import BagWriter
from dad_ros.data.bag import read_bag

pytestmark = pytest.mark.slow

SIZE = 56  # network input of the tiny SALAD
TRAIN = ['--base', 'tiny', '--image-size', str(SIZE), '--epochs', '1', '--batch-size', '8',
         '--threads', '1', '--device', 'cpu', '--val-holdout', 'none', '--depth-norm',
         'relative', '--no-progress']


def _bag(path: Path, seed: int) -> Path:
    frames = loop_frames(n=12, size=SIZE, laps=2, seed=seed, depth=False)
    with BagWriter(path, depth_topic=None) as writer:
        for frame in frames:
            writer.write_frame(frame)
    return path


@pytest.fixture(scope='module')
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('dav2run')
    bags = [_bag(root / f'toy-{k}', k) for k in range(2)]
    dav2 = tiny_dav2(root)
    run = root / 'run'
    code = main(['train', '--bag', *map(str, bags), *TRAIN, '--depth-source', 'dav2',
                 '--depth-checkpoint', str(dav2), '--depth-kind', 'relative',
                 '--depth-input-size', str(DAV2_INPUT), '--out', str(run)])
    assert code == 0
    return {'root': root, 'toy-0': bags[0], 'toy-1': bags[1], 'dav2': dav2, 'run': run}


def _depth_files(folder: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in folder.glob('depth-*/*.npy')}


def test_train_on_bags_without_depth_records_and_caches_dav2_depth(data, tmp_path: Path,
                                                                    capsys) -> None:
    import shutil

    from dad_ros.depth import DepthEstimator
    from dad_ros.model import Preprocessor

    frames = [f for bag in ('toy-0', 'toy-1') for f in read_bag(data[bag])]
    assert len(frames) == 48 and all(f.depth is None for f in frames)
    estimator = DepthEstimator.load(data['dav2'], 'relative', None, DAV2_INPUT)
    ckpt = torch.load(data['run'] / 'dad.pt', weights_only=True)
    record = ckpt['config']['depth']
    assert record['source'] == 'dav2' and record['depth_norm'] == 'relative'
    assert record['dav2']['fingerprint'] == estimator.fingerprint
    assert (record['dav2']['kind'], record['dav2']['input_size']) == ('relative', DAV2_INPUT)
    start = json.loads((data['run'] / 'log.jsonl').read_text().splitlines()[0])
    assert start['type'] == 'start' and start['depth'] == record
    # Every frame's depth computed once, and what the frame cache holds is that depth.
    cache = data['run'] / 'cache'
    files = _depth_files(cache)
    assert len(files) == len(frames)
    (trav,) = [d for d in cache.glob('toy-0-*') if d.is_dir()]
    (depth_file,) = trav.glob('depth-*.npy')  # one depth (source + normalisation) per file
    held = np.load(depth_file)
    pre = Preprocessor(image_size=SIZE, resize='tensor', depth_norm='relative')
    np.testing.assert_allclose(held[3], pre.depth(estimator.infer(frames[3].rgb)).numpy(),
                               atol=1e-6)
    # Another image size in (a copy of) the run folder: new frame caches, the depth is reused.
    run = tmp_path / 'run'
    shutil.copytree(data['run'], run)
    cache = run / 'cache'
    files = _depth_files(cache)
    args = ['train', '--bag', str(data['toy-0']), str(data['toy-1']), *TRAIN,
            '--depth-source', 'dav2', '--depth-checkpoint', str(data['dav2']),
            '--depth-kind', 'relative', '--depth-input-size', str(DAV2_INPUT), '--out', str(run)]
    capsys.readouterr()
    assert main([*args, '--image-size', '42']) == 0
    assert _depth_files(cache) == files
    assert len([d for d in cache.glob('toy-0-*') if d.is_dir()]) == 2
    # Another DAv2 input size is another depth: its own files, keyed by its fingerprint.
    assert main([*args, '--depth-input-size', '42']) == 0
    assert len(list(cache.glob('depth-*'))) == 2
    assert len(_depth_files(cache)) == 2 * len(frames)
    # Relative DAv2 depth with a metric normalisation is allowed, with a note.
    assert main([*args, '--depth-norm', 'metric']) == 0
    assert 'use depth_norm relative' in capsys.readouterr().err


def test_train_dav2_refusals_are_one_line(data, tmp_path: Path, capsys) -> None:
    base = ['train', '--bag', str(data['toy-0']), *TRAIN, '--depth-source', 'dav2',
            '--out', str(tmp_path / 'run')]
    assert main(base) == 2
    assert '--depth-checkpoint' in capsys.readouterr().err
    broken = tmp_path / 'broken.pth'
    broken.write_bytes(b'no weights')
    assert main([*base, '--depth-checkpoint', str(broken), '--depth-kind', 'relative']) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(broken) in err
    assert not (tmp_path / 'run' / 'cache').exists()  # stopped before any data was read


def _eval(data, out: Path, *extra: str) -> int:
    return main(['eval', '--bag', str(data['toy-0']), str(data['toy-1']), '--base', 'tiny',
                 '--dad', str(data['run'] / 'dad.pt'), '--image-size', str(SIZE), '--stride',
                 '1', '--time-window', '5', '--threshold', '8', '--min-database', '3',
                 '--examples', '0', '--out', str(out), '--no-progress', *extra])


def test_eval_with_dav2_depth_checks_the_record_and_caches(data, tmp_path: Path,
                                                          capsys) -> None:
    out = tmp_path / 'ev'
    dav2 = ['--depth-source', 'dav2', '--depth-checkpoint', str(data['dav2'])]
    # kind and input size come from the checkpoint's record
    assert _eval(data, out, *dav2) == 0
    res = json.loads((out / 'results.json').read_text())
    assert res['intra']['dad']['toy-0']['queries'] > 0
    files = _depth_files(out / 'cache')
    assert len(files) == 48
    cached = {p: p.stat().st_mtime_ns for p in (out / 'cache').rglob('dad-*.npy')}
    assert len(cached) == 2
    assert _eval(data, out, *dav2) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / 'cache').rglob('dad-*.npy')} == cached
    assert _depth_files(out / 'cache') == files
    capsys.readouterr()
    # Other depth than the record names: one line naming both sides, nothing embedded.
    for extra, needle in (((), 'source dav2 vs sensor'),
                          ((*dav2, '--depth-input-size', '42'), 'input_size 28 vs 42')):
        assert _eval(data, tmp_path / 'bad', *extra) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err and '--allow-depth-mismatch' in err
        assert not (tmp_path / 'bad').exists()
    assert _eval(data, tmp_path / 'ok', *dav2, '--depth-input-size', '42',
                 '--allow-depth-mismatch') == 0
    assert 'running anyway' in capsys.readouterr().err


def test_embed_with_dav2_depth_matches_the_student(data, tmp_path: Path, capsys) -> None:
    import cv2

    from dad_ros.depth import DepthEstimator
    from dad_ros.model import load_dad, load_salad, resolve_preprocessing

    frames = list(read_bag(data['toy-0']))[:3]
    images = []
    for i, frame in enumerate(frames):
        images.append(tmp_path / f'{i}.png')
        cv2.imwrite(str(images[-1]), frame.rgb[:, :, ::-1])
    salad = tmp_path / 'salad.ckpt'
    from dad_ros.model import build_model, save_salad

    save_salad(build_model('tiny', seed=0), salad)
    out = tmp_path / 'z.npy'
    argv = ['embed', *map(str, images), '--checkpoint', str(salad), '--dad',
            str(data['run'] / 'dad.pt'), '--depth-source', 'dav2', '--depth-checkpoint',
            str(data['dav2']), '--device', 'cpu', '--precision', 'fp32', '--backend', 'torch',
            '--out', str(out)]
    assert main(argv) == 0
    model = load_salad(salad)
    pre = resolve_preprocessing(load_dad(model, data['run'] / 'dad.pt'),
                                patch_size=model.config.patch_size,
                                num_clusters=model.config.num_clusters)
    estimator = DepthEstimator.load(data['dav2'], 'relative', None, DAV2_INPUT)
    with torch.inference_mode():
        rgb, depth = pre.batch([f.rgb for f in frames], [estimator.infer(f.rgb) for f in frames])
        expected = model.student(rgb, depth).numpy()
    np.testing.assert_allclose(np.load(out), expected, atol=1e-5)
    capsys.readouterr()
    assert main([*argv, '--depth', str(images[0])]) == 2
    assert 'no --depth files' in capsys.readouterr().err
