"""Pick the right reader for a path: rosbag2 directory, .mcap, ROS 1 .bag or WildCross folder."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from dad_ros.data.stream import FrameStream
from dad_ros.errors import BagDataError

BAG_SUFFIXES = ('.mcap', '.bag', '.db3')


def source_kind(path: str | Path) -> str:
    """'bag' or 'sequence' for a path, by what is on disk.

    Raises:
        BagDataError: the path does not exist or is neither.

    """
    from dad_ros.data.sequence import is_sequence

    path = Path(path)
    if not path.exists():
        raise BagDataError(f'{path} does not exist')
    if path.is_file():
        if path.suffix in BAG_SUFFIXES:
            return 'bag'
        raise BagDataError(f'{path} is neither a bag (.mcap, .bag, rosbag2 folder) nor a '
                           f'WildCross sequence folder')
    if (path / 'metadata.yaml').exists() or any(path.glob('*.db3')) or any(path.glob('*.mcap')):
        return 'bag'
    if is_sequence(path):
        return 'sequence'
    if not any(path.iterdir()):
        raise BagDataError(f'{path} is an empty folder (no bag, no sequence)')
    raise BagDataError(f'{path} is neither a rosbag2 folder (metadata.yaml) nor a WildCross '
                       f'sequence folder (images/ or images_shrunk/)')


def open_frames(path: str | Path | Sequence[str | Path], rgb_topic: str | None = None,
                depth_topic: str | None = None, pose_topic: str | None = None, every: int = 1,
                **options: object) -> FrameStream:
    """Frames from a bag, several bags (merged by time) or a WildCross sequence folder.

    Topic arguments apply to bags only; `options` go to BagReader or SequenceReader.
    """
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if not paths:
        raise BagDataError('no frame source given')
    kinds = {source_kind(p) for p in paths}
    if kinds == {'bag'}:
        from dad_ros.data.bag import read_bag

        bags = [Path(p).parent if Path(p).suffix == '.db3' else Path(p) for p in paths]
        return read_bag(bags, rgb_topic, depth_topic, pose_topic, every, **options)
    if len(paths) > 1:
        raise BagDataError('several sources can only be merged when all are bags; read '
                           'sequence folders one at a time')
    from dad_ros.data.sequence import read_sequence

    return read_sequence(paths[0], every, **options)
