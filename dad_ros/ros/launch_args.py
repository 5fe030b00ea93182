"""What launch/vpr.launch.py turns its arguments into (ROS-free, so it is unit-tested here).

The launch file itself needs `launch`/`launch_ros`, which have no wheels; it only passes the
strings through `node_settings` and hands the result to `launch_ros.actions.Node`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

#: rcutils severities `--log-level` accepts.
LOG_LEVELS = ('debug', 'info', 'warn', 'error', 'fatal')
#: Seconds before a crashed node is started again with use_respawn (nav2's value).
RESPAWN_DELAY_S = 2.0
#: Launch arguments that override a parameter of the params file when not empty.
OVERRIDES = ('base_checkpoint', 'dad_checkpoint', 'map_path', 'rgb_topic', 'depth_topic',
             'odom_topic', 'device')


@dataclass(frozen=True)
class NodeSettings:
    """The keyword arguments of launch_ros' Node, from the launch arguments."""

    namespace: str
    overrides: dict[str, str] = field(default_factory=dict)
    use_sim_time: bool = False
    ros_arguments: list[str] = field(default_factory=list)
    respawn: bool = False
    respawn_delay: float = 0.0
    remappings: list[tuple[str, str]] = field(default_factory=list)


def parse_bool(name: str, value: str) -> bool:
    """'true'/'false' (any case) as launch users write them; anything else is an error."""
    text = value.strip().lower()
    if text in ('true', '1', 'yes'):
        return True
    if text in ('false', '0', 'no', ''):
        return False
    msg = f'launch argument {name}:={value!r} is not true or false'
    raise ValueError(msg)


def normalise_namespace(namespace: str) -> str:
    """'' or '/' -> '' (root); 'robot1' and '/robot1/' -> 'robot1' (relative to the launch)."""
    return '/'.join(p for p in namespace.strip().split('/') if p)


def node_settings(args: Mapping[str, str]) -> NodeSettings:
    """Launch argument strings -> Node settings; a bad value raises a one-line ValueError."""
    level = args.get('log_level', 'info').strip().lower() or 'info'
    if level not in LOG_LEVELS:
        msg = f'launch argument log_level:={level!r}: one of {", ".join(LOG_LEVELS)}'
        raise ValueError(msg)
    respawn = parse_bool('use_respawn', args.get('use_respawn', 'false'))
    loop_topic = args.get('loop_topic', '')
    return NodeSettings(
        namespace=normalise_namespace(args.get('namespace', '')),
        overrides={k: args[k] for k in OVERRIDES if args.get(k)},
        use_sim_time=parse_bool('use_sim_time', args.get('use_sim_time', 'false')),
        ros_arguments=['--log-level', level],
        respawn=respawn, respawn_delay=RESPAWN_DELAY_S if respawn else 0.0,
        remappings=[('~/loop_closure', loop_topic)] if loop_topic else [])
