"""`dad_ros map`: inspect, check, export, compact and sync maps; run a fleet map server."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dad_ros.mapping.index import IndexConfig

HELP = 'inspect, verify, export, compact or sync a descriptor map; run a fleet map server'
DESCRIPTION = ('Tools for a dad_ros descriptor map: a directory (manifest.json, keyframes.sqlite, '
               'index.faiss) or a fleet map URI (postgresql:///fleet?host=DIR/socket). `info` '
               'prints JSON, `verify` exits 1 when the map is inconsistent, `export` writes every '
               'record to one .npz, `import` adds one, `compact` rebuilds the search index, '
               "`server` runs the bundled PostgreSQL, `sync` uploads a robot's map to the fleet "
               'map, `grant` gives a robot its own role.')
MAP_HELP = 'map directory or postgresql:// URI'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the map tools as sub-subcommands."""
    sub = parser.add_subparsers(dest='map_command', metavar='ACTION', required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter

    info = sub.add_parser('info', help='print count, sessions, dim, fingerprint, index kind and '
                          'size on disk as JSON', formatter_class=fmt)
    info.add_argument('path', help=MAP_HELP)

    verify = sub.add_parser('verify', help='check that database, index and manifest agree '
                            '(exit 1 on any problem)', formatter_class=fmt)
    verify.add_argument('path', help=MAP_HELP)

    export = sub.add_parser('export', help='write ids, stamps, sessions, poses, frame ids and '
                            'descriptors to an .npz', formatter_class=fmt)
    export.add_argument('path', help=MAP_HELP)
    export.add_argument('out', help='output .npz file (written atomically)')

    imp = sub.add_parser('import', help='add the records of an export .npz (new ids, a new '
                         'session)', formatter_class=fmt)
    imp.add_argument('path', help=MAP_HELP)
    imp.add_argument('source', help='.npz written by dad_ros map export')
    imp.add_argument('--robot', default=None, help='fleet map only: the robot to add as')

    compact = sub.add_parser('compact', help='rebuild the search index from the database '
                             '(refits the PCA of an approximate index or of a fleet map)',
                             formatter_class=fmt)
    compact.add_argument('path', help=MAP_HELP)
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
    compact.add_argument('--robot-indexes', action='store_true',
                         help='fleet map only: build the partial HNSW index of each robot '
                         'holding a small share of the map (fast robot filters), no refit')
    _fleet_arguments(sub, fmt)


def _fleet_arguments(sub: argparse._SubParsersAction[argparse.ArgumentParser],
                     fmt: type[argparse.HelpFormatter]) -> None:
    """The fleet map tools: server, sync, grant."""
    server = sub.add_parser('server', help='init, start or stop the bundled PostgreSQL (Unix '
                            'socket only) for a fleet map', formatter_class=fmt)
    server.add_argument('server_action', choices=('init', 'start', 'stop'))
    server.add_argument('dir', help='server directory (data/, socket/, server.log)')

    sync = sub.add_parser('sync', help="upload a robot's embedded map to a fleet map "
                          "(idempotent, resumable) and download the other robots' codes",
                          formatter_class=fmt)
    sync.add_argument('local', help="the robot's map directory")
    sync.add_argument('uri', help='fleet map postgresql:// URI')
    sync.add_argument('--robot', required=True, help='robot name the keyframes belong to')
    sync.add_argument('--batch', type=int, default=64, help='keyframes per transaction')
    sync.add_argument('--no-download', action='store_true',
                      help="upload only (no LOCAL.fleet.npz of the other robots' codes)")

    grant = sub.add_parser('grant', help='register a robot in a team with its own login role '
                           '(row-level security)', formatter_class=fmt)
    grant.add_argument('uri', help='fleet map postgresql:// URI (as the operator)')
    grant.add_argument('--robot', required=True, help='robot name')
    grant.add_argument('--team', required=True, help='team whose rows the robot may read')
    grant.add_argument('--role', default=None, help='login role (default robot_<name>)')
    grant.add_argument('--operator', action='store_true',
                       help='the role reads every team (member of fleet_operator)')


def _config(args: argparse.Namespace, stored: IndexConfig) -> IndexConfig:
    """The stored index settings with the flags given to `compact` put over them."""
    from dad_ros.mapping.index import IndexConfig

    values = stored.to_dict()
    if args.approximate_above is not None:
        values['approximate_above'] = args.approximate_above or None
    for name in ('method', 'pca_dim', 'rerank'):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    return IndexConfig.from_dict(values)


def _server(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dad_ros.mapping.server import PgServer

    server = PgServer(Path(args.dir))
    if args.server_action == 'init':
        server.init()
        print(f'initialised a PostgreSQL server in {args.dir}; start it with dad_ros map '
              f'server start {args.dir}')
    elif args.server_action == 'start':
        print(server.start())
    else:
        pid = server.stop()
        print(f'stopped server pid {pid}' if pid else f'no server running in {args.dir}')
    return 0


def _sync(args: argparse.Namespace) -> int:
    from dad_ros.mapping.sync import sync_map

    report = sync_map(args.local, args.uri, args.robot, batch=args.batch,
                      download=not args.no_download)
    print(json.dumps({'uploaded': report.uploaded, 'already_there': report.already,
                      'downloaded': report.downloaded,
                      'cache': None if report.cache is None else str(report.cache)}))
    return 0


def _grant(args: argparse.Namespace) -> int:
    from dad_ros.mapping.postgres import grant_robot

    role = grant_robot(args.uri, args.robot, args.team, role=args.role, operator=args.operator)
    print(f'robot {args.robot} (team {args.team}) connects as role {role}')
    return 0


def _compact(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dad_ros.mapping.backend import is_uri
    from dad_ros.mapping.descriptor_map import DescriptorMap
    from dad_ros.mapping.errors import MapError
    from dad_ros.mapping.index import IndexConfig
    from dad_ros.mapping.manifest import MANIFEST_NAME, read_manifest

    if is_uri(args.path):
        from dad_ros.mapping.postgres import PostgresMap

        with PostgresMap.open(args.path, session=False) as fleet:
            if args.robot_indexes:
                robots = fleet.build_robot_indexes(concurrently=True)  # writers go on
                print(f"robots with their own index in {args.path}: "
                      f"{', '.join(robots) or 'none'}")
                return 0
            recoded = fleet.refit_projection()
            robots = fleet.stats()['index'].get('robot_indexes', [])
        print(f'refitted the fleet PCA and recoded {recoded} keyframes in {args.path}; robots '
              f"with their own index: {', '.join(robots) or 'none'}")
        return 0
    if args.robot_indexes:
        msg = (f'--robot-indexes builds a fleet map\'s per-robot indexes; {args.path} is an '
               'embedded map (give a postgresql:// URI)')
        raise MapError(msg)
    stored = read_manifest(Path(args.path) / MANIFEST_NAME).index
    config = _config(args, IndexConfig.from_dict(stored))
    with DescriptorMap.rebuild(args.path, index=config) as dmap:
        stats = dmap.stats()
    print(f"rebuilt the {stats['index']['kind']} index of {stats['count']} keyframes in "
          f'{args.path}')
    return 0


def run(args: argparse.Namespace) -> int:
    """Run one map tool; map problems raise MapError (one line, exit 2)."""
    from dad_ros.mapping.backend import open_map

    action = args.map_command
    special = {'server': _server, 'sync': _sync, 'grant': _grant, 'compact': _compact}
    if action in special:
        return special[action](args)
    if action == 'info':
        with open_map(args.path, readonly=True) as dmap:  # builds no search index
            stats = dmap.stats()
        stats.pop('current_session', None)
        print(json.dumps(stats, indent=2, sort_keys=True))
        return 0
    if action == 'verify':
        with open_map(args.path, readonly=True) as dmap:
            problems = dmap.verify()
            count = len(dmap)
        print(json.dumps({'path': args.path, 'count': count, 'ok': not problems,
                          'problems': problems}, indent=2))
        for problem in problems:
            print(f'dad_ros map verify: {problem}', file=sys.stderr)
        return 1 if problems else 0
    if action == 'export':
        with open_map(args.path, readonly=True) as dmap:
            out = dmap.export(args.out)
            count = len(dmap)
        print(f'wrote {count} keyframes to {out}')
        return 0
    if action == 'import':
        with open_map(args.path, robot=args.robot) as dmap:
            count = dmap.import_npz(args.source)
        print(f'added {count} keyframes to {args.path}')
        return 0
    raise AssertionError(f'unknown map action {action}')  # argparse restricts the choices
