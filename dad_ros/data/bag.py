"""Frames from rosbags (rosbag2 sqlite3/mcap, ROS 1), streamed with bounded memory.

One or several bags are read through rosbags' AnyReader (merged by time), RGB and depth are
paired by the approximate time synchroniser, and each pair gets the pose interpolated at the RGB
stamp from an Odometry / PoseStamped / PoseWithCovarianceStamped topic. Topics can be named or
left to be found by message type (and the word 'depth' in the name) when only one fits. A
`sensor_msgs/CameraInfo` topic next to the RGB topic (same namespace) gives each frame its
intrinsics; bags without one give `intrinsics=None`.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

from dad_ros.data import images, tf_tree
from dad_ros.data.bagwrite import camera_info_topic_for, typestore
from dad_ros.data.frame import CameraInfoLike, Frame, Intrinsics, Pose
from dad_ros.data.poses import POSE_TYPES, PoseMessage, PoseTrack
from dad_ros.data.stream import FrameStream
from dad_ros.data.sync import ApproximateTimeSynchronizer
from dad_ros.errors import BagDataError, ImageFormatError
from dad_ros.util.stamps import header_stamp_ns, ns_to_sec

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

log = logging.getLogger(__name__)

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
TF_TYPE = 'tf2_msgs/msg/TFMessage'


@dataclass(frozen=True)
class BagTopics:
    """The topics a reader uses (depth/pose None when the bag has none or they are disabled)."""

    rgb: str
    depth: str | None
    pose: str | None
    camera_info: str | None = None


def bag_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """Normalise bag arguments: a directory without metadata.yaml but one .mcap reads that file."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    result = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise BagDataError(f'bag {path} does not exist')
        if path.is_dir() and not (path / 'metadata.yaml').exists():
            mcaps = sorted(path.glob('*.mcap'))
            if len(mcaps) == 1:
                path = mcaps[0]
            else:
                what = 'is empty' if not any(path.iterdir()) else 'has no metadata.yaml'
                msg = (f'bag {path} {what} (not a rosbag2 directory, or the recording was '
                       f'interrupted before it was closed)')
                raise BagDataError(msg)
        result.append(path)
    if not result:
        raise BagDataError('no bag given')
    return result


def _names(paths: Sequence[Path]) -> str:
    return ', '.join(str(p) for p in paths)


#: An RGB message and its depth partner (None without a depth topic), as synchronised.
Pair = tuple[images.AnyImageMessage, images.AnyImageMessage | None]
#: A pair waiting for its pose, with the RGB stamp in seconds.
Pending = tuple[float, images.AnyImageMessage, images.AnyImageMessage | None]


