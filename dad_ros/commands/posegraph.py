"""`dad_ros posegraph`: score published loop closures and feed them to a GTSAM pose graph."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dad_ros.eval.loops.settings import GraphSettings
    from dad_ros.verify.edge import LoopEdge

from dad_ros.commands.pose_tf import add_pose_tf_argument, apply_pose_tf

HELP = 'score loop closures against ground truth and measure their effect on a pose graph'
DESCRIPTION = (
    'Judge verified edges (~/loop_closure_edges rows, LoopEdge JSON lines) and unverified '
    'candidates (~/candidates rows, e.g. a candidate_log file) against the ground-truth poses '
    'of the bags or sequence they came from: precision, recall of revisits, the '
    'precision-recall curve and the maximum recall at 100% precision. Then optimise odometry '
    'with simulated drift three ways with GTSAM (odometry only, plus the verified edges, plus '
    'the candidates as identity transforms) and report the trajectory error. Writes table.md, '
    'results.json, loops.jsonl, pr_curve.png, trajectories.png and TUM trajectories '
    '(truth.tum, odometry.tum, optimised.tum, optimised_candidates.tum: timestamp tx ty tz qx '
    'qy qz qw, for evo_ape and other SLAM tools) to --out. With --odometry recorded the pose '
    "topic is the robot's own odometry: no scoring, the graph of that odometry plus the edges "
    'is written as odometry.tum and optimised.tum.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's flags."""
    # The numpy-free settings module: `dad_ros --help` builds every parser.
    from dad_ros.eval.loops.settings import (
        EDGE_RANKINGS,
        KERNELS,
        DriftModel,
        GraphSettings,
        ScoringConfig,
    )

    s, g, d = ScoringConfig(), GraphSettings(), DriftModel()
    data = parser.add_argument_group('inputs')
    data.add_argument('--poses', nargs='+', required=True, type=Path, metavar='PATH',
                      help='ground truth: bag(s) (merged by time) or one WildCross sequence '
                      'folder; poses are taken at the RGB stamps')
    data.add_argument('--pose-topic', default=None, metavar='TOPIC',
                      help='pose/odometry topic in bags (default: auto-detect)')
    add_pose_tf_argument(data)
    data.add_argument('--rgb-topic', default=None, metavar='TOPIC',
                      help='RGB topic whose stamps are the frames (default: auto-detect)')
    data.add_argument('--map', type=Path, default=None, metavar='DIR',
                      help='the node\'s descriptor map: its keyframes (ids, stamps, sessions) '
                      'become the graph nodes and the queries of the recall; without it every '
                      '--every-th frame is a node')
    data.add_argument('--every', type=int, default=1, metavar='N',
                      help='without --map: every N-th frame is a node (loop ends always are)')
    data.add_argument('--edges', type=Path, default=None, metavar='EDGES.jsonl',
                      help='verified edges: LoopEdge.to_dict() lines, candidate_log records '
                      'of topic loop_closure_edges, or a bag recording ~/loop_closures '
                      '(dad_ros_interfaces/LoopClosureArray) or the deprecated '
                      '~/loop_closure_edges arrays')
    data.add_argument('--edges-topic', default=None, metavar='TOPIC',
                      help='when --edges is a bag: its ~/loop_closure_edges topic (default: the '
                      'one whose name ends in loop_closure_edges)')
    data.add_argument('--verify-results', type=Path, default=None, metavar='RESULTS.jsonl',
                      help='edges from `dad_ros verify --pairs` results (accepted lines)')
    data.add_argument('--verify-pairs', type=Path, default=None, metavar='PAIRS.jsonl',
                      help='the pairs file of --verify-results: its lines give each pair\'s '
                      'query_stamp and match_stamp (joined by id)')
    data.add_argument('--odometry', choices=('simulated', 'recorded'), default='simulated',
                      help='simulated: --poses are ground truth, odometry is simulated drift, '
                      'loops are scored; recorded: --poses are the robot\'s own odometry, '
                      'used as is, and only odometry.tum and optimised.tum are written')
    data.add_argument('--candidates', type=Path, default=None, metavar='CANDS.jsonl',
                      help='unverified candidates: ~/candidates rows, or candidate_log records '
                      'of topic candidates (its loop_closure records are scored too)')
    score = parser.add_argument_group('scoring')
    score.add_argument('--radius', type=float, default=s.radius_m, metavar='M',
                       help='same place: a candidate is correct and a node is a revisit within '
                       'this distance')
    score.add_argument('--exclude-recent', type=float, default=s.exclude_recent_s, metavar='S',
                       help="the node's recency window: a revisit needs a match at least this "
                       'much older (same session)')
    score.add_argument('--max-edge-error-m', type=float, default=s.max_translation_m,
                       metavar='M', help='a verified edge is correct within this translation '
                       'error of the ground-truth relative pose')
    score.add_argument('--max-edge-error-deg', type=float, default=s.max_rotation_deg,
                       metavar='DEG', help='...and within this rotation error')
    score.add_argument('--rank-edges-by', choices=EDGE_RANKINGS, default='inliers',
                       help="what the edges' precision-recall curve sweeps over")
    score.add_argument('--stamp-tolerance', type=float, default=s.tolerance_s, metavar='S',
                       help='a loop stamp matches a ground-truth frame this close')
    graph = parser.add_argument_group('pose graph')
    graph.add_argument('--no-graph', action='store_true',
                       help='score the loops only (no GTSAM, no trajectory outputs)')
    graph.add_argument('--drift', type=float, default=d.translation_frac, metavar='FRAC',
                       help='odometry translation noise per axis, as a fraction of each step')
    graph.add_argument('--heading-drift', type=float, default=d.heading_deg_per_sqrt_m,
                       metavar='DEG', help='odometry heading random walk, deg per sqrt(m)')
    graph.add_argument('--tilt-drift', type=float, default=d.tilt_deg_per_sqrt_m,
                       metavar='DEG', help='odometry roll/pitch random walk, deg per sqrt(m)')
    graph.add_argument('--seed', type=int, default=g.seed, help='odometry noise seed')
    graph.add_argument('--kernel', choices=KERNELS, default=g.kernel,
                       help='robust kernel of the loop factors')
    graph.add_argument('--kernel-k', type=float, default=g.kernel_k, metavar='K',
                       help='kernel width, in whitened residual norm of the 6-D factor')
    graph.add_argument('--nominal-sigma-m', type=float, default=g.nominal_sigma_m, metavar='M',
                       help='translation sigma given to an unverified candidate (identity '
                       'transform)')
    graph.add_argument('--nominal-sigma-deg', type=float, default=g.nominal_sigma_deg,
                       metavar='DEG', help='rotation sigma given to an unverified candidate')
    graph.add_argument('--candidate-ranks', type=int, default=g.candidate_max_rank, metavar='K',
                       help='candidates of rank <= K become loops (1: what ~/loop_closure '
                       'publishes)')
    parser.add_argument('--out', required=True, type=Path, metavar='DIR',
                        help='output folder')


