"""The verification step of place recognition: features per keyframe, verified loops per query.

`PlaceRecognizer` owns one `LoopVerifier` and calls it on its worker thread:

1. `features(frame)`: SIFT where depth is valid, extracted once per keyframe from the frame's
   RGB, depth in metres and intrinsics. The recognizer stores the blob with the keyframe (map
   attachment `FEATURES`) in the same SQLite transaction as its descriptor, so a restart, even
   after `kill -9`, keeps the two together and verifying a later candidate never re-extracts.
2. `check(...)`: the query's retrieval candidates, best score first, each verified against the
   match keyframe's stored features until `max_loops` are accepted. An accepted candidate
   becomes a `LoopEdge` in the robot base frame (`camera_to_base`). A candidate that cannot be
   verified is *unverifiable*: its map keyframe has no features (maps written before
   verification, keyframes stored without depth or intrinsics) or unreadable ones, or the query
   itself has no depth or intrinsics. Unverifiable candidates are rejected, or with
   `unverifiable='pass'` handed to `~/loop_closure` unverified (never as edges: they have no
   transform).
3. Optional temporal agreement (ORB-SLAM3 accepts a loop once consecutive keyframes agree): with
   `consistency_frames` N > 1 an edge is published only when it extends a chain of N consecutive
   keyframes whose verified loops land on neighbouring map keyframes (same session, match
   stamps within `consistency_tolerance_s`) and, where odometry gives all four poses, whose
   transforms predict each other within `consistency_m` / `consistency_deg`. Edges still
   waiting are *held*.

Everything is counted in `VerifyStats` (the node's /diagnostics reads a snapshot).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from dad_ros.errors import DadRosError, ImageFormatError
from dad_ros.util.jsontypes import JsonObject
from dad_ros.util.se3 import invert, make_transform, transform_error

# re-exported: the step's settings live with the thresholds, numpy-free for settings code
from dad_ros.verify.config import UNVERIFIABLE, StepConfig  # noqa: F401
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.estimate import Verification, verify
from dad_ros.verify.features import Features, extract_features

if TYPE_CHECKING:
    from dad_ros.data.frame import Frame, Pose

#: Name of the per-keyframe map attachment holding `Features.to_bytes()`.
FEATURES = 'features'
#: Outcome statuses of one candidate.
STATUSES = ('verified', 'held', 'rejected', 'unverifiable', 'passed')
#: Latencies kept for the percentiles in /diagnostics.
HISTORY = 1000


class FeatureSource(Protocol):
    """The map as verification reads it: a keyframe's stored features (`DescriptorMap`)."""

    def attachment(self, key: int, name: str, /) -> bytes | None:
        """The blob `name` of keyframe `key`, None without one; KeyError when it is gone."""
        ...


class CandidateLike(Protocol):
    """A retrieval candidate as verification reads it (`mapping.loop_closure.Candidate`).

    A Protocol, since verification sits beside the map layer, not above it.
    """

    @property
    def query_id(self) -> int:
        """The query keyframe's id."""
        ...
    @property
    def query_stamp(self) -> float:
        """The query's stamp (s)."""
        ...
    @property
    def match_id(self) -> int:
        """The matched keyframe's id."""
        ...
    @property
    def match_stamp(self) -> float:
        """The match's stamp (s)."""
        ...
    @property
    def match_session(self) -> int:
        """The match's session."""
        ...
    @property
    def score(self) -> float:
        """Cosine similarity."""
        ...
    @property
    def match_pose(self) -> Pose | None:
        """The match's stored pose, if any."""
        ...


C = TypeVar('C', bound=CandidateLike)


@dataclass(frozen=True, eq=False)
class Outcome(Generic[C]):
    """What verification made of one candidate.

    Attributes:
        candidate: the retrieval candidate (a `dad_ros.mapping.loop_closure.Candidate`).
        status: one of STATUSES.
        reason: why it was rejected, unverifiable or held ('' when verified); a stable key.
        verification: the verdict (None when the candidate could not be verified).
        edge: the loop edge of a verified or held candidate.
        seconds: time spent on this candidate (features read + matching + RANSAC + checks).

    """

    candidate: C
    status: str
    reason: str = ''
    verification: Verification | None = None
    edge: LoopEdge | None = None
    seconds: float = 0.0


