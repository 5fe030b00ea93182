"""Encode time on a shared CPU: each backend and thread setting with 0, 1, 2 busy processes.

Every variant runs in a fresh child process (OpenMP reads its wait policy once, at start),
encodes batch-1 frames of the ViT-B/14 SALAD teacher at 322 px (random weights) and reports
the median. Busy processes are plain Python loops, one per core they take. The table gives
ms/frame per load level and the slowdown against the quiet machine; `policy` is what
`apply_thread_policy(0)` + `Encoder(precision='auto', backend='auto')` do by default.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

#: name -> (backend, precision, torch threads or 0, extra environment, use the policy)
VARIANTS: dict[str, tuple[str, str, int, dict[str, str], bool]] = {
    'torch fp32 2 threads (old default)': ('torch', 'fp32', 2, {}, False),
    'torch bf16 1 thread': ('torch', 'bf16', 1, {}, False),
    'torch bf16 2 threads': ('torch', 'bf16', 2, {}, False),
    'torch bf16 2 threads PASSIVE': ('torch', 'bf16', 2, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'openvino bf16 default threads': ('openvino', 'bf16', 0, {}, False),
    'openvino bf16 1 thread': ('openvino', 'bf16', 1, {}, False),
    'policy (auto/auto)': ('auto', 'auto', 0, {}, True),
}


def child(args: argparse.Namespace) -> None:
    backend, precision, threads, _env, policy = VARIANTS[args.child]
    if policy:
        from dad_ros.util.threads import apply_thread_policy

        apply_thread_policy(0)
    import torch

    from dad_ros.model import build_model
    from dad_ros.model.runtime import Encoder

    if not policy and backend == 'torch':
        torch.set_num_threads(threads)
    model = build_model(args.preset, seed=0)
    enc = Encoder(model, precision, backend, num_threads=threads if backend != 'torch' else 0,
                  cache_dir=args.cache_dir, log=lambda _m: None)
    x = torch.randn(1, 3, args.image_size, args.image_size)
    for _ in range(2):
        enc.teacher(x)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        enc.teacher(x)
        times.append((time.perf_counter() - start) * 1000)
    print(json.dumps({'ms': statistics.median(times), 'tag': enc.tag,
                      'threads': torch.get_num_threads()}))


def busy(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]


def measure(name: str, args: argparse.Namespace) -> float:
    env = {**os.environ, **VARIANTS[name][3]}
    env.pop('OMP_NUM_THREADS', None)
    if 'OMP_WAIT_POLICY' not in VARIANTS[name][3]:
        env.pop('OMP_WAIT_POLICY', None)
    cmd = [sys.executable, __file__, '--child', name, '--preset', args.preset, '--image-size',
           str(args.image_size), '--repeats', str(args.repeats), '--cache-dir', args.cache_dir]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])['ms'])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', default='vitb14')
    parser.add_argument('--image-size', type=int, default=322)
    parser.add_argument('--repeats', type=int, default=5, help='timed encodes per child')
    parser.add_argument('--busy', type=int, nargs='+', default=[0, 1, 2],
                        help='busy processes per round')
    parser.add_argument('--variants', nargs='+', default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument('--cache-dir', default=None, help='OpenVINO cache (default: temp)')
    parser.add_argument('--child', default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    tmp = None
    if args.cache_dir is None:
        tmp = tempfile.TemporaryDirectory()
        args.cache_dir = tmp.name
    for name in args.variants:  # convert once, untimed, so no round pays for it
        if VARIANTS[name][0] != 'torch':
            measure(name, argparse.Namespace(**{**vars(args), 'repeats': 1}))
    table: dict[str, dict[int, float]] = {name: {} for name in args.variants}
    for n in args.busy:
        procs = busy(n)
        try:
            time.sleep(0.5)
            for name in args.variants:
                table[name][n] = measure(name, args)
                print(f'  busy {n}: {name}: {table[name][n]:.1f} ms', file=sys.stderr)
        finally:
            for p in procs:
                p.kill()
                p.wait()
    print(f'{args.preset} {args.image_size}x{args.image_size}, batch 1, median of '
          f'{args.repeats}, {os.cpu_count()} cores')
    head = ' | '.join(f'{n} busy ms' for n in args.busy)
    slow = ' | '.join(f'{n} busy / quiet' for n in args.busy if n)
    print(f'| variant | {head} | {slow} |')
    print('| --- |' + ' --- |' * (len(args.busy) + len([n for n in args.busy if n])))
    for name, row in table.items():
        quiet = row.get(0)
        cells = ' | '.join(f'{row[n]:.0f}' for n in args.busy)
        ratios = ' | '.join(f'{row[n] / quiet:.2f}' if quiet else '' for n in args.busy if n)
        print(f'| {name} | {cells} | {ratios} |')
    if tmp is not None:
        tmp.cleanup()


if __name__ == '__main__':
    main()
