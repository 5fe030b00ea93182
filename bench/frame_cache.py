"""Peak memory of building a training frame cache (prints figures, asserts nothing).

`dad_ros.frames.cache.load_traversal` decodes a traversal once into network-ready arrays on disk.
This measures how much the process's peak resident memory grows while it does, against the
size of the arrays it writes: a builder that collects every preprocessed frame before writing
holds the traversal in memory (twice, when it stacks), one that streams them holds a frame.

Each case runs in a fresh process (so the peak is its own): N synthetic 320x240 RGB-D frames
with poses, preprocessed at --size px (322: SALAD's evaluation size), with and without depth.

Run: .venv/bin/python bench/frame_cache.py [--frames N] [--size PX]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = r'''
import json, resource, sys, tempfile
from pathlib import Path
import numpy as np
from dad_ros.data import Frame, Pose
from dad_ros.frames.cache import load_traversal
from dad_ros.model import Preprocessor

frames, size, need_depth = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == '1'
pre = Preprocessor(image_size=size, resize='tensor')
rng = np.random.default_rng(0)
rgb = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
depth = rng.uniform(0.5, 30.0, (240, 320)).astype(np.float32)


def reader(path, topics, every):
    for i in range(frames):  # one frame alive at a time, as a bag reader yields them
        pose = Pose(np.array([i * 0.5, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
        yield Frame(stamp=1000.0 + i, rgb=rgb.copy(), depth=depth.copy(), pose=pose, index=i)


pre.rgb(rgb), pre.depth(depth)  # warm up torch and the resize before the baseline
kib = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with tempfile.TemporaryDirectory() as tmp:
    source = Path(tmp) / 'source'
    source.mkdir()
    before = kib()
    trav = load_traversal(str(source), Path(tmp) / 'cache', pre, {}, 1, need_depth,
                          frames=reader)
    grown = kib() - before
    written = trav.rgb.nbytes + (trav.depth.nbytes if trav.depth is not None else 0)
print(json.dumps({'grown_mib': grown / 1024, 'written_mib': written / 2 ** 20}))
'''


def measure(frames: int, size: int, need_depth: bool) -> dict[str, float]:
    out = subprocess.run([sys.executable, '-c', CHILD, str(frames), str(size),
                          '1' if need_depth else '0'], capture_output=True, text=True,
                         check=True, cwd=tempfile.gettempdir())
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=300, help='frames per traversal')
    parser.add_argument('--size', type=int, default=322, help='network input side (px)')
    args = parser.parse_args()
    print(f'{args.frames} frames of 320x240 RGB-D preprocessed at {args.size} px, one process '
          'per case (peak RSS growth while building the cache)')
    print('| case | arrays written (MiB) | peak RSS growth (MiB) | growth / written |')
    print('| --- | --- | --- | --- |')
    for need_depth in (False, True):
        r = measure(args.frames, args.size, need_depth)
        name = 'RGB + depth' if need_depth else 'RGB only'
        print(f'| {name} | {r["written_mib"]:.0f} | {r["grown_mib"]:.0f} | '
              f'{r["grown_mib"] / r["written_mib"]:.2f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
