"""Parity of dad_ros.depth with the authors' Depth Anything V2 code, same weights, same images.

    .venv/bin/python bench/dav2_parity.py --reference-repo PATH [--models tiny,vits,vitb]
        [--sizes 518,266] [--write-fixture test/data/dav2_parity.npz]

PATH is a checkout of DepthAnything/Depth-Anything-V2 (docs/depth.md's table used commit
a561b849). Its code is imported from there at run time and never copied; torchvision, which
their dpt.py imports for `Compose` only, is replaced by a three-line stand-in when absent.

For every model (seeded random weights in the released key layout: `tiny`, and the real
vits / vitb shapes), kind (relative; metric with max depth 20) and input size, both
implementations run on the same images: theirs gets BGR as from cv2.imread, ours the RGB. The
table gives, per map, rel = max|ours - theirs| / max|theirs| (worst and median over the
images) and the largest difference of the preprocessed network input; the bf16 rows are our
bf16 autocast against their float32.

--write-fixture stores the tiny model (float16-exact weights), the images, their network
inputs (sampled) and their outputs, which test/test_depth_parity.py compares against without
their code.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import tempfile
import types
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from dad_ros.depth import DepthEstimator, load_dav2
from dad_ros.depth.config import Dav2Config, resolve_config
from dad_ros.depth.model import random_state

#: (height, width) of the parity images: the spec's size-rule examples (74 x 101 is the
#: half-to-even tie at 518; 266 x 266 is the unresampled 518 x 518 position embedding).
IMAGE_SIZES = [(180, 240), (250, 180), (74, 101), (72, 200), (280, 300), (266, 266)]
#: The fixture's images: small, so the committed outputs are small (2 x 5 and 2 x 3 are
#: size-rule ties at 518 and 266; 37 x 37 becomes 518 x 518 at 518).
FIXTURE_SIZES = [(45, 60), (50, 34), (37, 37), (2, 5), (2, 3)]
FIXTURE_STRIDE = 29
METRIC_MAX_DEPTH = 20.0


def synthetic_image(height: int, width: int, seed: int) -> np.ndarray:
    """uint8 RGB with smooth structure, edges and noise (cubic resizing sees all three)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    channels = []
    for c in range(3):
        f = rng.uniform(2, 9, 2)
        phase = rng.uniform(0, 6.3, 2)
        wave = np.sin(f[0] * 6.3 * x + phase[0]) * np.cos(f[1] * 6.3 * y + phase[1])
        edge = (x + 0.3 * c > 0.5 + 0.2 * y).astype(float)
        channels.append(0.45 * wave + 0.3 * edge + 0.25 * rng.standard_normal((height, width)))
    image = np.stack(channels, axis=-1)
    image = (image - image.min()) / (image.max() - image.min())
    return np.round(image * 255).astype(np.uint8)


# ------------------------------------------------------------------------ their code


def _stub_torchvision() -> None:
    if importlib.util.find_spec('torchvision') is not None:
        return

    class Compose:
        def __init__(self, transforms: list[Any]) -> None:
            self.transforms = transforms

        def __call__(self, sample: Any) -> Any:
            for transform in self.transforms:
                sample = transform(sample)
            return sample

    package = types.ModuleType('torchvision')
    transforms = types.ModuleType('torchvision.transforms')
    transforms.Compose = Compose  # type: ignore[attr-defined]
    package.transforms = transforms  # type: ignore[attr-defined]
    sys.modules['torchvision'] = package
    sys.modules['torchvision.transforms'] = transforms


def load_reference(repo: Path) -> dict[str, tuple[Any, Any, Any]]:
    """(dpt, dinov2, dinov2_layers) modules of the relative and the metric package."""
    _stub_torchvision()
    found: dict[str, tuple[Any, Any, Any]] = {}
    for kind, root in (('relative', repo), ('metric', repo / 'metric_depth')):
        if not (root / 'depth_anything_v2' / 'dpt.py').is_file():
            raise SystemExit(f'{root} has no depth_anything_v2/dpt.py')
        sys.path.insert(0, str(root))
        try:
            dpt, dinov2, layers = (importlib.import_module(f'depth_anything_v2.{name}')
                                   for name in ('dpt', 'dinov2', 'dinov2_layers'))
            found[kind] = (dpt, dinov2, layers)
        finally:
            sys.path.remove(str(root))
            for name in [n for n in sys.modules if n.split('.')[0] == 'depth_anything_v2']:
                del sys.modules[name]
    return found


