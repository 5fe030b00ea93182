"""A pose graph on a user's own recording: the bag's odometry plus verified loops, no simulation.

`dad_ros posegraph --odometry recorded` takes the pose topic of a bag as what it is on a robot,
odometry (not ground truth), chains its increments between graph nodes with the `DriftModel`
covariance as their noise, adds the loops and writes the odometry-only and optimised
trajectories in TUM format (there is no ground truth to score against; score them with evo
against whatever reference you have). Loops come from any of:

- `LoopEdge` JSON lines or `candidate_log` records (`dad_ros.eval.loops.read_edges`),
- `~/loop_closure_edges` messages recorded in a bag (`edges_from_bag`),
- `dad_ros verify --pairs` results joined to their pairs file by id (`edges_from_verify`); the
  pair lines then need `query_stamp` and `match_stamp` (seconds, the frames' stamps in the bag).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast

import numpy as np
from numpy.typing import NDArray

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops import tum
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.scoring import row_float, row_int
from dad_ros.eval.loops.settings import GraphSettings
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.util.jsontypes import JsonDict
from dad_ros.util.se3 import OPTICAL_IN_BODY, adjoint, invert
from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL, LoopEdge


class _Dimension(Protocol):
    label: str
    size: int


class _Layout(Protocol):
    dim: Sequence[_Dimension]


class _MultiArray(Protocol):
    """The std_msgs/Float64MultiArray fields an edges message is read from."""

    layout: _Layout
    data: Sequence[float]

#: Message type of `~/loop_closure_edges`.
EDGE_MSGTYPE = 'std_msgs/msg/Float64MultiArray'


def recorded_odometry(nodes: Trajectory, settings: GraphSettings) -> pg.Odometry:
    """Increments of the recorded poses between consecutive nodes, with the drift covariance.

    A recorded odometry topic carries an absolute pose covariance (or none), not the
    covariance of each increment, so the increments get `DriftModel.covariance(step)`, the
    same noise model the simulated runs use.
    """
    if len(nodes) < 2:
        raise LoopDataError(f'a pose graph needs at least 2 nodes, got {len(nodes)}')
    incs = pg.true_increments(nodes)
    covs = np.array([settings.drift.covariance(float(np.linalg.norm(i[:3, 3]))) for i in incs])
    return pg.Odometry(incs, covs)


@dataclass(frozen=True, eq=False)
class RecordedGraph:
    """Odometry-only and optimised poses of the nodes, and the optimiser's report."""

    nodes: Trajectory
    loops: tuple[pg.LoopFactor, ...]
    result: pg.GraphResult

    def write(self, out: str | Path) -> list[Path]:
        """`odometry.tum` and `optimised.tum` in `out`."""
        return tum.write_runs(out, self.nodes.stamps,
                              {'odometry only': self.nodes.poses,
                               'odometry + verified edges': self.result.poses})


def optimise_recorded(nodes: Trajectory, edges: Sequence[LoopEdge],
                      settings: GraphSettings | None = None) -> RecordedGraph:
    """Optimise the recorded odometry of `nodes` with `edges` (first node held where it was)."""
    settings = settings or GraphSettings()
    odometry = recorded_odometry(nodes, settings)
    loops = pg.edge_factors(edges, nodes, None, settings.tolerance_s)
    result = pg.optimise(odometry, loops, nodes.poses[0], nodes.poses, settings.kernel,
                         settings.kernel_k, settings.max_iterations)
    return RecordedGraph(nodes, tuple(loops), result)


# --------------------------------------------------------------------------------- edge sources


