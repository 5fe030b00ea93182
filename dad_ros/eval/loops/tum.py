"""Trajectories in the TUM RGB-D format, the one evo, the TUM tools and most SLAM benchmarks read.

One pose per line, `timestamp tx ty tz qx qy qz qw` (seconds, metres, a unit quaternion with
the scalar last), `#` lines are comments. Writing our trajectories this way lets anyone score
them with their own tool (`evo_ape tum truth.tum optimised.tum --align`) instead of trusting our
ATE; `test/test_eval_tum.py` checks that evo's number equals ours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.util import atomic_write
from dad_ros.util.se3 import make_transform, matrix_to_quat

#: Digits after the point: stamps to the nanosecond, positions to 0.1 um.
STAMP_DIGITS = 9
VALUE_DIGITS = 7


def format_tum(stamps: ArrayLike, poses: ArrayLike, comment: str = '') -> str:
    """TUM text of `poses` [N, 4, 4] (`T_world_base`) at `stamps` [N] seconds."""
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (len(t), 4, 4):
        raise LoopDataError(f'TUM output needs N stamps and N x 4 x 4 poses, got {t.shape} '
                            f'and {p.shape}')
    lines = [f'# {line}' for line in comment.splitlines()]
    lines.append('# timestamp tx ty tz qx qy qz qw')
    for stamp, pose in zip(t, p, strict=True):
        q = matrix_to_quat(pose[:3, :3])
        values = ' '.join(f'{v:.{VALUE_DIGITS}f}' for v in (*pose[:3, 3], *q))
        lines.append(f'{stamp:.{STAMP_DIGITS}f} {values}')
    return '\n'.join(lines) + '\n'


def write_tum(path: str | Path, stamps: ArrayLike, poses: ArrayLike,
              comment: str = '') -> Path:
    """Write a TUM trajectory file atomically; returns its path."""
    out = Path(path)
    atomic_write(out, format_tum(stamps, poses, comment))
    return out


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(stamps [N], poses [N, 4, 4]) of a TUM file; a bad line is one error naming it."""
    try:
        text = Path(path).read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        raise LoopDataError(f'cannot read TUM trajectory {path}: {err}') from None
    stamps: list[float] = []
    poses: list[NDArray[np.float64]] = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        try:
            values = [float(v) for v in line.replace(',', ' ').split()]
        except ValueError:
            values = []
        if len(values) != 8 or not np.all(np.isfinite(values)):
            raise LoopDataError(f'{path}:{number}: a TUM line is 8 finite numbers '
                                f'(timestamp tx ty tz qx qy qz qw)')
        q = np.asarray(values[4:])
        if not 0.5 < float(np.linalg.norm(q)) < 1.5:
            raise LoopDataError(f'{path}:{number}: the quaternion is not unit length')
        stamps.append(values[0])
        poses.append(make_transform(values[1:4], q / np.linalg.norm(q)))
    if not stamps:
        raise LoopDataError(f'{path} holds no poses')
    return np.asarray(stamps), np.array(poses)


#: TUM file of each pose-graph run of `dad_ros posegraph` (by `GraphRun.name`); the ground
#: truth goes to TRUTH_FILE.
TRUTH_FILE = 'truth.tum'
RUN_FILES = {
    'odometry only': 'odometry.tum',
    'odometry + verified edges': 'optimised.tum',
    'odometry + unverified candidates (identity)': 'optimised_candidates.tum',
}


def run_file(name: str) -> str:
    """The TUM file name of a run (a slug of its name for runs RUN_FILES does not know)."""
    known = RUN_FILES.get(name)
    if known is not None:
        return known
    slug = ''.join(c if c.isalnum() else '_' for c in name.lower()).strip('_')
    return f'{slug or "run"}.tum'


def write_runs(out: str | Path, stamps: ArrayLike, runs: dict[str, NDArray[np.float64]],
               truth: NDArray[np.float64] | None = None) -> list[Path]:
    """One TUM file per run (and the ground truth when given) in `out`; returns the paths."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    if truth is not None:
        written.append(write_tum(folder / TRUTH_FILE, stamps, truth, 'ground truth'))
    for name, poses in runs.items():
        written.append(write_tum(folder / run_file(name), stamps, poses, name))
    return written
