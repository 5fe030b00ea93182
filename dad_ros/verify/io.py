"""Pair lines for verification and the RGB-D files they name (PNG/JPEG/TIFF or .npy).

Files are read by `dad_ros.data.images.read_rgb_file` / `read_depth_file`. Depth files:
16-bit integer images times `depth_scale` are metres (0.001: millimetres, the RealSense/ROS
16UC1 convention), 0 = invalid; float images (TIFF, .npy) are metres, NaN or 0 = invalid.
Paths in a pairs file are relative to the pairs file's folder.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dad_ros.data.frame import Intrinsics
from dad_ros.data.images import MM_DEPTH_SCALE, read_depth_file, read_rgb_file
from dad_ros.errors import DadRosError, ImageFormatError
from dad_ros.util.jsonl import JsonLineError, parse_json_object
from dad_ros.util.jsontypes import JsonDict

#: Fields every pairs line must have (depth_scale is optional, default 0.001).
PAIR_FIELDS = ('id', 'query_rgb', 'query_depth', 'match_rgb', 'match_depth', 'fx', 'fy', 'cx',
               'cy')
DEFAULT_DEPTH_SCALE = MM_DEPTH_SCALE


class PairInputError(DadRosError):
    """One pair cannot be verified as given (missing field, unreadable file, size mismatch)."""


@dataclass(frozen=True, eq=False)
class PairImages:
    """The loaded images of one pair (depth in metres) and the shared intrinsics."""

    id: object  # the line's own id, echoed into its result
    query_rgb: npt.NDArray[np.uint8]
    query_depth: npt.NDArray[np.float32]
    match_rgb: npt.NDArray[np.uint8]
    match_depth: npt.NDArray[np.float32]
    intrinsics: Intrinsics


def _number(line: Mapping[str, object], name: str) -> float:
    value = line[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value):
        raise PairInputError(f'field {name!r} must be a finite number, got {value!r}')
    return float(value)


def load_pair(line: Mapping[str, object], base: Path) -> PairImages:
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
        query_rgb = read_rgb_file(paths['query_rgb'])
        match_rgb = read_rgb_file(paths['match_rgb'])
        query_depth = read_depth_file(paths['query_depth'], scale)
        match_depth = read_depth_file(paths['match_depth'], scale)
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


def parse_line(text: str) -> JsonDict:
    """One JSON object of a pairs file (`dad_ros.util.jsonl.parse_json_object`).

    Raises:
        PairInputError: not JSON, or not an object.

    """
    try:
        return parse_json_object(text)
    except JsonLineError as err:
        raise PairInputError(str(err)) from None
