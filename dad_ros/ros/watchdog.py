"""Silent-input watchdog: which subscribed topics have delivered nothing lately (ROS-free).

A miswired node (a topic name that does not match, a type or QoS that cannot match) receives
nothing and otherwise says nothing; like rtabmap, the node names every silent topic with the
type it expects, every `period` seconds, and /diagnostics turns WARN with the same reason.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

#: Seconds without a message before a topic counts as silent, and between two warnings.
SILENT_AFTER_S = 5.0


@dataclass(frozen=True)
class Silent:
    """One silent input: the resolved topic, the type expected there and for how long."""

    topic: str
    type_name: str
    seconds: float
    ever: bool  # whether it delivered anything before going quiet

    def describe(self) -> str:
        """`rgb/image (sensor_msgs/msg/Image) for 5 s` style text."""
        what = 'nothing since' if self.ever else 'nothing in'
        return f'{self.topic} ({self.type_name}): {what} {self.seconds:.0f} s'


class InputWatchdog:
    """Last arrival time per topic; `silent()` lists the quiet ones, `warning()` throttles."""

    def __init__(self, expected: Mapping[str, str], period: float = SILENT_AFTER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.expected = dict(expected)  # topic -> type name
        self.period = period
        self._clock = clock
        self._lock = threading.Lock()
        start = clock()
        self._last = dict.fromkeys(self.expected, start)
        self._seen: set[str] = set()
        self._warned = start  # the first warning comes `period` after start

    def seen(self, topic: str) -> None:
        """A message arrived on `topic` (called from the subscription callbacks)."""
        if topic not in self.expected:
            return
        with self._lock:
            self._last[topic] = self._clock()
            self._seen.add(topic)

    def silent(self) -> list[Silent]:
        """The topics that delivered nothing during the last `period` seconds."""
        now = self._clock()
        with self._lock:
            return [Silent(topic, self.expected[topic], now - last, topic in self._seen)
                    for topic, last in self._last.items() if now - last >= self.period]

    def warning(self) -> str | None:
        """A WARN text naming every silent topic, at most once per `period`; else None."""
        now = self._clock()
        if now - self._warned < self.period:
            return None
        quiet = self.silent()
        if not quiet:
            return None
        self._warned = now
        return reason(quiet)


def reason(quiet: list[Silent]) -> str:
    """One line for the log and /diagnostics: what is silent and what to check."""
    listed = '; '.join(s.describe() for s in quiet)
    return (f'no input on {listed} (check the topic names and remappings, the message type '
            'and QoS of the publisher)')
