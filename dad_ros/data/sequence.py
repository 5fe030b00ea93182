"""WildCross sequence folders <-> frames.

Layout (WildCross `benchmarking/VPR`): `images/` or `images_shrunk/` with `<stamp>.png` RGB,
`depth/` (or `depth_shrunk/`) with uint16 millimetre PNGs of the same stems (0 = invalid), and
`camera_poses.csv` with header `%time,x,y,z,qx,qy,qz,qw`, one row per image in sorted order.
Images and poses pair by position, as the official evaluation does; stamps come from the stems.
Intrinsics come from the calibration YAML whose name starts with 'p' (WildCross reads
`p*.yaml`), key `centre-camera` -> `intrinsics` -> `K: [fx, fy, cx, cy]` as in WildScenes'
calibration files; they apply to full-size `images/` and are scaled for `images_shrunk/`.
dad_ros writes `params.yaml` in that layout with `width`/`height` (the size K applies to).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from dad_ros.data.errors import SequenceError
from dad_ros.data.frame import Frame, Intrinsics, Pose
from dad_ros.data.images import metres_to_mm, read_depth_png
from dad_ros.data.stream import FrameStream
from dad_ros.errors import ImageFormatError

POSE_FILES = ('camera_poses.csv', 'camera_poses_aligned.csv')
POSE_HEADER = ('%time', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
IMAGE_DIRS = ('images_shrunk', 'images')
CALIBRATION_FILE = 'params.yaml'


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


def read_image(path: Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB from an image file."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageFormatError(f'cannot read image {path}')
    return np.ascontiguousarray(image[:, :, ::-1])


class SequenceReader(FrameStream):
    """Frames of one WildCross sequence folder.

    Args:
        path: the sequence folder.
        every: yield every Nth image.
        image_dir: 'images' or 'images_shrunk' (default: images_shrunk when present, as the
            WildCross VPR code does).
        depth: read depth images when the folder has them.
        skip_bad: count unreadable files instead of raising.

    """

    def __init__(self, path: str | Path, every: int = 1, image_dir: str | None = None,
                 depth: bool = True, skip_bad: bool = False) -> None:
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
        if depth:
            shrunk = self.path / 'depth_shrunk'
            if image_dir == 'images_shrunk' and shrunk.is_dir():
                self.depth_dir = shrunk
            elif (self.path / 'depth').is_dir():
                self.depth_dir = self.path / 'depth'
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
                h0, w0 = read_image(full[0]).shape[:2]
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
                rgb = read_image(image_path)
                stats.read['rgb'] += 1
                depth = None
                if self.depth_dir is not None:
                    depth_path = self.depth_dir / image_path.name
                    if depth_path.exists():
                        depth = read_depth_png(depth_path)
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
    depth_dir = out / ('depth_shrunk' if image_dir == 'images_shrunk' else 'depth')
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
