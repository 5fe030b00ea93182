"""End-to-end training on tiny posed traversals: outputs, exact resume, errors before training."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from train_eval_data import loop_frames, write_loops

from dad_ros.cli import main
from dad_ros.data import write_sequence
from dad_ros.errors import BagDataError, CheckpointError, ConfigError
from dad_ros.train.config import TrainConfig
from dad_ros.train.rundir import read_log
from dad_ros.train.trainer import train

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def loops(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return write_loops(tmp_path_factory.mktemp('loops'), count=3)


def config(loops: list[Path], **changes) -> TrainConfig:
    base = TrainConfig(sequences=[str(p) for p in loops], base='tiny', image_size=[56, 56],
                       epochs=2, batch_size=16, lr=2e-3, negatives=2, negative_pool=5,
                       threads=1)
    return base.replace(**changes)


def test_dad_run_writes_checkpoint_log_curves_and_resumes_exactly(loops: list[Path],
                                                                  tmp_path: Path) -> None:
    from dad_ros.model import load_base, load_dad

    full = train(config(loops), tmp_path / 'full', progress=False)
    assert full.name == 'dad.pt'
    run = full.parent
    for name in ('config.yaml', 'log.jsonl', 'curves.png', 'resume.pt'):
        assert (run / name).is_file()
    log = read_log(run / 'log.jsonl')
    epochs = [r for r in log if r['type'] == 'epoch']
    steps = [r for r in log if r['type'] == 'step']
    assert [r['epoch'] for r in epochs] == [0, 1, 2]
    assert {'triplet', 'alignment', 'alpha', 'lr'} <= set(steps[0])
    assert {'val_R@1', 'val_R@5', 'teacher_val_R@1'} <= set(epochs[0])
    assert epochs[-1]['val_queries'] > 0
    # F_d and alpha moved; the base is untouched (its fingerprint is in the checkpoint).
    model = load_base('tiny')
    cfg = load_dad(model, full)
    assert cfg['preprocess'] == {'image_size': [56, 56], 'resize': 'tensor',
                                 'max_depth': 60.0, 'depth_norm': 'metric'}
    assert float(model.alpha.detach()) != pytest.approx(0.01, abs=1e-6)

    # One epoch, then --resume to two: identical weights to the uninterrupted run.
    half = train(config(loops, epochs=1), tmp_path / 'half', progress=False)
    assert main(['train', '--resume', str(half.parent), '--epochs', '2', '--no-progress']) == 0
    a = torch.load(full, weights_only=True)
    b = torch.load(half, weights_only=True)
    assert torch.equal(a['alpha'], b['alpha'])
    for key in a['depth_embed']:
        assert torch.equal(a['depth_embed'][key], b['depth_embed'][key])
    log_b = read_log(half.parent / 'log.jsonl')
    losses = [(r['step'], r['loss']) for r in log_b if r['type'] == 'step']
    assert losses == [(r['step'], r['loss']) for r in steps]


def test_teacher_is_never_run_per_step_with_the_cache(loops: list[Path], tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from dad_ros.model import DadModel

    calls = {'teacher_target': 0}
    original = DadModel.teacher_target

    def counting(self, rgb):
        calls['teacher_target'] += 1
        return original(self, rgb)

    monkeypatch.setattr(DadModel, 'teacher_target', counting)
    train(config(loops, epochs=1), tmp_path / 'cached', progress=False)
    assert calls['teacher_target'] == 0
    assert list((tmp_path / 'cached' / 'cache').glob('teacher-*.npy'))
    train(config(loops, epochs=1, teacher_cache=False), tmp_path / 'uncached', progress=False)
    steps = [r for r in read_log(tmp_path / 'uncached' / 'log.jsonl') if r['type'] == 'step']
    assert calls['teacher_target'] == len(steps)


def test_rgb_finetune_and_salad_modes_write_loadable_checkpoints(loops: list[Path],
                                                                 tmp_path: Path) -> None:
    from dad_ros.model import fingerprint, load_base, load_rgb_finetune, load_salad

    ft = train(config(loops, mode='rgb-finetune', epochs=1), tmp_path / 'ft', progress=False)
    assert ft.name == 'rgb_finetuned.pt'
    model = load_base('tiny')
    before = model.backbone.patch_embed.proj.weight.clone()
    load_rgb_finetune(model, ft)
    assert not torch.equal(before, model.backbone.patch_embed.proj.weight)

    sal = train(config(loops, mode='salad', epochs=1, places_per_batch=8, views=2,
                       min_positives=2), tmp_path / 'salad', progress=False)
    assert sal.name == 'salad.ckpt'
    trained = load_salad(sal)
    assert trained.descriptor_dim == load_base('tiny').descriptor_dim
    assert fingerprint(trained) != load_base('tiny').base_fingerprint
    log = read_log(tmp_path / 'salad' / 'log.jsonl')
    assert any('ms_loss' in r for r in log if r['type'] == 'step')


def test_missing_poses_fail_before_training(tmp_path: Path) -> None:
    seq = tmp_path / 'noposes'
    frames = loop_frames(n=12)
    for f in frames:
        f.pose = None
    write_sequence(frames, seq)
    with pytest.raises(BagDataError, match='no pose'):
        train(TrainConfig(sequences=[str(seq)], base='tiny', image_size=[56, 56]),
              tmp_path / 'run', progress=False)
    assert not (tmp_path / 'run' / 'dad.pt').exists()


def test_missing_depth_fails_in_dad_mode(tmp_path: Path) -> None:
    seq = tmp_path / 'nodepth'
    write_sequence(loop_frames(n=12, depth=False), seq)
    with pytest.raises(BagDataError, match='no depth'):
        train(TrainConfig(sequences=[str(seq)], base='tiny', image_size=[56, 56]),
              tmp_path / 'run', progress=False)


def test_no_positives_fail_with_advice(tmp_path: Path) -> None:
    seq = tmp_path / 'small'
    write_sequence(loop_frames(n=12, radius=5.0), seq)  # 31 m around: nothing beyond 50 m
    with pytest.raises(BagDataError, match='no training anchor'):
        train(TrainConfig(sequences=[str(seq)], base='tiny', image_size=[56, 56]),
              tmp_path / 'run', progress=False)


def test_bad_base_and_base_mismatch_on_resume(loops: list[Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(CheckpointError, match='neither an existing checkpoint'):
        train(config(loops, base='no-such-model'), tmp_path / 'x', progress=False)
    from dad_ros.model import build_model, save_salad

    base_file = tmp_path / 'base.ckpt'
    save_salad(build_model('tiny', seed=0), base_file)
    run = tmp_path / 'run'
    train(config(loops, epochs=1, base=str(base_file)), run, progress=False)
    with pytest.raises(ConfigError, match='cannot change lr'):
        train(config(loops, epochs=2, lr=0.5, base=str(base_file)), run, resume=True,
              progress=False)
    save_salad(build_model('tiny', seed=1), base_file)  # the base file changed since
    with pytest.raises(CheckpointError, match='trained on base'):
        train(config(loops, epochs=2, base=str(base_file)), run, resume=True, progress=False)
    capsys.readouterr()  # the runs above reported their precision
    code = main(['train', '--sequence', str(loops[0]), '--base', 'tiny', '--image-size', '55',
                 '--out', str(tmp_path / 'y')])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and 'multiples of the patch size' in err


def test_config_is_written_next_to_checkpoints(loops: list[Path], tmp_path: Path) -> None:
    code = main(['train', '--sequence', *map(str, loops[:2]), '--base', 'tiny', '--image-size',
                 '56', '--epochs', '1', '--lr', '0.003', '--out', str(tmp_path / 'r'),
                 '--no-progress', '--threads', '1'])
    assert code == 0
    saved = TrainConfig.from_yaml(tmp_path / 'r' / 'config.yaml')
    assert saved.lr == 0.003 and saved.sequences == [str(p) for p in loops[:2]]
    payload = torch.load(tmp_path / 'r' / 'dad.pt', weights_only=True)
    assert payload['config']['lr'] == 0.003
    json.dumps(payload['config'])
    assert np.isfinite(float(payload['alpha']))


def test_runs_sharing_a_cache_dir_decode_each_traversal_once(
        loops: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dad_ros.data.source as source

    opened: list[str] = []
    real = source.open_frames

    def counting(path: str, **options: object) -> object:
        opened.append(Path(path).name)
        return real(path, **options)

    monkeypatch.setattr(source, 'open_frames', counting)
    shared = tmp_path / 'cache'
    runs = {name: tmp_path / name for name in ('ft', 'dad', 'dad-fp32', 'dad-new-data')}
    train(config(loops, mode='rgb-finetune', epochs=1, cache_dir=str(shared)), runs['ft'],
          progress=False)
    assert sorted(opened) == sorted(p.name for p in loops)  # one read per traversal
    train(config(loops, epochs=1, cache_dir=str(shared), precision='bf16'), runs['dad'],
          progress=False)
    assert len(opened) == 2 * len(loops)  # DAD reads again for the depth alone, not the RGB
    train(config(loops, epochs=1, cache_dir=str(shared), precision='fp32', seed=1),
          runs['dad-fp32'], progress=False)
    assert len(opened) == 2 * len(loops)  # everything cached
    assert not any((run / 'cache').exists() for run in runs.values())
    assert len([p for p in shared.iterdir() if p.is_dir()]) == len(loops)
    # the teacher cache is keyed by the precision and stored at it: bf16 takes half
    teachers = {read_log(runs[r] / 'log.jsonl')[0]['precision']: r for r in ('dad', 'dad-fp32')}
    assert set(teachers) == {'bf16', 'fp32'}
    stored = sorted((np.load(p) for p in shared.glob('teacher-*.npy')), key=lambda a: a.nbytes)
    assert [a.dtype for a in stored] == [np.int16, np.float32]  # bf16 bit patterns
    assert stored[0].shape == stored[1].shape and 2 * stored[0].nbytes == stored[1].nbytes
    # a traversal regenerated with as many frames is new data: new frames, new teacher cache
    data = tmp_path / 'data'
    copies = [data / p.name for p in loops]
    for src, dst in zip(loops, copies, strict=True):
        shutil.copytree(src, dst)
    train(config(copies, epochs=1, cache_dir=str(shared), precision='fp32'),
          tmp_path / 'copy', progress=False)
    assert len(opened) == 3 * len(loops)  # another path: another signature
    shutil.rmtree(copies[0])
    write_sequence(loop_frames(seed=7), copies[0])
    opened.clear()
    train(config(copies, epochs=1, cache_dir=str(shared), precision='fp32'),
          runs['dad-new-data'], progress=False)
    assert opened == [copies[0].name]
    assert len(list(shared.glob('teacher-*.npy'))) == 4


def test_augmented_run_trains_differently_and_resumes_exactly(loops: list[Path],
                                                              tmp_path: Path) -> None:
    plain = torch.load(train(config(loops, epochs=1), tmp_path / 'plain', progress=False),
                       weights_only=True)
    full = train(config(loops, augment=0.5), tmp_path / 'full', progress=False)
    half = train(config(loops, augment=0.5, epochs=1), tmp_path / 'half', progress=False)
    a1 = torch.load(half, weights_only=True)
    assert not torch.equal(a1['alpha'], plain['alpha'])  # the augmented images were seen
    assert main(['train', '--resume', str(half.parent), '--epochs', '2', '--no-progress']) == 0
    a, b = torch.load(full, weights_only=True), torch.load(half, weights_only=True)
    assert torch.equal(a['alpha'], b['alpha'])
    for key in a['depth_embed']:
        assert torch.equal(a['depth_embed'][key], b['depth_embed'][key])