def reference_model(modules: dict[str, tuple[Any, Any, Any]], config: Dav2Config, kind: str,
                    state: dict[str, torch.Tensor]) -> Any:
    dpt, dinov2, layers = modules[kind]
    kwargs: dict[str, Any] = {'features': config.features,
                              'out_channels': list(config.out_channels)}
    if kind == 'metric':
        kwargs['max_depth'] = METRIC_MAX_DEPTH
    if config.encoder != 'custom':
        model = dpt.DepthAnythingV2(encoder=config.encoder, **kwargs)
    else:  # their classes at a custom width: the ViT as their DINOv2() factory builds it
        model = dpt.DepthAnythingV2(encoder='vits', **kwargs)
        v = config.vit
        model.pretrained = dinov2.DinoVisionTransformer(
            img_size=v.img_size, patch_size=v.patch_size, embed_dim=v.embed_dim, depth=v.depth,
            num_heads=v.num_heads, mlp_ratio=v.mlp_hidden / v.embed_dim,
            block_fn=partial(layers.NestedTensorBlock, attn_class=layers.MemEffAttention),
            init_values=1.0, ffn_layer='mlp', block_chunks=0, num_register_tokens=0,
            interpolate_antialias=False, interpolate_offset=0.1)
        model.depth_head = dpt.DPTHead(v.embed_dim, config.features, False,
                                       out_channels=list(config.out_channels))
        model.intermediate_layer_idx = {'vits': list(config.layers)}
    model.load_state_dict(state, strict=True)
    return model.eval()


# -------------------------------------------------------------------------- comparing


def ours(state: dict[str, torch.Tensor], kind: str, size: int, precision: str,
         tmp: Path) -> DepthEstimator:
    path = tmp / f'{kind}.pth'
    torch.save(state, path)
    max_depth = METRIC_MAX_DEPTH if kind == 'metric' else None
    return DepthEstimator(load_dav2(path, kind, max_depth), size, 'cpu', precision)


def rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(a - ref).max() / max(float(np.abs(ref).max()), 1e-12))


def compare(modules: dict[str, tuple[Any, Any, Any]], name: str, sizes: list[int],
            images: list[np.ndarray], tmp: Path, bf16: bool) -> list[dict[str, Any]]:
    config = resolve_config(name)
    state = random_state(config, seed=1)
    rows = []
    for kind in ('relative', 'metric'):
        theirs = reference_model(modules, config, kind, state)
        for size in sizes:
            mine = ours(state, kind, size, 'fp32', tmp)
            half = ours(state, kind, size, 'bf16', tmp) if bf16 else None
            errs, half_errs, input_diffs = [], [], []
            for rgb in images:
                bgr = np.ascontiguousarray(rgb[:, :, ::-1])
                ref_in = theirs.image2tensor(bgr, size)[0][0].numpy()
                input_diffs.append(float(np.abs(mine.prepare(rgb) - ref_in).max()))
                ref = theirs.infer_image(bgr, size)
                errs.append(rel(mine.infer(rgb), ref))
                if half is not None:
                    half_errs.append(rel(half.infer(rgb), ref))
            row = {'model': name, 'kind': kind, 'size': size, 'maps': len(images),
                   'rel_max': max(errs), 'rel_median': float(np.median(errs)),
                   'input_max_abs': max(input_diffs)}
            if half_errs:
                row['bf16_rel_max'] = max(half_errs)
                row['bf16_rel_median'] = float(np.median(half_errs))
            rows.append(row)
            print_row(row)
    return rows


def print_row(row: dict[str, Any]) -> None:
    bf16 = (f" | {row['bf16_rel_max']:.2e} | {row['bf16_rel_median']:.2e}"
            if 'bf16_rel_max' in row else ' | - | -')
    print(f"| {row['model']} | {row['kind']} | {row['size']} | {row['maps']} | "
          f"{row['rel_max']:.2e} | {row['rel_median']:.2e} | {row['input_max_abs']:.1e}{bf16} |",
          flush=True)


# ---------------------------------------------------------------------------- fixture


def reference_label(repo: Path) -> str:
    """'<repo> @ <commit>' when the checkout is a git work tree, else the path."""
    import subprocess

    result = subprocess.run(['git', '-C', str(repo), 'rev-parse', 'HEAD'], capture_output=True,
                            text=True, check=False)
    return f'{repo} @ {result.stdout.strip()}' if result.returncode == 0 else str(repo)


