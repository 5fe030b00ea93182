"""WildCross sequence folders <-> frames.

Layout (WildCross `benchmarking/VPR`): `images/` or `images_shrunk/` with `<stamp>.png` RGB,
`depth/` (or `depth_shrunk/`) with uint16 millimetre PNGs of the same stems (0 = invalid), and
`camera_poses.csv` with header `%time,x,y,z,qx,qy,qz,qw`, one row per image in sorted order.
`dad_ros depth --sequence` adds `depth_dav2/` (`depth_shrunk_dav2/`) beside the recorded depth,
never in it, with a `depth.json` record of the model and of what its PNGs hold (metric
millimetres, or relative inverse depth scaled to 65535); `SequenceReader(depth_dir=...)` reads
any depth folder with the encoding its record names (no record: millimetres).
Images and poses pair by position, as the official evaluation does; stamps come from the stems.
Intrinsics come from the calibration YAML whose name starts with 'p' (WildCross reads
`p*.yaml`), key `centre-camera` -> `intrinsics` -> `K: [fx, fy, cx, cy]` as in WildScenes'
calibration files; they apply to full-size `images/` and are scaled for `images_shrunk/`.
dad_ros writes `params.yaml` in that layout with `width`/`height` (the size K applies to).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dad_ros.data.errors import SequenceError
from dad_ros.data.frame import Frame, Intrinsics, Pose
from dad_ros.data.images import MM_DEPTH_SCALE, metres_to_mm, read_depth_file, read_rgb_file
from dad_ros.data.stream import FrameStream
from dad_ros.errors import ImageFormatError

POSE_FILES = ('camera_poses.csv', 'camera_poses_aligned.csv')
POSE_HEADER = ('%time', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
IMAGE_DIRS = ('images_shrunk', 'images')
CALIBRATION_FILE = 'params.yaml'


#: The record inside a depth folder saying what its PNGs hold (written by `dad_ros depth`).
DEPTH_RECORD = 'depth.json'
#: Name of the DAv2 folder beside a recorded one: `depth` -> `depth_dav2`.
DAV2_SUFFIX = '_dav2'
#: uint16 value the largest relative (inverse-depth) value of an image is written as.
RELATIVE_PNG_MAX = 65535
DEPTH_ENCODINGS = ('metric', 'relative')


def recorded_depth_dir(image_dir: str) -> str:
    """The recorded depth folder that goes with an RGB folder (WildCross naming)."""
    return 'depth_shrunk' if image_dir == 'images_shrunk' else 'depth'


def dav2_depth_dir(image_dir: str) -> str:
    """The folder `dad_ros depth --sequence` writes for an RGB folder (`depth_dav2`...)."""
    return recorded_depth_dir(image_dir) + DAV2_SUFFIX


@dataclass(frozen=True)
class DepthEncoding:
    """What a depth folder's uint16 PNGs hold.

    Attributes:
        norm: 'metric' (value x scale = metres) or 'relative' (a relative model's inverse
            depth, value x scale in (0, 1]; only a per-image normalisation makes sense of it).
        scale: units per PNG value (0.001: millimetres).
        record: the record file it was read from (None: no record, the WildCross default).

    """

    norm: str = 'metric'
    scale: float = MM_DEPTH_SCALE
    record: Path | None = None


def _depth_record_path(folder: Path) -> Path | None:
    """The folder's record: inside it, or (older dad_ros) `<folder>.json` beside it."""
    for path in (folder / DEPTH_RECORD, folder.with_name(f'{folder.name}.json')):
        if path.is_file():
            return path
    return None


