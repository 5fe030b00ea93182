"""Ground-truth trajectories: the stamped base poses loop closures and pose graphs are judged by.

A `Trajectory` is a list of nodes (keyframes, or every frame of a bag or sequence) with a stamp,
a world pose of the robot base (`P = T_world_base`, 4x4) and the keyframe id and session the
node has in the map. Loop edges and candidates name their two ends by stamp; `rows` finds the
node of each stamp, so the same file can be scored against a bag, a sequence or a map.

Relative ground truth follows `dad_ros.util.se3`: the true `T_match_query` of a loop is
`inv(P_match) @ P_query`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.settings import STAMP_TOLERANCE
from dad_ros.util.se3 import invert, make_transform

if TYPE_CHECKING:
    from dad_ros.data.frame import Frame, Pose



def nearest_rows(stamps: Sequence[float] | NDArray[np.float64],
                 reference: Sequence[float] | NDArray[np.float64],
                 tolerance: float = STAMP_TOLERANCE) -> list[int]:
    """Row of `reference` (sorted ascending) nearest each stamp.

    Raises:
        LoopDataError: `reference` is empty, or a stamp has no row within `tolerance` s.

    """
    ref = np.asarray(reference, dtype=np.float64)
    if len(ref) == 0:
        raise LoopDataError('no ground-truth stamps')
    out = []
    for t in stamps:
        i = int(np.searchsorted(ref, t))
        best = min((j for j in (i - 1, i) if 0 <= j < len(ref)), key=lambda j: abs(ref[j] - t))
        if not abs(ref[best] - t) <= tolerance:
            msg = f'stamp {t:.3f} has no ground-truth frame within {tolerance} s'
            raise LoopDataError(msg)
        out.append(best)
    return out


def pose_matrix(pose: Pose) -> NDArray[np.float64]:
    """4x4 `T_world_base` of a `dad_ros.data.Pose`."""
    return make_transform(pose.position, pose.orientation)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Stamped ground-truth base poses, one per graph node.

    Attributes:
        stamps: float64 [N] seconds, ascending; equal stamps are allowed (a bag replayed
            into two map sessions gives its keyframes twice, same stamps, same poses).
        poses: float64 [N, 4, 4] `T_world_base`.
        ids: int64 [N] map keyframe ids (the row index when there is no map).
        sessions: int64 [N] map session of each node (0 without a map).

    """

    stamps: NDArray[np.float64]
    poses: NDArray[np.float64]
    ids: NDArray[np.int64]
    sessions: NDArray[np.int64]

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(self.poses, dtype=np.float64)
        n = len(stamps)
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        sessions = np.asarray(self.sessions, dtype=np.int64).reshape(-1)
        if poses.shape != (n, 4, 4) or ids.shape != (n,) or sessions.shape != (n,):
            msg = (f'a trajectory needs N stamps, N x 4 x 4 poses, N ids and N sessions, got '
                   f'{stamps.shape}, {poses.shape}, {ids.shape}, {sessions.shape}')
            raise LoopDataError(msg)
        if n and not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
            raise LoopDataError('a trajectory has non-finite stamps or poses')
        if np.any(np.diff(stamps) < 0):
            raise LoopDataError('trajectory stamps must be in ascending order')
        for name, value in (('stamps', stamps), ('poses', poses), ('ids', ids),
                            ('sessions', sessions)):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.stamps)

    @classmethod
    def from_poses(cls, stamps: Sequence[float] | NDArray[np.float64], poses: ArrayLike,
                   ids: Sequence[int] | NDArray[np.int64] | None = None,
                   sessions: Sequence[int] | NDArray[np.int64] | None = None) -> Trajectory:
        """Build from arrays; ids default to the row index, sessions to 0."""
        n = len(stamps)
        return cls(np.asarray(stamps, dtype=np.float64), np.asarray(poses, dtype=np.float64),
                   np.arange(n) if ids is None else np.asarray(ids),
                   np.zeros(n, dtype=np.int64) if sessions is None else np.asarray(sessions))

    @classmethod
    def from_frames(cls, frames: Iterable[Frame]) -> Trajectory:
        """Nodes from frames with poses (frames without one are left out; images dropped)."""
        stamps: list[float] = []
        poses: list[NDArray[np.float64]] = []
        for frame in frames:
            if frame.pose is None or not frame.pose.is_finite():
                continue
            if stamps and frame.stamp <= stamps[-1]:
                continue  # a repeated stamp: the first frame keeps it
            stamps.append(float(frame.stamp))
            poses.append(pose_matrix(frame.pose))
        return cls.from_poses(stamps, np.array(poses).reshape(-1, 4, 4))

    @property
    def positions(self) -> NDArray[np.float64]:
        """[N, 3] base positions in the world frame."""
        return self.poses[:, :3, 3]

    def travelled(self) -> NDArray[np.float64]:
        """[N] distance driven from the first node (metres along the polyline)."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def rows(self, stamps: Sequence[float], tolerance: float = STAMP_TOLERANCE) -> list[int]:
        """Node row of each stamp (nearest within `tolerance` s, else LoopDataError)."""
        return nearest_rows(stamps, self.stamps, tolerance)

    def relative(self, match_row: int, query_row: int) -> NDArray[np.float64]:
        """True `T_match_query` between two nodes: `inv(P_match) @ P_query`."""
        return invert(self.poses[match_row]) @ self.poses[query_row]

    def subset(self, rows: Sequence[int] | NDArray[np.int64]) -> Trajectory:
        """The nodes at `rows` (ascending), keeping their ids and sessions."""
        r = np.asarray(rows, dtype=np.int64)
        return Trajectory(self.stamps[r], self.poses[r], self.ids[r], self.sessions[r])

    def at_stamps(self, stamps: Sequence[float], ids: Sequence[int] | None = None,
                  sessions: Sequence[int] | None = None,
                  tolerance: float = STAMP_TOLERANCE) -> Trajectory:
        """Nodes at other stamps (say, a map's keyframes) with this trajectory's poses.

        Raises:
            LoopDataError: some stamps have no ground-truth node within `tolerance`; the
                message counts them and names the first.

        """
        times = np.asarray(stamps, dtype=np.float64)
        n = len(times)
        given_ids = np.arange(n) if ids is None else np.asarray(ids, dtype=np.int64)
        key_sessions = np.zeros(n, dtype=np.int64) if sessions is None \
            else np.asarray(sessions, dtype=np.int64)
        # Equal stamps (one bag replayed in two sessions) keep session, then id, order.
        order = np.lexsort((given_ids, key_sessions, times))
        wanted = times[order]
        missing = []
        rows = []
        for t in wanted:
            try:
                rows.append(nearest_rows([t], self.stamps, tolerance)[0])
            except LoopDataError:
                missing.append(float(t))
        if missing:
            msg = (f'{len(missing)} of {len(wanted)} keyframes (first at {missing[0]:.3f} s) have '
                   f'no ground-truth pose within {tolerance} s: give the bags or sequences that '
                   f'cover them')
            raise LoopDataError(msg)
        key_ids = np.arange(n) if ids is None else given_ids[order]
        return Trajectory(wanted, self.poses[rows], key_ids, key_sessions[order])


def load_trajectory(paths: str | Path | Sequence[str | Path], pose_topic: str | None = None,
                    rgb_topic: str | None = None, every: int = 1) -> Trajectory:
    """Ground truth at the RGB stamps of bags (merged by time) or of one WildCross sequence.

    Bags: the pose topic (auto-detected, or `pose_topic`) interpolated at each RGB stamp, as
    training and evaluation read it; depth is not read. Sequences: `camera_poses.csv` paired
    with the image stems, without decoding images.

    Raises:
        BagDataError: a path is missing, not a bag/sequence, or lacks the topics.
        LoopDataError: no frame has a pose.

    """
    from dad_ros.data.source import open_frames, source_kind

    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if len(items) == 1 and source_kind(items[0]) == 'sequence':
        from dad_ros.data.sequence import SequenceReader

        reader = SequenceReader(items[0], every=every, depth=False)
        if reader.poses is None:
            raise LoopDataError(f'{items[0]} has no camera_poses.csv (no ground truth)')
        pairs = reader.stamped_poses()
        stamps = [t for t, p in pairs if p is not None and p.is_finite()]
        poses = [pose_matrix(p) for _, p in pairs if p is not None and p.is_finite()]
        trajectory = Trajectory.from_poses(stamps, np.array(poses).reshape(-1, 4, 4))
        where = str(items[0])
    else:
        stream = open_frames(items, rgb_topic=rgb_topic, depth_topic='', pose_topic=pose_topic,
                             every=every)
        trajectory = Trajectory.from_frames(stream)
        where = ', '.join(str(p) for p in items)
    if len(trajectory) == 0:
        raise LoopDataError(f'{where}: no frame has a ground-truth pose')
    return trajectory


def map_keyframes(truth: Trajectory, map_dir: str | Path,
                  tolerance: float = STAMP_TOLERANCE) -> Trajectory:
    """The keyframes of a descriptor map (ids, stamps, sessions) with ground-truth poses.

    These are the queries the node ran and the places it could match, so they are the nodes
    of the evaluation when the map is at hand.
    """
    from dad_ros.mapping import DescriptorMap

    if not Path(map_dir).is_dir():
        raise LoopDataError(f'map {map_dir} does not exist')
    with DescriptorMap.open_readonly(Path(map_dir)) as store:
        records = list(store.records())
    if not records:
        raise LoopDataError(f'map {map_dir} holds no keyframes')
    return truth.at_stamps([r.stamp for r in records], [r.id for r in records],
                           [r.session for r in records], tolerance)
