"""Fidelity of every precision and backend against fp32 torch, and the recall they give.

Part 1: min / median cosine to fp32 and top-1 agreement on synthetic forest frames: places
20 m apart along one forest path, the database from one drive, the queries from a drive on
another day (light, season, lateral line), so each query has one true match. Models: the
ViT-B/14 SALAD architecture with random weights at 322 px (the size that matters for
speed), and the bundled demo SALAD (tiny, trained on synthetic forests) at 126 px, teacher
and student (alpha 0.5 so depth matters).

Part 2 (--recall): `dad_ros eval --precision P --backend B` with the demo SALAD on a small
synthetic forest (3 traversals, WildCross protocol, the demo's thresholds), side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from dad_ros.cli import main as cli_main
from dad_ros.errors import ConfigError
from dad_ros.model import Preprocessor, build_model, load_salad
from dad_ros.model.fidelity import compare
from dad_ros.model.runtime import Encoder
from dad_ros.sim.forest import Camera, Forest, camera_pose, plan_traversal

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / 'models' / 'dad_ros_demo_salad.ckpt'
VARIANTS = [('torch', 'bf16'), ('torch', 'fp16'), ('openvino', 'fp32'), ('openvino', 'bf16')]


def forest_frames(count: int, size: tuple[int, int], seed: int) -> tuple[list, list]:
    """count/2 places 20 m apart along one forest path, seen on two forward drives.

    Database: traversal 0; queries: traversal 3 (another day's light and season, its own
    lateral line, starting 10 places later). So each query has one true match and the other
    database entries are other places, as in a map lookup.
    """
    half = count // 2
    forest = Forest(seed=seed, path_length=20.0 * (half + 20))
    cam = Camera(width=size[0], height=size[1])
    out = []
    for index in (3, 0):
        trav = plan_traversal(forest, index, 20.0 * half, 20.0, 'forward')
        frames = []
        for k in range(half):
            x, y, yaw = camera_pose(forest, trav, float(k))
            rgb, depth = forest.render(x, y, yaw, cam, trav.appearance)
            frames.append(SimpleNamespace(rgb=rgb, depth=depth))
        out.append(frames)
    return out[0], out[1]


def embed(run, frames: list, pre: Preprocessor, student: bool, batch: int = 8) -> np.ndarray:
    rows = []
    for i in range(0, len(frames), batch):
        chunk = frames[i:i + batch]
        rgb, depth = pre.batch([f.rgb for f in chunk],
                               [f.depth for f in chunk] if student else None)
        with torch.inference_mode():
            rows.append(np.asarray(run(rgb, depth)))
    return np.concatenate(rows)


def fidelity_rows(label: str, model, size: int, frames: tuple[list, list], kinds: list[str],
                  cache: str) -> list[str]:
    pre = Preprocessor(image_size=size, num_clusters=model.config.num_clusters)
    ref = Encoder(model, 'fp32', 'torch', log=lambda _m: None)
    out = []
    for kind in kinds:
        student = kind == 'student'
        base = [embed(ref, part, pre, student) for part in frames]
        for backend, precision in VARIANTS:
            try:
                enc = Encoder(model, precision, backend, cache_dir=cache, log=lambda _m: None)
            except ConfigError as err:
                out.append(f'| {label} {kind} | {backend} {precision} | not run: {err} | | | | |')
                continue
            start = time.perf_counter()
            got = [embed(enc, part, pre, student) for part in frames]
            secs = time.perf_counter() - start
            fid = compare(base[0], base[1], got[0], got[1])
            out.append(f'| {label} {kind} | {backend} {precision} | {fid.min_cosine:.6f} | '
                       f'{fid.median_cosine:.7f} | {100 * fid.top1_agreement:.1f}% of '
                       f'{fid.queries} | {fid.max_flip_margin:.1e} | {secs:.0f} |')
    return out


def recall_table(work: Path, args: argparse.Namespace) -> list[str]:
    data = work / 'forest'
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(['synth', '--out', str(data), '--seed', '2', '--traversals', '3',
                         '--frames', str(args.recall_frames), '--size', '160x120', '--fps',
                         '1.0', '--speed', '2.0', '--path-length', '300', '--format',
                         'wildcross', '--prefix', 'R'])
    assert code == 0
    seqs = sorted(str(p) for p in data.iterdir() if p.is_dir())
    rows, ref = [], None
    for backend, precision in [('torch', 'fp32'), *VARIANTS]:
        out = work / f'eval-{backend}-{precision}'
        with contextlib.redirect_stdout(io.StringIO()):
            code = cli_main(['eval', '--sequence', *seqs, '--base', str(DEMO), '--image-size',
                             '126', '--threshold', '25', '--time-window', '100',
                             '--precision', precision, '--backend', backend, '--ov-cache',
                             str(work / 'ov'), '--examples', '0', '--no-progress', '--out',
                             str(out)])
        if code != 0:
            rows.append(f'| {backend} {precision} | not run | | |')
            continue
        res = json.loads((out / 'results.json').read_text())
        intra = res['intra']['baseline']['average']
        inter = res['inter']['baseline']['average']
        vals = [intra['R@1'], intra['R@5'], inter['R@1'], inter['R@5']]
        ref = ref or vals
        cells = ['-' if v is None else f'{v:.2f}' for v in vals]
        delta = ' / '.join('-' if v is None or r is None else f'{v - r:+.2f}'
                           for v, r in zip(vals, ref, strict=True))
        rows.append(f'| {backend} {precision} | {cells[0]} / {cells[1]} | '
                    f'{cells[2]} / {cells[3]} | {delta} |')
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--images', type=int, default=200, help='frames (half queries)')
    parser.add_argument('--preset', default='vitb14', help='random-weight architecture')
    parser.add_argument('--image-size', type=int, default=322)
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--recall', action='store_true', help='also run part 2')
    parser.add_argument('--recall-frames', type=int, default=200, help='frames per traversal')
    parser.add_argument('--skip-random', action='store_true', help='only the demo model')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from encoder import cpu_header  # bench/ is this script's own folder

    print(cpu_header())
    frames = forest_frames(args.images, (320, 240), seed=7)
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        if not args.skip_random:
            model = build_model(args.preset, seed=0)
            rows += fidelity_rows(f'{args.preset} random {args.image_size}px', model,
                                  args.image_size, frames, ['teacher'], tmp)
            del model
        demo = load_salad(DEMO)
        with torch.no_grad():
            demo.alpha.fill_(0.5)
        rows += fidelity_rows('demo SALAD 126px', demo, 126, frames, ['teacher', 'student'], tmp)
        print(f'Descriptor fidelity vs torch fp32 ({args.images} synthetic forest frames)')
        print('| model | variant | min cosine | median cosine | top-1 unchanged | '
              'largest fp32 margin of a changed top-1 | s |')
        print('| --- | --- | --- | --- | --- | --- | --- |')
        print('\n'.join(rows))
        if args.recall:
            table = recall_table(Path(tmp), args)
            print('\nWildCross recall, demo SALAD (baseline), synthetic forest, 3 traversals')
            print('| variant | intra R@1 / R@5 | inter R@1 / R@5 | delta vs fp32 |')
            print('| --- | --- | --- | --- |')
            print('\n'.join(table))


if __name__ == '__main__':
    main()
