"""`dad_ros map`: inspect, check, export and compact a descriptor map directory."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dad_ros.mapping.index import IndexConfig

HELP = 'inspect, verify, export or compact a descriptor map'
DESCRIPTION = ('Tools for a dad_ros descriptor map directory (manifest.json, keyframes.sqlite, '
               'index.faiss). `info` prints JSON, `verify` exits 1 when the database, index and '
               'manifest disagree, `export` writes every record to one .npz, `compact` rebuilds '
               'the search index from the database.')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the map tools as sub-subcommands."""
    sub = parser.add_subparsers(dest='map_command', metavar='ACTION', required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter

    info = sub.add_parser('info', help='print count, sessions, dim, fingerprint, index kind and '
                          'size on disk as JSON', formatter_class=fmt)
    info.add_argument('path', help='map directory')

    verify = sub.add_parser('verify', help='check that database, index and manifest agree '
                            '(exit 1 on any problem)', formatter_class=fmt)
    verify.add_argument('path', help='map directory')

    export = sub.add_parser('export', help='write ids, stamps, sessions, poses, frame ids and '
                            'descriptors to an .npz', formatter_class=fmt)
    export.add_argument('path', help='map directory')
    export.add_argument('out', help='output .npz file (written atomically)')

    compact = sub.add_parser('compact', help='rebuild the search index from the database '
                             '(refits the PCA of an approximate index)', formatter_class=fmt)
    compact.add_argument('path', help='map directory')
    compact.add_argument('--approximate-above', type=int, default=None,
                         help='switch to the approximate index at this many keyframes; '
                         '0 = always exact, None keeps the map\'s stored setting')
    compact.add_argument('--method', choices=('pca-sq8', 'pca-flat', 'hnsw'), default=None,
                         help='approximate index structure; None keeps the stored setting')
    compact.add_argument('--pca-dim', type=int, default=None,
                         help='PCA dimension of the approximate codes; None keeps the stored '
                         'setting')
    compact.add_argument('--rerank', type=int, default=None,
                         help='shortlist size re-ranked exactly; None keeps the stored setting')


def _config(args: argparse.Namespace, stored: dict[str, Any]) -> IndexConfig:
    from dad_ros.mapping.index import IndexConfig

    values = IndexConfig.from_dict(stored).to_dict()
    if args.approximate_above is not None:
        values['approximate_above'] = args.approximate_above or None
    for name in ('method', 'pca_dim', 'rerank'):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    return IndexConfig.from_dict(values)


def run(args: argparse.Namespace) -> int:
    """Run one map tool; map problems raise MapError (one line, exit 2)."""
    from dad_ros.mapping.descriptor_map import DescriptorMap
    from dad_ros.mapping.manifest import MANIFEST_NAME, read_manifest

    action = args.map_command
    if action == 'info':
        with DescriptorMap.open_readonly(args.path) as dmap:  # builds no search index
            stats = dmap.stats()
        stats.pop('current_session', None)
        print(json.dumps(stats, indent=2, sort_keys=True))
        return 0
    if action == 'verify':
        with DescriptorMap.open_readonly(args.path) as dmap:
            problems = dmap.verify()
            count = len(dmap)
        print(json.dumps({'path': args.path, 'count': count, 'ok': not problems,
                          'problems': problems}, indent=2))
        for problem in problems:
            print(f'dad_ros map verify: {problem}', file=sys.stderr)
        return 1 if problems else 0
    if action == 'export':
        with DescriptorMap.open_readonly(args.path) as dmap:
            out = dmap.export(args.out)
            count = len(dmap)
        print(f'wrote {count} keyframes to {out}')
        return 0
    if action == 'compact':
        from pathlib import Path

        stored = read_manifest(Path(args.path) / MANIFEST_NAME).index
        config = _config(args, stored)
        with DescriptorMap.rebuild(args.path, index=config) as dmap:
            stats = dmap.stats()
        print(f"rebuilt the {stats['index']['kind']} index of {stats['count']} keyframes in "
              f'{args.path}')
        return 0
    raise AssertionError(f'unknown map action {action}')  # argparse restricts the choices
