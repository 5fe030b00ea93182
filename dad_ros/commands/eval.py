"""`dad_ros eval`: Baseline, Baseline fine-tuned and DAD side by side, WildCross protocol."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from dad_ros import defaults
from dad_ros.commands.pose_tf import add_pose_tf_argument, apply_pose_tf
from dad_ros.commands.runtime_args import (
    add_runtime_arguments,
    check_runtime_arguments,
    encoder_from_args,
)

if TYPE_CHECKING:
    from dad_ros.depth.settings import DepthSettings

HELP = 'evaluate SALAD, the RGB fine-tuned baseline and DAD with the WildCross protocol'
DESCRIPTION = (
    'Embed every --stride-th frame of each bag or sequence with each given model (the baseline '
    'always; DAD with --dad; the fine-tuned baseline with --rgb-finetuned) and compute '
    'WildCross intra-sequence (loop closure after --time-window seconds) and inter-sequence '
    '(every ordered pair of sequences of one environment) Recall@1/5. Environments come from '
    'the name prefix (V-* Venman, K-* Karawatha, else the part before "-") or --env. Writes '
    'results.json, table.md, inter-sequence R@1 heatmaps and a grid of queries where the '
    'models disagree to --out; descriptors are cached so re-running does not re-embed. '
    'With --loops it also runs the node\'s recognizer over the sources (as vpr_node would, '
    'with geometric verification) and scores its loop closures with and without '
    'verification in OUT/loops/.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags."""
    from dad_ros.depth.settings import add_depth_arguments
    from dad_ros.eval.retrieval.wildcross import Protocol

    p = Protocol()
    data = parser.add_argument_group('data')
    data.add_argument('--bag', dest='bags', action='extend', nargs='+', default=[],
                      metavar='BAG', help='rosbag2 folder(s) or files, one per sequence')
    data.add_argument('--sequence', dest='sequences', action='extend', nargs='+', default=[],
                      metavar='DIR', help='WildCross-layout sequence folder(s)')
    data.add_argument('--rgb-topic', default=None, metavar='TOPIC',
                      help='RGB topic in bags (default: auto-detect)')
    data.add_argument('--depth-topic', default=None, metavar='TOPIC',
                      help='depth topic in bags (default: auto-detect)')
    data.add_argument('--pose-topic', default=None, metavar='TOPIC',
                      help='pose/odometry topic in bags (default: auto-detect)')
    add_pose_tf_argument(data)
    data.add_argument('--env', action='append', default=[], metavar='NAME=SEQ,SEQ',
                      help='put sequences into a named environment (repeatable); others use '
                      'their name prefix')
    models = parser.add_argument_group('models')
    models.add_argument('--base', required=True, metavar='SALAD.ckpt',
                        help='base SALAD checkpoint (the Baseline), or a preset name such as '
                        'tiny for a seeded random base')
    models.add_argument('--base-seed', type=int, default=0,
                        help='seed of the random base when --base is a preset name')
    models.add_argument('--dad', default=None, metavar='RUN/dad.pt',
                        help='DAD checkpoint to evaluate as "dad"')
    models.add_argument('--rgb-finetuned', default=None, metavar='RUN/rgb_finetuned.pt',
                        help='RGB fine-tuned baseline to evaluate as "rgb_finetuned"')
    models.add_argument('--allow-base-mismatch', action='store_true',
                        help='accept checkpoints trained on other base weights')
    add_depth_arguments(parser.add_argument_group(
        'depth source (DAD; checked against the record in its checkpoint)'))
    proto = parser.add_argument_group('protocol (defaults: WildCross)')
    proto.add_argument('--protocol', choices=('intra', 'inter', 'both', 'none'),
                       default='both',
                       help='which WildCross evaluation to run (none: only --loops)')
    proto.add_argument('--stride', type=int, default=p.stride,
                       help='use every n-th frame of each sequence')
    proto.add_argument('--time-window', type=float, default=p.time_window, metavar='S',
                       help='intra: queries need this many seconds since the start, and the '
                       'database holds frames at least this much older (plus one)')
    proto.add_argument('--threshold', type=float, default=p.threshold, metavar='M',
                       help='metres: revisit test (< M), correct retrieval (<= M), inter '
                       'positives (<= M)')
    proto.add_argument('--min-database', type=int, default=p.min_database, metavar='N',
                       help='intra: a query counts only when its database has more frames')
    loops = parser.add_argument_group('loop closures (the node\'s recognizer offline)')
    loops.add_argument('--loops', action='store_true',
                       help="run vpr_node's PlaceRecognizer over the sources in order (one "
                       'map) and score what it would publish: candidates (unverified, correct '
                       'within --threshold m) and verified edges (correct within 0.5 m and 5 '
                       'deg): precision, recall, PR curve, max recall at 100%% precision, in '
                       'OUT/loops/; verification needs depth and intrinsics (CameraInfo)')
    loops.add_argument('--loop-params', type=Path, default=None, metavar='PARAMS.yaml',
                       help='vpr_node parameters of that run (min_score, top_k, '
                       'exclude_recent_s, keyframe policy, verify_*); default: the node\'s '
                       'defaults at the square --image-size')
    loops.add_argument('--loop-model', choices=('dad', 'baseline'), default=None,
                       help='descriptors of the run (default: dad with --dad, else baseline)')
    loops.add_argument('--loop-graph', action='store_true',
                       help='also optimise odometry with simulated drift plus the loops with '
                       'GTSAM (ATE table and trajectory plot)')
    run = parser.add_argument_group('run')
    run.add_argument('--out', required=True, type=Path, metavar='DIR',
                     help='output folder for results.json, table.md and figures')
    run.add_argument('--resize', choices=defaults.RESIZE_MODES,
                     default=defaults.WILDCROSS_RESIZE,
                     help="'tensor': WildCross eval (normalise, then antialiased float resize); "
                     "'pil': SALAD eval (Pillow bilinear on uint8)")
    run.add_argument('--image-size', type=int, nargs='+', default=[defaults.IMAGE_SIZE],
                     metavar='PX',
                     help='network input size: one value for a square or HEIGHT WIDTH')
    run.add_argument('--batch-size', type=int, default=32, metavar='N',
                     help='images per forward pass')
    run.add_argument('--device', default='auto', help='cpu, cuda, cuda:N or auto')
    add_runtime_arguments(run)
    run.add_argument('--cache-dir', type=Path, default=None, metavar='DIR',
                     help='descriptor cache (default: OUT/cache)')
    run.add_argument('--examples', type=int, default=8, metavar='N',
                     help='queries shown in the disagreement grid (0: no grid)')
    run.add_argument('--no-progress', action='store_true', help='hide the progress bars')


