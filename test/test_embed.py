"""`dad_ros embed` end to end on a tiny saved checkpoint and PNG files in tmp_path."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from dad_ros.cli import main
from dad_ros.model import Preprocessor, build_model, load_salad, save_dad, save_salad


@pytest.fixture(scope='module')
def files(tmp_path_factory) -> dict[str, object]:
    root = tmp_path_factory.mktemp('embed')
    model = build_model('tiny', seed=11)
    ckpt = save_salad(model, root / 'tiny_salad.ckpt')
    with torch.no_grad():
        model.alpha.fill_(0.5)
    dad = save_dad(model, root / 'dad.pt', {'preprocess': {'image_size': [126, 126]}})
    rng = np.random.default_rng(1)
    images, depths_png, depths_npy = [], [], []
    for i in range(3):
        rgb = rng.integers(0, 256, (150, 200, 3), dtype=np.uint8)
        path = root / f'img{i}.png'
        Image.fromarray(rgb).save(path)
        images.append(path)
        mm = rng.integers(500, 40000, (150, 200)).astype(np.uint16)
        mm[:20] = 0
        png = root / f'depth{i}.png'
        cv2.imwrite(str(png), mm)
        depths_png.append(png)
        metres = mm.astype(np.float32) / 1000
        metres[mm == 0] = np.nan
        npy = root / f'depth{i}.npy'
        np.save(npy, metres)
        depths_npy.append(npy)
    return {'root': root, 'ckpt': ckpt, 'dad': dad, 'images': images,
            'png': depths_png, 'npy': depths_npy}


def run(capsys, *argv: object) -> tuple[int, str, str]:
    code = main(['embed', *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_teacher_descriptors_match_the_model(files, tmp_path: Path, capsys) -> None:
    out = tmp_path / 'teacher.npy'
    code, stdout, _ = run(capsys, '--checkpoint', files['ckpt'], '--image-size', 126,
                          '--batch-size', 2, '--device', 'cpu', '--precision', 'fp32',
                          '--backend', 'torch', '--out', out, *files['images'])
    assert code == 0 and 'wrote 3 x 160 teacher' in stdout
    assert 'encoder: torch fp32 on cpu' in stdout
    desc = np.load(out)
    assert desc.shape == (3, 160) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-6)
    model = load_salad(files['ckpt'])
    pre = Preprocessor(image_size=126)
    rgbs = [np.asarray(Image.open(p).convert('RGB')) for p in files['images']]
    with torch.no_grad():
        expected = model.teacher(pre.batch(rgbs)[0]).numpy()
    np.testing.assert_allclose(desc, expected, atol=2e-6)


def test_student_descriptors_with_png_and_npy_depth(files, tmp_path: Path, capsys) -> None:
    results = {}
    for kind in ('png', 'npy'):
        out = tmp_path / f'student_{kind}.npy'
        code, stdout, err = run(capsys, '--checkpoint', files['ckpt'], '--dad', files['dad'],
                                '--depth', *files[kind], '--out', out, *files['images'])
        assert code == 0, err
        assert 'student (DAD)' in stdout
        results[kind] = np.load(out)
    np.testing.assert_allclose(results['png'], results['npy'], atol=1e-6)
    teacher = tmp_path / 'teacher.npy'
    run(capsys, '--checkpoint', files['ckpt'], '--image-size', 126, '--out', teacher,
        *files['images'])
    assert np.abs(np.load(teacher) - results['png']).max() > 1e-4


@pytest.mark.parametrize(('precision', 'backend', 'min_cosine'), [
    ('bf16', 'torch', 0.9995),
    pytest.param('fp32', 'openvino', 0.99999, marks=pytest.mark.slow),  # converts (seconds)
    ('auto', 'auto', 0.9995)])
def test_precision_and_backend_flags(files, tmp_path: Path, capsys, precision: str,
                                     backend: str, min_cosine: float) -> None:
    if backend != 'torch':
        pytest.importorskip('openvino')
    ref, out = tmp_path / 'fp32.npy', tmp_path / 'other.npy'
    common = ['--checkpoint', files['ckpt'], '--dad', files['dad'], '--depth', *files['png']]
    assert run(capsys, *common, '--precision', 'fp32', '--backend', 'torch', '--out', ref,
               *files['images'])[0] == 0
    code, stdout, err = run(capsys, *common, '--precision', precision, '--backend', backend,
                            '--out', out, *files['images'])
    assert code == 0, err
    if precision != 'auto':
        assert f'encoder: {backend} {precision} on cpu' in stdout
    cosine = (np.load(ref).astype(np.float64) * np.load(out)).sum(1)
    assert cosine.min() >= min_cosine


@pytest.mark.parametrize(('extra', 'match'), [
    (['--image-size', '100'], 'multiples of the patch size 14'),
    (['--image-size', '28'], 'gives 4 patches'),
    (['--depth', 'x.png'], '--depth needs --dad'),
    (['--batch-size', '0'], '--batch-size must be at least 1'),
    (['--threads', '-1'], '--threads must be >= 0'),
])
def test_bad_options_fail_cleanly(files, tmp_path: Path, capsys, extra, match) -> None:
    out = tmp_path / 'never.npy'
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], *extra, '--out', out,
                       *files['images'])
    assert code == 2
    assert match in err and err.count('\n') == 1
    assert not out.exists()


def test_depth_count_must_match(files, tmp_path: Path, capsys) -> None:
    out = tmp_path / 'never.npy'
    code, _, err = run(capsys, '--checkpoint', files['ckpt'], '--dad', files['dad'], '--depth',
                       files['png'][0], '--out', out, *files['images'])
    assert code == 2 and 'got 1 depth files for 3 images' in err
    assert not out.exists()


def test_corrupt_or_missing_inputs_write_nothing(files, tmp_path: Path, capsys) -> None:
    broken = tmp_path / 'broken.png'
    broken.write_bytes(b'\x89PNG\r\n\x1a\n' + b'garbage' * 20)
    junk_ckpt = tmp_path / 'junk.ckpt'
    junk_ckpt.write_bytes(b'junk' * 100)
    out = tmp_path / 'never.npy'
    cases = [
        (['--checkpoint', junk_ckpt], files['images'], 'junk.ckpt is not a readable PyTorch'),
        (['--checkpoint', tmp_path / 'nope.ckpt'], files['images'], 'nope.ckpt does not exist'),
        (['--checkpoint', files['ckpt'], '--image-size', 126], [*files['images'], broken],
         'cannot decode image'),
        (['--checkpoint', files['ckpt']], [tmp_path / 'missing.png'], 'not found'),
    ]
    for opts, images, match in cases:
        code, _, err = run(capsys, *opts, '--out', out, *images)
        assert code == 2, match
        assert match in err and err.count('\n') == 1, err
        assert not out.exists()
        assert not list(tmp_path.glob('.never.npy*'))


def test_existing_output_survives_a_failure(files, tmp_path: Path, capsys) -> None:
    out = tmp_path / 'keep.npy'
    np.save(out, np.ones((1, 2), np.float32))
    code, _, _ = run(capsys, '--checkpoint', files['ckpt'], '--image-size', 100, '--out', out,
                     *files['images'])
    assert code == 2
    assert np.load(out).shape == (1, 2)


def test_console_script_has_no_traceback(files, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, '-m', 'dad_ros', 'embed', '--checkpoint', str(tmp_path / 'x.ckpt'),
         '--out', str(tmp_path / 'o.npy'), str(files['images'][0])],
        capture_output=True, text=True, check=False)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f'dad_ros embed: error: checkpoint {tmp_path / "x.ckpt"} does not exist or is not a file']
