"""Write frames into real bags with rosbags' Writer: rosbag2 (sqlite3, mcap) or ROS 1.

The synthetic forest, the tests and tools that need a bag use this; messages are built with
rosbags' typestore classes (no ROS install needed) and serialised for the chosen format.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dad_ros.data import images
from dad_ros.data.frame import Frame, Intrinsics, Pose
from dad_ros.errors import BagDataError, ConfigError
from dad_ros.util.stamps import split_stamp

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.rosbag2 import Writer as Ros2Writer
    from rosbags.typesys.store import MsgType, Typestore

STORAGES = ('sqlite3', 'mcap', 'ros1')
RGB_ENCODINGS = ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8', 'jpeg', 'png')
DEPTH_ENCODINGS = ('32FC1', '16UC1', 'compressedDepth', 'compressedDepth32')
POSE_MSG_TYPES = {
    'odometry': 'nav_msgs/msg/Odometry',
    'pose': 'geometry_msgs/msg/PoseStamped',
    'pose_cov': 'geometry_msgs/msg/PoseWithCovarianceStamped',
}


@functools.lru_cache(maxsize=2)
def typestore(ros1: bool = False) -> Typestore:
    """Return the rosbags typestore for ROS 2 Jazzy (or ROS 1 Noetic for .bag files)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)


def camera_info_topic_for(image_topic: str) -> str:
    """The CameraInfo topic that ROS drivers publish next to an image topic."""
    namespace = image_topic.rsplit('/', 1)[0] if '/' in image_topic else ''
    return f'{namespace}/camera_info'


