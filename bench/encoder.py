"""Encoder speed and fidelity per precision and backend, against today's fp32 in the same run.

ViT-B/14 SALAD teacher (random weights) at 322 px on the CPU. Each variant is timed at batch
1 and 8 (median over repeats; measurements interleaved round-robin with a rotating start, so
load from other processes hits every variant alike) and compared with torch fp32 on
synthetic forest frames (min cosine, top-1 agreement of queries from one traversal against
a database from another). The thread policy (`apply_thread_policy`) is applied before torch
starts, as the CLI and node do. The header names the CPU model, its kind for the auto policy
and the load average; `--busy N` adds N busy processes for the whole run. bf16 rows are
left out on CPUs without bf16 units (emulated there, about 6x slower than fp32) unless
`--bf16`. OpenVINO rows: fp32 as the whole encoder in one graph (the default graph), as
the heads graph with the transport in torch, with OpenVINO's own thread choice and with the
throughput hint; INT8 (NNCF, the ViT blocks' Linear layers, 16 forest calibration frames;
`--no-int8` leaves it out); `--skip TEXT` leaves out rows by label. Targets: the default
(auto/auto) path >= 3.5x faster than fp32 at batch 1 on AMX, >= 2.5x on AVX2, with top-1
agreement >= 99%; the plain functional forward row checks the model adds no overhead over
hand-written torch (teacher / plain <= 1.05).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def plain_forward(model: Any, x: Any, pos: Any) -> Any:
    """The fp32 teacher written directly with torch.nn.functional (overhead baseline)."""
    import torch
    import torch.nn.functional as F

    from dad_ros.model.salad import log_sinkhorn_dustbin

    vit, agg = model.backbone, model.aggregator
    cfg = model.config
    p = vit.patch_embed.proj
    t = F.conv2d(x, p.weight, p.bias, stride=cfg.patch_size).flatten(2).transpose(1, 2)
    b, n, dim = t.shape
    t = torch.cat([vit.cls_token.expand(b, -1, -1), t], 1) + pos
    heads = cfg.num_heads
    for blk in vit.blocks:
        h = F.layer_norm(t, (dim,), blk.norm1.weight, blk.norm1.bias, 1e-6)
        qkv = F.linear(h, blk.attn.qkv.weight, blk.attn.qkv.bias)
        q, k, v = qkv.reshape(b, n + 1, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n + 1, dim)
        t = t + blk.ls1.gamma * F.linear(a, blk.attn.proj.weight, blk.attn.proj.bias)
        h = F.layer_norm(t, (dim,), blk.norm2.weight, blk.norm2.bias, 1e-6)
        h = F.gelu(F.linear(h, blk.mlp.fc1.weight, blk.mlp.fc1.bias))
        t = t + blk.ls2.gamma * F.linear(h, blk.mlp.fc2.weight, blk.mlp.fc2.bias)
    t = F.layer_norm(t, (dim,), vit.norm.weight, vit.norm.bias, 1e-6)
    cls, feats = t[:, 0], t[:, 1:]

    def mlp(z: Any, seq: Any) -> Any:
        w1, w2 = seq[0].weight.flatten(1), seq[3].weight.flatten(1)
        return F.linear(F.relu(F.linear(z, w1, seq[0].bias)), w2, seq[3].bias)

    local = mlp(feats, agg.cluster_features).transpose(1, 2)
    scores = mlp(feats, agg.score).transpose(1, 2)
    g = agg.token_features
    glob = F.linear(F.relu(F.linear(cls, g[0].weight, g[0].bias)), g[2].weight, g[2].bias)
    assign = log_sinkhorn_dustbin(scores, agg.dust_bin).exp()[:, :-1]
    v = F.normalize(torch.bmm(local, assign.transpose(1, 2)), dim=1).flatten(1)
    return F.normalize(torch.cat([F.normalize(glob, dim=-1), v], -1), dim=-1)


def build_variants(model: Any, args: argparse.Namespace, cache: str
                   ) -> tuple[dict[str, Callable[[Any], Any]], dict[str, str]]:
    """name -> fn(rgb) returning descriptors; plus notes (compile times, the default)."""
    import torch

    from dad_ros.errors import ConfigError
    from dad_ros.model.runtime import Encoder
    from dad_ros.sim.quantise_frames import ForestCalibration

    quiet = {'log': lambda _m: None, 'cache_dir': cache}
    fns: dict[str, Callable[[Any], Any]] = {}
    notes: dict[str, str] = {}
    fp32 = Encoder(model, 'fp32', 'torch', **quiet)
    fns['torch fp32 (today)'] = fp32.teacher
    pos = model.backbone.position_embedding(args.image_size, args.image_size)

    def plain(x: Any) -> Any:
        with torch.inference_mode():
            return plain_forward(model, x, pos)

    fns['plain F.* forward fp32'] = plain
    compiled_encoders = [('fp32', fp32)]
    if args.bf16:
        def autocast(x: Any) -> Any:
            with torch.inference_mode():
                with torch.autocast('cpu', torch.bfloat16):
                    heads = model.head_outputs(x)
                return model.aggregator.combine(*heads)

        fns['torch bf16 autocast, fp32 weights'] = autocast
        bf16 = Encoder(model, 'bf16', 'torch', **quiet)
        fns['torch bf16 weights'] = bf16.teacher
        compiled_encoders.append(('bf16 weights', bf16))
    if args.compile:
        for label, enc in compiled_encoders:
            net = enc._runner.model
            compiled = torch.compile(lambda x, net=net: net.aggregator.combine(
                *net.head_outputs(x)))
            for bs in args.batch_sizes:  # compile every batch size before timing
                start = time.perf_counter()
                with torch.inference_mode():
                    compiled(torch.zeros(bs, 3, args.image_size, args.image_size))
                notes[f'torch.compile {label} b{bs}'] = f'{time.perf_counter() - start:.0f} s'

            def run(x: Any, fn: Any = compiled) -> Any:
                with torch.inference_mode():
                    return fn(x)

            fns[f'torch.compile {label}'] = run
    ov_variants: list[tuple[str, str, dict[str, str], str | None]] = [
        ('openvino fp32', 'fp32', {}, None),  # the whole encoder in one graph
        ('openvino fp32 heads graph, torch transport', 'fp32', {}, 'heads'),
        # OpenVINO's own thread choice under the latency hint (the old setting)
        ('openvino fp32, its thread choice', 'fp32', {'INFERENCE_NUM_THREADS': '0'}, None),
        # the default hint with OpenVINO's own stream and thread choice
        ('openvino fp32, throughput hint', 'fp32', {'PERFORMANCE_HINT': 'THROUGHPUT',
                                                    'NUM_STREAMS': '0'}, None)]
    if args.bf16:
        ov_variants.append(('openvino bf16', 'bf16', {}, None))
    if args.int8:
        ov_variants.append(('openvino int8', 'int8', {}, None))
    for label, precision, props, graph in ov_variants:
        if any(skip in label for skip in args.skip):
            continue
        try:
            enc = Encoder(model, precision, 'openvino', num_threads=args.threads,
                          openvino_properties=props, openvino_graph=graph,
                          calibration=ForestCalibration() if precision == 'int8' else None,
                          **quiet)
        except ConfigError as err:
            notes[label] = str(err)
            continue
        start = time.perf_counter()
        enc.prepare(['teacher'], [args.image_size])
        notes[f'{label} start-up'] = f'{time.perf_counter() - start:.1f} s'
        fns[label] = enc.teacher
    if any(skip in 'onnxruntime fp32' for skip in args.skip):
        return _default(model, quiet, fns, notes)
    try:
        ort = Encoder(model, 'fp32', 'onnxruntime', num_threads=args.threads, **quiet)
        start = time.perf_counter()
        ort.prepare(['teacher'], [args.image_size])
        notes['onnxruntime fp32 start-up'] = f'{time.perf_counter() - start:.1f} s'
        fns['onnxruntime fp32'] = ort.teacher
    except ConfigError as err:
        notes['onnxruntime fp32'] = str(err)
    return _default(model, quiet, fns, notes)


def _default(model: Any, quiet: dict[str, Any], fns: dict[str, Callable[[Any], Any]],
             notes: dict[str, str]) -> tuple[dict[str, Callable[[Any], Any]], dict[str, str]]:
    """Note which row the default (auto/auto) encoder runs."""
    from dad_ros.model.runtime import Encoder

    default = Encoder(model, 'auto', 'auto', **quiet)
    notes['default (auto/auto)'] = default.describe()
    row = f'{default.backend} {default.precision}'
    notes['default row'] = {'torch fp32': 'torch fp32 (today)',
                            'torch bf16': 'torch bf16 weights'}.get(row, row)
    return fns, notes


def cpu_header() -> str:
    """CPU model, its kind for the auto policy and the load average (for every table)."""
    from dad_ros.model.policy import cpu_kind, load_per_core
    from dad_ros.model.precision import cpu_flags

    name = 'unknown CPU'
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                name = line.partition(':')[2].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    return (f'CPU {name}, {os.cpu_count()} cores, kind {cpu_kind(cpu_flags())}, load average '
            f'{load:.1f} ({load_per_core():.2f} per core) at the start')


def start_busy(count: int) -> list[subprocess.Popen[bytes]]:
    """Busy processes (plain Python loops) that hold `count` cores for the run."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(count)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', default='vitb14', help='architecture (random weights)')
    parser.add_argument('--image-size', type=int, default=322, help='square input side')
    parser.add_argument('--batch-sizes', type=int, nargs='+', default=[1, 8])
    parser.add_argument('--repeats', type=int, default=5, help='timed runs per variant')
    parser.add_argument('--threads', type=int, default=0,
                        help='thread policy count (0: every core, passive wait)')
    parser.add_argument('--frames', type=int, default=64,
                        help='synthetic frames for the fidelity columns (half are queries)')
    parser.add_argument('--compile', action='store_true', help='also time torch.compile')
    parser.add_argument('--bf16', action=argparse.BooleanOptionalAction, default=None,
                        help='time the bf16 rows (default: where the CPU has bf16 units)')
    parser.add_argument('--int8', action=argparse.BooleanOptionalAction, default=True,
                        help='time OpenVINO INT8 (NNCF, ViT Linear layers; needs nncf)')
    parser.add_argument('--skip', nargs='*', default=[], metavar='TEXT',
                        help='leave out OpenVINO / onnxruntime rows whose label has TEXT')
    parser.add_argument('--busy', type=int, default=0, metavar='N',
                        help='busy processes (one core each) running during the whole run')
    args = parser.parse_args()
    from dad_ros.util.threads import apply_thread_policy

    policy = apply_thread_policy(args.threads)
    import numpy as np
    import torch

    from dad_ros.model import Preprocessor, build_model
    from dad_ros.model.fidelity import compare

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from fidelity import embed, forest_frames

    from dad_ros.model.precision import cpu_fast_dtype

    if args.bf16 is None:
        args.bf16 = cpu_fast_dtype('bf16')[0]
    header = cpu_header()
    busy = start_busy(args.busy)
    model = build_model(args.preset, seed=0)
    s = args.image_size
    with tempfile.TemporaryDirectory() as cache:
        fns, notes = build_variants(model, args, cache)
        pre = Preprocessor(image_size=s, num_clusters=model.config.num_clusters)
        frames = forest_frames(args.frames, (320, 240), seed=7)
        descs = {name: [embed(lambda rgb, _d, fn=fn: fn(rgb), part, pre, False)
                        for part in frames] for name, fn in fns.items()}
        ref = descs['torch fp32 (today)']
        fid = {name: compare(ref[0], ref[1], *d) for name, d in descs.items()}
        times: dict[str, dict[int, float]] = {name: {} for name in fns}
        names = list(fns)
        for bs in args.batch_sizes:
            x = torch.randn(bs, 3, s, s, generator=torch.Generator().manual_seed(bs))
            for fn in fns.values():
                fn(x)  # warm-up at this batch size
            runs: dict[str, list[float]] = {k: [] for k in names}
            for r in range(args.repeats):
                for name in names[r % len(names):] + names[:r % len(names)]:
                    start = time.perf_counter()
                    fns[name](x)
                    runs[name].append((time.perf_counter() - start) * 1000 / bs)
            for name in names:
                times[name][bs] = statistics.median(runs[name])
    for proc in busy:
        proc.kill()
        proc.wait()
    base = times['torch fp32 (today)']
    print(header)
    print(f'preset {args.preset}, {s}x{s}, CPU, {policy.reason}, median of {args.repeats}, '
          f'{args.busy} busy processes, fidelity on {args.frames} synthetic forest frames')
    cols = ' | '.join(f'b{bs} ms/frame' for bs in args.batch_sizes)
    ratios = ' / '.join(f'b{bs}' for bs in args.batch_sizes)
    print(f'| variant | {cols} | vs fp32 ({ratios}) | min cosine | top-1 unchanged |')
    print('| --- |' + ' --- |' * (len(args.batch_sizes) + 3))
    for name in names:
        cells = ' | '.join(f'{times[name][bs]:.1f}' for bs in args.batch_sizes)
        rel = ' / '.join(f'{base[bs] / times[name][bs]:.2f}' for bs in args.batch_sizes)
        mark = ' **default**' if name == notes['default row'] else ''
        f = fid[name]
        print(f'| {name}{mark} | {cells} | {rel} | {f.min_cosine:.6f} | '
              f'{100 * f.top1_agreement:.0f}% of {f.queries} |')
    for key, value in notes.items():
        if key != 'default row':
            print(f'{key}: {value}')
    dmax = float(np.abs(descs['plain F.* forward fp32'][0] - ref[0]).max())
    print(f'plain vs teacher max |diff| {dmax:.1e}; teacher / plain at b1 '
          f'{base[1] / times["plain F.* forward fp32"][1]:.3f}' if 1 in base else '')


if __name__ == '__main__':
    main()