def read_depth_encoding(folder: Path, image_dir: str | None = None) -> DepthEncoding:
    """How to read a depth folder's PNGs, from its record (no record: WildCross millimetres).

    Raises:
        SequenceError: an unreadable record, an unknown encoding, or depth written for another
            RGB folder than `image_dir`.

    """
    path = _depth_record_path(folder)
    if path is None:
        return DepthEncoding()
    try:
        record = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SequenceError(f'cannot read depth record {path}: {err}') from None
    if not isinstance(record, dict):
        raise SequenceError(f'depth record {path} must hold a JSON object')
    norm = record.get('depth_norm', 'metric')
    if norm not in DEPTH_ENCODINGS:
        raise SequenceError(f'depth record {path}: depth_norm must be one of '
                            f'{DEPTH_ENCODINGS}, got {norm!r}')
    default = MM_DEPTH_SCALE if norm == 'metric' else 1.0 / RELATIVE_PNG_MAX
    scale = record.get('depth_scale', default)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not (
            math.isfinite(scale) and scale > 0):
        raise SequenceError(f'depth record {path}: depth_scale must be a positive number, '
                            f'got {scale!r}')
    images = record.get('images')
    if image_dir is not None and images is not None and images != image_dir:
        raise SequenceError(f'{folder} holds depth for {images}/, but the frames come from '
                            f'{image_dir}/; choose the matching image_dir or depth_dir')
    return DepthEncoding(norm, float(scale), path)


def is_sequence(path: str | Path) -> bool:
    """Whether a directory looks like a WildCross sequence folder."""
    path = Path(path)
    return path.is_dir() and any((path / d).is_dir() for d in IMAGE_DIRS)


def _stamp(path: Path) -> float:
    try:
        return float(path.stem)
    except ValueError:
        raise SequenceError(f'image name {path.name} is not a <stamp>.png') from None


def _read_poses(csv_path: Path) -> list[Pose | None]:
    poses: list[Pose | None] = []
    with csv_path.open(newline='') as handle:
        reader = csv.DictReader(handle)
        fields = [f.strip() for f in reader.fieldnames or []]
        missing = [c for c in POSE_HEADER[1:] if c not in fields]
        if missing:
            raise SequenceError(f'{csv_path}: missing columns {", ".join(missing)}')
        for line, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                values = [float(row[c]) for c in POSE_HEADER[1:]]
            except (TypeError, ValueError):
                raise SequenceError(f'{csv_path}:{line}: not a number in {row}') from None
            if all(math.isfinite(v) for v in values):
                poses.append(Pose(np.array(values[:3]), np.array(values[3:])))
            else:
                poses.append(None)
    return poses


Calibration = tuple[float, float, float, float, int | None, int | None]


def read_calibration(folder: Path) -> Calibration | None:
    """(fx, fy, cx, cy, width, height) from the folder's p*.yaml, or None when it has none.

    Width and height are None when the file does not say (WildScenes files do not).

    Raises:
        SequenceError: a calibration file that cannot be parsed or has a malformed K.

    """
    import yaml

    for path in sorted(folder.glob('p*.yaml')):
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as err:
            raise SequenceError(f'cannot read calibration {path}: {err}') from None
        camera = data.get('centre-camera') if isinstance(data, dict) else None
        intr = camera.get('intrinsics') if isinstance(camera, dict) else None
        if not isinstance(intr, dict) or 'K' not in intr:
            continue
        k = intr['K']
        try:
            fx, fy, cx, cy = (float(v) for v in k)
            size = [int(intr[n]) if n in intr else None for n in ('width', 'height')]
        except (TypeError, ValueError):
            raise SequenceError(f'{path}: centre-camera intrinsics K must be [fx, fy, cx, cy], '
                                f'got {k!r}') from None
        return fx, fy, cx, cy, size[0], size[1]
    return None


def write_calibration(folder: Path, intrinsics: Intrinsics) -> Path:
    """Write params.yaml (WildScenes/WildCross layout; identity extrinsics)."""
    import yaml

    data = {'centre-camera': {
        'intrinsics': {'K': [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy],
                       'D': [0.0] * 5, 'width': intrinsics.width, 'height': intrinsics.height},
        'extrinsics': {'translation': [0.0, 0.0, 0.0], 'rotation': [0.0, 0.0, 0.0, 1.0]},
    }}
    path = folder / CALIBRATION_FILE
    path.write_text('# camera calibration written by dad_ros (K = fx, fy, cx, cy in OpenCV '
                    'pixel convention)\n' + yaml.safe_dump(data, sort_keys=False))
    return path