@dataclass(frozen=True, eq=False)
class LoopCheck(Generic[C]):
    """The verification of one query's candidates.

    Attributes:
        outcomes: one per candidate tried, best score first (untried ones are left out).
        query_problem: why the query itself cannot be verified ('' when it can).

    """

    outcomes: tuple[Outcome[C], ...]
    query_problem: str = ''

    @property
    def edges(self) -> list[LoopEdge]:
        """The edges to publish (verified and, with temporal agreement, consistent)."""
        return [o.edge for o in self.outcomes if o.status == 'verified' and o.edge is not None]

    @property
    def loops(self) -> list[C]:
        """Candidates `~/loop_closure` may carry, best first: verified, or passed unverified."""
        return [o.candidate for o in self.outcomes if o.status in ('verified', 'passed')]

    def count(self, status: str) -> int:
        """Outcomes with that status."""
        return sum(o.status == status for o in self.outcomes)


class VerifyStats:
    """Counters of the step, updated by the worker and read by /diagnostics (thread-safe)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.status: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.unverifiable: Counter[str] = Counter()
        self.verify_s: deque[float] = deque(maxlen=HISTORY)
        self.features_s: deque[float] = deque(maxlen=HISTORY)
        self.keyframes_without_features = 0

    def record(self, check: LoopCheck) -> None:
        """Count one query's outcomes."""
        with self.lock:
            for o in check.outcomes:
                self.status[o.status] += 1
                if o.status == 'rejected':
                    self.rejected[o.reason] += 1
                elif o.status in ('unverifiable', 'passed'):
                    self.unverifiable[o.reason] += 1
                if o.verification is not None:
                    self.verify_s.append(o.seconds)

    def snapshot(self) -> JsonObject:
        """A consistent copy: counts per status and reason, latency percentiles in ms."""
        with self.lock:
            verify_ms = np.array(self.verify_s) * 1000
            features_ms = np.array(self.features_s) * 1000
            out: JsonObject = {
                'verified': self.status['verified'], 'held': self.status['held'],
                'rejected': self.status['rejected'],
                'unverifiable': self.status['unverifiable'] + self.status['passed'],
                'passed_unverified': self.status['passed'],
                'rejected_by_reason': dict(self.rejected),
                'unverifiable_by_reason': dict(self.unverifiable),
                'keyframes_without_features': self.keyframes_without_features,
            }
        for name, values in (('verify_ms', verify_ms), ('features_ms', features_ms)):
            for q in (50, 95):
                out[f'{name}_p{q}'] = float(np.percentile(values, q)) if len(values) \
                    else float('nan')
        return out


@dataclass(frozen=True, eq=False)
class _Link:
    """A verified edge remembered for the agreement test of the next keyframe."""

    edge: LoopEdge
    session: int
    query_pose: npt.NDArray[np.float64] | None
    match_pose: npt.NDArray[np.float64] | None
    streak: int


