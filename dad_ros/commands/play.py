"""`dad_ros play`: publish a bag's topics at recorded timing (a stand-in for `ros2 bag play`)."""

from __future__ import annotations

import argparse

HELP = 'publish a bag on ROS 2 topics at its recorded timing, optionally with /clock'
DESCRIPTION = (
    'Replay rosbag2 (sqlite3/mcap) or ROS 1 bags through rclpy publishers, at the recorded '
    'pace times --rate. With --clock, /clock carries the bag time so nodes started with '
    'use_sim_time:=true follow it. Messages are converted generically by type name, so any '
    'type installed for rclpy plays. Extra ROS arguments (remaps) go after --ros-args.')


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f'must be > 0, got {text}')
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the flags of `dad_ros play`."""
    parser.add_argument('--bag', action='append', required=True, metavar='BAG',
                        help='bag directory, .mcap or .bag file (repeat to merge bags by time)')
    parser.add_argument('--rate', type=_positive, default=1.0,
                        help='playback speed factor (2 = twice as fast)')
    parser.add_argument('--loop', action='store_true', help='start again at the end until '
                        'interrupted (bag time jumps back at each restart)')
    parser.add_argument('--clock', action='store_true',
                        help='publish /clock with the bag time')
    parser.add_argument('--clock-hz', type=_positive, default=100.0,
                        help='rate of /clock messages between bag messages')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', default=None,
                        help='play only these topics (default: all)')
    parser.add_argument('--wait-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S seconds for every topic to have a subscriber')
    parser.add_argument('--delay', type=float, default=0.0, metavar='S',
                        help='sleep S seconds before the first message')
    parser.add_argument('--no-progress', action='store_true', help='hide the progress bar')
    parser.add_argument('--ros-args', nargs=argparse.REMAINDER, default=[], dest='ros_args',
                        help='ROS arguments for the player node (e.g. -r /old:=/new)')


def run(args: argparse.Namespace) -> int:
    """Play the bags; prints a one-line summary."""
    from dad_ros.ros.play import main

    ros_args = ['--ros-args', *args.ros_args] if args.ros_args else []
    stats = main(args.bag, rate=args.rate, loop=args.loop, clock=args.clock,
                 clock_hz=args.clock_hz, topics=args.topics,
                 wait_subscribers_s=args.wait_subscribers, delay_s=args.delay,
                 progress=not args.no_progress, ros_args=ros_args)
    topics = ', '.join(f'{t} {n}' for t, n in sorted(stats.per_topic.items()))
    print(f'played {stats.messages} messages in {stats.wall_s:.1f} s '
          f'({stats.loops} pass{"es" if stats.loops != 1 else ""}): {topics}')
    return 0
