"""Image files for verification: RGB and depth from PNG/JPEG/TIFF or .npy, and pair lines.

Depth files: 16-bit integer images times `depth_scale` are metres (0.001: millimetres, the
RealSense/ROS 16UC1 convention), 0 = invalid; float images (TIFF, .npy) are metres, NaN or 0 =
invalid. Paths in a pairs file are relative to the pairs file's folder.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dad_ros.data.frame import Intrinsics
from dad_ros.errors import DadRosError, ImageFormatError
from dad_ros.verify.features import metric_depth

#: Fields every pairs line must have (depth_scale is optional, default 0.001).
PAIR_FIELDS = ('id', 'query_rgb', 'query_depth', 'match_rgb', 'match_depth', 'fx', 'fy', 'cx',
               'cy')
DEFAULT_DEPTH_SCALE = 0.001


class PairInputError(DadRosError):
    """One pair cannot be verified as given (missing field, unreadable file, size mismatch)."""


def _load(path: Path, what: str) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise ImageFormatError(f'{what} {path} does not exist')
    if path.suffix.lower() == '.npy':
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ImageFormatError(f'cannot read {what} {path}: {err}') from None
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageFormatError(f'cannot read {what} {path} (not an image OpenCV reads)')
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB from an image file (OpenCV's BGR order is undone) or .npy (RGB)."""
    path = Path(path)
    image = _load(path, 'RGB image')
    if path.suffix.lower() != '.npy' and image.ndim == 3:
        image = image[:, :, 2::-1] if image.shape[2] >= 3 else image
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ImageFormatError(f'RGB image {path} has shape {image.shape}, expected HxWx3')
    image = image[:, :, :3]
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ImageFormatError(f'RGB image {path} is {image.dtype.name}, expected 8-bit')
    return np.ascontiguousarray(image)


def read_depth(path: str | Path, depth_scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """float32 [H, W] metres (NaN invalid) from a 16-bit or float depth file."""
    path = Path(path)
    image = _load(path, 'depth image')
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise ImageFormatError(f'depth image {path} has shape {image.shape}, expected one '
                               'channel')
    if image.dtype == np.uint8:
        raise ImageFormatError(f'depth image {path} is 8-bit; depth needs 16-bit integers '
                               '(times depth_scale) or float metres')
    return metric_depth(image, depth_scale)


@dataclass(frozen=True, eq=False)
class PairImages:
    """The loaded images of one pair (depth in metres) and the shared intrinsics."""

    id: Any
    query_rgb: np.ndarray
    query_depth: np.ndarray
    match_rgb: np.ndarray
    match_depth: np.ndarray
    intrinsics: Intrinsics


def _number(line: dict[str, Any], name: str) -> float:
    value = line[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value):
        raise PairInputError(f'field {name!r} must be a finite number, got {value!r}')
    return float(value)


def load_pair(line: dict[str, Any], base: Path) -> PairImages:
    """Images of one pairs line (paths relative to `base`).

    Raises:
        PairInputError: a field is missing or not a number, a file cannot be read, or the
            images disagree in size.

    """
    missing = [name for name in PAIR_FIELDS if name not in line]
    if missing:
        raise PairInputError(f'missing field{"s" if len(missing) > 1 else ""} '
                             f'{", ".join(missing)}')
    scale = _number(line, 'depth_scale') if 'depth_scale' in line else DEFAULT_DEPTH_SCALE
    if scale <= 0:
        raise PairInputError(f'depth_scale must be positive, got {scale}')
    fx, fy, cx, cy = (_number(line, name) for name in ('fx', 'fy', 'cx', 'cy'))
    try:
        paths = {name: base / str(line[name]) for name in PAIR_FIELDS[1:5]}
        query_rgb = read_rgb(paths['query_rgb'])
        match_rgb = read_rgb(paths['match_rgb'])
        query_depth = read_depth(paths['query_depth'], scale)
        match_depth = read_depth(paths['match_depth'], scale)
    except ImageFormatError as err:
        raise PairInputError(str(err)) from None
    h, w = query_rgb.shape[:2]
    sizes = {'query_rgb': query_rgb.shape[:2], 'query_depth': query_depth.shape,
             'match_rgb': match_rgb.shape[:2], 'match_depth': match_depth.shape}
    odd = [f'{name} {s[1]}x{s[0]}' for name, s in sizes.items() if tuple(s) != (h, w)]
    if odd:
        raise PairInputError(f'size mismatch: query_rgb is {w}x{h}, {", ".join(odd)}')
    try:
        intrinsics = Intrinsics(fx, fy, cx, cy, w, h)
    except ValueError as err:
        raise PairInputError(str(err)) from None
    return PairImages(line['id'], query_rgb, query_depth, match_rgb, match_depth, intrinsics)


def parse_line(text: str) -> dict[str, Any]:
    """One JSON object of a pairs file.

    Raises:
        PairInputError: not JSON, or not an object.

    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise PairInputError(f'not a JSON line ({err.msg} at column {err.colno})') from None
    if not isinstance(value, dict):
        raise PairInputError(f'a pairs line must be a JSON object, got {type(value).__name__}')
    return value
