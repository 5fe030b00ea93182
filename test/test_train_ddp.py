"""`dad_ros train` under torchrun: two CPU processes (gloo) train one model with DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_eval_data import write_loops

from dad_ros.model import build_model, load_dad


def steps_per_epoch(run: Path) -> int:
    lines = [json.loads(line) for line in (run / 'log.jsonl').read_text().splitlines()]
    epochs = [r for r in lines if r['type'] == 'epoch' and r['epoch'] == 1]
    return int(epochs[0]['step'])


def train_cmd(seqs: list[Path], out: Path) -> list[str]:
    # fp32: the comparison is to float32 resolution (in bf16 the two ranks' half batches round
    # differently: 4.7e-5 apart after one epoch, above the bound below).
    return ['-m', 'dad_ros.cli', 'train', '--sequence', *map(str, seqs), '--base', 'tiny',
            '--image-size', '56', '--epochs', '1', '--out', str(out), '--no-progress',
            '--threads', '1', '--device', 'cpu', '--val-holdout', 'none', '--precision', 'fp32']


@pytest.mark.slow
def test_torchrun_two_processes_train_the_same_model_as_one(tmp_path: Path) -> None:
    """The batch is global: two ranks split each batch, DDP averages, the maths is unchanged."""
    seqs = write_loops(tmp_path / 'data', count=3)
    env = {**os.environ, 'OMP_NUM_THREADS': '1'}
    single = subprocess.run([sys.executable, *train_cmd(seqs, tmp_path / 'one')], env=env,
                            capture_output=True, text=True, timeout=300, check=False)
    assert single.returncode == 0, single.stderr
    torchrun = [sys.executable, '-m', 'torch.distributed.run', '--standalone',
                '--nproc_per_node=2']
    double = subprocess.run([*torchrun, *train_cmd(seqs, tmp_path / 'two')], env=env,
                            capture_output=True, text=True, timeout=300, check=False)
    assert double.returncode == 0, double.stderr[:3000]
    assert double.stdout.count('checkpoint:') == 1
    assert steps_per_epoch(tmp_path / 'two') == steps_per_epoch(tmp_path / 'one')
    one = torch.load(tmp_path / 'one' / 'dad.pt', weights_only=True)
    two = torch.load(tmp_path / 'two' / 'dad.pt', weights_only=True)
    assert float(one['alpha']) != pytest.approx(0.01)
    torch.testing.assert_close(two['alpha'], one['alpha'], rtol=1e-4, atol=1e-6)
    for key, value in one['depth_embed'].items():
        torch.testing.assert_close(two['depth_embed'][key], value, rtol=1e-3, atol=1e-5)
    model = build_model('tiny', seed=0)
    load_dad(model, tmp_path / 'two' / 'dad.pt')


def _agree(rank: int, port: int, flags: list[bool], out: str) -> None:
    from dad_ros.train.distributed import Dist, all_agree

    torch.distributed.init_process_group('gloo', init_method=f'tcp://127.0.0.1:{port}',
                                         rank=rank, world_size=len(flags))
    try:
        Path(out, f'{rank}.txt').write_text(str(all_agree(flags[rank], Dist(rank, len(flags)))))
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_ranks_agree_on_a_cache_only_one_of_them_found(tmp_path: Path) -> None:
    """A shared cache written between two ranks' checks: neither may skip the collective."""
    import socket

    import torch.multiprocessing as mp

    for flags in ([True, False], [True, True]):
        with socket.socket() as s:
            s.bind(('127.0.0.1', 0))
            port = s.getsockname()[1]
        mp.spawn(_agree, args=(port, flags, str(tmp_path)), nprocs=2, join=True)
        answers = {(tmp_path / f'{r}.txt').read_text() for r in range(2)}
        assert answers == {str(all(flags))}
