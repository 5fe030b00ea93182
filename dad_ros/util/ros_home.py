"""Where ROS keeps per-user state: `$ROS_HOME` (`~/.ros` when unset), per namespace (ROS-free).

Two robots on one host run the same params file under different namespaces; a map path with
`{namespace}` gives each its own directory (and map lock) without a second file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

#: The default map_path: the map of `/robot1/vpr_node` is `~/.ros/dad_ros/robot1/map`.
DEFAULT_MAP_PATH = '{ros_home}/dad_ros{namespace}/map'
PLACEHOLDERS = ('{ros_home}', '{namespace}')


def ros_home(env: Mapping[str, str] | None = None) -> Path:
    """`$ROS_HOME`, or `~/.ros` when it is unset or empty (as rcl's logging does)."""
    env = os.environ if env is None else env
    return Path(os.path.expanduser(env.get('ROS_HOME') or '~/.ros'))


def namespace_path(namespace: str) -> str:
    """A node namespace as a path part: '/' and '' -> '', '/robot1/' -> '/robot1'."""
    parts = [p for p in namespace.split('/') if p]
    return ''.join(f'/{p}' for p in parts)


def resolve_map_path(path: str, namespace: str = '',
                     env: Mapping[str, str] | None = None) -> Path:
    """`path` with `{ros_home}`, `{namespace}` and `~` expanded; other braces are an error."""
    text = path.replace('{ros_home}', str(ros_home(env))).replace(
        '{namespace}', namespace_path(namespace))
    if '{' in text or '}' in text:
        msg = (f'map_path {path!r}: only {{ros_home}} and {{namespace}} may appear in braces')
        raise ValueError(msg)
    return Path(os.path.expanduser(text))
