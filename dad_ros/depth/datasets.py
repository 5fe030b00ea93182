"""Give existing data DAv2 depth once: image files, a copy of a bag, a WildCross sequence.

Every writer stages its output and moves it into place only when everything succeeded, so a
bad image or an interrupted run leaves no partial result and touches nothing already stored.

What the written numbers mean:

* metric models: metres (planar z-depth, (0, max_depth));
* relative models: the network's affine-invariant inverse depth (larger is nearer; scale and
  shift unknown per image). Only a per-image normalisation (`depth_norm: relative`) makes
  sense of it. In a sequence's uint16 PNGs it is scaled per image so its maximum is 65535
  (a positive scale, which that normalisation removes again); 0 stays 0 (= invalid).

A sequence's DAv2 depth goes to its own folder (`depth_dav2/`, `depth_shrunk_dav2/`) with its
`depth.json` record inside, so recorded sensor depth is never touched and the PNGs and their
record are published together by one rename.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn, Protocol, cast

import numpy as np
import yaml
from numpy.typing import NDArray

from dad_ros.data.errors import SequenceError
from dad_ros.data.images import (
    MAX_MM_DEPTH,
    MM_DEPTH_SCALE,
    image_fields,
    image_to_rgb,
    metres_to_mm,
    read_rgb_file,
)
from dad_ros.data.sequence import RELATIVE_PNG_MAX
from dad_ros.depth.estimator import DepthEstimator
from dad_ros.depth.names import DEFAULT_DEPTH_TOPIC
from dad_ros.errors import BagDataError, ConfigError, ImageFormatError
from dad_ros.util.atomic import fsync_directory, temporary_sibling

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.rosbag2 import Writer as Ros2Writer
    from rosbags.typesys.store import Msgarg, Typestore
    from tqdm import tqdm

    from dad_ros.data.images import AnyImageMessage


class _Time(Protocol):
    sec: int
    nanosec: int


class _Header(Protocol):
    stamp: _Time
    frame_id: str


class _Stamped(Protocol):
    """A deserialized message with a std_msgs/Header (what a depth image copies from)."""

    header: _Header


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


@contextlib.contextmanager
def _staging(target: Path) -> Iterator[Path]:
    """A fresh hidden folder beside `target` (same file system: renames out of it are atomic).

    It is removed afterwards with whatever is still in it, so a failed run leaves nothing.
    """
    staging = temporary_sibling(target)
    staging.mkdir(parents=True)
    try:
        yield staging
    finally:
        _remove(staging)


def _publish(staging: Path, target: Path) -> None:
    """Move every file of `staging` into `target` (a rename of the folder when it is new)."""
    if not target.exists():
        os.replace(staging, target)
        fsync_directory(target.parent)
        return
    for item in sorted(staging.iterdir()):
        os.replace(item, target / item.name)
    fsync_directory(target)


def _replace_folder(staging: Path, target: Path) -> None:
    """Put the folder `staging` where `target` is, the old `target` going only afterwards.

    Two renames (Python has no atomic exchange): the old folder is moved aside, the new one in,
    then the old one deleted; should the second rename fail, the old folder is moved back.
    """
    old = None
    if target.exists():
        old = temporary_sibling(target)
        os.replace(target, old)
    try:
        os.replace(staging, target)
    except OSError:
        if old is not None:
            os.replace(old, target)
        raise
    fsync_directory(target.parent)
    if old is not None:
        _remove(old)


def _write_durably(path: Path, data: bytes) -> None:
    with open(path, 'wb') as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _progress(total: int, enabled: bool) -> tqdm[NoReturn]:
    from tqdm import tqdm

    return tqdm(total=total, desc='depth', unit='img', disable=not enabled, leave=False)


# ------------------------------------------------------------------------- image files


def check_image_files(images: Sequence[Path], out: Path, save_input: bool,
                      overwrite: bool) -> None:
    """Refuse missing or undecodable files, shared stems and outputs that exist already."""
    import cv2

    missing = [str(p) for p in images if not p.is_file()]
    if missing:
        msg = f'image file(s) not found: {", ".join(missing[:5])}'
        raise ImageFormatError(msg)
    unreadable = [str(p) for p in images if not cv2.haveImageReader(str(p))]
    if unreadable:
        msg = f'not an image OpenCV can decode: {", ".join(unreadable[:5])}'
        raise ImageFormatError(msg)
    stems: dict[str, Path] = {}
    for path in images:
        if path.stem in stems:
            msg = f'{stems[path.stem]} and {path} would both write {path.stem}.npy'
            raise ConfigError(msg)
        stems[path.stem] = path
    if out.exists() and not out.is_dir():
        msg = f'output {out} exists and is not a folder'
        raise ConfigError(msg)
    if out.is_dir() and not overwrite:
        names = [f'{s}.npy' for s in stems] + ([f'{s}.input.npy' for s in stems]
                                                if save_input else [])
        there = [n for n in names if (out / n).exists()]
        if there:
            msg = (f'{out} already holds {", ".join(there[:3])}; choose another folder or '
                   'pass --overwrite')
            raise ConfigError(msg)


def depth_image_files(estimator: DepthEstimator, images: Sequence[Path], out: Path, *,
                      save_input: bool = False, overwrite: bool = False,
                      progress: bool = True) -> int:
    """Write `out/<stem>.npy` (float32, the image's H x W) for every image.

    With save_input, `out/<stem>.input.npy` holds the network input (float32 [3, H', W']).
    Nothing appears in `out` unless every image succeeded.
    """
    check_image_files(images, out, save_input, overwrite)
    # Staged inside `out` when it exists (its files are then replaced one by one), else
    # beside it (the whole folder appears with one rename).
    with _staging(out / 'depth' if out.is_dir() else out) as staging, \
            _progress(len(images), progress) as bar:
        for path in images:
            rgb = read_rgb_file(path)
            np.save(staging / f'{path.stem}.npy', estimator.infer(rgb))
            if save_input:
                np.save(staging / f'{path.stem}.input.npy', estimator.prepare(rgb))
            bar.update(1)
        _publish(staging, out)
    return len(images)


# -------------------------------------------------------------------------------- bags


def _storage(path: Path) -> str:
    """'ros1', 'mcap' or 'sqlite3' for a bag path (as dad_ros.data.bag.bag_paths gives it)."""
    if path.suffix == '.bag':
        return 'ros1'
    if path.suffix == '.mcap':
        return 'mcap'
    if path.suffix == '.db3':
        return 'sqlite3'
    try:
        info = yaml.safe_load((path / 'metadata.yaml').read_text())
        ident = str(info['rosbag2_bagfile_information']['storage_identifier'])
    except (OSError, KeyError, TypeError, yaml.YAMLError) as err:
        msg = f'bag {path}: cannot read its storage kind from metadata.yaml ({err})'
        raise BagDataError(msg) from None
    return 'mcap' if ident == 'mcap' else 'sqlite3'


class _CopyWriter:
    """A rosbags writer that re-creates a source bag's connections and adds one Image topic."""

    def __init__(self, path: Path, storage: str) -> None:
        from dad_ros.data.bagwrite import typestore

        self.storage = storage
        self.store = typestore(ros1=storage == 'ros1')
        if storage == 'ros1':
            from rosbags.rosbag1 import Writer as Ros1Writer

            self._ros1: Ros1Writer | None = Ros1Writer(path)
            self._ros2: Ros2Writer | None = None
            self.writer: Ros1Writer | Ros2Writer = self._ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
            self._ros1, self._ros2 = None, Writer(path, version=9, storage_plugin=plugin)
            self.writer = self._ros2
        self.conns: dict[tuple[str, str], Connection] = {}

    def __enter__(self) -> _CopyWriter:
        self.writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.writer.close()

    def copy_connection(self, conn: Connection) -> Connection:
        """The output connection for a source connection (one per topic and type)."""
        key = (conn.topic, conn.msgtype)
        if key in self.conns:
            return self.conns[key]
        ext = conn.ext
        if self._ros1 is not None:  # storage 'ros1'
            known = bool(conn.msgdef.data) and bool(conn.digest)
            new = self._ros1.add_connection(
                conn.topic, conn.msgtype, typestore=None if known else self.store,
                msgdef=conn.msgdef.data if known else None, md5sum=conn.digest if known else None,
                callerid=getattr(ext, 'callerid', None), latching=getattr(ext, 'latching', None))
        else:
            assert self._ros2 is not None  # __init__ opens one of the two
            known = bool(conn.msgdef.data) and str(conn.digest).startswith('RIHS01_')
            new = self._ros2.add_connection(
                conn.topic, conn.msgtype, typestore=None if known else self.store,
                msgdef=conn.msgdef.data if known else None, rihs01=conn.digest if known else None,
                serialization_format=getattr(ext, 'serialization_format', 'cdr'),
                offered_qos_profiles=getattr(ext, 'offered_qos_profiles', ()))
        self.conns[key] = new
        return new

    def add_image_topic(self, topic: str, like: Connection) -> Connection:
        """A sensor_msgs/Image connection (QoS / caller id copied from `like`)."""
        ext = like.ext
        if self._ros1 is not None:  # storage 'ros1'
            return self._ros1.add_connection(topic, 'sensor_msgs/msg/Image', typestore=self.store,
                                             callerid=getattr(ext, 'callerid', None))
        assert self._ros2 is not None  # __init__ opens one of the two
        return self._ros2.add_connection(
            topic, 'sensor_msgs/msg/Image', typestore=self.store,
            offered_qos_profiles=getattr(ext, 'offered_qos_profiles', ()))

    def serialize(self, msg: object) -> bytes:
        """Bytes of a message in this bag's serialisation."""
        if self.storage == 'ros1':
            return bytes(self.store.serialize_ros1(msg, 'sensor_msgs/msg/Image'))
        return bytes(self.store.serialize_cdr(msg, 'sensor_msgs/msg/Image'))


def depth_message(store: Typestore, rgb_msg: _Stamped, depth: NDArray[np.float32]) -> object:
    """A 32FC1 sensor_msgs/Image of `depth` with the RGB message's header (stamp, frame id)."""
    types = store.types
    header_cls = types['std_msgs/msg/Header']
    stamp = types['builtin_interfaces/msg/Time'](sec=int(rgb_msg.header.stamp.sec),
                                                  nanosec=int(rgb_msg.header.stamp.nanosec))
    fields: dict[str, Msgarg] = {'stamp': stamp, 'frame_id': str(rgb_msg.header.frame_id)}
    if 'seq' in getattr(header_cls, '__dataclass_fields__', {}):  # ROS 1 headers have a seq
        fields['seq'] = int(getattr(rgb_msg.header, 'seq', 0))
    pixels = np.ascontiguousarray(depth, dtype=np.float32)
    return types['sensor_msgs/msg/Image'](header=header_cls(**fields),
                                          **image_fields(pixels, '32FC1'))


def depth_bag(estimator: DepthEstimator, src: str | Path, dst: str | Path, *,
              rgb_topic: str | None = None, depth_topic: str = DEFAULT_DEPTH_TOPIC,
              progress: bool = True) -> int:
    """Copy a bag and add `depth_topic`: one 32FC1 image per RGB message, same header.

    Every message of the source is copied byte for byte (same connections, same receive
    times); each depth message has the RGB message's receive time, stamp and frame id. The
    copy has the source's format (rosbag2 sqlite3 / mcap, or ROS 1), uncompressed.

    Returns:
        The number of depth messages written.

    Raises:
        BagDataError: unreadable source, `dst` exists, the depth topic exists already.
        ImageFormatError: an RGB message cannot be decoded (nothing is left at `dst`).

    """
    from dad_ros.data.bag import bag_paths, open_reader, select_topics

    paths = bag_paths(src)
    if len(paths) != 1:
        raise BagDataError(f'give one bag to copy, got {len(paths)}')
    source = paths[0]
    dst = Path(dst)
    if dst.exists():
        raise BagDataError(f'{dst} exists already; bags are never overwritten')
    storage = _storage(source)
    reader = open_reader(paths)
    try:
        topics = select_topics(reader.connections, rgb_topic, '', '', where=f'bag {source}')
        if any(c.topic == depth_topic for c in reader.connections):
            raise BagDataError(f'bag {source} already has a topic {depth_topic}; choose another '
                               'with --depth-topic')
        rgb_conns = [c for c in reader.connections if c.topic == topics.rgb]
        total = sum(int(c.msgcount) for c in rgb_conns)
        if total == 0:
            raise BagDataError(f'bag {source}: topic {topics.rgb} has no messages')
        with _staging(dst) as staging:
            # The bag is written under its own name (rosbag2 names its storage file after the
            # folder) inside the hidden staging folder, then renamed into place.
            written = _copy_with_depth(estimator, reader, source, staging / dst.name, storage,
                                       topics.rgb, depth_topic, rgb_conns, total, progress)
            os.replace(staging / dst.name, dst)
            fsync_directory(dst.parent)
    finally:
        reader.close()
    return written


def _copy_with_depth(estimator: DepthEstimator, reader: AnyReader, source: Path, path: Path,
                     storage: str, rgb_topic: str, depth_topic: str, rgb_conns: list[Connection],
                     total: int, progress: bool) -> int:
    """Write the copy of `reader`'s bag with the depth topic at `path`; the depth count."""
    written = 0
    with _CopyWriter(path, storage) as writer, _progress(total, progress) as bar:
        for conn in reader.connections:
            writer.copy_connection(conn)
        depth_conn = writer.add_image_topic(depth_topic, rgb_conns[0])
        for conn, stamp, raw in _messages(reader, source):
            writer.writer.write(writer.copy_connection(conn), stamp, raw)
            if conn.topic != rgb_topic:
                continue
            # select_topics chose rgb_topic for its Image / CompressedImage type.
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                rgb = image_to_rgb(cast('AnyImageMessage', msg), rgb_topic)
            except ImageFormatError as err:
                raise ImageFormatError(f'bag {source}: {err}') from None
            depth = estimator.infer(rgb)
            writer.writer.write(depth_conn, stamp,
                                writer.serialize(depth_message(writer.store, cast('_Stamped', msg),
                                                               depth)))
            written += 1
            bar.update(1)
    return written


def _messages(reader: AnyReader, source: Path) -> Iterator[tuple[Connection, int, bytes]]:
    try:
        yield from reader.messages()
    except (BagDataError, ImageFormatError):
        raise
    except Exception as err:  # noqa: BLE001 (rosbags storage errors mid-stream)
        msg = f'bag {source}: reading stopped: {type(err).__name__}: {err}'
        raise BagDataError(msg) from None


# --------------------------------------------------------------------------- sequences


def depth_png(estimator: DepthEstimator, depth: NDArray[np.float32]) -> NDArray[np.uint16]:
    """uint16 PNG pixels for a depth map (see the module docstring for what they mean).

    Metric: millimetres, saturated at 65.535 m (the largest a uint16 holds) rather than
    marked invalid. Relative: scaled so the image's maximum is 65535.
    """
    if estimator.kind == 'metric':
        return metres_to_mm(np.minimum(depth, MAX_MM_DEPTH))
    top = float(np.max(depth)) if depth.size else 0.0
    if not np.isfinite(top) or top <= 0:
        return np.zeros(depth.shape, dtype=np.uint16)
    scaled = np.rint(np.clip(depth, 0, None) * (RELATIVE_PNG_MAX / top))
    return np.clip(scaled, 0, RELATIVE_PNG_MAX).astype(np.uint16)


def png_encoding(estimator: DepthEstimator) -> dict[str, str | float]:
    """What a sequence's depth PNGs hold, for its record (`SequenceReader` reads it back)."""
    if estimator.kind == 'metric':
        return {'png': 'uint16 millimetres, 0 = invalid, saturated at 65535 (65.535 m)',
                'depth_norm': 'metric', 'depth_scale': MM_DEPTH_SCALE}
    return {'png': f'uint16 relative inverse depth (larger is nearer), each image scaled so '
                   f'its maximum is {RELATIVE_PNG_MAX}; 0 = invalid',
            'depth_norm': 'relative', 'depth_scale': 1.0 / RELATIVE_PNG_MAX}


def depth_sequence(estimator: DepthEstimator, sequence: str | Path, *,
                   image_dir: str | None = None, overwrite: bool = False,
                   progress: bool = True) -> Path:
    """Write DAv2 depth PNGs for a WildCross sequence folder into `depth_dav2/`.

    One PNG per image, same file name, in `depth_dav2/` (`depth_shrunk_dav2/` for
    `images_shrunk/`), plus `depth.json` inside it recording the model
    (`DepthEstimator.describe`) and what the PNGs hold; read them back with
    `SequenceReader(path, depth_dir='depth_dav2')`. The recorded `depth/` is never touched.
    An earlier DAv2 folder is replaced only with `overwrite`, and only as a whole once every
    image succeeded (a folder without a record is not ours and is refused).

    Returns:
        The depth folder.

    """
    import cv2

    from dad_ros.data.sequence import DEPTH_RECORD, SequenceReader, dav2_depth_dir

    reader = SequenceReader(sequence, image_dir=image_dir, depth=False)
    target = reader.path / dav2_depth_dir(reader.image_dir.name)
    if target.exists() and not target.is_dir():
        raise SequenceError(f'{target} exists and is not a folder')
    if target.is_dir() and any(target.iterdir()):
        if not overwrite:
            raise SequenceError(f'{target} already holds depth images; pass --overwrite to '
                                'replace them')
        if not (target / DEPTH_RECORD).is_file():
            raise SequenceError(f'{target} has no {DEPTH_RECORD}, so dad_ros did not write it; '
                                'move it away instead of overwriting it')
    record = {**estimator.describe(), **png_encoding(estimator), 'images': reader.image_dir.name,
              'count': len(reader.images)}
    with _staging(target) as staging:
        with _progress(len(reader.images), progress) as bar:
            for path in reader.images:
                png = depth_png(estimator, estimator.infer(read_rgb_file(path)))
                ok, data = cv2.imencode('.png', png)
                if not ok:
                    raise SequenceError(f'cannot encode the depth PNG of {path}')
                _write_durably(staging / path.name, data.tobytes())
                bar.update(1)
        _write_durably(staging / DEPTH_RECORD, (json.dumps(record, indent=1) + '\n').encode())
        _replace_folder(staging, target)
    return target
