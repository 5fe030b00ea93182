"""`dad_ros export --format onnx`: the teacher and/or student as deployable ONNX graphs."""

from __future__ import annotations

import argparse
from pathlib import Path

from dad_ros.errors import ConfigError

HELP = 'write the encoder (teacher, or student with its depth input) as ONNX graphs'
DESCRIPTION = (
    'Write the SALAD teacher (input rgb [B, 3, H, W]) and/or the DAD student (inputs rgb and '
    'depth [B, 1, H, W]) as ONNX files OUT/<kind>-<H>x<W>-<precision>.onnx with a dynamic '
    'batch, opset 18 (LayerNorm as LayerNormalization) and one output, descriptor [B, D] '
    'float32 unit vectors. Inputs are preprocessed as for `dad_ros embed` (ImageNet-normalised '
    'RGB, scaled depth). fp16 files hold fp16 weights with float32 inputs and output and '
    'the optimal transport in float32. For onnxruntime and TensorRT (docs/model.md).'
)
FORMATS = ('onnx',)
KIND_CHOICES = ('teacher', 'student', 'both')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags."""
    parser.add_argument('--format', choices=FORMATS, default='onnx', help='graph format')
    parser.add_argument('--checkpoint', required=True, type=Path, metavar='SALAD.ckpt',
                        help='SALAD weights in the official flat layout')
    parser.add_argument('--dad', type=Path, metavar='DAD.pt', default=None,
                        help='DAD checkpoint (needed for the student)')
    parser.add_argument('--kind', choices=KIND_CHOICES, default=None,
                        help='what to export (default: both with --dad, else the teacher)')
    parser.add_argument('--precision', nargs='+', choices=('fp32', 'fp16'), default=['fp32'],
                        help='weight formats to write (fp16 for GPUs and TensorRT)')
    parser.add_argument('--image-size', nargs='+', type=int, default=None, metavar='PX',
                        help='input size: one value for a square or HEIGHT WIDTH, multiples '
                        "of 14 (default: the --dad checkpoint's, else 322)")
    parser.add_argument('--out', required=True, type=Path, metavar='DIR',
                        help='output folder')


def kinds_of(args: argparse.Namespace) -> list[str]:
    """The kinds to export; the student needs --dad.

    Raises:
        ConfigError: a student asked for without --dad.

    """
    kind = args.kind or ('both' if args.dad is not None else 'teacher')
    kinds = ['teacher', 'student'] if kind == 'both' else [kind]
    if 'student' in kinds and args.dad is None:
        msg = 'exporting the student needs --dad DAD.pt (the teacher needs only --checkpoint)'
        raise ConfigError(msg)
    return kinds


def run(args: argparse.Namespace) -> int:
    """Load the weights and write one ONNX file per kind and precision."""
    kinds = kinds_of(args)
    if args.image_size is not None and len(args.image_size) > 2:
        msg = f'--image-size takes one or two values, got {len(args.image_size)}'
        raise ConfigError(msg)
    from dad_ros.model import load_dad, load_salad, resolve_preprocessing
    from dad_ros.model.onnx_export import export_onnx

    model = load_salad(args.checkpoint, device='cpu')
    recorded = load_dad(model, args.dad) if args.dad is not None else None
    pre = resolve_preprocessing(recorded, overrides={'image_size': args.image_size},
                                patch_size=model.config.patch_size,
                                num_clusters=model.config.num_clusters)
    size = pre.image_size
    for kind in kinds:
        for precision in dict.fromkeys(args.precision):
            path = args.out / f'{kind}-{size[0]}x{size[1]}-{precision}.onnx'
            export_onnx(model, kind, (size[0], size[1]), path, precision)
            print(f'wrote {path} ({kind}, {precision}, {size[0]}x{size[1]}, dynamic batch)')
    return 0
