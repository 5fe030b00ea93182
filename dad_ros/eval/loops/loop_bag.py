"""Typed loop closures (`dad_ros_interfaces/msg/LoopClosureArray`) in rosbags, without ROS.

rosbags knows only the standard types, so the package's .msg definitions are registered in
its typestore first: from the installed share directory (`make install` puts it in the
venv; a ROS install puts it under AMENT_PREFIX_PATH) or, in a source checkout, from
interfaces/. Reading deserialises through rosbags and converts with the same
`record_from_message` the node's tests use.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dad_ros.errors import BagDataError
from dad_ros.verify.loop_record import LOOP_CLOSURE_ARRAY_TYPE, LoopRecord, records_from_array

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.interfaces.typing import Typesdict
    from rosbags.typesys.store import Typestore

PACKAGE = 'dad_ros_interfaces'
#: Message files in dependency order (the array refers to the element).
MESSAGES = ('LoopClosure', 'LoopClosureArray')
#: The node's typed topic (relative to the node: `/vpr_node/loop_closures` by default).
TOPIC_SUFFIX = 'loop_closures'


def msg_dirs() -> list[Path]:
    """Where the .msg files may be: installed prefixes first, then the source tree."""
    prefixes = [Path(sys.prefix)]
    prefixes += [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    dirs = [p / 'share' / PACKAGE / 'msg' for p in prefixes]
    dirs.append(Path(__file__).resolve().parents[2] / 'interfaces' / PACKAGE / 'msg')
    return dirs


def msg_definitions() -> dict[str, str]:
    """Type name -> .msg text of the package's messages (the first directory that has them)."""
    for folder in msg_dirs():
        if all((folder / f'{name}.msg').is_file() for name in MESSAGES):
            return {f'{PACKAGE}/msg/{name}': (folder / f'{name}.msg').read_text()
                    for name in MESSAGES}
    raise BagDataError(f'no {PACKAGE} message definitions in any of '
                       f'{", ".join(str(d) for d in msg_dirs())}')


def register(store: Typestore) -> Typestore:
    """Add the dad_ros_interfaces messages to a rosbags typestore; returns it."""
    from rosbags.typesys import get_types_from_msg

    types: Typesdict = {}
    for name, text in msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def loop_typestore() -> Typestore:
    """The ROS 2 Jazzy typestore with the dad_ros_interfaces messages registered."""
    from rosbags.typesys import Stores, get_typestore

    return register(get_typestore(Stores.ROS2_JAZZY))


def _pick_topic(connections: Sequence[Connection], topic: str | None, where: str) -> str:
    typed = sorted({c.topic for c in connections if c.msgtype == LOOP_CLOSURE_ARRAY_TYPE})
    if topic is not None:
        if topic not in typed:
            raise BagDataError(f'{where}: no {LOOP_CLOSURE_ARRAY_TYPE} topic {topic} '
                               f'(typed topics: {typed or "none"})')
        return topic
    if len(typed) != 1:
        raise BagDataError(f'{where}: {len(typed)} {LOOP_CLOSURE_ARRAY_TYPE} topics '
                           f'({typed or "none"}); name one')
    return typed[0]


def iter_loop_records(path: str | Path, topic: str | None = None) -> Iterator[LoopRecord]:
    """Every typed loop closure of a bag, in recording order.

    Args:
        path: a rosbag2 directory or .mcap file.
        topic: the LoopClosureArray topic; None: the bag's only one.

    Raises:
        BagDataError: no bag there, no (or several) typed topics, a record of another version.

    """
    from rosbags.highlevel import AnyReader, AnyReaderError

    from dad_ros.data.bag import bag_paths

    store = loop_typestore()
    try:
        with AnyReader(bag_paths(path), default_typestore=store) as reader:
            chosen = _pick_topic(reader.connections, topic, str(path))
            conns = [c for c in reader.connections if c.topic == chosen]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                try:
                    yield from records_from_array(msg)
                except ValueError as err:
                    raise BagDataError(f'{path}: {chosen}: {err}') from None
    except AnyReaderError as err:
        raise BagDataError(f'{path}: {err}') from None


def read_loop_records(path: str | Path, topic: str | None = None) -> list[LoopRecord]:
    """`iter_loop_records` as a list."""
    return list(iter_loop_records(path, topic))


def typed_topics(path: str | Path) -> list[str]:
    """The LoopClosureArray topics a bag records (none in a bag of the deprecated arrays)."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    from dad_ros.data.bag import bag_paths

    try:
        with AnyReader(bag_paths(path), default_typestore=loop_typestore()) as reader:
            return sorted({c.topic for c in reader.connections
                           if c.msgtype == LOOP_CLOSURE_ARRAY_TYPE})
    except AnyReaderError as err:
        raise BagDataError(f'{path}: {err}') from None


def is_bag(path: str | Path) -> bool:
    """True for a rosbag2 directory or a bag file (what `read_loop_records` takes)."""
    p = Path(path)
    return (p.is_dir() and ((p / 'metadata.yaml').exists() or any(p.glob('*.mcap')))) \
        or p.suffix in {'.mcap', '.db3'}
