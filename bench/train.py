"""Benchmark of training and evaluation on the synthetic forest (prints figures, asserts nothing).

1. Three forests from `dad_ros synth`: F (only for the base), A (six training traversals plus
   A-04 held out) and B (held out entirely).
2. A base model trained from the random `tiny` preset with `--mode salad` on forest F (a random
   ViT gives near-constant descriptors, so it is no fair baseline), then frozen.
3. DAD (the proof recipe of test/test_train_integration.py: lr 1e-2 for F_d and alpha,
   cross-traversal positives with --exclude-adjacent-s 30) and the RGB fine-tuned baseline on
   A's training traversals; DAD twice more for two epochs, with the teacher cache and
   recomputing the teacher every step, for the time ratio.
4. `dad_ros eval` (intra + inter) on A (training and held-out traversals) and on B; the table,
   and the per-epoch validation R@1 on A-04 (DAD against its frozen teacher).

Run: .venv/bin/python bench/train.py [--frames N] [--size WxH] [--epochs E] [--seed S] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from dad_ros.cli import main as cli


def run(argv: list[str]) -> None:
    code = cli(argv)
    if code != 0:
        sys.exit(f'command failed ({code}): dad_ros {" ".join(argv)}')


def read(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / 'log.jsonl').read_text().splitlines()]


def epoch_times(run_dir: Path) -> list[float]:
    return [r['train_s'] for r in read(run_dir) if r['type'] == 'epoch' and r['epoch'] > 0]


def val_curve(run_dir: Path) -> list[float]:
    return [r['val_R@1'] for r in read(run_dir) if r['type'] == 'epoch']


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=100, help='frames per traversal')
    parser.add_argument('--size', default='112x84', help='rendered image size WxH')
    parser.add_argument('--epochs', type=int, default=8, help='training epochs per model')
    parser.add_argument('--seed', type=int, default=1, help='seed of forest A')
    parser.add_argument('--out', type=Path, default=None, help='keep everything here')
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix='dad_bench_'))
    if args.out and root.exists():
        shutil.rmtree(root)
    px = args.size.split('x')[1]
    t0 = time.perf_counter()
    for forest, seed, count in (('F', 11, 4), ('A', args.seed, 7), ('B', 7, 3)):
        run(['synth', '--out', str(root / forest), '--seed', str(seed), '--traversals',
             str(count), '--frames', str(args.frames), '--size', args.size, '--path-length',
             '150', '--format', 'wildcross', '--prefix', forest])
    f = [str(root / 'F' / f'F-0{i}') for i in range(1, 5)]
    a = [str(root / 'A' / f'A-0{i}') for i in range(1, 8)]
    b = [str(root / 'B' / f'B-0{i}') for i in range(1, 4)]
    held_out = a[3]
    train_seqs = [s for s in a if s != held_out]
    common = ['--image-size', px, '--positive-radius', '3', '--negative-radius', '15',
              '--val-threshold', '5', '--warmup-epochs', '0.5', '--no-progress']
    run(['train', '--sequence', *f, '--base', 'tiny', '--mode', 'salad', '--epochs',
         str(args.epochs), '--lr', '1e-3', '--places-per-batch', '16', '--views', '2',
         '--min-positives', '2', '--val-holdout', 'none', '--out', str(root / 'base'), *common])
    base = str(root / 'base' / 'salad.ckpt')
    triplet = ['--batch-size', '16', '--negatives', '2', '--negative-pool', '5',
               '--exclude-adjacent-s', '30', '--val-sequence', held_out]
    run(['train', '--sequence', *train_seqs, '--base', base, '--epochs', str(args.epochs),
         '--lr', '1e-2', '--out', str(root / 'dad'), *triplet, *common])
    run(['train', '--sequence', *train_seqs, '--base', base, '--mode', 'rgb-finetune',
         '--epochs', str(args.epochs), '--lr', '1e-3', '--out', str(root / 'rgbft'), *triplet,
         *common])
    timing = {}
    for name, flag in (('cached', '--teacher-cache'), ('recomputed', '--no-teacher-cache')):
        run(['train', '--sequence', *train_seqs, '--base', base, '--epochs', '2', '--lr', '1e-2',
             flag, '--out', str(root / f'time_{name}'), *triplet, *common])
        timing[name] = min(epoch_times(root / f'time_{name}'))
    train_done = time.perf_counter()
    proto = ['--threshold', '5', '--time-window', '20', '--stride', '1', '--min-database', '10',
             '--image-size', px, '--no-progress']
    for forest, seqs in (('A', a), ('B', b)):
        run(['eval', '--sequence', *seqs, '--base', base, '--dad', str(root / 'dad' / 'dad.pt'),
             '--rgb-finetuned', str(root / 'rgbft' / 'rgb_finetuned.pt'), '--out',
             str(root / f'eval_{forest}'), *proto])
    print('\n== dad_ros training/evaluation benchmark (synthetic forest, tiny model, CPU)')
    print(f'frames per traversal {args.frames}, image {args.size}, epochs {args.epochs}; '
          f'base trained on forest F; forest A (seed {args.seed}): A-01..A-03, A-05..A-07 '
          'train, A-04 held out; forest B: all held out')
    print('\n-- validation R@1 on A-04 (queries) against the training traversals, within 5 m')
    print('| epoch | ' + ' | '.join(str(e) for e in range(args.epochs + 1)) + ' |')
    print('|---|' + '---|' * (args.epochs + 1))
    for name in ('dad', 'rgbft'):
        val = val_curve(root / name)
        print(f'| {name} | ' + ' | '.join(f'{v:.1f}' for v in val) + ' |')
    teacher = [r for r in read(root / 'dad') if r['type'] == 'epoch'][0]['teacher_val_R@1']
    print(f'| frozen base | {teacher:.1f} |' + ' |' * args.epochs)
    for forest in ('A', 'B'):
        print(f'\n-- forest {forest}')
        print((root / f'eval_{forest}' / 'table.md').read_text())
    ratio = timing['cached'] / timing['recomputed']
    print(f'time per DAD epoch (training steps): teacher cache {timing["cached"]:.2f} s, '
          f'teacher recomputed every step {timing["recomputed"]:.2f} s, ratio {ratio:.2f} '
          '(target <= 0.6)')
    print(f'wall time: training {train_done - t0:.0f} s, evaluation '
          f'{time.perf_counter() - train_done:.0f} s; outputs in {root}')


if __name__ == '__main__':
    main()
