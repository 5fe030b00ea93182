"""One map interface, two backends: the embedded SQLite + faiss map and the fleet PostgreSQL map.

The node, the recognizer and the CLIs talk to a map only through ``MapBackend``, so where a map
lives (a directory on the robot, a database on the base station) is decided once, by
``open_map``, from the string the user gave: a path or a libpq URI (``postgresql://...``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from dad_ros.mapping.errors import MapError
from dad_ros.mapping.manifest import Fingerprint
from dad_ros.mapping.records import MapStats, Match, PoseInput, Record
from dad_ros.util.jsontypes import JsonDict

__all__ = ['URI_SCHEMES', 'MapBackend', 'is_uri', 'open_map']

#: The URI prefixes that name a fleet map (libpq accepts both spellings).
URI_SCHEMES = ('postgresql://', 'postgres://')


@runtime_checkable
class MapBackend(Protocol):
    """What the node, recognizer and tools need of a map, wherever it is stored.

    ``add`` is durable when it returns; ids are assigned by the map at insert (a fleet map's
    ids come from the server), so ``next_id`` may return None: label a query after its insert.
    """

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        ...

    @property
    def session(self) -> int:
        """The session keyframes added now carry (-1 for a read-only open)."""
        ...

    @property
    def robot(self) -> str:
        """The robot this open writes as ('' for the embedded map: one robot)."""
        ...

    @property
    def fingerprint(self) -> JsonDict | None:
        """The model fingerprint the map was built with (normalised)."""
        ...

    @property
    def location(self) -> str:
        """Where the map lives, for messages (a path, or a URI without secrets)."""
        ...

    def __len__(self) -> int: ...

    def __enter__(self) -> MapBackend: ...

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 trace: TracebackType | None) -> None: ...

    def add(self, descriptor: ArrayLike, stamp: float, pose: PoseInput = None,
            frame_id: str = '', *, attachments: Mapping[str, bytes] | None = None) -> int:
        """Store one keyframe and its attachments in one transaction; returns its id."""
        ...

    def add_many(self, descriptors: ArrayLike, stamps: Sequence[float] | npt.NDArray[np.float64],
                 poses: Sequence[PoseInput] | None = None,
                 frame_ids: Sequence[str] | None = None, *,
                 attachments: Sequence[Mapping[str, bytes] | None] | None = None) -> list[int]:
        """Store several keyframes in one transaction (all or none)."""
        ...

    def next_id(self) -> int | None:
        """The id the next add gets when the map knows it in advance, else None."""
        ...

    def search(self, descriptor: ArrayLike, k: int = 1, *, min_score: float | None = None,
               exclude_ids: Iterable[int] = (), max_stamp: float | None = None,
               session: int | None = None, exclude_session: int | None = None,
               where: Callable[[Match], bool] | None = None) -> list[Match]:
        """The ``k`` best matches after the filters; a filter never hides a passing match."""
        ...

    def search_batch(self, descriptors: ArrayLike, k: int = 1) -> list[list[Match]]:
        """Unfiltered top-k for several descriptors."""
        ...

    def descriptor(self, key: int) -> npt.NDArray[np.float32]:
        """The stored descriptor of keyframe ``key`` (KeyError when absent)."""
        ...

    def record(self, key: int, descriptor: bool = False) -> Record:
        """One keyframe's record (KeyError when absent)."""
        ...

    def records(self, descriptors: bool = False, batch: int = 1024) -> Iterator[Record]:
        """Every keyframe in id order."""
        ...

    def ids(self) -> list[int]:
        """Every keyframe id, ascending."""
        ...

    def attachment(self, key: int, name: str) -> bytes | None:
        """The blob ``name`` of keyframe ``key`` exactly as added, None when it has none."""
        ...

    def attachment_names(self, key: int | None = None) -> list[str]:
        """Sorted attachment names of one keyframe or of the whole map."""
        ...

    def sessions(self) -> list[int]:
        """Every session id, ascending."""
        ...

    def stats(self) -> MapStats:
        """Counts, model and index as plain JSON-able values."""
        ...

    def verify(self) -> list[str]:
        """Deep consistency check; the problems found (empty: clean)."""
        ...

    def export(self, out: str | os.PathLike[str]) -> Path:
        """Every record and descriptor into one ``.npz``."""
        ...

    def import_npz(self, source: str | os.PathLike[str]) -> int:
        """Add every record of an ``export`` file (new ids, the current session); how many."""
        ...

    def reset(self) -> int:
        """Delete every keyframe this open may delete; how many."""
        ...

    def new_session(self) -> int:
        """Start a new session on a writable open; keyframes added next carry its id."""
        ...

    def save(self) -> None:
        """Flush whatever is not durable yet (an index file); records already are."""
        ...

    def close(self) -> None:
        """Release the map (safe to call twice)."""
        ...


def is_uri(location: str | os.PathLike[str]) -> bool:
    """Tell a libpq URI (a fleet map) from a map directory."""
    return isinstance(location, str) and location.startswith(URI_SCHEMES)


def open_map(location: str | os.PathLike[str], dim: int | None = None,
             fingerprint: Fingerprint = None, *,
             preprocessing: Mapping[str, object] | None = None,
             readonly: bool = False, robot: str | None = None) -> MapBackend:
    """Open the map a path or URI names: embedded for a path, PostgreSQL for a URI.

    Args:
        location: a map directory or ``postgresql://...`` (e.g.
            ``postgresql:///fleet?host=/run/dad_ros``).
        dim: descriptor dimension (required to create a map).
        fingerprint: model fingerprint, refused when it differs from the map's.
        preprocessing: preprocessing settings, stored on creation and compared on open.
        readonly: tools' opens: no lock, no session, nothing written.
        robot: the fleet map robot to write as (default: the connecting role's robot).

    """
    if is_uri(location):
        from dad_ros.mapping.postgres import PostgresMap

        return PostgresMap.open(str(location), dim, fingerprint, preprocessing=preprocessing,
                                readonly=readonly, robot=robot)
    if isinstance(location, str) and '://' in location:
        msg = (f'map location {location!r} is neither a directory nor a postgresql:// URI '
               '(e.g. postgresql:///fleet?host=/run/dad_ros)')
        raise MapError(msg)
    from dad_ros.mapping.descriptor_map import DescriptorMap

    path = Path(os.path.expanduser(os.fspath(location)))
    if readonly:
        return DescriptorMap.open_readonly(path, dim, fingerprint)
    return DescriptorMap.open(path, dim, fingerprint, preprocessing=preprocessing)


if TYPE_CHECKING:  # mypy proves both backends satisfy the Protocol
    from dad_ros.mapping.descriptor_map import DescriptorMap
    from dad_ros.mapping.postgres import PostgresMap

    def _conforms(embedded: DescriptorMap, fleet: PostgresMap) -> list[MapBackend]:
        return [embedded, fleet]
