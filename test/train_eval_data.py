"""Small posed RGB-D traversals for the training and evaluation tests (no downloads).

A circular route of `n` frames; the picture of a frame is a 4x4 colour mosaic chosen by which
of 12 arc segments the frame is on, plus per-traversal noise, and its depth is a pattern chosen
by the same segment. Several traversals of the route revisit the same places.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dad_ros.data import Frame, Pose, write_sequence
from dad_ros.data.frame import yaw_to_quaternion


def loop_frames(n: int = 48, radius: float = 30.0, phase: float = 0.0, seed: int = 0,
                size: int = 56, t0: float = 1000.0, dt: float = 1.0, laps: int = 1,
                depth: bool = True) -> list[Frame]:
    rng = np.random.default_rng(seed)
    ang = phase + np.linspace(0, 2 * np.pi * laps, n * laps, endpoint=False)
    frames = []
    for i, a in enumerate(ang):
        pos = np.array([radius * np.cos(a), radius * np.sin(a), 0.0])
        cell = int((a % (2 * np.pi)) / (2 * np.pi) * 12)
        mosaic = np.random.default_rng(cell).integers(0, 255, size=(4, 4, 3))
        img = np.kron(mosaic, np.ones((size // 4, size // 4, 1)))
        img = img + rng.normal(0, 40, (size, size, 3))
        d = (5 + 10 * np.random.default_rng(100 + cell).random((size, size))).astype(np.float32)
        frames.append(Frame(stamp=t0 + i * dt, rgb=np.clip(img, 0, 255).astype(np.uint8),
                            depth=d if depth else None,
                            pose=Pose(pos, yaw_to_quaternion(a + np.pi / 2)), index=i))
    return frames


def write_loops(root: Path, count: int = 3, prefix: str = 'loop', **kwargs) -> list[Path]:
    paths = []
    for k in range(count):
        out = root / f'{prefix}-{k}'
        write_sequence(loop_frames(seed=k, phase=0.02 * k, **kwargs), out)
        paths.append(out)
    return paths
