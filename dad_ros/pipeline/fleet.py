"""The recognizer's side of the fleet: start the sync thread, find and name cross-robot loops.

LIO-SAM's ``[t_query, t_match]`` cannot name another robot, so a loop whose match another
robot mapped goes out on its own topic as a typed `LoopRecord` naming both robots and
sessions. Two kinds reach it: candidates of a fleet map searched directly (``map_path`` a URI;
verified like any other when their features are on the server), and candidates the sync
thread's downloaded codes give while the node writes its embedded map (never verified here:
the other robot's features stay on the server). An unverified one carries no relative pose:
identity, ``inliers`` 0 and covariance[0] = -1 (the ROS convention for "no estimate").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros.util.jsontypes import JsonObject
from dad_ros.util.stamps import sec_to_ns
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.loop_record import LoopRecord

if TYPE_CHECKING:
    from dad_ros.mapping.backend import MapBackend
    from dad_ros.mapping.fleet_link import FleetLink
    from dad_ros.mapping.loop_closure import Candidate
    from dad_ros.mapping.selector_config import SelectorConfig
    from dad_ros.pipeline.node_config import NodeConfig

__all__ = ['cross_robot_candidates', 'cross_robot_records', 'fleet_diagnostics',
           'start_fleet_link', 'unverified_edge']


def start_fleet_link(config: NodeConfig, local: MapBackend,
                     log: Callable[[str], None]) -> FleetLink | None:
    """The running sync thread for ``config.fleet_uri`` (None: no sync configured)."""
    if not config.fleet_uri:
        return None
    from dad_ros.mapping.descriptor_map import DescriptorMap
    from dad_ros.mapping.fleet_link import FleetLink

    if not isinstance(local, DescriptorMap):
        msg = 'fleet_uri needs an embedded map at map_path (a directory)'
        raise TypeError(msg)
    link = FleetLink(local, config.fleet_uri, config.fleet_robot,
                     period=config.fleet_sync_period_s, log=log)
    link.start()
    return link


def cross_robot_candidates(link: FleetLink | None, descriptor: NDArray[np.float32], stamp: float,
                           query_id: int, selector: SelectorConfig) -> list[Candidate]:
    """Other robots' keyframes like this one, from the codes held in memory (no network)."""
    codes = None if link is None else link.codes
    if link is None or codes is None:
        return []
    return codes.search(descriptor, selector.top_k, selector.min_score, query_id=query_id,
                        query_stamp=stamp, query_robot=link.robot, query_session=link.session)


def unverified_edge(candidate: Candidate) -> LoopEdge:
    """A retrieval-only loop: no relative pose (identity, covariance[0] = -1, 0 inliers)."""
    covariance = np.zeros((6, 6))
    covariance[0, 0] = -1.0
    return LoopEdge(query_stamp=candidate.query_stamp, match_stamp=candidate.match_stamp,
                    query_id=candidate.query_id, match_id=candidate.match_id,
                    T_match_query=np.eye(4), covariance=covariance, inliers=0, matches=0,
                    score=float(candidate.score), rms=float('nan'))


def cross_robot_records(candidates: list[Candidate], edges: list[LoopEdge], query_id: int,
                        query_stamp_ns: int) -> list[LoopRecord]:
    """The typed records of the cross-robot candidates: verified edges where there are some.

    ``query_id`` is the keyframe's id once inserted (-1: not stored); the query stamp is the
    exact sensor stamp, the match's the map's seconds rounded to the nanosecond.
    """
    verified = {edge.match_id: edge for edge in edges}
    out = []
    for c in candidates:
        if not c.cross_robot:
            continue
        edge = verified.get(c.match_id) or unverified_edge(c)
        if query_id >= 0 and edge.query_id != query_id:
            edge = dataclasses.replace(edge, query_id=query_id)
        out.append(LoopRecord.from_edge(edge, query_stamp_ns, sec_to_ns(c.match_stamp),
                                        query_robot=c.query_robot, match_robot=c.match_robot,
                                        query_session=c.query_session,
                                        match_session=c.match_session))
    return out


def fleet_diagnostics(link: FleetLink | None) -> JsonObject:
    """The /diagnostics values of the sync thread: link state, backlog (empty: no sync)."""
    if link is None:
        return {}
    state = link.state()
    return {'fleet_link': state.link, 'fleet_link_error': state.error,
            'fleet_upload_backlog': state.backlog, 'fleet_uploaded': state.uploaded,
            'fleet_keyframes_offline': state.fleet_keyframes, 'fleet_session': state.session}