def run(args: argparse.Namespace) -> int:
    """Embed, evaluate, and write the report (and the loop-closure report with --loops)."""
    from dad_ros.depth.settings import settings_from_args
    from dad_ros.errors import ConfigError
    from dad_ros.util import resolve_device

    apply_pose_tf(args)
    sources = list(args.bags) + list(args.sequences)
    if not sources:
        msg = 'give the sequences to evaluate with --bag or --sequence'
        raise ConfigError(msg)
    check_runtime_arguments(args)
    if args.batch_size < 1 or len(args.image_size) not in (1, 2):
        msg = '--batch-size must be >= 1 and --image-size takes one or two numbers'
        raise ConfigError(msg)
    if args.protocol == 'none' and not args.loops:
        raise ConfigError('--protocol none evaluates nothing without --loops')
    if args.loop_model == 'dad' and not args.dad:
        raise ConfigError('--loop-model dad needs --dad')
    device = str(resolve_device(args.device))
    depth = settings_from_args(args)
    if depth.is_dav2 and not args.dad:
        msg = '--depth-source dav2 feeds the DAD student: give --dad'
        raise ConfigError(msg)
    if args.protocol != 'none':
        _wildcross(args, sources, device, depth)
    if args.loops:
        _loops(args, sources, device, depth)
    return 0


