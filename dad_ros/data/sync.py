"""Approximate time synchronisation of two or three message streams by header stamp.

Same constructor and callback API as message_filters' Python ApproximateTimeSynchronizer (so a
real one can be swapped in), with three deliberate differences:

- output is in time order: every stream's stamps strictly increase from one set to the next, and
  a message older than what was already emitted on its stream is dropped as stale;
- a set is chosen with the earliest queued message as anchor and each other stream's nearest
  message as partner; the anchor waits until its own stream shows a later message, so a closer
  anchor cannot turn up afterwards (one message of latency; call `flush()` at the end of a bag);
- `slop` is inclusive (spread <= slop), and user callbacks run outside the lock, one set at a
  time and in order, so a slow callback never blocks `add()` from other threads.

Pure Python, no ROS: rclpy subscriptions, the bag reader and tests all feed it with `add()`.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from dad_ros.util.stamps import header_stamp_ns, sec_to_ns

#: A set of messages, one per input, in input order (messages are opaque here: only their
#: header stamp is read).
MessageSet = tuple[object, ...]
#: Callbacks stay Callable[..., object]: as with message_filters they take one message per
#: input, of the types the caller subscribed to (ImageMessage, ...), then the registered *args;
#: no ParamSpec or Protocol accepts such typed callbacks while the messages here are `object`.


class MessageFilter(Protocol):
    """What `connectInput` needs of an input (a message_filters.Subscriber has it)."""

    def registerCallback(self, cb: Callable[..., object], *args: object) -> object:  # noqa: N802
        """Call `cb(msg, *args)` for every message."""


@dataclass
class SyncStats:
    """Counters a caller can report (per stream lists are indexed like the inputs)."""

    sets: int = 0
    stale: list[int] = field(default_factory=list)
    unmatched: list[int] = field(default_factory=list)
    overflow: list[int] = field(default_factory=list)
    duplicates: list[int] = field(default_factory=list)
    headerless: list[int] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        """Messages that never made it into a set."""
        return sum(self.stale) + sum(self.unmatched) + sum(self.overflow) + sum(self.headerless)


class ApproximateTimeSynchronizer:
    """Emit sets of messages, one per input, whose header stamps lie within `slop` seconds.

    Args:
        fs: the number of inputs (2 or 3), or a sequence of filters that have
            `registerCallback(cb, *args)` (message_filters.Subscriber-like); each will feed
            `add(msg, index)`.
        queue_size: messages kept per input while waiting for partners (oldest stamp dropped).
        slop: largest allowed spread (max - min stamp) of a set, seconds, inclusive.
        allow_headerless: stamp messages without a header by wall-clock arrival time instead of
            dropping them.

    """

    def __init__(self, fs: int | Sequence[MessageFilter], queue_size: int, slop: float,
                 allow_headerless: bool = False) -> None:
        n_inputs = fs if isinstance(fs, int) else len(fs)
        if n_inputs < 2:
            raise ValueError(f'a synchroniser needs at least 2 inputs, got {n_inputs}')
        if queue_size < 1:
            raise ValueError(f'queue_size must be >= 1, got {queue_size}')
        if slop < 0:
            raise ValueError(f'slop must be >= 0 seconds, got {slop}')
        self.n_inputs = n_inputs
        self.queue_size = int(queue_size)
        self.slop = float(slop)
        self.allow_headerless = allow_headerless
        self._slop_ns = sec_to_ns(slop)
        self._stamps: list[list[int]] = [[] for _ in range(n_inputs)]
        self._msgs: list[list[object]] = [[] for _ in range(n_inputs)]
        self._last: list[int | None] = [None] * n_inputs
        self._callbacks: list[tuple[Callable[..., object], tuple[object, ...]]] = []
        self._lock = threading.Lock()
        self._pending: deque[MessageSet] = deque()
        self._delivering = False
        zeros = [0] * n_inputs
        self.stats = SyncStats(stale=list(zeros), unmatched=list(zeros), overflow=list(zeros),
                               duplicates=list(zeros), headerless=list(zeros))
        if not isinstance(fs, int):
            self.connectInput(fs)

    # -- message_filters-compatible API ---------------------------------------------------------

    def connectInput(self, fs: Sequence[MessageFilter]) -> None:  # noqa: N802 (message_filters name)
        """Feed each filter's messages into input `i` (filters must have registerCallback)."""
        if len(fs) != self.n_inputs:
            raise ValueError(f'expected {self.n_inputs} filters, got {len(fs)}')
        for index, f in enumerate(fs):
            f.registerCallback(self.add, index)

    def registerCallback(self, cb: Callable[..., object], *args: object) -> None:  # noqa: N802
        """Call `cb(msg_0, ..., msg_{n-1}, *args)` for every set, in time order."""
        self._callbacks.append((cb, args))

    # -- feeding ----------------------------------------------------------------------------------

    def add(self, msg: object, index: int, stamp: float | None = None) -> None:
        """Offer one message to input `index` (stamp in seconds overrides the header stamp)."""
        ready = self._insert(msg, index, stamp)
        self._deliver(ready)

    def flush(self) -> None:
        """Decide every set still possible without waiting for more messages (end of stream)."""
        with self._lock:
            ready = self._match(final=True)
        self._deliver(ready)

    def clear(self) -> None:
        """Forget queued messages and the time-order memory (e.g. after a bag loops)."""
        with self._lock:
            for i in range(self.n_inputs):
                self._stamps[i].clear()
                self._msgs[i].clear()
                self._last[i] = None

    def queued(self) -> list[int]:
        """Messages waiting per input."""
        with self._lock:
            return [len(s) for s in self._stamps]

    # -- internals --------------------------------------------------------------------------------

    def _insert(self, msg: object, index: int, stamp: float | None) -> list[MessageSet]:
        if not 0 <= index < self.n_inputs:
            raise IndexError(f'input index {index} out of range for {self.n_inputs} inputs')
        stamp_ns = sec_to_ns(stamp) if stamp is not None else header_stamp_ns(msg)
        with self._lock:
            if stamp_ns is None:
                if not self.allow_headerless:
                    self.stats.headerless[index] += 1
                    return []
                stamp_ns = time.time_ns()
            last = self._last[index]
            if last is not None and stamp_ns <= last:
                self.stats.stale[index] += 1
                return []
            stamps, msgs = self._stamps[index], self._msgs[index]
            pos = bisect.bisect_left(stamps, stamp_ns)
            if pos < len(stamps) and stamps[pos] == stamp_ns:
                msgs[pos] = msg  # same stamp on one input: the newer message wins
                self.stats.duplicates[index] += 1
            else:
                stamps.insert(pos, stamp_ns)
                msgs.insert(pos, msg)
            while len(stamps) > self.queue_size:
                stamps.pop(0)
                msgs.pop(0)
                self.stats.overflow[index] += 1
            return self._match(final=False)

    def _match(self, final: bool) -> list[MessageSet]:
        """Form every decidable set; caller holds the lock."""
        ready: list[MessageSet] = []
        stamps = self._stamps
        while all(stamps):
            anchor = min(range(self.n_inputs), key=lambda i: stamps[i][0])
            t_anchor = stamps[anchor][0]
            others = [i for i in range(self.n_inputs) if i != anchor]
            # The anchor is the earliest queued message, so each other input's head is its
            # nearest partner; later arrivals on those inputs can only be farther away.
            t_last = max(stamps[i][0] for i in others)
            if t_last - t_anchor > self._slop_ns:
                self._drop_head(anchor)
                continue
            own = stamps[anchor]
            better = False
            for i in others:
                t_partner = stamps[i][0]
                gap = t_partner - t_anchor
                if len(own) > 1 and abs(own[1] - t_partner) < gap:
                    better = True  # a later message on the anchor's input fits that partner
                    break
            if better:
                self._drop_head(anchor)
                continue
            decided = final or own[-1] >= t_last or t_last == t_anchor
            if not decided:
                break  # a closer anchor may still arrive
            chosen = []
            for i in range(self.n_inputs):
                self._last[i] = stamps[i].pop(0)
                chosen.append(self._msgs[i].pop(0))
            self.stats.sets += 1
            ready.append(tuple(chosen))
        return ready

    def _drop_head(self, index: int) -> None:
        self._last[index] = self._stamps[index].pop(0)
        self._msgs[index].pop(0)
        self.stats.unmatched[index] += 1

    def _deliver(self, ready: list[MessageSet]) -> None:
        """Run callbacks outside the lock; one deliverer at a time keeps sets in order."""
        with self._lock:
            self._pending.extend(ready)
            if self._delivering or not self._pending:
                return
            self._delivering = True
        try:
            while True:
                with self._lock:
                    if not self._pending:
                        self._delivering = False
                        return
                    item = self._pending.popleft()
                for cb, args in list(self._callbacks):
                    cb(*item, *args)
        except BaseException:
            with self._lock:
                self._delivering = False
            raise
