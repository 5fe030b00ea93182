"""The rtabmap_msgs/Link fields for a dad_ros loop closure (the RTAB-Map bridge, ROS-free).

RTAB-Map takes external loops through its `add_link` service (`rtabmap_msgs/srv/AddLink`,
one `Link`: from_id, to_id, type, geometry_msgs/Transform transform, float64[36]
information). Its loop links point from the new node to the old one, in its own node ids, so
per loop closure (docs/posegraph.md, "which way round"):

- from_id / to_id: RTAB-Map's nodes at the query and match stamps (`NodeIndex`, filled from
  rtabmap's MapData / `get_map_data` node stamps);
- transform: `T_query_match = inv(T_match_query)`;
- information: the inverse of `Ad(T) cov Ad(T)^T`, T = T_match_query (the covariance moved
  to the reversed edge's perturbation frame), translation first like RTAB-Map's own order.

rtabmap_msgs has no wheel, so this returns plain values; docs/node.md shows the few lines
that copy them into an `rtabmap_msgs/Link` on a ROS machine.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dad_ros.util.se3 import adjoint, invert, split_transform
from dad_ros.util.stamps import NS_PER_S
from dad_ros.verify.loop_record import LoopRecord

#: rtabmap::Link::kUserClosure: a link added from outside (kGlobalClosure is 1).
USER_CLOSURE = 4


@dataclass(frozen=True)
class RtabmapLink:
    """The fields of one rtabmap_msgs/Link (transform as xyz + quaternion xyzw)."""

    from_id: int
    to_id: int
    type: int
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    information: tuple[float, ...]  # 36 values, row-major, translation first

    @property
    def transform(self) -> NDArray[np.float64]:
        """The 4x4 `T_query_match` the link carries."""
        from dad_ros.util.se3 import make_transform
        return make_transform(self.translation, self.rotation)


class NodeIndex:
    """RTAB-Map node ids by stamp: the node nearest a stamp, within a tolerance."""

    def __init__(self, nodes: Iterable[tuple[int, int]], tolerance_ns: int = NS_PER_S // 20,
                 ) -> None:
        """`nodes`: (stamp in ns, rtabmap node id) pairs, in any order."""
        pairs = sorted((int(s), int(i)) for s, i in nodes)
        self._stamps = [s for s, _ in pairs]
        self._ids = [i for _, i in pairs]
        self.tolerance_ns = int(tolerance_ns)

    def node_at(self, stamp_ns: int) -> int:
        """The id of the node nearest `stamp_ns`; KeyError when none lies within tolerance."""
        pos = bisect.bisect_left(self._stamps, stamp_ns)
        near = [j for j in (pos - 1, pos) if 0 <= j < len(self._stamps)]
        if near:
            best = min(near, key=lambda j: abs(self._stamps[j] - stamp_ns))
            if abs(self._stamps[best] - stamp_ns) <= self.tolerance_ns:
                return self._ids[best]
        msg = (f'no RTAB-Map node within {self.tolerance_ns / 1e9:g} s of stamp '
               f'{stamp_ns / 1e9:.9f}')
        raise KeyError(msg)


def reversed_information(t_match_query: NDArray[np.float64], covariance: NDArray[np.float64]
                         ) -> NDArray[np.float64]:
    """Information of the reversed edge: `inv(Ad(T) cov Ad(T)^T)`, translation first."""
    ad = adjoint(np.asarray(t_match_query, dtype=np.float64))
    moved = ad @ np.asarray(covariance, dtype=np.float64) @ ad.T
    return np.linalg.inv(0.5 * (moved + moved.T))


def rtabmap_link(record: LoopRecord, nodes: NodeIndex, link_type: int = USER_CLOSURE,
                 ) -> RtabmapLink:
    """The Link RTAB-Map's add_link wants for one loop closure (see the module docstring).

    Raises:
        KeyError: a stamp has no RTAB-Map node (it did not keep that frame).
        numpy.linalg.LinAlgError: a singular covariance (no information to give).

    """
    edge = record.edge
    xyz, quat = split_transform(invert(edge.T_match_query))
    info = reversed_information(edge.T_match_query, edge.covariance)
    return RtabmapLink(from_id=nodes.node_at(record.query_stamp_ns),
                       to_id=nodes.node_at(record.match_stamp_ns), type=int(link_type),
                       translation=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
                       rotation=(float(quat[0]), float(quat[1]), float(quat[2]),
                                 float(quat[3])),
                       information=tuple(float(v) for v in info.ravel()))