def edges_from_bag(paths: Sequence[str | Path], topic: str | None = None) -> list[LoopEdge]:
    """`~/loop_closure_edges` messages recorded in bags, every row an edge, in bag order.

    `topic` defaults to the one Float64MultiArray topic whose name ends in
    `loop_closure_edges`.
    """
    from dad_ros.data.bag import bag_paths, open_reader

    files = bag_paths(list(paths))
    reader = open_reader(files)
    try:
        names = [c.topic for c in reader.connections if c.msgtype == EDGE_MSGTYPE
                 and (c.topic == topic if topic else c.topic.endswith('loop_closure_edges'))]
        if len(set(names)) != 1:
            found = ', '.join(sorted(set(names))) or 'none'
            raise LoopDataError(f'bag {files[0]}: need one {EDGE_MSGTYPE} loop_closure_edges '
                                f'topic, found {found} (name it with --edges-topic)')
        conns = [c for c in reader.connections if c.topic == names[0]]
        edges: list[LoopEdge] = []
        for conn, _, raw in reader.messages(connections=conns):
            # the connections were picked by EDGE_MSGTYPE: a Float64MultiArray
            msg = cast('_MultiArray', reader.deserialize(raw, conn.msgtype))
            edges += _message_edges(msg, names[0])
    finally:
        reader.close()
    return edges


def _message_edges(msg: _MultiArray, where: str) -> list[LoopEdge]:
    dims = list(msg.layout.dim)
    if len(dims) != 2 or dims[0].label != EDGE_LABEL:
        raise LoopDataError(f'{where}: not a {EDGE_LABEL} message (labels '
                            f'{[d.label for d in dims]})')
    k, data = int(dims[1].size), np.asarray(msg.data, dtype=np.float64)
    if k != len(EDGE_FIELDS) or len(data) != int(dims[0].size) * k:
        raise LoopDataError(f'{where}: {len(data)} values are not {dims[0].size} rows of '
                            f'{len(EDGE_FIELDS)}')
    return [LoopEdge.from_row(list(data[i:i + k])) for i in range(0, len(data), k)]


def _jsonl(path: str | Path) -> list[JsonDict]:
    try:
        lines = Path(path).read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise LoopDataError(f'cannot read {path}: {err}') from None
    out = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            raise LoopDataError(f'{path}:{number}: not JSON') from None
        if not isinstance(value, dict):
            raise LoopDataError(f'{path}:{number}: not a JSON object')
        out.append(value)
    return out


def verify_result_edge(result: Mapping[str, object], pair: Mapping[str, object],
                       camera_to_base: NDArray[np.float64] = OPTICAL_IN_BODY,
                       where: str = 'results') -> LoopEdge:
    """A `LoopEdge` (base frame) of one accepted `dad_ros verify` result and its pair line.

    The result is in optical frames; the loop becomes `C T C^-1` and its right-perturbation
    covariance `Ad(C) cov Ad(C)^T`, C = the optical frame's pose in the base frame.
    """
    try:
        t = np.asarray(result['T_match_query'], dtype=np.float64).reshape(4, 4)
        cov = np.asarray(result['covariance'], dtype=np.float64).reshape(6, 6)
        q_stamp = row_float(pair.get('query_stamp', result.get('query_stamp')))
        m_stamp = row_float(pair.get('match_stamp', result.get('match_stamp')))
    except (KeyError, TypeError, ValueError):
        raise LoopDataError(f'{where}: pair {result.get("id")!r} needs T_match_query, '
                            f'covariance, query_stamp and match_stamp') from None
    c = np.asarray(camera_to_base, dtype=np.float64)
    ad = adjoint(c)
    return LoopEdge(query_stamp=q_stamp, match_stamp=m_stamp,
                    query_id=row_int(pair.get('query_id', -1)),
                    match_id=row_int(pair.get('match_id', -1)),
                    T_match_query=c @ t @ invert(c), covariance=ad @ cov @ ad.T,
                    inliers=row_int(result.get('inliers', 0)),
                    matches=row_int(result.get('matches', 0)),
                    score=row_float(pair.get('score', 0.0)), rms=-1.0)


def edges_from_verify(results: str | Path, pairs: str | Path | None = None,
                      camera_to_base: NDArray[np.float64] = OPTICAL_IN_BODY) -> list[LoopEdge]:
    """Edges of the accepted results of `dad_ros verify --pairs`, stamps from the pairs file."""
    by_id = {p.get('id'): p for p in _jsonl(pairs)} if pairs is not None else {}
    edges = []
    for result in _jsonl(results):
        if result.get('accepted'):
            edges.append(verify_result_edge(result, by_id.get(result.get('id'), {}),
                                            camera_to_base, str(results)))
    return edges
