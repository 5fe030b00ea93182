"""A one-pass iterator of frames that also reports how the reading went."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from dad_ros.data.frame import Frame


@dataclass
class ReadStats:
    """What a frame source did: yielded, skipped and lost, so tools can report it.

    Attributes:
        source: the bag(s) or folder read.
        frames: frames yielded.
        skipped_pose: synchronised frames dropped because no pose covers their stamp.
        skipped_every: frames left out by `every` subsampling.
        unmatched: RGB/depth messages the synchroniser could not pair (or stale/overflow).
        unreadable: messages that could not be deserialised or decoded.
        expected: per topic (or file kind), the count the bag metadata / folder listing promises.
        read: per topic, the messages actually read.

    """

    source: str = ''
    frames: int = 0
    skipped_pose: int = 0
    skipped_every: int = 0
    unmatched: int = 0
    unreadable: int = 0
    expected: dict[str, int] = field(default_factory=dict)
    read: dict[str, int] = field(default_factory=dict)

    @property
    def lost(self) -> dict[str, int]:
        """Per topic, messages the metadata promises that were never read (damaged storage)."""
        return {k: n - self.read.get(k, 0) for k, n in self.expected.items()
                if n > self.read.get(k, 0)}

    def summary(self) -> str:
        """One human-readable line."""
        parts = [f'{self.frames} frames']
        for name, value in (('skipped (no pose)', self.skipped_pose),
                            ('unmatched', self.unmatched), ('unreadable', self.unreadable)):
            if value:
                parts.append(f'{value} {name}')
        lost = self.lost
        if lost:
            parts.append('LOST ' + ', '.join(f'{n} on {k}' for k, n in lost.items()))
        return f'{self.source}: ' + ', '.join(parts)


class FrameStream(Iterator[Frame]):
    """Base of the bag and sequence readers: iterate once, then read `.stats`."""

    def __init__(self, source: str) -> None:
        self.stats = ReadStats(source=source)
        self._gen: Iterator[Frame] | None = None

    def _frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def __iter__(self) -> FrameStream:
        return self

    def __next__(self) -> Frame:
        if self._gen is None:
            self._gen = self._frames()
        return next(self._gen)

    def close(self) -> None:
        """Stop reading early and release files."""
        if self._gen is not None:
            close = getattr(self._gen, 'close', None)
            if close is not None:
                close()
