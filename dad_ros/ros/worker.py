"""The node's inference thread and the bounded latest-wins buffer that feeds it.

Subscription callbacks only `put` work here, so the executor never waits for the encoder. The
worker thread owns every stateful resource (model, map database): it builds them, runs each
keyframe, answers service requests between keyframes and closes them, so nothing needs a lock
and SQLite is only ever touched from one thread.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Generic, Protocol, TypeVar

T = TypeVar('T')
R = TypeVar('R')


class FrameBuffer(Generic[T]):
    """A bounded FIFO that drops its oldest item when full: the latest frame always wins."""

    def __init__(self, size: int = 1) -> None:
        if size < 1:
            raise ValueError(f'buffer size must be >= 1, got {size}')
        self._items: deque[T] = deque()
        self._size = size
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.accepted = 0

    def put(self, item: T) -> bool:
        """Add an item; returns True when an older one had to be dropped to make room."""
        with self._cond:
            if self._closed:
                return False
            dropped = len(self._items) >= self._size
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.accepted += 1
            self._cond.notify()
            return dropped

    def get(self, timeout: float | None = None) -> T | None:
        """Pop the oldest item; None after `timeout` seconds or once closed and empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def wake(self) -> None:
        """Wake a waiting `get` so the consumer can look at other work."""
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        """Refuse new items and wake the consumer; items still waiting are discarded."""
        with self._cond:
            self._closed = True
            self._items.clear()
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class _Pending(Protocol):
    """A queued `Worker.call`, whatever its result type."""

    def run(self) -> None:
        """Run the function and hand its result (or exception) to the waiting caller."""
        ...

    def fail(self, err: BaseException) -> None:
        """Hand `err` to the caller without running the function."""
        ...


class _Call(Generic[R]):
    """One function to run on the worker and the future its caller waits on."""

    def __init__(self, fn: Callable[[], R]) -> None:
        self.fn = fn
        self.future: Future[R] = Future()

    def run(self) -> None:
        try:
            self.future.set_result(self.fn())
        except BaseException as err:  # handed to the caller, not swallowed
            self.future.set_exception(err)

    def fail(self, err: BaseException) -> None:
        self.future.set_exception(err)


class Worker(threading.Thread, Generic[T]):
    """Runs `setup`, then `handle(item)` for each buffered item and queued calls, then `teardown`.

    `start_and_wait` returns once `setup` finished and re-raises its exception in the caller, so
    a node fails start-up with the real error (missing checkpoint, incompatible map).
    """

    def __init__(self, buffer: FrameBuffer[T], setup: Callable[[], None],
                 handle: Callable[[T], None], teardown: Callable[[], None],
                 on_error: Callable[[BaseException], None], name: str = 'vpr_worker') -> None:
        super().__init__(name=name, daemon=True)
        self._buffer = buffer
        self._setup = setup
        self._handle = handle
        self._teardown = teardown
        self._on_error = on_error
        self._calls: deque[_Pending] = deque()
        self._stopping = threading.Event()
        self._ready: Future[None] = Future()
        self.busy = False

    def start_and_wait(self, timeout: float | None = None) -> None:
        """Start the thread and wait for `setup`; raises what `setup` raised."""
        self.start()
        self._ready.result(timeout)

    def call(self, fn: Callable[[], R], timeout: float | None = None) -> R:
        """Run `fn` on the worker thread between items and return its result (or raise)."""
        pending = _Call(fn)
        if not self.is_alive() or self._stopping.is_set():
            raise RuntimeError('the worker thread is not running')
        self._calls.append(pending)
        self._buffer.wake()
        return pending.future.result(timeout)

    def stop(self, timeout: float | None = None) -> None:
        """Finish the item in progress, run `teardown` and join the thread."""
        self._stopping.set()
        self._buffer.close()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout)

    def _run_calls(self) -> None:
        while self._calls:
            self._calls.popleft().run()

    def run(self) -> None:
        """Thread body: setup, the item loop, teardown."""
        try:
            self._setup()
        except BaseException as err:
            self._ready.set_exception(err)
            return
        self._ready.set_result(None)
        try:
            while not self._stopping.is_set():
                self._run_calls()
                item = self._buffer.get(timeout=0.1)
                if item is None:
                    continue
                self.busy = True
                try:
                    self._handle(item)
                except Exception as err:  # noqa: BLE001 - reported, the loop keeps running
                    self._on_error(err)
                finally:
                    self.busy = False
            self._run_calls()
        finally:
            for pending in self._calls:
                pending.fail(RuntimeError('the worker thread stopped'))
            self._calls.clear()
            self._teardown()
