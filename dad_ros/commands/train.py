"""`dad_ros train`: train DAD's depth embedding, the RGB fine-tuned baseline, or SALAD itself."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from dad_ros.commands.pose_tf import add_pose_tf_argument, apply_pose_tf

HELP = 'train DAD (F_d, alpha), the RGB fine-tuned baseline or SALAD on posed traversals'
DESCRIPTION = (
    'Train on bags or WildCross sequence folders with poses. --mode dad trains only the depth '
    'patch embedding F_d and alpha with triplet + lambda * (1 - cos(z_s, z_t)); --mode '
    'rgb-finetune trains only the RGB patch embedding with the triplet loss (the paper\'s '
    '"Baseline fine-tuned"); --mode salad follows WildCross\'s SALAD fine-tuning recipe (last '
    'blocks + aggregator, multi-similarity loss), and from a preset base (--base tiny) trains '
    'every weight. Options come from --config (YAML, see params/train.yaml), overridden by '
    'flags; the resolved config, one checkpoint per epoch, log.jsonl, curves.png and resume.pt '
    'go to --out. Under torchrun the same command trains with DistributedDataParallel.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags (one per TrainConfig field plus run control)."""
    from dad_ros.train.config import add_config_arguments

    run = parser.add_argument_group('run')
    run.add_argument('--out', type=Path, metavar='RUN_DIR', default=None,
                     help='run directory for checkpoints, logs and caches (required unless '
                     '--resume)')
    run.add_argument('--resume', type=Path, metavar='RUN_DIR', default=None,
                     help='continue the run in RUN_DIR exactly where its last epoch ended '
                     '(its config.yaml is used; only --epochs and runtime flags may change)')
    run.add_argument('--config', type=Path, metavar='YAML', default=None,
                     help='training options as YAML (e.g. params/train.yaml); flags win')
    run.add_argument('--no-progress', action='store_true',
                     help='hide the progress bars')
    add_pose_tf_argument(run)
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Resolve the config, train, and print where the checkpoint is."""
    from dad_ros.errors import ConfigError
    from dad_ros.train.config import TrainConfig, config_from_args
    from dad_ros.train.rundir import CONFIG_NAME
    from dad_ros.train.trainer import train

    apply_pose_tf(args)
    notes: list[str] = []
    if args.resume is not None:
        if args.out is not None and args.out.resolve() != args.resume.resolve():
            msg = '--out and --resume name different run directories; give only --resume'
            raise ConfigError(msg)
        if args.config is not None:
            msg = '--config cannot be combined with --resume (the run keeps its own config)'
            raise ConfigError(msg)
        saved = args.resume / CONFIG_NAME
        if not saved.is_file():
            msg = f'{args.resume} has no {CONFIG_NAME}: not a dad_ros training run'
            raise ConfigError(msg)
        config = config_from_args(args, TrainConfig.from_yaml(saved, notes), notes)
        _print_notes(notes)
        out = train(config, args.resume, resume=True, progress=not args.no_progress)
    else:
        if args.out is None:
            msg = 'give the run directory with --out (or --resume RUN_DIR)'
            raise ConfigError(msg)
        config = config_from_args(args, notes=notes)
        _print_notes(notes)
        out = train(config, args.out, progress=not args.no_progress)
    if os.environ.get('RANK', '0') == '0':  # under torchrun only rank 0 reports
        print(f'checkpoint: {out}')
        print(f'log: {out.parent / "log.jsonl"}  curves: {out.parent / "curves.png"}')
    return 0


def _print_notes(notes: list[str]) -> None:
    if os.environ.get('RANK', '0') == '0':
        for note in notes:
            print(f'dad_ros train: note: {note}', file=sys.stderr)