def write_fixture(modules: dict[str, tuple[Any, Any, Any]], sizes: list[int], out: Path,
                  label: str) -> None:
    """The tiny model's weights, the images, and their code's inputs and outputs."""
    config = resolve_config('tiny')
    state = random_state(config, seed=7, half_exact=True)
    arrays: dict[str, np.ndarray] = {f'weight.{k}': v.half().numpy() for k, v in state.items()}
    images = [synthetic_image(h, w, seed=100 + i) for i, (h, w) in enumerate(FIXTURE_SIZES)]
    for i, rgb in enumerate(images):
        arrays[f'image.{i}'] = rgb
    for kind in ('relative', 'metric'):
        theirs = reference_model(modules, config, kind, state)
        for i, rgb in enumerate(images):
            bgr = np.ascontiguousarray(rgb[:, :, ::-1])
            for size in sizes:
                if kind == 'relative':
                    full = theirs.image2tensor(bgr, size)[0][0].numpy()
                    arrays[f'input_shape.{i}.{size}'] = np.array(full.shape)
                    arrays[f'input_sample.{i}.{size}'] = full[:, ::FIXTURE_STRIDE,
                                                              ::FIXTURE_STRIDE].copy()
                    arrays[f'input_sum.{i}.{size}'] = full.astype(np.float64).sum(axis=(1, 2))
                arrays[f'output.{kind}.{i}.{size}'] = theirs.infer_image(bgr, size)
    meta = {'format': 'dad_ros.dav2-parity-fixture/1', 'encoder': 'tiny', 'seed': 7,
            'sizes': sizes, 'images': len(images), 'max_depth': METRIC_MAX_DEPTH,
            'stride': FIXTURE_STRIDE, 'reference': label, 'torch': torch.__version__,
            'opencv': cv2.__version__, 'numpy': np.__version__}
    arrays['meta'] = np.array(json.dumps(meta))
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)  # type: ignore[arg-type]
    print(f'wrote {out} ({out.stat().st_size / 1024:.0f} KiB)')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--reference-repo', type=Path,
                        default=os.environ.get('DAV2_REFERENCE_REPO') or None,
                        help='checkout of DepthAnything/Depth-Anything-V2 (default: '
                        '$DAV2_REFERENCE_REPO; without either the bench is skipped)')
    parser.add_argument('--models', default='tiny,vits,vitb')
    parser.add_argument('--sizes', default='518,266')
    parser.add_argument('--images', type=int, default=None,
                        help='images per map set (default: all 6 for tiny, 3 otherwise)')
    parser.add_argument('--no-bf16', action='store_true')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--write-fixture', type=Path, default=None)
    parser.add_argument('--json', type=Path, default=None, help='also write the rows here')
    parser.add_argument('--reference-label', default=None,
                        help='how the fixture names the reference (default: path @ git commit)')
    args = parser.parse_args()
    if args.reference_repo is None:  # `make bench` runs every script without arguments
        print('skipped: give --reference-repo (or DAV2_REFERENCE_REPO), a checkout of '
              'DepthAnything/Depth-Anything-V2')
        return 0
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(',')]
    modules = load_reference(args.reference_repo)
    all_images = [synthetic_image(h, w, seed=i) for i, (h, w) in enumerate(IMAGE_SIZES)]
    print(f'torch {torch.__version__}, OpenCV {cv2.__version__}, numpy {np.__version__}, '
          f'{args.threads} thread(s); rel = max|ours - theirs| / max|theirs| per map')
    print('| model | kind | input size | maps | rel max | rel median | input max abs diff '
          '| bf16 rel max | bf16 rel median |')
    print('|---|---|---|---|---|---|---|---|---|')
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(','):
            count = args.images or (len(all_images) if name == 'tiny' else 3)
            rows += compare(modules, name, sizes, all_images[:count], Path(tmp),
                            not args.no_bf16)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.write_fixture is not None:
        label = args.reference_label or reference_label(args.reference_repo)
        write_fixture(modules, sizes, args.write_fixture, label)
    worst = max(r['rel_max'] for r in rows)
    print(f'worst float32 rel error {worst:.2e} (bar 1e-5): {"PASS" if worst <= 1e-5 else "FAIL"}')
    return 0 if worst <= 1e-5 else 1


if __name__ == '__main__':
    sys.exit(main())