class SequenceReader(FrameStream):
    """Frames of one WildCross sequence folder.

    Args:
        path: the sequence folder.
        every: yield every Nth image.
        image_dir: 'images' or 'images_shrunk' (default: images_shrunk when present, as the
            WildCross VPR code does).
        depth: read depth images when the folder has them.
        skip_bad: count unreadable files instead of raising.
        depth_dir: the depth folder to read, e.g. `dav2_depth_dir('images')` = 'depth_dav2'
            (default: the recorded `depth_shrunk/` or `depth/`); it must exist. Its PNGs are
            read with the encoding its `depth.json` records (`depth_encoding`).

    Attributes:
        depth_encoding: how the depth folder's PNGs are read (`DepthEncoding`; None without
            depth): metric depth in metres, or a relative model's inverse depth in (0, 1].

    """

    def __init__(self, path: str | Path, every: int = 1, image_dir: str | None = None,
                 depth: bool = True, skip_bad: bool = False,
                 depth_dir: str | None = None) -> None:
        self.path = Path(path)
        super().__init__(str(self.path))
        if not self.path.is_dir():
            raise SequenceError(f'sequence folder {self.path} does not exist')
        if every < 1:
            raise SequenceError(f'every must be >= 1, got {every}')
        if image_dir is None:
            image_dir = next((d for d in IMAGE_DIRS if (self.path / d).is_dir()), None)
            if image_dir is None:
                raise SequenceError(f'{self.path} has neither images/ nor images_shrunk/')
        self.image_dir = self.path / image_dir
        if not self.image_dir.is_dir():
            raise SequenceError(f'{self.image_dir} does not exist')
        self.every = every
        self.skip_bad = skip_bad
        self.images = sorted(self.image_dir.glob('*.png'), key=_stamp)
        if not self.images:
            raise SequenceError(f'{self.image_dir} holds no <stamp>.png images')
        self.depth_dir: Path | None = None
        self.depth_encoding: DepthEncoding | None = None
        if depth:
            self.depth_dir = self._find_depth(image_dir, depth_dir)
        if self.depth_dir is not None:
            self.depth_encoding = read_depth_encoding(self.depth_dir, image_dir)
        self.poses: list[Pose | None] | None = None
        pose_file = next((self.path / f for f in POSE_FILES if (self.path / f).exists()), None)
        if pose_file is not None:
            self.poses = _read_poses(pose_file)
            if len(self.poses) != len(self.images):
                msg = (f'{pose_file} has {len(self.poses)} rows but {self.image_dir} has '
                       f'{len(self.images)} images (they pair by sorted order)')
                raise SequenceError(msg)
        self._calibration = read_calibration(self.path)
        self._camera: dict[tuple[int, int], Intrinsics | None] = {}
        self.stats.expected = {'rgb': len(self.images)}
        if self.depth_dir is not None:
            self.stats.expected['depth'] = len(self.images)

    def __len__(self) -> int:
        return -(-len(self.images) // self.every)

    def _find_depth(self, image_dir: str, depth_dir: str | None) -> Path | None:
        if depth_dir is not None:
            chosen = self.path / depth_dir
            if not chosen.is_dir():
                raise SequenceError(f'depth folder {chosen} does not exist')
            return chosen
        shrunk = self.path / 'depth_shrunk'
        if image_dir == 'images_shrunk' and shrunk.is_dir():
            return shrunk
        if (self.path / 'depth').is_dir():
            return self.path / 'depth'
        return None

    def stamped_poses(self) -> list[tuple[float, Pose | None]]:
        """(stamp, pose) of every `every`-th image, paired as the frames are, without decoding.

        The pose is None where the folder has no pose file or the row is NaN (ground truth
        readers skip those frames).
        """
        poses = self.poses if self.poses is not None else [None] * len(self.images)
        return [(_stamp(image), pose)
                for k, (image, pose) in enumerate(zip(self.images, poses, strict=True))
                if k % self.every == 0]

    def intrinsics_for(self, width: int, height: int) -> Intrinsics | None:
        """The calibration scaled to an image of this size (None without a calibration file)."""
        key = (width, height)
        if key not in self._camera:
            self._camera[key] = self._scale(width, height)
        return self._camera[key]

    def _scale(self, width: int, height: int) -> Intrinsics | None:
        if self._calibration is None:
            return None
        fx, fy, cx, cy, w0, h0 = self._calibration
        if w0 is None or h0 is None:  # K is for full-size images/: take their size
            full = sorted((self.path / 'images').glob('*.png'))[:1]
            if full:
                h0, w0 = read_rgb_file(full[0]).shape[:2]
            else:
                w0, h0 = width, height
        try:
            return Intrinsics(fx, fy, cx, cy, w0, h0).for_size(width, height)
        except ValueError as err:
            raise SequenceError(f'{self.path}: calibration does not fit the images: '
                                f'{err}') from None

    def _frames(self) -> Iterator[Frame]:
        stats = self.stats
        stats.read = dict.fromkeys(stats.expected, 0)
        for index, image_path in enumerate(self.images):
            if index % self.every:
                stats.skipped_every += 1
                continue
            try:
                rgb = read_rgb_file(image_path)
                stats.read['rgb'] += 1
                depth = None
                if self.depth_dir is not None and self.depth_encoding is not None:
                    depth_path = self.depth_dir / image_path.name
                    if depth_path.exists():
                        depth = read_depth_file(depth_path, self.depth_encoding.scale)
                        stats.read['depth'] += 1
            except ImageFormatError:
                if not self.skip_bad:
                    raise
                stats.unreadable += 1
                continue
            pose = self.poses[index] if self.poses is not None else None
            stats.frames += 1
            yield Frame(stamp=_stamp(image_path), rgb=rgb, depth=depth, pose=pose,
                        frame_id='', index=index,
                        intrinsics=self.intrinsics_for(rgb.shape[1], rgb.shape[0]))


def read_sequence(path: str | Path, every: int = 1, **options: object) -> SequenceReader:
    """Frames of a WildCross sequence folder (see SequenceReader)."""
    return SequenceReader(path, every, **options)  # type: ignore[arg-type]


def stamp_name(stamp: float) -> str:
    """Name the file stem of a frame: seconds with microseconds, the WildCross style."""
    return f'{stamp:.6f}'


def write_sequence(frames: Iterable[Frame], out: str | Path, *, image_dir: str = 'images',
                   overwrite: bool = False) -> int:
    """Write frames as a WildCross sequence folder; returns the number written.

    Each frame's files are written before its pose row, and rows are flushed as they go, so an
    interrupted run leaves a consistent (shorter) sequence. Frames without a pose get a NaN row;
    a frame whose stamp repeats the previous file name is skipped. The first frame with
    intrinsics writes them to params.yaml.

    Raises:
        SequenceError: `out` exists and is not empty (unless overwrite), or a file cannot be
            written.

    """
    import cv2

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise SequenceError(f'{out} exists and is not empty; choose a new folder')
    images_dir = out / image_dir
    depth_dir = out / recorded_depth_dir(image_dir)
    images_dir.mkdir(parents=True, exist_ok=True)
    written = 0
    calibrated = False
    seen: set[str] = set()
    with (out / 'camera_poses.csv').open('w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(POSE_HEADER)
        for frame in frames:
            stem = stamp_name(frame.stamp)
            if stem in seen:
                continue
            seen.add(stem)
            if frame.intrinsics is not None and not calibrated:
                write_calibration(out, frame.intrinsics)
                calibrated = True
            rgb = np.ascontiguousarray(frame.rgb[:, :, ::-1])
            if not cv2.imwrite(str(images_dir / f'{stem}.png'), rgb):
                raise SequenceError(f'cannot write {images_dir / stem}.png')
            if frame.depth is not None:
                depth_dir.mkdir(exist_ok=True)
                if not cv2.imwrite(str(depth_dir / f'{stem}.png'), metres_to_mm(frame.depth)):
                    raise SequenceError(f'cannot write {depth_dir / stem}.png')
            if frame.pose is not None:
                values = [*frame.pose.position, *frame.pose.orientation]
            else:
                values = [float('nan')] * 7
            writer.writerow([stem, *(repr(float(v)) for v in values)])
            handle.flush()
            written += 1
    return written
