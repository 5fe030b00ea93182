"""Loop-closure candidates: which map matches of a query are worth sending to a SLAM back end.

A raw nearest neighbour is usually the robot's own previous frame. The selector removes matches
that are too recent (time window and/or travelled distance), below a score threshold, or
near-duplicates of a better match (same place seen in consecutive keyframes), keeps the top-k,
and can demand temporal consistency: a match is accepted only after N consecutive queries
matched the same stretch of the map, which trades a little latency for precision.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

# re-exported: the selector's settings live apart so settings code needs no numpy
from dad_ros.mapping.selector_config import SCOPES, SelectorConfig  # noqa: F401

if TYPE_CHECKING:
    import numpy.typing as npt
    from numpy.typing import ArrayLike

    from dad_ros.data.frame import Pose
    from dad_ros.mapping.backend import MapBackend
    from dad_ros.mapping.records import Match, PoseInput

@dataclass(frozen=True)
class Candidate:
    """One accepted loop-closure candidate; ``rank`` 1 is the query's best."""

    query_id: int
    query_stamp: float
    match_id: int
    match_stamp: float
    match_session: int
    score: float
    rank: int
    match_pose: Pose | None = None
    #: Fleet maps: the robots and sessions of both ends ('' / -1 in an embedded map), so a
    #: multi-robot back end can add an inter-robot factor.
    match_robot: str = ''
    query_robot: str = ''
    query_session: int = -1

    @property
    def cross_robot(self) -> bool:
        """True when the match was mapped by another robot (its own loop topic)."""
        return self.match_robot != self.query_robot


def _position(pose: PoseInput) -> npt.NDArray[np.float64] | None:
    if pose is None:
        return None
    if hasattr(pose, 'position'):
        return np.asarray(pose.position, dtype=np.float64)[:3]
    return np.asarray(pose, dtype=np.float64).ravel()[:3]


class CandidateSelector:
    """Stateful filter from map matches to loop-closure candidates (one per robot session).

    The node calls ``select`` (or ``query``) for each keyframe, then ``observe`` with the id the
    keyframe got once it is inserted, so the selector knows how far the robot has travelled
    since each keyframe.
    """

    def __init__(self, config: SelectorConfig | None = None, session: int | None = None,
                 robot: str = '') -> None:
        self.config = config or SelectorConfig()
        self.session = session
        #: The robot the queries come from: the recency rules never apply to another robot's
        #: keyframes (another clock, another session).
        self.robot = robot
        self._odometer = 0.0
        self._last_position: npt.NDArray[np.float64] | None = None
        self._travelled: dict[int, float] = {}
        self._history: deque[list[Candidate]] = deque(
            maxlen=max(0, self.config.match_consistency_frames - 1))

    def reset(self) -> None:
        """Forget the travelled path and the consistency history (e.g. after a map reset)."""
        self._odometer = 0.0
        self._last_position = None
        self._travelled.clear()
        self._history.clear()

    @property
    def travelled(self) -> float:
        """Distance the robot has moved so far (metres), from the poses seen."""
        return self._odometer

    def _advance(self, pose: PoseInput) -> None:
        position = _position(pose)
        if position is None or not np.all(np.isfinite(position)):
            return
        if self._last_position is not None:
            self._odometer += float(np.linalg.norm(position - self._last_position))
        self._last_position = position

    def observe(self, keyframe_id: int, pose: PoseInput = None) -> None:
        """Record that keyframe ``keyframe_id`` was inserted at the current travelled distance."""
        self._advance(pose)
        self._travelled[int(keyframe_id)] = self._odometer

    def _too_recent(self, match: Match, query_stamp: float, session: int | None) -> bool:
        cfg = self.config
        if match.robot != self.robot:
            return False
        same_session = session is None or match.session == session
        if cfg.exclude_scope == 'all' or same_session:
            if abs(query_stamp - match.stamp) < cfg.exclude_recent_s:
                return True
        if cfg.exclude_recent_m > 0 and same_session and match.id in self._travelled:
            if self._odometer - self._travelled[match.id] < cfg.exclude_recent_m:
                return True
        return False

    def _duplicate(self, match: Match, kept: list[Match]) -> bool:
        cfg = self.config
        for better in kept:
            if cfg.duplicate_window_s > 0 and better.session == match.session \
                    and abs(better.stamp - match.stamp) <= cfg.duplicate_window_s:
                return True
            if cfg.duplicate_radius_m > 0:
                a, b = _position(better.pose), _position(match.pose)
                if a is not None and b is not None \
                        and float(np.linalg.norm(a - b)) <= cfg.duplicate_radius_m:
                    return True
        return False

    def _consistent(self, candidate: Candidate) -> bool:
        need = self.config.match_consistency_frames - 1
        if need == 0:
            return True
        if len(self._history) < need:
            return False
        tolerance = self.config.consistency_tolerance_s
        for previous in list(self._history)[-need:]:
            if not any(c.match_session == candidate.match_session
                       and abs(c.match_stamp - candidate.match_stamp) <= tolerance
                       for c in previous):
                return False
        return True

    def select(self, query_stamp: float, matches: Sequence[Match], query_id: int = -1,
               query_pose: PoseInput = None, session: int | None = None) -> list[Candidate]:
        """Filter one query's matches (any order) into ranked candidates.

        Args:
            query_stamp: the query frame's time (seconds).
            matches: raw map matches (``MapBackend.search`` results).
            query_id: the id the query keyframe has or will get (-1: not a keyframe).
            query_pose: the query's pose, to track travelled distance.
            session: the map session the query belongs to (default: the selector's).

        """
        self._advance(query_pose)
        session = self.session if session is None else session
        cfg = self.config
        kept: list[Match] = []
        for match in sorted(matches, key=lambda m: (-m.score, m.id)):
            if match.score < cfg.min_score or match.id == query_id:
                continue
            if self._too_recent(match, query_stamp, session) or self._duplicate(match, kept):
                continue
            kept.append(match)
        raw = [Candidate(query_id=int(query_id), query_stamp=float(query_stamp),
                         match_id=m.id, match_stamp=m.stamp, match_session=m.session,
                         score=m.score, rank=0, match_pose=m.pose, match_robot=m.robot,
                         query_robot=self.robot, query_session=-1 if session is None else session)
               for m in kept]
        accepted = [c for c in raw if self._consistent(c)]
        if self._history.maxlen:
            self._history.append(raw)
        return [replace(c, rank=i + 1) for i, c in enumerate(accepted[:cfg.top_k])]

    def query(self, dmap: MapBackend, descriptor: ArrayLike, query_stamp: float,
              query_id: int = -1, query_pose: PoseInput = None) -> list[Candidate]:
        """Search ``dmap`` and select; recency is filtered inside the search so it widens."""
        session = self.session if self.session is not None else dmap.session
        cfg = self.config
        self._advance(query_pose)  # select() advances again with the same pose: no-op

        def eligible(match: Match) -> bool:
            return not self._too_recent(match, query_stamp, session)

        matches = dmap.search(descriptor, cfg.fetch_k, min_score=cfg.min_score,
                              exclude_ids=() if query_id < 0 else (query_id,), where=eligible)
        return self.select(query_stamp, matches, query_id=query_id, query_pose=query_pose,
                           session=session)
