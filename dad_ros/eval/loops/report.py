"""What `dad_ros posegraph` leaves for people: loop-closure and trajectory tables, curves, plots.

`write_report` is the whole evaluation on loaded inputs, so the demo (or a notebook) can call it
in-process with what it already holds; the command only reads files and parses flags.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops import scoring as lp
from dad_ros.eval.loops import tum
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.util import atomic_write
from dad_ros.util.jsontypes import JsonObject
from dad_ros.verify.edge import LoopEdge

#: Files write_report creates in its output folder (with the graph: TUM trajectories too,
#: `dad_ros.eval.loops.tum.TRUTH_FILE` and `RUN_FILES`).
OUTPUTS = ('table.md', 'results.json', 'loops.jsonl', 'pr_curve.png', 'trajectories.png')


def graph_nodes(truth: Trajectory, every: int, edges: Sequence[LoopEdge] | None,
                candidates: Sequence[Candidate] | None, tolerance: float) -> Trajectory:
    """Every `every`-th ground-truth frame plus the frames every loop end falls on.

    Without a map the nodes are frames; a loop end that is not among the subsampled frames
    would otherwise have no node to attach to.
    """
    if every < 1:
        raise LoopDataError(f'every must be >= 1, got {every}')
    keep = set(range(0, len(truth), every))
    stamps: list[float] = []
    for e in edges or ():
        stamps += [e.query_stamp, e.match_stamp]
    for c in candidates or ():
        stamps += [c.query_stamp, c.match_stamp]
    try:
        keep.update(truth.rows(stamps, tolerance))
    except LoopDataError as err:
        raise LoopDataError(f'a loop end outside the ground truth: {err}') from None
    return truth.subset(sorted(keep))


def _judged_record(kind: str, criterion: str, j: lp.JudgedLoop, truth: Trajectory
                   ) -> JsonObject:
    def num(v: float) -> float | None:
        return None if math.isnan(v) else round(float(v), 6)

    return {'kind': kind, 'criterion': criterion, 'query_stamp': float(truth.stamps[j.query_row]),
            'match_stamp': float(truth.stamps[j.match_row]), 'query_id': j.query_id,
            'match_id': j.match_id, 'value': j.value, 'rank': j.rank, 'correct': j.correct,
            'distance_m': num(j.distance_m), 'translation_error_m': num(j.translation_error_m),
            'rotation_error_deg': num(j.rotation_error_deg)}


def write_report(truth: Trajectory, out: str | Path, *,
                 edges: Sequence[LoopEdge] | None = None,
                 candidates: Sequence[Candidate] | None = None,
                 scoring: lp.ScoringConfig | None = None,
                 settings: pg.GraphSettings | None = None,
                 rank_edges_by: str = 'inliers', graph: bool = True,
                 published: Sequence[Candidate] | None = None,
                 sources: Mapping[str, object] | None = None) -> JsonObject:
    """Score the loops, run the three pose graphs and write OUTPUTS into `out`.

    Args:
        truth: the graph nodes with ground-truth poses (map keyframes or frames).
        out: output folder (created).
        edges: verified edges, or None when there are none to judge.
        candidates: unverified candidates, or None.
        published: what `~/loop_closure` published (scored by place; not a graph input).
        scoring: what counts as correct and as a revisit.
        settings: drift, seed, kernel and the candidates' nominal covariance.
        rank_edges_by: 'inliers' or 'score' for the edges' precision-recall curve.
        graph: False skips the pose graphs (no GTSAM needed; no trajectory outputs).
        sources: where the inputs came from, recorded in results.json.

    Returns:
        The results.json content.

    """
    if edges is None and candidates is None and not published:
        raise LoopDataError('nothing to evaluate: give verified edges, candidates or both')
    scoring = scoring or lp.ScoringConfig()
    settings = settings or pg.GraphSettings()
    # Everything that can refuse the inputs runs before anything is computed or written.
    if graph:
        pg.require_gtsam()
    for edge in edges or ():
        pg.check_covariance(edge.covariance, f'edge {edge.query_stamp:.3f} -> '
                            f'{edge.match_stamp:.3f}')
    judgement = lp.judge_loops(truth, scoring, candidates, edges, rank_edges_by, published)
    sets = lp.loop_sets(judgement, scoring)
    records = [_judged_record(s.name, s.criterion, j, truth) for s in sets for j in s.judged]
    results: JsonObject = {
        'sources': sources or {},
        'nodes': len(truth), 'distance_m': float(truth.travelled()[-1]),
        'scoring': asdict(scoring),
        'revisit_definition': (
            f'a node whose ground-truth position lies within {scoring.radius_m:g} m of a node '
            f'inserted before it (smaller id) that is not within the recency window (same '
            f'session and less than {scoring.exclude_recent_s:g} s older)'),
        'loops': [s.as_dict() for s in sets],
    }
    text = ['## Loop closures', '', lp.loops_table(sets)]
    runs: list[pg.GraphRun] = []
    if graph:
        edge_ok = None if judgement.edges is None else [j.correct for j in judgement.edges]
        cand_ok = None if judgement.candidates is None else \
            [j.correct for j in judgement.candidates]
        runs = pg.compare(truth, settings, edges, candidates, edge_ok, cand_ok)
        results['posegraph'] = pg.summary(runs, settings)
        d = settings.drift
        text += ['## Pose graph (GTSAM, Levenberg-Marquardt)', '',
                 f'Odometry: ground-truth increments with {100 * d.translation_frac:g}% '
                 f'translation noise, {d.heading_deg_per_sqrt_m:g} deg/sqrt(m) heading and '
                 f'{d.tilt_deg_per_sqrt_m:g} deg/sqrt(m) roll/pitch random walk (seed '
                 f'{settings.seed}); loops with a {settings.kernel} kernel (k = '
                 f'{settings.kernel_k:g}); candidates as identity transforms with sigma '
                 f'{settings.nominal_sigma_m:g} m / {settings.nominal_sigma_deg:g} deg. '
                 f'{len(truth)} nodes over {truth.travelled()[-1]:.0f} m.', '',
                 pg.runs_table(runs)]
    # Only now, with every number computed, does anything reach the folder.
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lp.plot_pr_curves(sets, out / 'pr_curve.png')
    if graph:
        pg.plot_trajectories(truth, runs, out / 'trajectories.png')
        tum.write_runs(out, truth.stamps, {r.name: r.poses for r in runs}, truth.poses)
    atomic_write(out / 'loops.jsonl', ''.join(json.dumps(r) + '\n' for r in records))
    atomic_write(out / 'table.md', '\n'.join(text))
    atomic_write(out / 'results.json', json.dumps(results, indent=2) + '\n')
    return results


def _objects(value: object) -> list[Mapping[str, object]]:
    """The objects of a results.json list (its loop sets, its pose-graph runs)."""
    return [v for v in value if isinstance(v, Mapping)] if isinstance(value, list) else []


def summary_lines(results: Mapping[str, object]) -> list[str]:
    """A few lines for a terminal: precision/recall per loop set and ATE per run."""
    lines = []
    for s in _objects(results['loops']):
        p, r = s['precision'], s['recall']
        lines.append(f'{s["name"]} ({s["criterion"]}): {s["correct"]}/{s["published"]} correct'
                     f', precision {_pct(p)}, recall {_pct(r)}, max recall @100% P '
                     f'{_pct(s["max_recall_at_100p"])}')
    graph = results.get('posegraph')
    for run in _objects(graph.get('runs') if isinstance(graph, Mapping) else None):
        lines.append(f'{run["name"]}: ATE {run["ate_aligned_rmse_m"]:.2f} m aligned, '
                     f'{run["ate_rmse_m"]:.2f} m anchored')
    return lines


def _pct(value: object) -> str:
    if not isinstance(value, int | float) or (isinstance(value, float) and np.isnan(value)):
        return 'n/a'  # None: undefined (no loop, no revisit)
    return f'{100 * value:.1f}%'
