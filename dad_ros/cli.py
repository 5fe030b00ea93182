"""The `dad_ros` console script: a dispatcher over the modules in `dad_ros.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

from dad_ros.errors import DadRosError
from dad_ros.util.threads import apply_thread_policy

#: Subcommands in the order `--help` lists them.
COMMANDS = ('embed', 'synth', 'extract', 'depth', 'train', 'eval', 'play', 'map', 'posegraph',
            'verify', 'export')


def _load(name: str) -> ModuleType | None:
    """Import a command module; a command whose module is absent is simply not offered."""
    module_name = f'dad_ros.commands.{name}'
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with one subparser per available command."""
    parser = argparse.ArgumentParser(
        prog='dad_ros',
        description='Depth-Aware Distillation place recognition: tools for data, training, '
        'evaluation and maps.',
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name in COMMANDS:
        module = _load(name)
        if module is None:
            continue
        child = sub.add_parser(
            name,
            help=module.HELP,
            description=getattr(module, 'DESCRIPTION', module.HELP),
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        module.add_arguments(child)
        child.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; errors a user can fix become one line on stderr and exit code 2.

    The CPU thread policy is applied between parsing and running, before any command
    imports torch (see `dad_ros.util.threads`).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    threads = getattr(args, 'threads', 0)
    try:
        apply_thread_policy(threads if isinstance(threads, int) and threads > 0 else 0)
        return int(args._run(args))
    except DadRosError as err:
        print(f'dad_ros {args.command}: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'dad_ros {args.command}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
