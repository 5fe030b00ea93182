"""Synthetic forest speed at 320x240: frames/s rendered, and with a rosbag written.

Baseline in the same run: the naive renderer the issue describes (every pixel's ray tested
against every trunk, 150 trunks, no culling, no column sharing), trunks only.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dad_ros.sim.forest import (
    Camera,
    Forest,
    camera_pose,
    generate_traversal,
    plan_traversal,
    write_traversal,
)

FRAMES = 60


def naive_trunks(forest: Forest, x: float, y: float, yaw: float, cam: Camera,
                 n: int = 150) -> np.ndarray:
    """Depth of the nearest of the n closest trunks per pixel, full 3-D ray test each."""
    t = forest.trunks
    d = np.hypot(t['x'] - x, t['y'] - y)
    ids = np.argsort(d)[:n]
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    xn = ((u + 0.5 - cam.cx) / cam.fx).reshape(-1)
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    right = np.array([np.sin(yaw), -np.cos(yaw)])
    dirs = fwd[None] + xn[:, None] * right[None]                # [P, 2] horizontal part
    px = t['x'][ids] - x
    py = t['y'][ids] - y
    a = (dirs ** 2).sum(1)[:, None]
    b = dirs[:, :1] * px[None] + dirs[:, 1:] * py[None]
    c = px ** 2 + py ** 2 - t['r'][ids] ** 2
    disc = b * b - a * c[None]
    z = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    z = np.where(z > 0, z, np.inf)
    return z.min(axis=1).reshape(cam.height, cam.width)


def thumb(frame, kind: str) -> np.ndarray:
    """A 16x12 normalised thumbnail: the simplest global descriptor of RGB or of depth."""
    if kind == 'rgb':
        x = cv2.resize(frame.rgb, (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32)
        x = (x - x.mean(axis=(0, 1))) / (x.std(axis=(0, 1)) + 1e-6)
    else:
        inv = 1.0 / np.maximum(np.nan_to_num(frame.depth, nan=45.0), 0.5)
        x = cv2.resize(inv, (16, 12), interpolation=cv2.INTER_AREA)
        x = (x - x.mean()) / (x.std() + 1e-6)
    x = x.reshape(-1)
    return x / np.linalg.norm(x)


def difficulty() -> None:
    """Thumbnail retrieval of traversal 3 (other light, season, fog) against traversal 1."""
    forest = Forest(0)
    kw = dict(frames=100, size=(96, 72), fps=1.0, speed=2.0)
    db = list(generate_traversal(forest, 0, **kw))
    queries = list(generate_traversal(forest, 2, **kw))
    pos_db = np.array([f.pose.position[:2] for f in db])
    pos_q = np.array([f.pose.position[:2] for f in queries])
    dist = np.linalg.norm(pos_q[:, None] - pos_db[None], axis=2)
    print('place recognition difficulty: thumbnail descriptors, queries S-03 vs database S-01')
    print('| descriptor | R@1 within 5 m | R@1 within 25 m |')
    print('| --- | ---: | ---: |')
    for kind in ('rgb', 'depth'):
        d = np.array([thumb(f, kind) for f in db])
        q = np.array([thumb(f, kind) for f in queries])
        top = np.argmax(q @ d.T, axis=1)
        hit = dist[np.arange(len(queries)), top]
        print(f'| {kind} thumbnail | {100 * (hit <= 5).mean():.0f}% | '
              f'{100 * (hit <= 25).mean():.0f}% |')
    print(f'| chance | {100 * (dist <= 5).mean():.0f}% | {100 * (dist <= 25).mean():.0f}% |')


def main() -> None:
    cam = Camera(320, 240)
    forest = Forest(0)
    plan = plan_traversal(forest, 1, 100.0)
    poses = [camera_pose(forest, plan, k / 5.0) for k in range(FRAMES)]
    forest.render(*poses[0], cam, plan.appearance)  # shadow map for this appearance
    start = time.perf_counter()
    for pose in poses:
        forest.render(*pose, cam, plan.appearance, depth_noise=0.0008)
    ours = (time.perf_counter() - start) / FRAMES
    start = time.perf_counter()
    for pose in poses[:10]:
        naive_trunks(forest, *pose, cam)
    naive = (time.perf_counter() - start) / 10
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        write_traversal(forest, 1, Path(tmp) / 'bag', frames=FRAMES, size=(320, 240), fps=5.0)
        bag = (time.perf_counter() - start) / FRAMES
    print(f'synthetic forest, 320x240, {len(forest.trunks["x"])} trunks in the forest, '
          f'OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS", "unset")}, {os.cpu_count()} CPUs, '
          f'load average {os.getloadavg()[0]:.1f} (other work slows both rows alike)')
    print('| what | ms/frame | frames/s |')
    print('| --- | ---: | ---: |')
    print(f'| render RGB + depth (ours) | {ours * 1e3:.1f} | {1 / ours:.1f} |')
    print(f'| naive per-pixel rays x 150 trunks, trunks only (baseline) | {naive * 1e3:.1f} | '
          f'{1 / naive:.1f} |')
    print(f'| render + write sqlite3 rosbag2 (RGB, depth, 30 Hz odom) | {bag * 1e3:.1f} | '
          f'{1 / bag:.1f} |')
    print(f'speed-up over the naive baseline: {naive / ours:.1f}x; target >= 20 frames/s: '
          f'{"met" if 1 / ours >= 20 else "NOT met"}')


if __name__ == '__main__':
    main()
    difficulty()