def run(args: argparse.Namespace) -> int:
    """Read the inputs, evaluate, write the report, print a summary."""
    apply_pose_tf(args)
    from dad_ros.errors import ConfigError
    from dad_ros.eval.loops.errors import LoopDataError
    from dad_ros.eval.loops.posegraph import require_gtsam
    from dad_ros.eval.loops.report import graph_nodes, summary_lines, write_report
    from dad_ros.eval.loops.scoring import (
        parse_candidates,
        parse_loop_topic,
        read_edges,
        read_jsonl,
    )
    from dad_ros.eval.loops.settings import DriftModel, GraphSettings, ScoringConfig
    from dad_ros.eval.loops.trajectory import load_trajectory, map_keyframes

    if args.edges is None and args.candidates is None and args.verify_results is None:
        raise ConfigError('give --edges, --candidates, --verify-results or some of them')
    try:
        scoring = ScoringConfig(radius_m=args.radius, exclude_recent_s=args.exclude_recent,
                                max_translation_m=args.max_edge_error_m,
                                max_rotation_deg=args.max_edge_error_deg,
                                tolerance_s=args.stamp_tolerance)
        drift = DriftModel(translation_frac=args.drift, heading_deg_per_sqrt_m=args.heading_drift,
                           tilt_deg_per_sqrt_m=args.tilt_drift)
        settings = GraphSettings(drift=drift, seed=args.seed, kernel=args.kernel,
                                 kernel_k=args.kernel_k, nominal_sigma_m=args.nominal_sigma_m,
                                 nominal_sigma_deg=args.nominal_sigma_deg,
                                 candidate_max_rank=args.candidate_ranks,
                                 tolerance_s=args.stamp_tolerance)
    except LoopDataError as err:
        raise ConfigError(str(err)) from None
    if not args.no_graph:
        require_gtsam()  # before the slow reading
    edges = _edges(args, read_edges)
    if args.odometry == 'recorded':
        return _run_recorded(args, edges or [], settings, scoring.tolerance_s)
    candidates = published = None
    if args.candidates is not None:
        records = read_jsonl(args.candidates)
        candidates = parse_candidates(records, str(args.candidates))
        published = parse_loop_topic(records, str(args.candidates))
    truth = load_trajectory(args.poses, args.pose_topic, args.rgb_topic)
    if args.map is not None:
        nodes = map_keyframes(truth, args.map, scoring.tolerance_s)
    else:
        ends = None if candidates is None else [*candidates, *(published or [])]
        nodes = graph_nodes(truth, args.every, edges, ends, scoring.tolerance_s)
    sources = {'poses': [str(p) for p in args.poses], 'map': str(args.map) if args.map else None,
               'edges': str(args.edges) if args.edges else None,
               'candidates': str(args.candidates) if args.candidates else None}
    results = write_report(nodes, args.out, edges=edges, candidates=candidates,
                           scoring=scoring, settings=settings, rank_edges_by=args.rank_edges_by,
                           graph=not args.no_graph, sources=sources, published=published)
    for line in summary_lines(results):
        print(line)
    print(f'wrote {args.out}/table.md, results.json, loops.jsonl, pr_curve.png'
          + ('' if args.no_graph else ', trajectories.png'))
    return 0


