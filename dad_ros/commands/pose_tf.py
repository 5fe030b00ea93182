"""`--pose-tf PARENT:CHILD` for the bag tools: poses from /tf and /tf_static, not a topic.

Many field bags carry odometry and ground truth as TF only; the flag turns into the pose
topic `tf:PARENT:CHILD` that `dad_ros.data.bag` composes and interpolates at image stamps.
"""

from __future__ import annotations

import argparse

from dad_ros.commands.runtime_args import ArgumentTarget
from dad_ros.errors import ConfigError


def add_pose_tf_argument(parser: ArgumentTarget) -> None:
    """Declare --pose-tf on a parser or argument group."""
    parser.add_argument('--pose-tf', default=None, metavar='PARENT:CHILD',
                        help='poses from /tf and /tf_static instead of a pose topic, e.g. '
                        'odom:base_link or map:base_link (the chain is composed and '
                        'interpolated at the image stamps)')


def apply_pose_tf(args: argparse.Namespace) -> None:
    """Put --pose-tf into args.pose_topic; refuse it together with --pose-topic."""
    from dad_ros.data.tf_tree import TF_PREFIX, parse_pose_tf

    if getattr(args, 'pose_tf', None) is None:
        return
    if getattr(args, 'pose_topic', None):
        raise ConfigError('give --pose-topic or --pose-tf, not both')
    try:
        parent, child = parse_pose_tf(args.pose_tf)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    args.pose_topic = f'{TF_PREFIX}{parent}:{child}'
