"""Helpers shared by the node tests: isolated ROS graphs, tiny checkpoints, revisit frames."""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
IMAGE_SIZE = 126  # 9 x 9 patches of 14 px: more than the tiny model's 8 SALAD clusters
_DOMAINS = itertools.count()


def new_domain_id() -> int:
    """A ROS_DOMAIN_ID no other test of this run uses (and unlikely to clash across runs)."""
    return 20 + (os.getpid() * 7 + next(_DOMAINS)) % 180


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment for a child process on the test's own loopback-only ROS graph."""
    env = dict(os.environ)
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               OMP_NUM_THREADS='1', PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
    return env


@contextlib.contextmanager
def ros_context(domain_id: int | None = None) -> Iterator[Any]:
    """An rclpy context of its own, on a private domain, shut down afterwards."""
    import rclpy

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=new_domain_id() if domain_id is None else domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@contextlib.contextmanager
def spinning(context: Any, *nodes: Any) -> Iterator[Any]:
    """Spin nodes in a background MultiThreadedExecutor while the test body runs."""
    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(num_threads=4, context=context)
    for node in nodes:
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield executor
    finally:
        executor.shutdown(timeout_sec=5)
        thread.join(timeout=5)


def wait_for(predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    """Poll until `predicate()` is true or `timeout` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def wait_until_heard(node: Any, listener: Any, timeout: float = 10.0) -> bool:
    """True once each of `node`'s publishers on a topic `listener` reads has matched it.

    A reliable, volatile publisher drops what it sends before it has matched a reader, and
    DDS matches each topic on its own: waiting only for the node to hear the player leaves
    a loaded machine free to lose the first outputs of a topic matched late.
    """
    topics = {sub.topic_name for sub in listener.subscriptions}
    pubs = [pub for pub in node.publishers if pub.topic_name in topics]
    return bool(pubs) and wait_for(
        lambda: all(pub.get_subscription_count() > 0 for pub in pubs), timeout)


class Inbox:
    """Collects messages per topic from callbacks running on executor threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: dict[str, list[Any]] = {}

    def callback(self, key: str) -> Callable[[Any], None]:
        """A subscription callback that appends to `self[key]`."""
        def keep(msg: Any) -> None:
            with self.lock:
                self.items.setdefault(key, []).append(msg)
        return keep

    def __getitem__(self, key: str) -> list[Any]:
        with self.lock:
            return list(self.items.get(key, []))


class TinyModel(NamedTuple):
    """Tiny SALAD + DAD checkpoints and a `min_score` measured to separate revisits."""

    base: Path
    dad: Path
    min_score: float


def tiny_model(directory: Path) -> TinyModel:
    """`tiny_checkpoints` plus a min_score derived from the model's own scores.

    Encodes `revisit_frames()` through the recognizer (student and teacher alike) and puts the
    threshold halfway between the best score of two different places and the worst score of a
    place and its revisit; fails when no threshold separates them.
    """
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.recognizer import PlaceRecognizer

    base, dad = tiny_checkpoints(directory)
    assert dad is not None
    n_new = 6
    frames = revisit_frames(n_new=n_new, n_revisit=3)
    place = [i % n_new for i in range(len(frames))]
    same, other = [], []
    for kind, checkpoint in (('student', str(dad)), ('teacher', '')):
        config = NodeConfig(base_checkpoint=str(base), dad_checkpoint=checkpoint, device='cpu',
                            map_path=str(directory / f'scores_{kind}'), image_size=IMAGE_SIZE)
        recognizer = PlaceRecognizer.from_config(config)
        try:
            z = np.stack([recognizer.encode(frame)[0] for frame in frames])
        finally:
            recognizer.close()
        sim = z @ z.T
        for a, b in itertools.combinations(range(len(frames)), 2):
            (same if place[a] == place[b] else other).append(float(sim[a, b]))
    lo, hi = max(other), min(same)
    assert lo < hi, f'no min_score separates revisits ({hi:.5f}) from other places ({lo:.5f})'
    return TinyModel(base, dad, (lo + hi) / 2)


def tiny_checkpoints(directory: Path, dad: bool = True) -> tuple[Path, Path | None]:
    """Save a seeded tiny SALAD checkpoint (and a DAD checkpoint for it) in `directory`."""
    import torch

    from dad_ros.model import build_model, save_dad, save_salad

    directory.mkdir(parents=True, exist_ok=True)
    model = build_model('tiny', seed=0)
    base = save_salad(model, directory / 'tiny_salad.ckpt')
    if not dad:
        return base, None
    with torch.no_grad():
        model.alpha.fill_(0.5)
    config = {'preprocess': {'image_size': [IMAGE_SIZE, IMAGE_SIZE], 'resize': 'pil',
                             'max_depth': 30.0, 'depth_norm': 'metric'}}
    return base, save_dad(model, directory / 'dad.pt', config)


def revisit_frames(n_new: int = 6, n_revisit: int = 3, size: tuple[int, int] = (96, 128),
                   period: float = 1.0, seed: int = 0) -> list[Any]:
    """Frames along a path of distinct places, then a revisit of the first places.

    Each place has its own random texture and depth layout; the revisit shows the same place
    with mild pixel noise, so a working encoder scores it far above the
    others. Poses advance 5 m per place; revisits repeat the poses of the places they show.
    """
    from dad_ros.data import Frame, Pose

    rng = np.random.default_rng(seed)
    h, w = size
    places = []
    for _ in range(n_new):
        coarse = rng.integers(0, 256, size=(h // 16, w // 16, 3), dtype=np.uint8)
        rgb = np.kron(coarse, np.ones((16, 16, 1), dtype=np.uint8))
        depth = np.kron(rng.uniform(1.0, 20.0, size=(h // 16, w // 16)),
                        np.ones((16, 16))).astype(np.float32)
        places.append((rgb, depth))
    frames = []
    order = list(range(n_new)) + list(range(n_revisit))
    for i, place in enumerate(order):
        rgb, depth = places[place]
        if i >= n_new:
            noise = rng.integers(-6, 7, size=rgb.shape)
            rgb = np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        pose = Pose(np.array([5.0 * place, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
        frames.append(Frame(stamp=100.0 + period * i, rgb=rgb, depth=depth, pose=pose,
                            frame_id='camera', index=i))
    return frames


def write_bag(path: Path, frames: list[Any], **kwargs: Any) -> Path:
    """Write frames (RGB, depth, odometry) into a rosbag2 with the data layer's writer."""
    from dad_ros.data import BagWriter

    with BagWriter(path, **kwargs) as writer:
        for frame in frames:
            writer.write_frame(frame, depth_offset=0.002)
    return path


#: Synthetic camera of the textured frames (SIFT needs `detail` and at least 320x240).
TEXTURED_SIZE = (320, 240)


def textured_frames(places: tuple[float, ...] = (20.0, 60.0, 100.0),
                    revisits: tuple[tuple[int, float, float], ...] = ((0, 0.6, 0.2),),
                    period: float = 1.0, seed: int = 3,
                    size: tuple[int, int] = TEXTURED_SIZE) -> list[Any]:
    """Rendered forest frames with texture, depth, intrinsics and ground-truth base poses.

    The first frames stand at `places` (path positions in metres, tens of metres apart, so
    their views share nothing); each revisit `(place, forward_m, left_m)` returns to a place
    displaced along and across the path, same heading, same light: a pair SIFT verification
    recovers at 320x240. Poses are the base (x forward, z up) at the camera's mount.
    """
    from dad_ros.data import Frame, Pose
    from dad_ros.data.frame import yaw_to_quaternion
    from dad_ros.sim.forest import FRAME_ID, Camera

    forest = _forest(seed)
    camera = Camera(*size)
    views = []
    for s in places:
        (x, y), heading = forest.path_point(s)
        views.append((float(x), float(y), float(heading)))
    for place, forward, left in revisits:
        x, y, heading = views[place]
        views.append((x + forward * np.cos(heading) - left * np.sin(heading),
                      y + forward * np.sin(heading) + left * np.cos(heading), heading))
    frames = []
    for i, (x, y, yaw) in enumerate(views):
        rgb, depth = forest.render(x, y, yaw, camera, depth_noise=0.0008, noise_seed=i)
        pose = Pose(np.array([x, y, camera.mount_height]), yaw_to_quaternion(yaw))
        frames.append(Frame(stamp=200.0 + period * i, rgb=rgb, depth=depth, pose=pose,
                            frame_id=FRAME_ID, index=i, intrinsics=camera.intrinsics()))
    return frames


_FORESTS: dict[int, Any] = {}


def _forest(seed: int) -> Any:
    from dad_ros.sim.forest import Forest

    if seed not in _FORESTS:
        _FORESTS[seed] = Forest(seed, path_length=200.0, detail=1.0)
    return _FORESTS[seed]


def relative_pose(match: Any, query: Any) -> np.ndarray:
    """Ground-truth T_match_query (base frames) of two frames' poses."""
    from dad_ros.util.se3 import invert, make_transform

    return invert(make_transform(match.position, match.orientation)) @ make_transform(
        query.position, query.orientation)


def rgbd_messages(stamp: int, frame_id: str = 'camera') -> tuple[Any, Any]:
    """An RGB and a depth sensor_msgs/Image of one revisit-frame place, stamped `stamp` s."""
    from sensor_msgs.msg import Image

    from dad_ros.data.images import depth_to_pixels, fill_image

    frame = revisit_frames(n_new=1, n_revisit=0)[0]
    rgb, depth = Image(), Image()
    fill_image(rgb, frame.rgb, 'rgb8')
    fill_image(depth, depth_to_pixels(frame.depth, '32FC1'), '32FC1')
    for msg in (rgb, depth):
        msg.header.stamp.sec = stamp
        msg.header.frame_id = frame_id
    return rgb, depth


def tiny_node_overrides(checkpoints: tuple[Path, Path | None], tmp_path: Path,
                        **extra: Any) -> list[Any]:
    """Parameters of an RGB-only tiny-model node without verification, storing every frame."""
    from rclpy.parameter import Parameter

    base, _ = checkpoints
    values: dict[str, Any] = dict(
        base_checkpoint=str(base), dad_checkpoint='', map_path=str(tmp_path / 'map'),
        device='cpu', image_size=IMAGE_SIZE, keyframe_min_interval_s=0.0, num_threads=1,
        verify='off')
    values.update(extra)
    return [Parameter(k, value=v) for k, v in values.items()]


def textured_image(stamp_s: int) -> Any:
    """A textured rgb8 sensor_msgs/Image at `stamp_s` (texture seeded by the stamp)."""
    from sensor_msgs.msg import Image

    rng = np.random.default_rng(stamp_s)
    pixels = rng.integers(0, 255, size=(96, 128, 3), dtype=np.uint8)
    msg = Image(height=96, width=128, encoding='rgb8', step=128 * 3, data=pixels.tobytes())
    msg.header.stamp.sec = stamp_s
    msg.header.frame_id = 'camera'
    return msg


def feed_images(pub: Any, stamp_s: int, until: Callable[[], bool],
                timeout: float = 20.0) -> bool:
    """Publish one image every 0.1 s until `until()` holds (discovery may lag)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.publish(textured_image(stamp_s))
        stamp_s += 1
        if wait_for(until, 0.1):
            return True
    return until()