def _wildcross(args: argparse.Namespace, sources: list[str], device: str,
               depth: DepthSettings) -> None:
    """Embed every model, run the WildCross protocol, write its report."""
    import sys

    from tqdm import tqdm

    from dad_ros.errors import ConfigError
    from dad_ros.eval.retrieval import report
    from dad_ros.eval.retrieval.runner import build_models, evaluate, load_sequence
    from dad_ros.eval.retrieval.wildcross import Protocol, parse_env_overrides

    protocol = Protocol(args.stride, args.time_window, args.threshold, args.min_database)
    env = parse_env_overrides(args.env)
    out: Path = args.out
    cache = args.cache_dir or out / 'cache'
    notes: list[str] = []
    models = build_models(args.base, args.base_seed, args.dad, args.rgb_finetuned,
                          args.image_size, args.resize, device, args.allow_base_mismatch,
                          depth, cache, args.allow_depth_mismatch, notes,
                          lambda model: encoder_from_args(model, args))
    for note in notes:
        print(f'dad_ros eval: note: {note}', file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    topics = {'rgb': args.rgb_topic, 'depth': args.depth_topic, 'pose': args.pose_topic}
    bar = None if args.no_progress else (lambda it, d: tqdm(it, desc=d, unit='frame',
                                                            leave=False))
    seqs = [load_sequence(s, models, args.stride, cache, topics, args.batch_size, device, bar)
            for s in sources]
    names = [s.name for s in seqs]
    unknown = sorted(set(env) - set(names))
    if unknown:
        msg = f'--env names sequences that are not evaluated: {", ".join(unknown)}'
        raise ConfigError(msg)
    ev = evaluate(seqs, [m.name for m in models], protocol, args.protocol, env)
    written = [report.write_results(ev.results, out), report.write_table(ev.results, names, out,
                                                                         env)]
    if ev.inter:
        written += report.write_heatmaps(ev.results, names, out)
    if args.examples > 0:
        thumbs = {s.name: s.thumbs for s in seqs}
        second = 'dad' if args.dad else ('rgb_finetuned' if args.rgb_finetuned else None)
        if second:
            grid = report.write_example_grid(ev, thumbs, out, 'baseline', second,
                                             args.examples)
            if grid is not None:
                written.append(grid)
    print(report.table_markdown(ev.results, names, env))
    print(f'preprocessing: resize={args.resize}, image size {models[0].preprocess.image_size}')
    for path in written:
        print(f'wrote {path}')


def _loops(args: argparse.Namespace, sources: list[str], device: str,
           depth: DepthSettings) -> None:
    """The node's recognizer over the sources; loop closures scored into OUT/loops/."""
    from tqdm import tqdm

    from dad_ros.eval.loops.report import OUTPUTS, summary_lines
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.replay import evaluate_loops, loop_config

    out: Path = args.out / 'loops'
    out.mkdir(parents=True, exist_ok=True)
    if args.loop_params is not None:
        params = NodeConfig.from_yaml(args.loop_params)
    else:
        params = NodeConfig(image_size=args.image_size[0]) if len(args.image_size) == 1 \
            else NodeConfig()
    use_dad = args.loop_model == 'dad' or (args.loop_model is None and bool(args.dad))
    base = _base_file(args.base, args.base_seed, out)
    config = loop_config(params, base, args.dad if use_dad else '', out / 'map', device,
                         depth if use_dad else None)
    topics = {'rgb': args.rgb_topic, 'depth': args.depth_topic, 'pose': args.pose_topic}
    bar = None if args.no_progress else (lambda it, d: tqdm(it, desc=d, unit='frame',
                                                            leave=False))
    results = evaluate_loops(sources, config, out, radius_m=args.threshold, stride=args.stride,
                             topics=topics, graph=args.loop_graph, progress=bar)
    counts = results['run']  # the run's counts (LoopRun.counts), a JSON object
    verified = isinstance(counts, dict) and bool(counts['verifying'])
    print('## Loop closures (' + ('DAD student' if use_dad else 'baseline teacher')
          + (', verified' if verified else ', verification off') + ')')
    for line in summary_lines(results):
        print(line)
    names = [n for n in OUTPUTS if (out / n).is_file()]
    print(f'wrote {out}/' + ', '.join([*names, 'log.jsonl']))


def _base_file(base: str, seed: int, out: Path) -> str:
    """`base` when it is a file, else the preset it names saved as a checkpoint in `out`.

    The recognizer loads checkpoints as the node does; a preset (e.g. `tiny`) is built with
    its seed and written once.
    """
    if Path(base).is_file():
        return base
    from dad_ros.model import load_base, save_salad

    path = out / f'base-{base}-seed{seed}.ckpt'
    if not path.is_file():
        save_salad(load_base(base, seed, 'cpu'), path)
    return str(path)
