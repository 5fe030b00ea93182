"""`dad_ros depth`: Depth Anything V2 depth for image files, a bag, or a sequence folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dad_ros.errors import ConfigError

HELP = 'compute Depth Anything V2 depth for images, a bag (adds a topic) or a sequence folder'
DESCRIPTION = (
    'Run a Depth Anything V2 checkpoint (the released depth_anything_v2_*.pth files or a '
    'metric_depth/train.py checkpoint such as WildCross\'s fine-tunes) exactly as the authors\' '
    'infer_image does. With IMAGE files it writes OUT/<stem>.npy (float32, the image\'s height '
    'and width); with --bag it copies the bag to --out adding a 32FC1 depth topic with the RGB '
    'stamps and frame ids; with --sequence it writes uint16 PNGs and a depth.json record into '
    'the folder\'s depth_dav2/ (depth_shrunk_dav2/ for images_shrunk/), never into its recorded '
    'depth/. Metric models give metres; relative models give '
    'affine-invariant inverse depth (use depth_norm relative with it). Nothing is written '
    'unless every input succeeds.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags."""
    from dad_ros.defaults import PRECISIONS
    from dad_ros.depth.names import DEFAULT_DEPTH_TOPIC, KINDS

    parser.add_argument('images', nargs='*', metavar='IMAGE', type=Path,
                        help='image files (any format OpenCV reads)')
    parser.add_argument('--checkpoint', required=True, type=Path, metavar='CKPT',
                        help='Depth Anything V2 weights (.pth)')
    parser.add_argument('--kind', required=True, choices=KINDS,
                        help='relative (inverse depth) or metric (metres) head; the files do '
                        'not record it')
    parser.add_argument('--max-depth', type=float, default=None, metavar='M',
                        help='metric models: output range in metres (default from the released '
                        'file names: hypersim 20, vkitti 80; WildCross fine-tunes need 60)')
    parser.add_argument('--input-size', type=int, default=518, metavar='N',
                        help='short side the image is resized to (the authors use 518)')
    parser.add_argument('--device', default='auto', metavar='DEV',
                        help='cpu, cuda, cuda:N or auto')
    parser.add_argument('--precision', choices=PRECISIONS, default='fp32',
                        help='fp32 (reference), bf16 or fp16 autocast (about 2e-2 relative '
                        'error; fp16 only where the device has fast fp16) or auto (bf16 on '
                        'CPUs with AVX-512 BF16 or AMX and GPUs with bf16, else fp32)')
    parser.add_argument('--out', type=Path, default=None, metavar='OUT',
                        help='output folder (images) or new bag (--bag)')
    parser.add_argument('--save-input', action='store_true',
                        help='images: also write OUT/<stem>.input.npy, the network input')
    parser.add_argument('--bag', type=Path, default=None, metavar='BAG',
                        help='bag to copy with an added depth topic (rosbag2 or ROS 1)')
    parser.add_argument('--rgb-topic', default=None,
                        help='--bag: RGB topic (default: the only image topic without "depth")')
    parser.add_argument('--depth-topic', default=DEFAULT_DEPTH_TOPIC,
                        help='--bag: name of the added depth topic')
    parser.add_argument('--sequence', type=Path, default=None, metavar='DIR',
                        help='WildCross sequence folder to write depth PNGs into')
    parser.add_argument('--image-dir', choices=('images', 'images_shrunk'), default=None,
                        help='--sequence: which RGB folder (default: images_shrunk when present)')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace depth files that exist already (--sequence: the whole '
                        'earlier depth_dav2/ folder, once every image succeeded)')


def _check(args: argparse.Namespace) -> str:
    """The mode ('images', 'bag', 'sequence') the flags ask for, or a ConfigError."""
    modes = [name for name, given in (('images', bool(args.images)),
                                      ('bag', args.bag is not None),
                                      ('sequence', args.sequence is not None)) if given]
    if len(modes) != 1:
        what = ' and '.join(modes) if modes else 'nothing'
        msg = f'give exactly one of IMAGE files, --bag or --sequence (got {what})'
        raise ConfigError(msg)
    mode = modes[0]
    if mode == 'sequence' and args.out is not None:
        raise ConfigError('--sequence writes into DIR/depth_dav2; drop --out')
    if mode != 'sequence' and args.out is None:
        raise ConfigError(f'{"IMAGE files need" if mode == "images" else "--bag needs"} --out')
    if args.save_input and mode != 'images':
        raise ConfigError('--save-input applies to IMAGE files only')
    if mode == 'bag' and args.out.exists():
        raise ConfigError(f'{args.out} exists already; bags are never overwritten')
    return mode


def run(args: argparse.Namespace) -> int:
    """Load the model, compute depth, write it where the mode says."""
    mode = _check(args)
    from dad_ros.depth.datasets import depth_bag, depth_image_files, depth_sequence
    from dad_ros.depth.estimator import DepthEstimator

    if mode == 'images':  # refuse missing files before the (slow) model load
        from dad_ros.depth.datasets import check_image_files

        check_image_files(args.images, args.out, args.save_input, args.overwrite)
    estimator = DepthEstimator.load(args.checkpoint, args.kind, args.max_depth,
                                    args.input_size, args.device, args.precision)
    if estimator.warning:
        print(f'dad_ros depth: note: {estimator.warning}', file=sys.stderr)
    what = ('metres' if estimator.kind == 'metric'
            else 'relative inverse depth (use depth_norm relative)')
    if mode == 'images':
        count = depth_image_files(estimator, args.images, args.out,
                                  save_input=args.save_input, overwrite=args.overwrite)
        print(f'wrote {count} depth maps ({what}) to {args.out}')
    elif mode == 'bag':
        count = depth_bag(estimator, args.bag, args.out, rgb_topic=args.rgb_topic,
                          depth_topic=args.depth_topic)
        print(f'wrote {args.out}: {count} depth images ({what}) on {args.depth_topic}')
    else:
        folder = depth_sequence(estimator, args.sequence, image_dir=args.image_dir,
                                overwrite=args.overwrite)
        print(f'wrote depth PNGs ({what}) to {folder}')
    return 0
