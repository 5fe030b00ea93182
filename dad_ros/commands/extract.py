"""`dad_ros extract`: write WildCross sequence folders from rosbags."""

from __future__ import annotations

import argparse

from dad_ros.commands.pose_tf import add_pose_tf_argument, apply_pose_tf

HELP = 'extract synchronised RGB, depth and poses from rosbags into a WildCross sequence folder'
DESCRIPTION = (
    'Read one or several bags (rosbag2 sqlite3/mcap or ROS 1; several are merged by time), '
    'pair RGB and depth by header stamp, interpolate the pose at each RGB stamp, and write '
    'images/<stamp>.png, depth/<stamp>.png (uint16 mm) and camera_poses.csv. Topics left out '
    'are found by message type; pass an empty string to leave depth or poses out.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the extract flags."""
    parser.add_argument('--bag', action='append', required=True, metavar='BAG',
                        help='bag directory, .mcap or .bag file (repeat to merge several)')
    parser.add_argument('--out', required=True, help='sequence folder to create (must be new '
                        'or empty)')
    parser.add_argument('--rgb-topic', default=None, help='RGB Image/CompressedImage topic '
                        '(default: the only image topic without "depth" in its name)')
    parser.add_argument('--depth-topic', default=None, help='depth topic (default: the only '
                        'image topic with "depth" in its name; "" for none)')
    parser.add_argument('--pose-topic', default=None, help='Odometry/PoseStamped/'
                        'PoseWithCovarianceStamped topic (default: found by type; "" for none)')
    add_pose_tf_argument(parser)
    parser.add_argument('--every', type=int, default=1, help='keep every Nth frame')
    parser.add_argument('--image-dir', choices=('images', 'images_shrunk'), default='images',
                        help='name of the RGB folder to write')
    parser.add_argument('--slop', type=float, default=0.05,
                        help='largest RGB/depth stamp difference to pair, seconds')
    parser.add_argument('--skip-bad', action='store_true', help='skip undecodable images '
                        'instead of stopping')
    parser.add_argument('--strict', action='store_true', help='fail when the bag metadata '
                        'promises messages that could not be read')


def run(args: argparse.Namespace) -> int:
    """Extract and report what was read, skipped and lost."""
    from tqdm import tqdm

    from dad_ros.data.bag import read_bag
    from dad_ros.data.sequence import write_sequence
    from dad_ros.errors import BagDataError

    apply_pose_tf(args)
    if args.every < 1:
        raise BagDataError(f'--every must be >= 1, got {args.every}')
    reader = read_bag(args.bag, args.rgb_topic, args.depth_topic, args.pose_topic, args.every,
                      slop=args.slop, skip_bad=args.skip_bad, strict=args.strict)
    topics = reader.topics
    print(f'rgb: {topics.rgb}  depth: {topics.depth or "-"}  pose: {topics.pose or "-"}')
    frames = tqdm(reader, total=len(reader), desc='extract', unit='frame')
    written = write_sequence(frames, args.out, image_dir=args.image_dir)
    print(reader.stats.summary())
    if written == 0:
        raise BagDataError(f'no frames written from {reader.stats.source}: '
                           f'{reader.stats.summary()}')
    print(f'wrote {written} frames to {args.out}')
    return 0