class LoopVerifier:
    """Extracts keyframe features and verifies candidates; owned by one worker thread."""

    def __init__(self, config: StepConfig | None = None) -> None:
        self.config = config or StepConfig()
        self.stats = VerifyStats()
        self._previous: list[_Link] = []

    def update(self, config: StepConfig) -> None:
        """Take new settings; the counters and the agreement chain are kept."""
        self.config = config

    def reset(self) -> None:
        """Forget the agreement chain (the map was reset or the input restarted)."""
        self._previous = []

    # Per keyframe ------------------------------------------------------------------------

    def features(self, frame: Frame) -> tuple[Features | None, str]:
        """The frame's features, or None and why the frame cannot be verified.

        Needs depth (metres, as the recognizer prepared it) and intrinsics for the frame's
        image size (scaled when given for another size of the same aspect).
        """
        if frame.depth is None:
            problem = 'query has no depth'
        elif frame.intrinsics is None:
            problem = 'no intrinsics'
        else:
            t0 = time.perf_counter()
            try:
                features = extract_features(frame.rgb, frame.depth, frame.intrinsics,
                                            self.config.verify)
            except ImageFormatError as err:
                problem = f'features not extracted ({err})'
            else:
                with self.stats.lock:
                    self.stats.features_s.append(time.perf_counter() - t0)
                return features, ''
        with self.stats.lock:
            self.stats.keyframes_without_features += 1
        return None, problem

    def check(self, descriptor_map: FeatureSource, candidates: Sequence[C],
              query: Features | None, query_problem: str = '',
              query_pose: Pose | None = None) -> LoopCheck[C]:
        """Verify candidates best first until `max_loops` are accepted (see module docstring).

        Args:
            descriptor_map: the map the candidates come from (features are read from it).
            candidates: retrieval candidates, best first.
            query: the query's features, or None when it cannot be verified.
            query_problem: why `query` is None.
            query_pose: the query's odometry pose (`dad_ros.data.Pose`) for the agreement test.

        """
        cfg = self.config
        outcomes: list[Outcome[C]] = []
        accepted = 0
        for candidate in candidates:
            if accepted >= cfg.max_loops:
                break
            outcome = self._one(descriptor_map, candidate, query, query_problem)
            if outcome.status == 'unverifiable' and cfg.unverifiable == 'pass':
                outcome = Outcome(candidate, 'passed', outcome.reason)
            accepted += outcome.status in ('verified', 'passed')
            outcomes.append(outcome)
        outcomes = self._agree(outcomes, query_pose)
        check = LoopCheck(tuple(outcomes), query_problem)
        self.stats.record(check)
        return check

    def _one(self, descriptor_map: FeatureSource, candidate: C, query: Features | None,
             query_problem: str) -> Outcome[C]:
        if query is None:
            return Outcome(candidate, 'unverifiable', query_problem or 'query has no features')
        t0 = time.perf_counter()
        try:
            blob = descriptor_map.attachment(candidate.match_id, FEATURES)
        except KeyError:
            return Outcome(candidate, 'unverifiable', 'map keyframe is gone')
        except DadRosError:  # MapCorruptError: the row's size or checksum is wrong
            return Outcome(candidate, 'unverifiable', 'stored features unreadable')
        if blob is None:
            return Outcome(candidate, 'unverifiable', 'map keyframe has no features')
        try:
            match = Features.from_bytes(blob)
        except DadRosError:  # FeatureFormatError: foreign, newer or corrupt blob
            return Outcome(candidate, 'unverifiable', 'stored features unreadable')
        result = verify(query, match, self.config.verify)
        seconds = time.perf_counter() - t0
        if not result.accepted:
            return Outcome(candidate, 'rejected', result.reason_key, result, seconds=seconds)
        edge = result.to_edge(candidate.query_stamp, candidate.match_stamp, candidate.query_id,
                              candidate.match_id, float(candidate.score),
                              self.config.camera_to_base_matrix)
        return Outcome(candidate, 'verified', '', result, edge, seconds)

    # Temporal agreement ------------------------------------------------------------------

    def _agree(self, outcomes: list[Outcome[C]], query_pose: Pose | None) -> list[Outcome[C]]:
        """Hold the verified edges not yet extending a chain of `consistency_frames` keyframes."""
        cfg = self.config
        q_pose = _matrix(query_pose)
        links: list[_Link] = []
        out = []
        for o in outcomes:
            if o.status != 'verified' or o.edge is None:
                out.append(o)
                continue
            link = _Link(o.edge, int(o.candidate.match_session), q_pose,
                         _matrix(o.candidate.match_pose), 1)
            streak = 1 + max((p.streak for p in self._previous if self._agrees(p, link)),
                             default=0)
            link = _Link(link.edge, link.session, link.query_pose, link.match_pose, streak)
            links.append(link)
            if streak < cfg.consistency_frames:
                out.append(Outcome(o.candidate, 'held',
                                   f'waiting for agreement ({streak}/{cfg.consistency_frames})',
                                   o.verification, o.edge, o.seconds))
            else:
                out.append(o)
        self._previous = links
        return out

    def _agrees(self, before: _Link, now: _Link) -> bool:
        """Whether two consecutive keyframes' edges describe the same loop."""
        cfg = self.config
        if before.session != now.session:
            return False
        if abs(now.edge.match_stamp - before.edge.match_stamp) > cfg.consistency_tolerance_s:
            return False
        poses = (before.query_pose, before.match_pose, now.query_pose, now.match_pose)
        if any(p is None for p in poses):
            return True  # without odometry only the map neighbourhood can be checked
        pq0, pm0, pq1, pm1 = poses
        assert pq0 is not None and pm0 is not None and pq1 is not None and pm1 is not None
        predicted = invert(pm1) @ pm0 @ before.edge.T_match_query @ invert(pq0) @ pq1
        err_t, err_r = transform_error(now.edge.T_match_query, predicted)
        return err_t <= cfg.consistency_m and err_r <= cfg.consistency_deg


def _matrix(pose: Pose | None) -> npt.NDArray[np.float64] | None:
    """4x4 of a `dad_ros.data.Pose` (None when absent or not finite)."""
    if pose is None:
        return None
    position = np.asarray(pose.position, dtype=np.float64)
    orientation = np.asarray(pose.orientation, dtype=np.float64)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(orientation))):
        return None
    try:
        return make_transform(position, orientation)
    except ValueError:
        return None