class MessageFactory:
    """Builds rosbags message objects of one typestore from plain values."""

    def __init__(self, store: Typestore) -> None:
        self.store = store
        self.types = store.types
        header = self.types['std_msgs/msg/Header']
        self._ros1 = dataclasses.is_dataclass(header) and 'seq' in {
            f.name for f in dataclasses.fields(header)}

    def header(self, stamp: float, frame_id: str) -> MsgType:
        """std_msgs/Header at `stamp` seconds."""
        sec, nanosec = split_stamp(stamp)
        time = self.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)
        if self._ros1:
            return self.types['std_msgs/msg/Header'](seq=0, stamp=time, frame_id=frame_id)
        return self.types['std_msgs/msg/Header'](stamp=time, frame_id=frame_id)

    def camera_info(self, intrinsics: Intrinsics, stamp: float, frame_id: str) -> MsgType:
        """sensor_msgs/CameraInfo of a rectified pinhole camera (no distortion)."""
        k = intrinsics.matrix()
        p = np.zeros((3, 4))
        p[:, :3] = k
        fields = {'k': k.ravel(), 'r': np.eye(3).ravel(), 'p': p.ravel()}
        if self._ros1:
            fields = {name.upper(): value for name, value in fields.items()}
        roi = self.types['sensor_msgs/msg/RegionOfInterest'](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.types['sensor_msgs/msg/CameraInfo'](
            header=self.header(stamp, frame_id), height=intrinsics.height,
            width=intrinsics.width, distortion_model='plumb_bob',
            **{'D' if self._ros1 else 'd': np.zeros(5)}, **fields, binning_x=0, binning_y=0,
            roi=roi)

    def image(self, fields: images.ImageFields, stamp: float, frame_id: str) -> MsgType:
        """sensor_msgs/Image (fields from images.image_fields)."""
        return self.types['sensor_msgs/msg/Image'](header=self.header(stamp, frame_id), **fields)

    def compressed(self, fields: images.CompressedFields, stamp: float,
                   frame_id: str) -> MsgType:
        """sensor_msgs/CompressedImage (fields from images.compressed*_fields)."""
        cls = self.types['sensor_msgs/msg/CompressedImage']
        return cls(header=self.header(stamp, frame_id), **fields)

    def _pose(self, pose: Pose) -> MsgType:
        t = self.types
        p, q = pose.position, pose.orientation
        return t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=t['geometry_msgs/msg/Quaternion'](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )

    def pose_message(self, kind: str, pose: Pose, stamp: float, frame_id: str,
                     child_frame_id: str = 'base_link') -> MsgType:
        """Build an Odometry, PoseStamped or PoseWithCovarianceStamped message."""
        t = self.types
        header = self.header(stamp, frame_id)
        if kind == 'pose':
            return t['geometry_msgs/msg/PoseStamped'](header=header, pose=self._pose(pose))
        with_cov = t['geometry_msgs/msg/PoseWithCovariance'](
            pose=self._pose(pose), covariance=np.zeros(36, dtype=np.float64))
        if kind == 'pose_cov':
            return t['geometry_msgs/msg/PoseWithCovarianceStamped'](header=header, pose=with_cov)
        vec = t['geometry_msgs/msg/Vector3']
        twist = t['geometry_msgs/msg/TwistWithCovariance'](
            twist=t['geometry_msgs/msg/Twist'](linear=vec(x=0.0, y=0.0, z=0.0),
                                               angular=vec(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36, dtype=np.float64))
        return t['nav_msgs/msg/Odometry'](header=header, child_frame_id=child_frame_id,
                                          pose=with_cov, twist=twist)


class BagWriter:
    """Write RGB, depth and pose messages to a new bag.

    Args:
        path: bag directory (rosbag2) or `.bag` file (ros1); must not exist yet.
        storage: 'sqlite3', 'mcap' or 'ros1'.
        rgb_topic, depth_topic, pose_topic: topic names (depth/pose may be None to omit).
        camera_info_topic: CameraInfo topic; '' (the default) puts it next to the RGB topic
            (`/camera/color/image_raw` -> `/camera/color/camera_info`), None omits it. The
            topic appears in the bag with the first `write_camera_info`.
        rgb_encoding: an Image colour encoding, or 'jpeg'/'png' for CompressedImage.
        depth_encoding: '32FC1' or '16UC1' Image, or 'compressedDepth' (16UC1 png) /
            'compressedDepth32' (quantised 32FC1 png) CompressedImage.
        pose_type: 'odometry', 'pose' or 'pose_cov'.
        world_frame: header frame of the poses.

    """

    def __init__(self, path: str | Path, *, storage: str = 'sqlite3',
                 rgb_topic: str = '/camera/color/image_raw',
                 depth_topic: str | None = '/camera/depth/image_raw',
                 pose_topic: str | None = '/odom', camera_info_topic: str | None = '',
                 rgb_encoding: str = 'rgb8',
                 depth_encoding: str = '32FC1', pose_type: str = 'odometry',
                 world_frame: str = 'world', child_frame: str = 'base_link') -> None:
        if storage not in STORAGES:
            raise ConfigError(f'unknown bag storage {storage!r} (choose from {STORAGES})')
        if rgb_encoding not in RGB_ENCODINGS:
            raise ConfigError(f'unknown RGB encoding {rgb_encoding!r} ({RGB_ENCODINGS})')
        if depth_encoding not in DEPTH_ENCODINGS:
            raise ConfigError(f'unknown depth encoding {depth_encoding!r} ({DEPTH_ENCODINGS})')
        if pose_type not in POSE_MSG_TYPES:
            raise ConfigError(f'unknown pose type {pose_type!r} ({tuple(POSE_MSG_TYPES)})')
        self.path = Path(path)
        if self.path.exists():
            raise BagDataError(f'{self.path} exists already; bags are never overwritten')
        self.storage = storage
        self.rgb_encoding = rgb_encoding
        self.depth_encoding = depth_encoding
        self.pose_type = pose_type
        self.world_frame = world_frame
        self.child_frame = child_frame
        if camera_info_topic == '':
            camera_info_topic = camera_info_topic_for(rgb_topic)
        self.topics = {'rgb': rgb_topic, 'depth': depth_topic, 'pose': pose_topic,
                       'camera_info': camera_info_topic}
        self.factory = MessageFactory(typestore(ros1=storage == 'ros1'))
        self.counts = {'rgb': 0, 'depth': 0, 'pose': 0, 'camera_info': 0}
        self._writer: Ros1Writer | Ros2Writer | None = None
        self._conns: dict[str, Connection] = {}

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def open(self) -> None:
        """Create the bag and its connections."""
        if self.storage == 'ros1':
            from rosbags.rosbag1 import Writer as Ros1Writer

            writer: Ros1Writer | Ros2Writer = Ros1Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
            writer = Writer(self.path, version=9, storage_plugin=plugin)
        self._writer = writer
        writer.open()
        compressed = self.rgb_encoding in ('jpeg', 'png')
        self._add('rgb', 'sensor_msgs/msg/CompressedImage' if compressed
                  else 'sensor_msgs/msg/Image')
        if self.topics['depth']:
            self._add('depth', 'sensor_msgs/msg/CompressedImage'
                      if self.depth_encoding.startswith('compressed') else 'sensor_msgs/msg/Image')
        if self.topics['pose']:
            self._add('pose', POSE_MSG_TYPES[self.pose_type])

    def _add(self, key: str, msgtype: str) -> None:
        topic = self.topics[key]
        if topic is None:  # open() and write_camera_info add only the topics they have
            msg = f'bag {self.path} has no {key} topic'
            raise ConfigError(msg)
        self._conns[key] = self._open_writer().add_connection(topic, msgtype,
                                                              typestore=self.factory.store)

    def _open_writer(self) -> Ros1Writer | Ros2Writer:
        if self._writer is None:
            msg = f'bag {self.path} is not open: call open() or use BagWriter in a with block'
            raise BagDataError(msg)
        return self._writer

    def close(self) -> None:
        """Finish the bag (writes metadata / index)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _write(self, key: str, msg: object, stamp: float) -> None:
        conn = self._conns[key]
        store = self.factory.store
        if self.storage == 'ros1':
            raw = store.serialize_ros1(msg, conn.msgtype)
        else:
            raw = store.serialize_cdr(msg, conn.msgtype)
        sec, nanosec = split_stamp(stamp)
        self._open_writer().write(conn, sec * 1_000_000_000 + nanosec, raw)
        self.counts[key] += 1

    def write_tf(self, stamp: float, transforms: list[tuple[str, str, Pose]], *,
                 static: bool = False) -> None:
        """One tf2_msgs/TFMessage on /tf (or /tf_static): (parent, child, Pose) triples."""
        key = 'tf_static' if static else 'tf'
        if key not in self._conns:
            topic = '/' + key
            self.topics[key] = topic
            self._conns[key] = self._open_writer().add_connection(
                topic, 'tf2_msgs/msg/TFMessage', typestore=self.factory.store)
            self.counts[key] = 0
        t = self.factory.types
        items = []
        for parent, child, pose in transforms:
            x, y, z = (float(v) for v in pose.position)
            qx, qy, qz, qw = (float(v) for v in pose.orientation)
            items.append(t['geometry_msgs/msg/TransformStamped'](
                header=self.factory.header(stamp, parent), child_frame_id=child,
                transform=t['geometry_msgs/msg/Transform'](
                    translation=t['geometry_msgs/msg/Vector3'](x=x, y=y, z=z),
                    rotation=t['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw))))
        self._write(key, t['tf2_msgs/msg/TFMessage'](transforms=items), stamp)

    def write_rgb(self, stamp: float, rgb: npt.NDArray[np.uint8], frame_id: str = '') -> None:
        """One colour message at `stamp` (also used as the bag receive time)."""
        if self.rgb_encoding in ('jpeg', 'png'):
            msg = self.factory.compressed(images.compressed_fields(rgb, self.rgb_encoding),
                                          stamp, frame_id)
        else:
            fields = images.image_fields(images.rgb_to_pixels(rgb, self.rgb_encoding),
                                         self.rgb_encoding)
            msg = self.factory.image(fields, stamp, frame_id)
        self._write('rgb', msg, stamp)

    def write_depth(self, stamp: float, depth: npt.NDArray[np.float32],
                    frame_id: str = '') -> None:
        """One depth message (metres in, NaN invalid)."""
        if self.depth_encoding.startswith('compressedDepth'):
            stored = '32FC1' if self.depth_encoding == 'compressedDepth32' else '16UC1'
            msg = self.factory.compressed(images.compressed_depth_fields(depth, stored),
                                          stamp, frame_id)
        else:
            fields = images.image_fields(images.depth_to_pixels(depth, self.depth_encoding),
                                         self.depth_encoding)
            msg = self.factory.image(fields, stamp, frame_id)
        self._write('depth', msg, stamp)

    def write_camera_info(self, stamp: float, intrinsics: Intrinsics, frame_id: str = '') -> None:
        """One CameraInfo message (stamped like the RGB image it describes)."""
        if not self.topics['camera_info']:
            raise ConfigError('this bag was opened without a camera_info topic')
        if 'camera_info' not in self._conns:  # added on first use: no empty topic otherwise
            self._add('camera_info', 'sensor_msgs/msg/CameraInfo')
        self._write('camera_info', self.factory.camera_info(intrinsics, stamp, frame_id), stamp)

    def write_pose(self, stamp: float, pose: Pose) -> None:
        """One pose message in the world frame."""
        msg = self.factory.pose_message(self.pose_type, pose, stamp, self.world_frame,
                                        self.child_frame)
        self._write('pose', msg, stamp)

    def write_frame(self, frame: Frame, depth_offset: float = 0.0) -> None:
        """RGB, its CameraInfo, depth (`depth_offset` s later) and the pose, when present."""
        self.write_rgb(frame.stamp, frame.rgb, frame.frame_id)
        if frame.intrinsics is not None and self.topics['camera_info']:
            self.write_camera_info(frame.stamp, frame.intrinsics, frame.frame_id)
        if frame.depth is not None and self.topics['depth']:
            self.write_depth(frame.stamp + depth_offset, frame.depth, frame.frame_id)
        if frame.pose is not None and self.topics['pose']:
            self.write_pose(frame.stamp, frame.pose)