def _edges(args: argparse.Namespace, read_edges: Callable[[Path], list[LoopEdge]]
           ) -> list[LoopEdge] | None:
    """Edges of --edges (JSON lines or a bag) and --verify-results, or None when neither."""
    from dad_ros.eval.loops.loop_bag import is_bag, typed_topics
    from dad_ros.eval.loops.recorded import edges_from_bag, edges_from_verify

    if args.edges is None and args.verify_results is None:
        return None
    edges: list[LoopEdge] = []
    if args.edges is not None:
        if not is_bag(args.edges):
            edges += read_edges(args.edges)
        elif args.edges_topic is None and typed_topics(args.edges):
            edges += read_edges(args.edges)  # the typed ~/loop_closures
        else:
            edges += edges_from_bag([args.edges], args.edges_topic)  # the deprecated arrays
    if args.verify_results is not None:
        edges += edges_from_verify(args.verify_results, args.verify_pairs)
    return edges


def _run_recorded(args: argparse.Namespace, edges: list[LoopEdge], settings: GraphSettings,
                  tolerance: float) -> int:
    """The bag's own odometry plus the edges: write odometry.tum and optimised.tum."""
    from dad_ros.eval.loops.recorded import optimise_recorded
    from dad_ros.eval.loops.report import graph_nodes
    from dad_ros.eval.loops.trajectory import load_trajectory

    recorded = load_trajectory(args.poses, args.pose_topic, args.rgb_topic)
    nodes = graph_nodes(recorded, args.every, edges, None, tolerance)
    graph = optimise_recorded(nodes, edges, settings)
    paths = graph.write(args.out)
    kept = int((graph.result.loop_weights >= 0.1).sum())
    print(f'{len(nodes)} nodes, {len(graph.loops)} loops ({kept} kept by the {settings.kernel} '
          f'kernel), {graph.result.iterations} iterations')
    print('wrote ' + ', '.join(str(p) for p in paths))
    return 0
