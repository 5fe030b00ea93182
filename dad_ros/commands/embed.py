"""`dad_ros embed`: SALAD (teacher) or DAD (student) descriptors for image files."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dad_ros import defaults
from dad_ros.commands.runtime_args import (
    add_runtime_arguments,
    check_runtime_arguments,
    encoder_from_args,
)
from dad_ros.depth.settings import add_depth_arguments
from dad_ros.errors import ConfigError, ImageFormatError
from dad_ros.util.device import CHOICES as DEVICE_CHOICES

if TYPE_CHECKING:
    import numpy as np
    import torch
    from numpy.typing import NDArray

    from dad_ros.model.preprocess import Preprocessor

    #: uint8 [H, W, 3] RGB, float32 [H, W] metres (NaN invalid), float32 [N, D] descriptors.
    Rgb = NDArray[np.uint8]
    Depth = NDArray[np.float32]
    Descriptors = NDArray[np.float32]

    #: What embeds a batch: model(rgb, depth or None) -> descriptors (DadModel, Encoder).
    Embedder = Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]

HELP = 'compute L2-normalised place descriptors for images (teacher, or student with depth)'
DESCRIPTION = (
    'Compute one descriptor per image and save them as a float32 N x D .npy array (row i for '
    'IMAGE i, unit L2 norm). Without --dad the descriptors come from the SALAD teacher; with '
    '--dad and one --depth file per image (or --depth-source dav2: Depth Anything V2 depth of '
    'each image) they come from the DAD student. Depth files are '
    '16-bit PNG in millimetres (0 = invalid) or .npy float metres (NaN/inf/<=0 invalid). '
    'Nothing is written unless every image succeeds.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags."""
    parser.add_argument('images', nargs='+', metavar='IMAGE', type=Path,
                        help='RGB image files (any format Pillow reads)')
    parser.add_argument('--checkpoint', required=True, type=Path, metavar='SALAD.ckpt',
                        help='SALAD weights in the official flat layout (dino_salad.ckpt or a '
                        'file written by dad_ros)')
    parser.add_argument('--dad', type=Path, metavar='DAD.pt', default=None,
                        help='DAD checkpoint: embed with the depth-aware student')
    parser.add_argument('--depth', nargs='+', type=Path, metavar='DEPTH', default=None,
                        help='one depth file per image (needs --dad): 16-bit PNG millimetres '
                        'or .npy metres')
    parser.add_argument('--out', required=True, type=Path, metavar='OUT.npy',
                        help='output .npy file (written atomically)')
    parser.add_argument('--image-size', nargs='+', type=int, default=None, metavar='PX',
                        help='network input size: one value for a square or HEIGHT WIDTH, '
                        'multiples of 14 (default: the --dad checkpoint\'s, else '
                        f'{defaults.IMAGE_SIZE})')
    parser.add_argument('--resize', choices=defaults.RESIZE_MODES, default=None,
                        help="resize mode: 'pil' = SALAD eval (Pillow bilinear on uint8), "
                        "'tensor' = WildCross eval (antialiased float resize) (default: the "
                        f"--dad checkpoint's, else {defaults.BASE_RESIZE})")
    parser.add_argument('--max-depth', type=float, default=None, metavar='M',
                        help="depth range in metres for 'metric' depth scaling (default: the "
                        f"--dad checkpoint's, else {defaults.MAX_DEPTH_M:g})")
    parser.add_argument('--depth-norm', choices=defaults.DEPTH_NORMS, default=None,
                        help="depth scaling: 'metric' (clip to --max-depth), 'inverted' "
                        "(1 - metric: near is large) or 'relative' (per-image min-max) "
                        f"(default: the --dad checkpoint's, else {defaults.DEPTH_NORM})")
    parser.add_argument('--batch-size', type=int, default=8, metavar='N',
                        help='images per forward pass')
    parser.add_argument('--device', choices=DEVICE_CHOICES, default='auto',
                        help='where to run the model (auto = cuda when available)')
    add_runtime_arguments(parser)
    add_depth_arguments(parser.add_argument_group(
        'depth source (with --dad; dav2 replaces the --depth files)'))


