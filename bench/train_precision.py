"""DAD trained in bf16 against DAD trained in fp32, same data and seeds (prints figures only).

1. A demo-like synthetic forest (`dad_ros synth`, the demo's 600 m loop at 160x120): A-01..A-03
   and A-05 train, A-04 validates, A-06 is held out.
2. For each training seed, DAD on the bundled base (`models/dad_ros_demo_salad.ckpt`; `--lr`,
   default 1e-2; cross-traversal positives, 126 px) twice, `--precision fp32` and
   `--precision bf16`, side by side (one thread each, one shared frame cache), so both see the
   same machine load. Training is chaotic: bf16's rounding sends a run down another path, much
   as another seed does, so the seeds give the spread a difference must be judged against.
3. `dad_ros eval` (intra + inter, fp32 torch: the reference numerics) of every checkpoint on
   the validation and held-out traversals.
4. One DAD training step (student forward and backward through the frozen ViT to F_d and
   alpha) of a larger preset (default vitb14 at 224 px, batch 8), fp32 against bf16 with the
   frozen weights in bf16, interleaved, median of --step-repeats: where bf16's speed shows
   (the demo's tiny model is too small for the matrix units to matter).

Run: .venv/bin/python bench/train_precision.py [--seeds 0 1 2] [--epochs E] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRECISIONS = ('fp32', 'bf16')


def dad_ros(*argv: str) -> list[str]:
    return [sys.executable, '-m', 'dad_ros.cli', *argv]


def run(cmd: list[str]) -> None:
    if subprocess.run(cmd, check=False).returncode != 0:
        sys.exit(f'failed: {" ".join(cmd)}')


def records(run_dir: Path, kind: str) -> list[dict]:
    lines = (run_dir / 'log.jsonl').read_text().splitlines()
    return [r for r in map(json.loads, filter(None, lines)) if r['type'] == kind]


def train_pair(root: Path, bags: dict[str, str], base: Path, seed: int, epochs: int,
               lr: float) -> None:
    """Both precisions of one seed at once (one thread each)."""
    common = ['--base', str(base), '--image-size', '126', '--epochs', str(epochs), '--lr',
              str(lr), '--exclude-adjacent-s', '30', '--anchor-every', '2', '--seed', str(seed),
              '--device', 'cpu', '--threads', '1', '--val-threshold', '25', '--no-progress',
              '--cache-dir', str(root / 'cache')]
    train = [bags['A-01'], bags['A-02'], bags['A-03'], bags['A-05']]
    env = {**os.environ, 'OMP_NUM_THREADS': '1'}
    jobs = [subprocess.Popen(dad_ros('train', '--bag', *train, '--val-bag', bags['A-04'],
                                     '--precision', p, '--out', str(root / f'{p}-s{seed}'),
                                     *common), env=env)
            for p in PRECISIONS]
    if any(job.wait() != 0 for job in jobs):
        sys.exit('a training run failed')


def evaluate(root: Path, bags: dict[str, str], base: Path, name: str) -> dict:
    out = root / f'eval-{name}'
    run(dad_ros('eval', '--bag', bags['A-04'], bags['A-06'], '--base', str(base), '--dad',
                str(root / name / 'dad.pt'), '--protocol', 'both', '--stride', '1',
                '--time-window', '100', '--threshold', '25', '--image-size', '126', '--device',
                'cpu', '--precision', 'fp32', '--backend', 'torch', '--threads', '1',
                '--no-progress', '--examples', '0', '--cache-dir', str(root / 'eval-cache'),
                '--out', str(out)))
    return json.loads((out / 'results.json').read_text())


def step_times(preset: str, size: int, batch: int, repeats: int) -> dict[str, float]:
    """Median seconds of one DAD step per precision (interleaved repeats, one thread)."""
    import torch

    from dad_ros.model import build_model
    from dad_ros.train.config import TrainConfig
    from dad_ros.train.modes import get_mode
    from dad_ros.train.precision import StepPrecision

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    rgb = torch.randn(batch, 3, size, size, generator=g)
    depth = torch.rand(batch, 1, size, size, generator=g)
    models = {}
    for p in PRECISIONS:
        model = build_model(preset, seed=0)
        get_mode('dad').trainable(model, TrainConfig(base=preset))
        StepPrecision('cpu', p).reduce_frozen(model)
        models[p] = model

    def step(p: str) -> float:
        model, precision = models[p], StepPrecision('cpu', p)
        t0 = time.perf_counter()
        with precision.autocast():
            z = model.student(rgb, depth)
        z.square().sum().backward()
        return time.perf_counter() - t0

    times: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    for p in PRECISIONS:
        step(p)  # warm-up
    for _ in range(repeats):
        for p in PRECISIONS:
            times[p].append(step(p))
    return {p: statistics.median(t) for p, t in times.items()}


def pair(a: float | None, b: float | None, digits: int) -> str:
    """'a / b' (None: '-', a recall with no query)."""
    return ' / '.join('-' if v is None else f'{v:.{digits}f}' for v in (a, b))


def mean_of(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.mean(known) if known else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=390, help='frames per traversal')
    parser.add_argument('--epochs', type=int, default=5, help='DAD epochs (the demo: 5)')
    parser.add_argument('--lr', type=float, default=1e-2, help='DAD learning rate (F_d, alpha)')
    parser.add_argument('--forest-seed', type=int, default=1, help='forest seed (the demo: 1)')
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2],
                        help='training seeds (the demo: 0)')
    parser.add_argument('--base', type=Path, default=ROOT / 'models' / 'dad_ros_demo_salad.ckpt')
    parser.add_argument('--step-preset', default='vitb14', help="'' skips the step timing")
    parser.add_argument('--step-size', type=int, default=224)
    parser.add_argument('--step-batch', type=int, default=8)
    parser.add_argument('--step-repeats', type=int, default=3)
    parser.add_argument('--out', type=Path, default=None, help='keep everything here')
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix='dad_precision_'))
    if args.out and root.exists():
        shutil.rmtree(root)
    bags = {f'A-{i:02d}': str(root / 'A' / f'A-{i:02d}') for i in range(1, 7)}
    run(dad_ros('synth', '--out', str(root / 'A'), '--seed', str(args.forest_seed),
                '--traversals', '6', '--frames', str(args.frames), '--size', '160x120',
                '--fps', '1', '--speed', '2', '--path-length', '600', '--prefix', 'A'))
    results = {}
    for seed in args.seeds:
        train_pair(root, bags, args.base, seed, args.epochs, args.lr)
        for p in PRECISIONS:
            results[p, seed] = evaluate(root, bags, args.base, f'{p}-s{seed}')
    steps = (step_times(args.step_preset, args.step_size, args.step_batch, args.step_repeats)
             if args.step_preset else None)

    print(f'\n== DAD in bf16 vs fp32: forest seed {args.forest_seed}, {args.frames} frames per '
          f'traversal, {args.epochs} epochs at lr {args.lr:g}, base {args.base.name}, 126 px, '
          'CPU, one thread each, the two precisions of a seed at once')
    print('\nValidation: A-04 queries against the training traversals (25 m), last epoch. '
          'Eval: dad_ros eval (fp32 torch) on A-04 and A-06. R@1 / R@5 (%); epoch: median '
          'training-step time per epoch (s).')
    print('\n| run | seed | validation | eval intra avg | eval inter avg | epoch (s) | alpha |')
    print('|---|---|---|---|---|---|---|')
    keys = ('val_R@1', 'val_R@5', 'intra_R@1', 'intra_R@5', 'inter_R@1', 'inter_R@5', 'epoch_s')
    rows: dict[str, list[dict[str, float | None]]] = {p: [] for p in PRECISIONS}
    base_row = None
    for seed in args.seeds:
        for p in PRECISIONS:
            epochs = records(root / f'{p}-s{seed}', 'epoch')
            res = results[p, seed]
            row = {'val_R@1': epochs[-1]['val_R@1'], 'val_R@5': epochs[-1]['val_R@5'],
                   'epoch_s': statistics.median(r['train_s'] for r in epochs[1:])}
            for part in ('intra', 'inter'):
                avg = res[part]['dad']['average']
                row[f'{part}_R@1'], row[f'{part}_R@5'] = avg['R@1'], avg['R@5']
            rows[p].append(row)
            base_row = base_row or {f'{part}_R@{k}': res[part]['baseline']['average'][f'R@{k}']
                                    for part in ('intra', 'inter') for k in (1, 5)}
            print(f'| DAD {p} | {seed} | {pair(row["val_R@1"], row["val_R@5"], 1)} | '
                  f'{pair(row["intra_R@1"], row["intra_R@5"], 2)} | '
                  f'{pair(row["inter_R@1"], row["inter_R@5"], 2)} | {row["epoch_s"]:.1f} | '
                  f'{epochs[-1]["alpha"]:.3f} |')
    mean = {p: {k: mean_of([r[k] for r in rows[p]]) for k in keys} for p in PRECISIONS}
    for p in PRECISIONS:
        m = mean[p]
        print(f'| DAD {p} | mean | {pair(m["val_R@1"], m["val_R@5"], 1)} | '
              f'{pair(m["intra_R@1"], m["intra_R@5"], 2)} | '
              f'{pair(m["inter_R@1"], m["inter_R@5"], 2)} | {m["epoch_s"]:.1f} | |')
    assert base_row is not None
    print(f'| frozen base | | | {pair(base_row["intra_R@1"], base_row["intra_R@5"], 2)} | '
          f'{pair(base_row["inter_R@1"], base_row["inter_R@5"], 2)} | | |')
    if len(args.seeds) > 1:
        print('\nbf16 - fp32 of the means, against the spread (standard deviation) of fp32 '
              'over the seeds:')
        for k in keys[:-1]:
            known = [v for v in (r[k] for r in rows['fp32']) if v is not None]
            a, b = mean['bf16'][k], mean['fp32'][k]
            if a is None or b is None or len(known) < 2:
                continue
            print(f'  {k}: {a - b:+.2f} (fp32 spread {statistics.stdev(known):.2f})')
    t16, t32 = mean['bf16']['epoch_s'], mean['fp32']['epoch_s']
    assert t16 is not None and t32 is not None
    print(f'bf16 / fp32 epoch time (tiny demo model): {t16 / t32:.2f}')
    if steps is not None:
        print(f'\nOne DAD step, {args.step_preset} at {args.step_size} px, batch '
              f'{args.step_batch}, one thread: fp32 {steps["fp32"]:.2f} s, bf16 '
              f'{steps["bf16"]:.2f} s, bf16 / fp32 {steps["bf16"] / steps["fp32"]:.2f}')
    print(f'outputs in {root}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
