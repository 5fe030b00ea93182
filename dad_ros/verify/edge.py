"""LoopEdge: one verified loop closure as a pose-graph back end consumes it.

The one definition of the edge fields: the node's `~/loop_closure_edges` rows, the JSON lines
tools write, and the pose-graph evaluation all go through `to_row` / `from_row`.

Conventions: `T_match_query` is the pose of the query's base frame in the match's base frame
(`X_match = T_match_query @ X_query`), metres. `covariance` is 6x6 over `delta = (x, y, z, rx,
ry, rz)` with `T_true = T_match_query @ Exp(delta)`: a right perturbation in the query frame,
translation first (REP 103 order). GTSAM's Pose3 tangent is rotation first: swap the blocks
(`gtsam_covariance`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dad_ros.util.se3 import make_transform, split_transform, to_gtsam_order

#: Column order of one edge row (K = 51); `~/loop_closure_edges` labels its second dimension
#: with these names joined by commas.
EDGE_FIELDS: tuple[str, ...] = (
    'query_stamp', 'match_stamp', 'query_id', 'match_id',
    'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw',
    *(f'cov_{i}{j}' for i in range(6) for j in range(6)),
    'inliers', 'matches', 'score', 'rms',
)
#: Label of the first layout dimension; it doubles as the format version.
EDGE_LABEL = 'edges:dad_ros.loop_edge/1'


@dataclass(frozen=True)
class LoopEdge:
    """A verified loop closure between two keyframes (see the module docstring for frames)."""

    query_stamp: float
    match_stamp: float
    query_id: int
    match_id: int
    T_match_query: npt.NDArray[np.float64]  # noqa: N815 (the frame names are the point)
    covariance: npt.NDArray[np.float64]
    inliers: int
    matches: int
    score: float
    rms: float

    def __post_init__(self) -> None:
        t = np.asarray(self.T_match_query, dtype=np.float64)
        cov = np.asarray(self.covariance, dtype=np.float64)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise ValueError(f'T_match_query must be a finite 4x4 matrix, got shape {t.shape}')
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
            raise ValueError(f'covariance must be a finite 6x6 matrix, got shape {cov.shape}')
        object.__setattr__(self, 'T_match_query', t)
        object.__setattr__(self, 'covariance', cov)

    def to_row(self) -> list[float]:
        """The edge as EDGE_FIELDS-ordered floats (quaternion with qw >= 0)."""
        xyz, quat = split_transform(self.T_match_query)
        return [float(self.query_stamp), float(self.match_stamp), float(self.query_id),
                float(self.match_id), *map(float, xyz), *map(float, quat),
                *map(float, self.covariance.ravel()), float(self.inliers),
                float(self.matches), float(self.score), float(self.rms)]

    @classmethod
    def from_row(cls, row: Sequence[float]) -> LoopEdge:
        """Inverse of `to_row`."""
        if len(row) != len(EDGE_FIELDS):
            raise ValueError(f'an edge row has {len(EDGE_FIELDS)} values, got {len(row)}')
        v = [float(x) for x in row]
        return cls(query_stamp=v[0], match_stamp=v[1], query_id=int(v[2]), match_id=int(v[3]),
                   T_match_query=make_transform(v[4:7], v[7:11]),
                   covariance=np.array(v[11:47]).reshape(6, 6), inliers=int(v[47]),
                   matches=int(v[48]), score=v[49], rms=v[50])

    def to_dict(self) -> dict[str, float]:
        """JSON-ready: the EDGE_FIELDS names and values."""
        return dict(zip(EDGE_FIELDS, self.to_row(), strict=True))

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> LoopEdge:
        """Inverse of `to_dict`; a missing field raises KeyError naming it."""
        return cls.from_row([_number(data[name], name) for name in EDGE_FIELDS])

    def gtsam_covariance(self) -> npt.NDArray[np.float64]:
        """The covariance reordered to GTSAM's Pose3 tangent (`util.se3.to_gtsam_order`)."""
        return to_gtsam_order(self.covariance)


def _number(value: object, name: str) -> float:
    """A field value as float() reads it, or a TypeError naming the field."""
    if not isinstance(value, (int, float, str)):
        raise TypeError(f'edge field {name} must be a number, not {value!r}')
    return float(value)
