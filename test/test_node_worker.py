"""The node's plumbing without a ROS graph: latest-wins buffer, worker thread, throttling."""

from __future__ import annotations

import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dad_ros.ros.worker import FrameBuffer, Worker

pytestmark = pytest.mark.ros


@given(st.integers(1, 5), st.lists(st.integers(), max_size=40))
def test_buffer_keeps_the_newest_items_and_counts_drops(size, items) -> None:
    buffer: FrameBuffer[int] = FrameBuffer(size)
    drops = [buffer.put(item) for item in items]
    assert buffer.dropped == max(0, len(items) - size) == sum(drops)
    assert buffer.accepted == len(items)
    kept = []
    while (item := buffer.get(timeout=0)) is not None:
        kept.append(item)
    assert kept == items[-size:] if items else kept == []


def test_buffer_rejects_bad_size_and_closes() -> None:
    with pytest.raises(ValueError, match='>= 1'):
        FrameBuffer(0)
    buffer: FrameBuffer[int] = FrameBuffer(2)
    buffer.put(1)
    buffer.close()
    assert buffer.get(timeout=0) is None
    assert buffer.put(2) is False and len(buffer) == 0


def test_buffer_get_waits_for_a_producer() -> None:
    buffer: FrameBuffer[str] = FrameBuffer(1)
    threading.Timer(0.05, buffer.put, args=('late',)).start()
    assert buffer.get(timeout=2.0) == 'late'


def _worker(buffer, handled, setup=lambda: None, teardown=lambda: None, errors=None):
    errors = [] if errors is None else errors
    return Worker(buffer, setup, handled.append, teardown, errors.append)


def test_worker_handles_items_in_its_own_thread_and_runs_calls_between() -> None:
    buffer: FrameBuffer[int] = FrameBuffer(10)
    threads = []
    handled: list[int] = []
    torn = threading.Event()

    def handle(item):
        threads.append(threading.current_thread().name)
        handled.append(item)

    worker = Worker(buffer, lambda: None, handle, torn.set, lambda err: None, name='w')
    worker.start_and_wait(timeout=5)
    for i in range(5):
        buffer.put(i)
    assert worker.call(lambda: threading.current_thread().name, timeout=5) == 'w'
    deadline = time.monotonic() + 5
    while len(handled) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert handled == [0, 1, 2, 3, 4] and set(threads) == {'w'}
    worker.stop(timeout=5)
    assert torn.is_set() and not worker.is_alive()
    with pytest.raises(RuntimeError, match='not running'):
        worker.call(lambda: 1)


def test_worker_setup_error_reaches_the_starter() -> None:
    def setup():
        raise OSError('no checkpoint here')

    worker = _worker(FrameBuffer(1), [], setup=setup)
    with pytest.raises(OSError, match='no checkpoint here'):
        worker.start_and_wait(timeout=5)


def test_worker_survives_a_failing_item_and_reports_it() -> None:
    buffer: FrameBuffer[int] = FrameBuffer(10)
    errors: list[BaseException] = []
    done: list[int] = []

    def handle(item):
        if item == 1:
            raise ValueError('bad item')
        done.append(item)

    worker = Worker(buffer, lambda: None, handle, lambda: None, errors.append)
    worker.start_and_wait(timeout=5)
    for i in range(3):
        buffer.put(i)
    deadline = time.monotonic() + 5
    while len(done) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    worker.stop(timeout=5)
    assert done == [0, 2]
    assert [str(e) for e in errors] == ['bad item']


def test_worker_call_exception_is_raised_in_the_caller() -> None:
    worker = _worker(FrameBuffer(1), [])
    worker.start_and_wait(timeout=5)
    try:
        with pytest.raises(KeyError):
            worker.call(lambda: {}['missing'], timeout=5)
    finally:
        worker.stop(timeout=5)


def test_throttle_lets_one_message_through_per_period_and_counts_the_rest() -> None:
    from dad_ros.ros.vpr_node import Throttle

    now = [0.0]
    throttle = Throttle(period=5.0, clock=lambda: now[0])
    assert throttle('/rgb') == 0
    assert throttle('/rgb') is None and throttle('/rgb') is None
    assert throttle('/depth') == 0  # topics are throttled separately
    now[0] = 5.0
    assert throttle('/rgb') == 2


def test_stats_snapshot_has_exactly_the_keys_its_typed_dict_declares() -> None:
    # StatsSnapshot is the static type of Stats.snapshot(): a counter added to one and not the
    # other would be read untyped (or fail at run time) in /diagnostics
    from dad_ros.ros.node_types import StatsSnapshot
    from dad_ros.ros.vpr_node import Stats

    stats = Stats()
    stats.count('rgb')
    stats.latency.append(0.5)
    snap = stats.snapshot()
    assert set(snap) == set(StatsSnapshot.__annotations__)
    assert snap['received'] == {'rgb': 1} and snap['latency'] == [0.5]
    assert isinstance(snap['frames'], int) and snap['frames'] == 0


def test_parameter_descriptors_carry_ranges_and_read_only() -> None:
    from dad_ros.pipeline.node_config import SPECS
    from dad_ros.ros.vpr_node import parameter_descriptor

    d = parameter_descriptor(SPECS['min_score'])
    assert d.floating_point_range[0].from_value == -1.0
    assert d.floating_point_range[0].to_value == 1.0 and not d.read_only
    d = parameter_descriptor(SPECS['top_k'])
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 100)
    d = parameter_descriptor(SPECS['map_path'])
    assert d.read_only and not d.floating_point_range and not d.integer_range
    assert 'cuda' in parameter_descriptor(SPECS['device']).additional_constraints
