"""Encode time on a shared CPU: each backend and thread setting with 0, 1, 2 busy processes.

Every variant lives in its own child process (OpenMP reads its wait policy once, at start)
that encodes batch-1 frames of the ViT-B/14 SALAD teacher at 322 px (random weights) when
asked. Rounds go over every (load level, variant) cell, rotating the variant order, so load
from other processes on the machine spreads over all cells; the median over rounds is
reported. Busy processes are plain Python loops, one per core they take. The table gives
ms/frame per load level and the slowdown against no busy process; `policy` is what
`apply_thread_policy(0)` + `Encoder(precision='auto', backend='auto')` do by default.
The "started on free / busy cores" rows fix the load the policy reads at start (its plan), so
each plan is timed at every load level.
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
    'openvino bf16 pinned': ('openvino', 'bf16', 0, {'OV_PROPS': 'ENABLE_CPU_PINNING=YES'},
                             False),
    'openvino bf16 TBB auto partitioner': ('openvino', 'bf16', 0,
                                           {'OV_PROPS': 'TBB_PARTITIONER=AUTO'}, False),
    'torch fp32 1 thread PASSIVE': ('torch', 'fp32', 1, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'torch fp32 2 threads PASSIVE': ('torch', 'fp32', 2, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'openvino fp32 default threads': ('openvino', 'fp32', 0, {}, False),
    'openvino fp32 1 thread': ('openvino', 'fp32', 1, {}, False),
    'openvino fp32 pinned (before)': ('openvino', 'fp32', 0,
                                      {'OV_PROPS': 'ENABLE_CPU_PINNING=YES'}, False),
    'openvino fp32 3 threads': ('openvino', 'fp32', 3, {}, False),
    'openvino fp32 4 threads': ('openvino', 'fp32', 4, {}, False),
    'torch fp32 3 threads PASSIVE': ('torch', 'fp32', 3, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'torch fp32 4 threads PASSIVE': ('torch', 'fp32', 4, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'torch fp32 6 threads PASSIVE': ('torch', 'fp32', 6, {'OMP_WAIT_POLICY': 'PASSIVE'}, False),
    'torch fp32 4 threads': ('torch', 'fp32', 4, {}, False),
    'policy (auto/auto)': ('auto', 'auto', 0, {}, True),
    'policy (auto/auto) started on free cores': ('auto', 'auto', 0, {'BENCH_LOAD': '0.0'}, True),
    'policy (auto/auto) started on busy cores': ('auto', 'auto', 0, {'BENCH_LOAD': '1.0'}, True),
}


def child(args: argparse.Namespace) -> None:
    """Build one variant, then time `n` encodes per line read from stdin ('quit' ends)."""
    backend, precision, threads, _env, policy = VARIANTS[args.child]
    if policy:
        from dad_ros.util.threads import apply_thread_policy

        apply_thread_policy(0)
        if os.environ.get('BENCH_LOAD'):  # the load the policy sees at start, not this cell's
            from dad_ros.model import runtime

            runtime.load_per_core = lambda: float(os.environ['BENCH_LOAD'])
    import torch

    from dad_ros.model import build_model
    from dad_ros.model.runtime import Encoder

    if not policy and backend == 'torch':
        torch.set_num_threads(threads)
    model = build_model(args.preset, seed=0)
    props = dict(kv.split('=') for kv in os.environ.get('OV_PROPS', '').split(',') if kv)
    enc = Encoder(model, precision, backend, num_threads=threads if backend != 'torch' else 0,
                  cache_dir=args.cache_dir, log=lambda _m: None, openvino_properties=props)
    x = torch.randn(1, 3, args.image_size, args.image_size)
    for _ in range(2):
        enc.teacher(x)
    print(json.dumps({'ready': enc.tag}), flush=True)
    for line in sys.stdin:
        if line.strip() == 'quit':
            break
        times = []
        for _ in range(int(line)):
            start = time.perf_counter()
            enc.teacher(x)
            times.append((time.perf_counter() - start) * 1000)
        print(json.dumps({'ms': statistics.median(times)}), flush=True)


class Child:
    """A long-lived measuring process for one variant (its environment set at start)."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        extra = VARIANTS[name][3]
        env = {k: v for k, v in os.environ.items()
               if k not in ('OMP_NUM_THREADS', 'OMP_WAIT_POLICY')}
        env.update(extra)
        cmd = [sys.executable, __file__, '--child', name, '--preset', args.preset,
               '--image-size', str(args.image_size), '--cache-dir', args.cache_dir]
        self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        self._read()

    def _read(self) -> dict:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            msg = 'measuring child died'
            raise RuntimeError(msg)
        return json.loads(line)

    def measure(self, n: int) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f'{n}\n')
        self.proc.stdin.flush()
        return float(self._read()['ms'])

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write('quit\n')
        self.proc.stdin.close()
        self.proc.wait()


def busy(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', default='vitb14')
    parser.add_argument('--image-size', type=int, default=322)
    parser.add_argument('--rounds', type=int, default=5,
                        help='rounds over every (load, variant) cell; the median is reported')
    parser.add_argument('--per-cell', type=int, default=3, help='encodes per cell and round')
    parser.add_argument('--busy', type=int, nargs='+', default=[0, 1, 2],
                        help='busy processes per load level')
    parser.add_argument('--variants', nargs='+', default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument('--cache-dir', default=None, help='OpenVINO cache (default: temp)')
    parser.add_argument('--child', default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    from encoder import cpu_header  # bench/ is this script's own folder

    header = cpu_header()
    tmp = None
    if args.cache_dir is None:
        tmp = tempfile.TemporaryDirectory()
        args.cache_dir = tmp.name
    children = {}
    for name in args.variants:  # one at a time: conversions do not race for the cache
        children[name] = Child(name, args)
    cells: dict[str, dict[int, list[float]]] = {n: {b: [] for b in args.busy}
                                                for n in args.variants}
    names = list(args.variants)
    try:
        for r in range(args.rounds):
            for n in args.busy:
                procs = busy(n)
                try:
                    time.sleep(0.3)
                    for name in names[r % len(names):] + names[:r % len(names)]:
                        cells[name][n].append(children[name].measure(args.per_cell))
                finally:
                    for p in procs:
                        p.kill()
                        p.wait()
            print(f'  round {r + 1}/{args.rounds} done', file=sys.stderr)
    finally:
        for c in children.values():
            c.close()
    table = {name: {n: statistics.median(v) for n, v in row.items()}
             for name, row in cells.items()}
    print(header)
    print(f'{args.preset} {args.image_size}x{args.image_size}, batch 1, median over '
          f'{args.rounds} interleaved rounds of {args.per_cell} encodes, {os.cpu_count()} cores')
    head = ' | '.join(f'{n} busy ms' for n in args.busy)
    slow = ' | '.join(f'{n} busy / quiet' for n in args.busy if n)
    print(f'| variant | {head} | {slow} |')
    print('| --- |' + ' --- |' * (len(args.busy) + len([n for n in args.busy if n])))
    for name, row in table.items():
        quiet = row.get(0)
        cells_txt = ' | '.join(f'{row[n]:.0f}' for n in args.busy)
        ratios = ' | '.join(f'{row[n] / quiet:.2f}' if quiet else '' for n in args.busy if n)
        print(f'| {name} | {cells_txt} | {ratios} |')
    if tmp is not None:
        tmp.cleanup()


if __name__ == '__main__':
    main()