def read_rgb(path: Path) -> Rgb:
    """Decode an image file to uint8 [H, W, 3] RGB with Pillow, as SALAD's eval loader does."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            image.load()
            return np.asarray(image.convert('RGB'))
    except FileNotFoundError:
        msg = f'image {path} does not exist'
        raise ImageFormatError(msg) from None
    except (UnidentifiedImageError, OSError, ValueError) as err:
        msg = f'cannot decode image {path}: {err}'
        raise ImageFormatError(msg) from None


def read_depth(path: Path) -> Depth:
    """Read a depth file to float32 [H, W] metres, NaN where invalid."""
    import numpy as np

    from dad_ros.data.images import read_depth_png

    if not path.is_file():
        msg = f'depth file {path} does not exist'
        raise ImageFormatError(msg)
    if path.suffix.lower() == '.npy':
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            msg = f'cannot read depth array {path}: {err}'
            raise ImageFormatError(msg) from None
        if depth.dtype.kind != 'f' or depth.ndim != 2:
            msg = f'depth array {path} must be 2-D float metres, got {depth.dtype} {depth.shape}'
            raise ImageFormatError(msg)
        return depth.astype(np.float32)
    if path.suffix.lower() != '.png':
        msg = f'depth file {path} must be a 16-bit .png (millimetres) or a .npy (metres)'
        raise ImageFormatError(msg)
    return read_depth_png(path)


def _check_inputs(args: argparse.Namespace) -> None:
    check_runtime_arguments(args)
    if args.depth is not None and args.dad is None:
        msg = '--depth needs --dad (depth is only used by the DAD student)'
        raise ConfigError(msg)
    dav2 = args.depth_source == 'dav2'
    if dav2 and (args.dad is None or args.depth is not None):
        msg = ('--depth-source dav2 computes the DAD student\'s depth from the images: give '
               '--dad and no --depth files')
        raise ConfigError(msg)
    if args.dad is not None and not dav2:
        if args.depth is None:
            msg = '--dad needs one --depth file per image (or --depth-source dav2)'
            raise ConfigError(msg)
        if len(args.depth) != len(args.images):
            msg = f'got {len(args.depth)} depth files for {len(args.images)} images'
            raise ConfigError(msg)
    if args.batch_size < 1:
        msg = f'--batch-size must be at least 1, got {args.batch_size}'
        raise ConfigError(msg)
    if args.image_size is not None and len(args.image_size) > 2:
        msg = f'--image-size takes one or two values, got {len(args.image_size)}'
        raise ConfigError(msg)
    if not args.out.parent.is_dir():
        msg = f'output directory {args.out.parent} does not exist'
        raise ConfigError(msg)
    missing = [str(p) for p in [*args.images, *(args.depth or [])] if not p.is_file()]
    if missing:
        msg = f'input file(s) not found: {", ".join(missing[:5])}'
        raise ImageFormatError(msg)


def save_atomic(array: Descriptors, path: Path) -> None:
    """np.save that leaves either the old file or the whole new one (dad_ros.util)."""
    import numpy as np

    from dad_ros.util import atomic_path

    with atomic_path(path) as tmp, open(tmp, 'wb') as handle:
        np.save(handle, array)


def embed_files(images: Sequence[Path], depths: Sequence[Path] | None, model: Embedder,
                preprocessor: Preprocessor, batch_size: int, device: str | torch.device,
                depth_of: Callable[[Rgb], Depth] | None = None) -> Descriptors:
    """Descriptors [N, D] float32 for image files (and depth for the student).

    The student's depth comes from the depth files, or from `depth_of(rgb)` (a depth model).
    `model` is anything called as model(rgb) / model(rgb, depth): a DadModel or an Encoder.
    """
    import numpy as np
    import torch
    from tqdm import tqdm

    rows = []
    with tqdm(total=len(images), unit='img', desc='embed', disable=len(images) <= batch_size,
              leave=False) as bar, torch.inference_mode():
        for start in range(0, len(images), batch_size):
            chunk = images[start:start + batch_size]
            rgbs = [read_rgb(p) for p in chunk]
            maps = None if depths is None else [read_depth(p)
                                               for p in depths[start:start + batch_size]]
            if depth_of is not None:
                maps = [depth_of(rgb) for rgb in rgbs]
            try:
                rgb, depth = preprocessor.batch(rgbs, maps)
            except ImageFormatError as err:
                msg = f'{err} (batch starting at {chunk[0]})'
                raise ImageFormatError(msg) from None
            rgb = rgb.to(device)
            desc = model(rgb, None if depth is None else depth.to(device))
            rows.append(desc.float().cpu().numpy())
            bar.update(len(chunk))
    return np.concatenate(rows).astype(np.float32, copy=False)


def _student_depth(args: argparse.Namespace, recorded: Mapping[str, object], depth_norm: str,
                   device: torch.device) -> Callable[[Rgb], Depth] | None:
    """DAv2 depth for --depth-source dav2 (None: the --depth files), checked against the record.

    Notes (an old checkpoint without a record, an allowed mismatch) go to stderr.
    """
    import sys

    from dad_ros.depth.settings import (
        DepthRecord,
        check_depth_record,
        relative_norm_note,
        settings_from_args,
    )

    settings = settings_from_args(args)
    trained = DepthRecord.from_config(recorded, str(args.dad))
    used = DepthRecord.sensor(depth_norm)
    notes: list[str | None] = []
    depth_of = None
    if settings.is_dav2:
        from dad_ros.depth.source import open_dav2

        dav2 = open_dav2(settings, device, trained)
        notes += [dav2.estimator.warning, relative_norm_note(dav2.kind, depth_norm)]
        used = dav2.record(depth_norm)
        depth_of = dav2.infer
    notes += check_depth_record(trained, used, allow=args.allow_depth_mismatch,
                                checkpoint=str(args.dad), override='--allow-depth-mismatch')
    for note in notes:
        if note:
            print(f'dad_ros embed: note: {note}', file=sys.stderr)
    return depth_of


def run(args: argparse.Namespace) -> int:
    """Embed the images and write OUT.npy."""
    _check_inputs(args)
    from dad_ros.model import load_dad, load_salad, resolve_preprocessing
    from dad_ros.util import resolve_device

    device = resolve_device(args.device)
    model = load_salad(args.checkpoint, device=device)
    recorded = load_dad(model, args.dad) if args.dad is not None else None
    overrides = {'image_size': args.image_size, 'resize': args.resize,
                 'max_depth': args.max_depth, 'depth_norm': args.depth_norm}
    preprocessor = resolve_preprocessing(recorded, overrides=overrides,
                                         patch_size=model.config.patch_size,
                                         num_clusters=model.config.num_clusters)
    depth_of = None
    if recorded is not None:
        depth_of = _student_depth(args, recorded, preprocessor.depth_norm, device)
    encoder = encoder_from_args(model, args)
    desc = embed_files(args.images, args.depth, encoder, preprocessor, args.batch_size, device,
                       depth_of)
    save_atomic(desc, args.out)
    kind = 'student (DAD)' if args.dad is not None else 'teacher (SALAD)'
    print(f'wrote {desc.shape[0]} x {desc.shape[1]} {kind} descriptors to {args.out}')
    return 0
