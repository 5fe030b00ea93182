"""`dad_ros synth`: render a procedural forest into rosbags or WildCross folders."""

from __future__ import annotations

import argparse
import json

HELP = 'render synthetic forest traversals (RGB-D + odometry) into rosbag2 or WildCross folders'
DESCRIPTION = (
    'Render N traversals of one seed-fixed procedural forest: traversal 1 drives the loop '
    'forward, 2 the same stretch in reverse, 3 starts halfway along 1 (partial overlap), and so '
    'on; lighting, colour cast, season and fog change between traversals while the geometry '
    'stays. Each traversal becomes one rosbag2 (RGB rgb8 on /camera/color/image_raw, depth on '
    '/camera/depth/image_raw, nav_msgs/Odometry on /odom, one shared world frame) or one '
    'WildCross sequence folder, named PREFIX-01, PREFIX-02, ... Poses lie in one world frame '
    'shared by all seeds: each forest sits at its own offset (a 5 km grid cell per seed, seed 0 '
    'at the origin), so traversals of different forests never share places. A synth.json next '
    'to them records the parameters, the forest origin and the camera intrinsics.'
)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise argparse.ArgumentTypeError(f'size must look like 320x240, got {text!r}') from None
    if width < 16 or height < 16 or width > 4096 or height > 4096:
        raise argparse.ArgumentTypeError(f'size must be 16..4096 pixels per side, got {text!r}')
    return width, height


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the synth flags."""
    parser.add_argument('--out', required=True, help='output folder (created; traversals go '
                        'inside it and must not exist yet)')
    parser.add_argument('--seed', type=int, default=0, help='forest seed: same seed, same '
                        'forest and the same frames')
    parser.add_argument('--traversals', type=int, default=3, help='number of traversals')
    parser.add_argument('--frames', type=int, default=300, help='frames per traversal')
    parser.add_argument('--size', type=_size, default=(320, 240), metavar='WxH',
                        help='image size in pixels')
    parser.add_argument('--fps', type=float, default=2.5, help='camera frame rate, Hz')
    parser.add_argument('--speed', type=float, default=2.0, help='driving speed, m/s (frame '
                        'spacing is speed/fps)')
    parser.add_argument('--path-length', type=float, default=200.0, help='length of the '
                        'forest path loop, metres (shorter than frames*speed/fps revisits)')
    parser.add_argument('--tree-spacing', type=float, default=4.0,
                        help='mean spacing of trees, metres')
    parser.add_argument('--max-range', type=float, default=40.0, help='depth sensor range, '
                        'metres; farther pixels have no return')
    parser.add_argument('--depth-noise', type=float, default=0.0008, help='depth noise sigma '
                        'per metre squared of range (0 = exact depth)')
    parser.add_argument('--format', choices=('rosbag', 'wildcross'), default='rosbag',
                        help='write rosbag2 bags or WildCross sequence folders')
    parser.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3',
                        help='rosbag2 storage plugin')
    parser.add_argument('--depth-encoding', choices=('32FC1', '16UC1'), default='32FC1',
                        help='depth Image encoding (32FC1 metres NaN-invalid, 16UC1 mm 0-invalid)')
    parser.add_argument('--detail', type=float, default=0.0, help='amplitude 0-1.5 of fine, '
                        'world-anchored surface texture (0 = the smooth default rendering; '
                        '1 gives SIFT enough texture to verify loops at 320x240)')
    parser.add_argument('--prefix', default='S', help='traversal name prefix (names become '
                        'PREFIX-01, ...; evaluation groups sequences by it)')


def run(args: argparse.Namespace) -> int:
    """Render and write every traversal."""
    from pathlib import Path

    from tqdm import tqdm

    from dad_ros.errors import ConfigError
    from dad_ros.sim.forest import Camera, Forest, plan_traversal, traversal_name, write_traversal
    from dad_ros.util import atomic_write

    if args.traversals < 1 or args.frames < 1:
        raise ConfigError('--traversals and --frames must be at least 1')
    if args.fps <= 0 or args.speed <= 0:
        raise ConfigError('--fps and --speed must be positive')
    out = Path(args.out)
    names = [traversal_name(args.prefix, i) for i in range(args.traversals)]
    existing = [n for n in names if (out / n).exists()]
    if existing:
        raise ConfigError(f'{out} already holds {", ".join(existing)}; choose another --out')
    out.mkdir(parents=True, exist_ok=True)
    forest = Forest(args.seed, path_length=args.path_length, tree_spacing=args.tree_spacing,
                    max_range=args.max_range, detail=args.detail)
    camera = Camera(width=args.size[0], height=args.size[1])
    distance = (args.frames - 1) * args.speed / args.fps
    manifest = {
        'format': 'dad_ros.synth/1', 'seed': args.seed, 'frames': args.frames,
        'size': list(args.size), 'fps': args.fps, 'speed': args.speed,
        'path_length': args.path_length, 'tree_spacing': args.tree_spacing,
        'max_range': args.max_range, 'detail': args.detail, 'origin': list(forest.origin),
        'output': args.format,
        'camera': {'fx': camera.fx, 'fy': camera.fx, 'cx': camera.cx, 'cy': camera.cy,
                   'mount_height': camera.mount_height},
        'traversals': {},
    }
    for index, name in enumerate(names):
        plan = plan_traversal(forest, index, distance, args.speed)
        manifest['traversals'][name] = plan.as_dict()

        def progress(stream, name=name):
            return tqdm(stream, total=args.frames, desc=name, unit='frame')

        write_traversal(forest, index, out / name, frames=args.frames, size=args.size,
                        fps=args.fps, speed=args.speed, fmt=args.format, storage=args.storage,
                        depth_encoding=args.depth_encoding, depth_noise=args.depth_noise,
                        progress=progress)
    atomic_write(out / 'synth.json', json.dumps(manifest, indent=2) + '\n')
    print(f'wrote {len(names)} traversals of {args.frames} frames to {out}')
    return 0
