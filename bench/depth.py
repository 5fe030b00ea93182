"""Depth Anything V2 speed next to the SALAD encoder, same process, same load.

Prints ms per frame for DAv2 vits and vitb (random weights in the real architectures) at
input sizes 518 and 266, fp32 and bf16 autocast, for a whole `DepthEstimator.infer` on a
camera-sized RGB image (OpenCV resize, network, upsample back), and the SALAD teacher
(ViT-B/14 + 8448-d SALAD at 322 x 322, `dad_ros.model.build_model`) on the same frame with
its own preprocessing. Each figure is the median of --repeats runs, interleaved round-robin
with a rotating start so load from other processes hits every variant alike; the ratio
column is against SALAD fp32 measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from dad_ros.depth import DepthEstimator, build_dav2
from dad_ros.depth.model import random_state
from dad_ros.model import Preprocessor, build_model


def salad_frame(image: np.ndarray, size: int, precision: str) -> Callable[[], None]:
    model = build_model('vitb14', seed=0)
    pre = Preprocessor(image_size=size)

    def step() -> None:
        with torch.inference_mode(), autocast(precision):
            model.teacher(pre.batch([image])[0])

    return step


def autocast(precision: str) -> torch.autocast:
    return torch.autocast('cpu', dtype=torch.bfloat16, enabled=precision == 'bf16')


def dav2_frame(image: np.ndarray, name: str, size: int, precision: str) -> Callable[[], None]:
    model = build_dav2(name)
    model.load_state_dict(random_state(name, seed=0))
    estimator = DepthEstimator(model, size, 'cpu', precision)

    def step() -> None:
        estimator.infer(image)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--models', default='vits,vitb', help='DAv2 encoders to time')
    parser.add_argument('--sizes', default='518,266', help='DAv2 input sizes')
    parser.add_argument('--precisions', default='fp32,bf16')
    parser.add_argument('--image', default='480x640', help='camera frame HEIGHTxWIDTH')
    parser.add_argument('--salad-size', type=int, default=322, help='SALAD input side')
    parser.add_argument('--repeats', type=int, default=3, help='timed runs per variant')
    parser.add_argument('--threads', type=int, default=1, help='torch intra-op threads')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    height, width = (int(v) for v in args.image.split('x'))
    image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    precisions = args.precisions.split(',')
    variants: dict[tuple[str, int, str], Callable[[], None]] = {}
    for precision in precisions:
        variants[('SALAD vitb14', args.salad_size, precision)] = salad_frame(
            image, args.salad_size, precision)
    for name in args.models.split(','):
        for size in (int(s) for s in args.sizes.split(',')):
            for precision in precisions:
                variants[(f'DAv2 {name}', size, precision)] = dav2_frame(image, name, size,
                                                                         precision)
    keys = list(variants)
    for key in keys:  # warm-up: first-call allocations, pos-embed caches
        variants[key]()
    times: dict[tuple[str, int, str], list[float]] = {k: [] for k in keys}
    for rep in range(args.repeats):
        shift = rep % len(keys)
        for key in keys[shift:] + keys[:shift]:
            start = time.perf_counter()
            variants[key]()
            times[key].append(time.perf_counter() - start)
    ms = {k: 1000 * statistics.median(v) for k, v in times.items()}
    base = ms[('SALAD vitb14', args.salad_size, 'fp32')]
    print(f'{height}x{width} RGB frame, CPU, {args.threads} thread(s), torch '
          f'{torch.__version__}, median of {args.repeats}')
    print('| model | input size | network input | precision | ms/frame | x SALAD fp32 |')
    print('|---|---|---|---|---|---|')
    for (model, size, precision), value in ms.items():
        if model.startswith('DAv2'):
            from dad_ros.depth import network_size

            shape = 'x'.join(map(str, network_size(height, width, size)))
        else:
            shape = f'{size}x{size}'
        print(f'| {model} | {size} | {shape} | {precision} | {value:.0f} | {value / base:.2f} |')


if __name__ == '__main__':
    main()
