"""What goes into a map and what comes out: input checks and the result types.

Every check here runs before anything is written, so a bad descriptor, stamp, pose or
attachment is refused with a one-line MapError and the map is left as it was.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, SupportsFloat, TypedDict

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from dad_ros.mapping.errors import MapError, MapMismatchError
from dad_ros.util.jsontypes import JsonDict

if TYPE_CHECKING:
    from dad_ros.data.frame import Pose


@dataclass(frozen=True)
class Match:
    """One search result; ``score`` is the exact cosine similarity (descriptors are unit)."""

    id: int
    score: float
    stamp: float
    session: int
    pose: Pose | None = None
    frame_id: str = ''
    #: The robot that added the keyframe ('' in an embedded map: the robot itself).
    robot: str = ''


@dataclass(frozen=True)
class Record:
    """One stored keyframe; ``descriptor`` is only filled when asked for."""

    id: int
    stamp: float
    session: int
    frame_id: str
    pose: Pose | None
    descriptor: npt.NDArray[np.float32] | None = None
    robot: str = ''


def make_pose(values: tuple[float, ...] | None) -> Pose | None:
    """Turn 7 stored floats (xyz, quaternion xyzw) into the data layer's Pose."""
    if values is None:
        return None
    from dad_ros.data.frame import Pose

    return Pose(position=np.array(values[:3], dtype=np.float64),
                orientation=np.array(values[3:], dtype=np.float64))


class PoseLike(Protocol):
    """Anything with a position xyz and an orientation quaternion xyzw (the data layer's Pose)."""

    @property
    def position(self) -> ArrayLike:
        """x, y, z."""
        ...

    @property
    def orientation(self) -> ArrayLike:
        """Quaternion x, y, z, w."""
        ...


#: What a keyframe's pose may be given as: a Pose-like object, 7 numbers, or nothing.
PoseInput = PoseLike | Sequence[float] | npt.NDArray[np.float64] | None


class AttachmentStats(TypedDict):
    """Use of one attachment name: keyframes holding it and their bytes."""

    keyframes: int
    bytes: int


class IndexStats(TypedDict, total=False):
    """The search index part of `map info`: kind and entries always, the rest by backend."""

    kind: str
    entries: int
    memory_bytes: int
    in_sync: bool
    problem: str
    settings: JsonDict
    code_dim: int
    projection_version: int
    #: The fleet map's robots with their own partial graph (fast robot filters).
    robot_indexes: list[str]


class MapStats(TypedDict, total=False):
    """`map info` of either backend (`MapBackend.stats`); JSON-able values only.

    Keys a backend does not have are absent: ``path``, ``disk_bytes``, ``files`` and
    ``next_id`` are the embedded map's, ``uri``, ``robot``, ``keyframes_per_robot`` and
    ``schema_version`` the fleet map's.
    """

    path: str
    uri: str
    count: int
    dim: int
    fingerprint: JsonDict | None
    preprocessing: JsonDict
    robot: str
    sessions: int
    keyframes_per_robot: dict[str, int]
    keyframes_per_session: dict[str, int]
    current_session: int
    schema_version: int
    index: IndexStats
    attachments: dict[str, AttachmentStats]
    disk_bytes: int
    files: dict[str, int]
    next_id: int


def pose_values(pose: PoseInput) -> tuple[float, ...] | None:
    """Accept a Pose-like object (``.position``, ``.orientation``) or 7 numbers."""
    if pose is None:
        return None
    if hasattr(pose, 'position') and hasattr(pose, 'orientation'):
        flat = np.concatenate([np.asarray(pose.position, dtype=np.float64).ravel(),
                               np.asarray(pose.orientation, dtype=np.float64).ravel()])
    else:
        flat = np.asarray(pose, dtype=np.float64).ravel()
    if flat.shape != (7,) or not np.all(np.isfinite(flat)):
        msg = ('keyframe pose must be finite position xyz + quaternion xyzw (7 numbers), '
               f'got {flat.tolist()}')
        raise MapError(msg)
    return tuple(float(v) for v in flat)


def stamp_value(value: SupportsFloat) -> float:
    """A keyframe stamp as finite seconds."""
    try:
        stamp = float(value)
    except (TypeError, ValueError):
        msg = f'keyframe stamp must be a number of seconds, not {value!r}'
        raise MapError(msg) from None
    if not math.isfinite(stamp):
        msg = f'keyframe stamp must be finite, not {stamp}'
        raise MapError(msg)
    return stamp


def attachment_values(attachments: Mapping[str, bytes] | None) -> dict[str, bytes]:
    """Check one keyframe's attachments before anything is written; bytes-likes become bytes."""
    if attachments is None:
        return {}
    if not isinstance(attachments, Mapping):
        msg = f'attachments must be a mapping of names to bytes, not {type(attachments).__name__}'
        raise MapError(msg)
    clean = {}
    for name, data in attachments.items():
        if not isinstance(name, str) or not name:
            msg = f'attachment names must be non-empty strings, not {name!r}'
            raise MapError(msg)
        if not isinstance(data, (bytes, bytearray, memoryview)):
            msg = f'attachment {name!r} must be bytes, not {type(data).__name__}'
            raise MapError(msg)
        clean[name] = bytes(data)
    return clean


def unit_rows(vecs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """L2-normalise float rows [n, dim]; NaN, infinite or all-zero rows are refused."""
    if not np.all(np.isfinite(vecs)):
        msg = 'descriptor contains NaN or infinite values'
        raise MapError(msg)
    norms = np.linalg.norm(vecs.astype(np.float64), axis=1, keepdims=True)
    if np.any(norms <= 1e-12):
        msg = 'descriptor is all zeros and cannot be normalised'
        raise MapError(msg)
    return (vecs / norms).astype(np.float32)


def descriptor_rows(descriptors: ArrayLike, dim: int, where: object) -> npt.NDArray[np.float32]:
    """Unit float32 [n, dim] rows from a [n, dim] array-like; another width is a mismatch."""
    vecs = np.asarray(descriptors, dtype=np.float32)
    if vecs.ndim != 2 or vecs.shape[1] != dim:
        msg = f'descriptors have shape {vecs.shape} but map {where} holds {dim}-d descriptors'
        raise MapMismatchError(msg)
    return unit_rows(vecs)


def one_row(descriptor: ArrayLike, dim: int, where: object) -> npt.NDArray[np.float32]:
    """A float32 [1, dim] array (not normalised) from a [dim] or [1, dim] array-like."""
    vec = np.asarray(descriptor, dtype=np.float32)
    if vec.ndim == 1:
        vec = vec[None]
    if vec.shape != (1, dim):
        msg = (f'descriptor has shape {tuple(np.shape(descriptor))} but map {where} '
               f'holds {dim}-d descriptors')
        raise MapMismatchError(msg)
    return vec


def query_vector(descriptor: ArrayLike, dim: int, where: object) -> npt.NDArray[np.float32]:
    """One unit float32 [dim] query from a [dim] or [1, dim] array-like."""
    return unit_rows(one_row(descriptor, dim, where))[0]