def open_reader(paths: Sequence[Path]) -> AnyReader:
    """Open an AnyReader; rosbags' errors become BagDataError naming the bag(s)."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    reader = AnyReader(list(paths), default_typestore=typestore())
    try:
        reader.open()
    except AnyReaderError as err:
        raise BagDataError(f'cannot read bag {_names(paths)}: {err}') from None
    except FileNotFoundError as err:
        raise BagDataError(f'cannot read bag {_names(paths)}: {err}') from None
    except Exception as err:  # noqa: BLE001 (rosbags raises assorted errors on junk files)
        msg = f'cannot read bag {_names(paths)}: {type(err).__name__}: {err}'
        raise BagDataError(msg) from None
    return reader


def _topic_types(connections: Sequence[Connection]) -> dict[str, str]:
    return {c.topic: c.msgtype for c in connections}


def _pick(kind: str, candidates: list[str], flag: str, where: str) -> str | None:
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        return None
    msg = (f'{where}: several {kind} topics fit ({", ".join(sorted(candidates))}); '
           f'choose one with {flag}')
    raise BagDataError(msg)


def select_topics(connections: Sequence[Connection], rgb_topic: str | None = None,
                  depth_topic: str | None = None, pose_topic: str | None = None,
                  where: str = 'bag', camera_info_topic: str | None = None) -> BagTopics:
    """Resolve the RGB, depth, pose and CameraInfo topics (None = find, '' = do not use).

    The CameraInfo topic is found next to the RGB topic (`.../image_raw` ->
    `.../camera_info`), or as the only CameraInfo topic of the bag; a bag without one is fine.

    Raises:
        BagDataError: a named topic is missing or of the wrong type, or the choice is ambiguous.

    """
    types = _topic_types(connections)
    listing = ', '.join(f'{t} [{m}]' for t, m in sorted(types.items())) or 'none'

    def check(topic: str, allowed: Sequence[str], kind: str) -> str:
        if topic not in types:
            raise BagDataError(f'{where}: no topic {topic!r} for {kind}; topics: {listing}')
        if types[topic] not in allowed:
            msg = (f'{where}: topic {topic!r} has type {types[topic]}, {kind} needs one of '
                   f'{", ".join(allowed)}')
            raise BagDataError(msg)
        return topic

    image_topics = [t for t, m in types.items() if m in IMAGE_TYPES]
    depth_like = [t for t in image_topics if 'depth' in t.lower()]
    if rgb_topic:
        rgb = check(rgb_topic, IMAGE_TYPES, 'RGB')
    else:
        found = _pick('RGB image', [t for t in image_topics if t not in depth_like],
                      '--rgb-topic', where)
        if found is None:
            raise BagDataError(f'{where}: no RGB image topic; topics: {listing}')
        rgb = found
    if depth_topic == '':
        depth = None
    elif depth_topic:
        depth = check(depth_topic, IMAGE_TYPES, 'depth')
    else:
        depth = _pick('depth image', [t for t in depth_like if t != rgb], '--depth-topic', where)
    if pose_topic == '':
        pose = None
    elif pose_topic and pose_topic.startswith(tf_tree.TF_PREFIX):
        tf_tree.parse_pose_tf(pose_topic.removeprefix(tf_tree.TF_PREFIX))
        if not {tf_tree.TF_TOPIC, tf_tree.TF_STATIC_TOPIC} & {
                t for t, m in types.items() if m == TF_TYPE}:
            msg = (f'{where}: --pose-tf needs {tf_tree.TF_TOPIC} or {tf_tree.TF_STATIC_TOPIC} '
                   f'({TF_TYPE}); topics: {listing}')
            raise BagDataError(msg)
        pose = pose_topic
    elif pose_topic:
        pose = check(pose_topic, POSE_TYPES, 'poses')
    else:
        fits = [t for t, m in types.items() if m in POSE_TYPES]
        odom = [t for t in fits if types[t] == 'nav_msgs/msg/Odometry']
        pose = _pick('pose', odom if len(odom) == 1 else fits, '--pose-topic', where)
    if camera_info_topic == '':
        info = None
    elif camera_info_topic:
        info = check(camera_info_topic, (CAMERA_INFO_TYPE,), 'intrinsics')
    else:
        infos = [t for t, m in types.items() if m == CAMERA_INFO_TYPE]
        beside = camera_info_topic_for(rgb)
        info = beside if beside in infos else (infos[0] if len(infos) == 1 else None)
    return BagTopics(rgb=rgb, depth=depth, pose=pose, camera_info=info)


class BagReader(FrameStream):
    """Iterate synchronised, posed frames of one or several bags (merged by time).

    Args:
        paths: bag directories, .mcap files or ROS 1 .bag files.
        rgb_topic, depth_topic, pose_topic: topic names; None finds them by type, '' disables
            depth or pose.
        camera_info_topic: CameraInfo topic for `Frame.intrinsics`; None finds it next to the
            RGB topic, '' disables it.
        every: yield every Nth frame (counted after pose association).
        slop: RGB/depth synchronisation tolerance, seconds.
        queue_size: synchroniser queue per stream.
        max_pose_gap: a frame between poses farther apart than this (s) gets none and is skipped.
        max_pose_wait: bag seconds to wait for a pose message after a frame's stamp.
        skip_bad: count undecodable images as unreadable instead of raising ImageFormatError.
        strict: raise BagDataError at the end when messages promised by the metadata are missing.

    """

    def __init__(self, paths: str | Path | Sequence[str | Path], rgb_topic: str | None = None,
                 depth_topic: str | None = None, pose_topic: str | None = None, every: int = 1,
                 *, slop: float = 0.05, queue_size: int = 30, max_pose_gap: float = 1.0,
                 max_pose_wait: float = 2.0, skip_bad: bool = False,
                 strict: bool = False, camera_info_topic: str | None = None) -> None:
        self.paths = bag_paths(paths)
        super().__init__(_names(self.paths))
        if every < 1:
            raise BagDataError(f'every must be >= 1, got {every}')
        self.every = int(every)
        self.slop = slop
        self.queue_size = queue_size
        self.max_pose_gap = max_pose_gap
        self.max_pose_wait = max_pose_wait
        self.skip_bad = skip_bad
        self.strict = strict
        reader = open_reader(self.paths)
        try:
            self.topics = select_topics(reader.connections, rgb_topic, depth_topic, pose_topic,
                                        where=f'bag {self.stats.source}',
                                        camera_info_topic=camera_info_topic)
            counts: dict[str, int] = {}
            for conn in reader.connections:
                if conn.topic in (self.topics.rgb, self.topics.depth, self.topics.pose):
                    counts[conn.topic] = counts.get(conn.topic, 0) + int(conn.msgcount)
            self.stats.expected = counts
        finally:
            reader.close()
        if counts.get(self.topics.rgb, 0) == 0:
            raise BagDataError(f'bag {self.stats.source}: topic {self.topics.rgb} has no messages')

    def __len__(self) -> int:
        """Upper bound on the frames this reader yields (RGB messages / every)."""
        return -(-self.stats.expected.get(self.topics.rgb, 0) // self.every)

    def _frames(self) -> Iterator[Frame]:
        stats = self.stats
        topics = self.topics
        kinds = {topics.rgb: 'rgb'}
        if topics.depth:
            kinds[topics.depth] = 'depth'
        track = PoseTrack(max_gap=self.max_pose_gap)
        if topics.pose and topics.pose.startswith(tf_tree.TF_PREFIX):
            self._fill_from_tf(track, topics.pose.removeprefix(tf_tree.TF_PREFIX))
        elif topics.pose:
            kinds[topics.pose] = 'pose'
        if topics.camera_info:
            kinds[topics.camera_info] = 'camera_info'
        self._camera: Intrinsics | None = None
        self._camera_warned = False
        stats.read = dict.fromkeys(kinds, 0)
        synced: list[Pair] = []
        sync = None
        if topics.depth:
            sync = ApproximateTimeSynchronizer(2, self.queue_size, self.slop)
            sync.registerCallback(lambda rgb, depth: synced.append((rgb, depth)))
        pending: deque[Pending] = deque()
        counter = [0]
        reader = open_reader(self.paths)
        try:
            conns = [c for c in reader.connections if c.topic in kinds]
            received = 0
            try:
                for conn, t_ns, raw in reader.messages(connections=conns):
                    received += 1
                    stats.read[conn.topic] += 1
                    kind = kinds[conn.topic]
                    try:
                        msg = reader.deserialize(raw, conn.msgtype)
                    except Exception:  # noqa: BLE001 (corrupt payload: count it, keep going)
                        stats.unreadable += 1
                        continue
                    if kind == 'camera_info':
                        # select_topics checked the type: sensor_msgs/CameraInfo
                        self._camera_info(cast(CameraInfoLike, msg))
                        continue
                    if kind == 'pose':
                        # select_topics checked the type: one of POSE_TYPES
                        track.add_msg(cast(PoseMessage, msg))
                        if len(track) > 4096:  # bounded memory with long image-less stretches
                            horizon = pending[0][0] if pending else t_ns / 1e9
                            track.trim(horizon - 2 * self.max_pose_wait - self.slop)
                    elif header_stamp_ns(msg) is None:
                        stats.unreadable += 1
                    elif sync is None:
                        # select_topics checked the type: Image or CompressedImage
                        synced.append((cast(images.AnyImageMessage, msg), None))
                    else:
                        sync.add(msg, 0 if kind == 'rgb' else 1)
                    self._queue(synced, pending)
                    yield from self._resolve(pending, track, t_ns / 1e9, False, counter)
            except BagDataError:
                raise
            except ImageFormatError:
                raise
            except Exception as err:  # noqa: BLE001 (rosbags storage errors mid-stream)
                msg = (f'bag {stats.source}: reading stopped after {received} messages: '
                       f'{type(err).__name__}: {err}')
                raise BagDataError(msg) from None
            if sync is not None:
                sync.flush()
            self._queue(synced, pending)
            yield from self._resolve(pending, track, float('inf'), True, counter)
            if sync is not None:
                stats.unmatched = sync.stats.dropped
        finally:
            reader.close()
        lost = stats.lost
        if lost:
            detail = ', '.join(f'{n} of {stats.expected[k]} on {k}' for k, n in lost.items())
            message = f'bag {stats.source}: messages missing (damaged storage?): {detail}'
            if self.strict:
                raise BagDataError(message)
            log.warning(message)

    def _fill_from_tf(self, track: PoseTrack, pose_tf: str) -> None:
        """Put the PARENT <- CHILD chain of /tf and /tf_static into `track` (a first pass)."""
        parent, child = tf_tree.parse_pose_tf(pose_tf)
        tree = tf_tree.TfTree(self.max_pose_gap)
        reader = open_reader(self.paths)
        try:
            conns = [c for c in reader.connections if c.msgtype == TF_TYPE
                     and c.topic in (tf_tree.TF_TOPIC, tf_tree.TF_STATIC_TOPIC)]
            for conn, _, raw in reader.messages(connections=conns):
                tf_msg = cast(tf_tree.TfMessage, reader.deserialize(raw, conn.msgtype))  # TF_TYPE
                tree.add_msg(tf_msg, static=conn.topic == tf_tree.TF_STATIC_TOPIC)
        finally:
            reader.close()
        where = f'bag {self.stats.source}'
        try:
            for stamp, pose in tree.samples(parent, child):
                if stamp == float('-inf'):
                    msg = (f'{where}: the TF chain {parent} <- {child} is static only: it '
                           'holds no motion to take poses from')
                    raise tf_tree.TfChainError(msg)
                track.add(stamp, pose)
        except tf_tree.TfChainError as err:
            if str(err).startswith(where):
                raise
            raise tf_tree.TfChainError(f'{where}: {err}') from None
        if not len(track):
            msg = (f'{where}: the TF chain {parent} <- {child} is never complete at one time '
                   f'(a dynamic edge has no samples within {self.max_pose_gap:g} s of another)')
            raise tf_tree.TfChainError(msg)

    def _camera_info(self, msg: CameraInfoLike) -> None:
        """Keep the latest calibrated intrinsics (an all-zero K means uncalibrated)."""
        try:
            camera = Intrinsics.from_camera_info(msg)
        except (ValueError, TypeError, AttributeError):
            camera = None
        if camera is None and not self._camera_warned:
            log.warning('bag %s: %s holds no usable intrinsics (uncalibrated camera?)',
                        self.stats.source, self.topics.camera_info)
            self._camera_warned = True
        self._camera = camera

    def _intrinsics_for(self, rgb: npt.NDArray[np.uint8]) -> Intrinsics | None:
        if self._camera is None:
            return None
        height, width = rgb.shape[:2]
        try:
            return self._camera.for_size(width, height)
        except ValueError as err:
            if not self._camera_warned:
                log.warning('bag %s: %s', self.stats.source, err)
                self._camera_warned = True
            return None

    @staticmethod
    def _queue(synced: list[Pair], pending: deque[Pending]) -> None:
        for rgb, depth in synced:
            pending.append((ns_to_sec(_stamp_ns(rgb)), rgb, depth))
        synced.clear()

    def _resolve(self, pending: deque[Pending], track: PoseTrack, now: float,
                 final: bool, counter: list[int]) -> Iterator[Frame]:
        """Yield pending pairs whose pose is decided (covered, or certainly not covered)."""
        stats = self.stats
        while pending:
            stamp, rgb_msg, depth_msg = pending[0]
            pose = None
            if self.topics.pose:
                end = track.end
                if end is None or end < stamp:
                    if not final and now - stamp <= self.max_pose_wait:
                        return  # the pose for this frame may still come
                    pending.popleft()
                    stats.skipped_pose += 1
                    continue
                pose = track.at(stamp)
                if pose is None:
                    pending.popleft()
                    stats.skipped_pose += 1
                    continue
                track.trim(stamp)
            pending.popleft()
            index = counter[0]
            counter[0] += 1
            if index % self.every:
                stats.skipped_every += 1
                continue
            frame = self._convert(stamp, rgb_msg, depth_msg, pose, index)
            if frame is not None:
                stats.frames += 1
                yield frame

    def _convert(self, stamp: float, rgb_msg: images.AnyImageMessage,
                 depth_msg: images.AnyImageMessage | None, pose: Pose | None,
                 index: int) -> Frame | None:
        try:
            rgb = images.image_to_rgb(rgb_msg, self.topics.rgb)
            depth = None
            if depth_msg is not None:
                depth = images.image_to_depth(depth_msg, self.topics.depth)
        except ImageFormatError as err:
            if self.skip_bad:
                self.stats.unreadable += 1
                return None
            raise ImageFormatError(f'bag {self.stats.source}: {err}') from None
        frame_id = str(getattr(getattr(rgb_msg, 'header', None), 'frame_id', ''))
        return Frame(stamp=stamp, rgb=rgb, depth=depth, pose=pose, frame_id=frame_id,
                     index=index, intrinsics=self._intrinsics_for(rgb))


def read_bag(paths: str | Path | Sequence[str | Path], rgb_topic: str | None = None,
             depth_topic: str | None = None, pose_topic: str | None = None, every: int = 1,
             **options: object) -> BagReader:
    """Frames of one or several bags (see BagReader for the options)."""
    return BagReader(paths, rgb_topic, depth_topic, pose_topic, every,
                     **options)  # type: ignore[arg-type]


def _stamp_ns(msg: object) -> int:
    """Header stamp of a message the reader already found to have one (ns)."""
    ns = header_stamp_ns(msg)
    if ns is None:  # only messages with a header stamp are synchronised
        raise BagDataError(f'a {type(msg).__name__} message lost its header stamp')
    return ns
