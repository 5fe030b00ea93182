"""The approximate time synchroniser: properties over jitter, drops, duplicates, reordering."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from dad_ros.data.sync import ApproximateTimeSynchronizer


def stamped(t: float, tag: str = '') -> SimpleNamespace:
    ns = round(t * 1e9)
    stamp = SimpleNamespace(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp), t=round(t, 9), tag=tag)


def collect(sync: ApproximateTimeSynchronizer) -> list[tuple]:
    out: list[tuple] = []
    sync.registerCallback(lambda *msgs: out.append(tuple(m.t for m in msgs)))
    return out


def test_pairs_nearest_and_waits_for_a_possibly_closer_message() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.03)
    out = collect(sync)
    sync.add(stamped(1.00), 0)
    sync.add(stamped(1.025), 1)
    assert out == []  # rgb 1.03 could still come and be closer to depth 1.025
    sync.add(stamped(1.03), 0)
    assert out == []  # 1.00 was dropped in favour of 1.03; a closer depth may still come
    sync.add(stamped(1.06), 0)
    assert out == []
    sync.add(stamped(1.058), 1)
    assert out == [(1.03, 1.025)]
    assert sync.stats.unmatched[0] == 1
    sync.flush()
    assert out == [(1.03, 1.025), (1.06, 1.058)]


def test_output_never_goes_back_in_time() -> None:
    # message_filters emits (1.31, 1.30) and then (1.00, 1.01); we drop the late, older set
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.05)
    out = collect(sync)
    for t, i in [(1.00, 0), (1.30, 1), (1.31, 0), (1.40, 0)]:
        sync.add(stamped(t), i)
    sync.add(stamped(1.01), 1)  # late: its partner 1.00 was already given up
    sync.flush()
    assert out == [(1.31, 1.30)]
    assert sync.stats.unmatched == [1, 1]
    sync.add(stamped(1.2), 1)  # older than the emitted depth 1.30
    assert sync.stats.stale[1] == 1


def test_slop_is_inclusive_and_three_inputs() -> None:
    sync = ApproximateTimeSynchronizer(3, queue_size=5, slop=0.5)
    out = collect(sync)
    sync.add(stamped(2.0), 0)
    sync.add(stamped(2.5), 1)
    sync.add(stamped(2.25), 2)
    sync.flush()
    assert out == [(2.0, 2.5, 2.25)]


def test_duplicates_overwrite_and_overflow_drops_oldest() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=2, slop=0.01)
    out: list = []
    sync.registerCallback(lambda a, b: out.append((a.tag, b.tag)))
    sync.add(stamped(1.0, 'old'), 0)
    sync.add(stamped(1.0, 'new'), 0)
    assert sync.stats.duplicates[0] == 1
    sync.add(stamped(1.0, 'd'), 1)
    assert out == [('new', 'd')]
    for t in (2.0, 2.1, 2.2):  # nothing on input 0: the queue of input 1 overflows
        sync.add(stamped(t, str(t)), 1)
    assert sync.stats.overflow[1] == 1 and sync.queued() == [0, 2]
    sync.add(stamped(2.1, 'r'), 0)
    sync.flush()
    assert out[-1] == ('r', '2.1')


def test_message_filters_style_inputs_and_headerless() -> None:
    class Filter:
        def __init__(self) -> None:
            self.cbs = []

        def registerCallback(self, cb, *args):  # noqa: N802
            self.cbs.append((cb, args))

        def signal(self, msg):
            for cb, args in self.cbs:
                cb(msg, *args)

    a, b = Filter(), Filter()
    sync = ApproximateTimeSynchronizer([a, b], queue_size=3, slop=0.1)
    got = []
    sync.registerCallback(lambda x, y, extra: got.append((x.t, y.t, extra)), 'arg')
    a.signal(stamped(5.0))
    b.signal(stamped(5.0))
    assert got == [(5.0, 5.0, 'arg')]  # identical stamps are final at once
    sync.add(SimpleNamespace(data=1), 0)
    assert sync.stats.headerless[0] == 1
    with pytest.raises(ValueError, match='at least 2 inputs'):
        ApproximateTimeSynchronizer(1, 3, 0.1)


def test_callbacks_run_outside_the_lock() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.01)
    entered, release = threading.Event(), threading.Event()
    seen = []
    running, most = [0], [0]  # callbacks running at once, and the most ever

    def slow(x, y):
        running[0] += 1
        most[0] = max(most[0], running[0])
        seen.append(x.t)
        if len(seen) == 1:
            entered.set()
            release.wait(5)
        running[0] -= 1

    sync.registerCallback(slow)
    worker = threading.Thread(target=lambda: (sync.add(stamped(1.0), 0),
                                              sync.add(stamped(1.0), 1)))
    worker.start()
    assert entered.wait(5)
    start = time.monotonic()
    sync.add(stamped(2.0), 0)  # must not block behind the slow callback
    sync.add(stamped(2.0), 1)
    # Blocking would last until release (5 s). Half of that, not a figure measured on one
    # machine: a loaded 2-core CI box can take a while to switch threads, never 2.5 s.
    assert time.monotonic() - start < 2.5
    release.set()
    worker.join(5)
    assert seen == [1.0, 2.0]  # the second set was delivered by the busy thread, in order
    assert most[0] == 1  # one set at a time: the second did not run beside the first


@settings(max_examples=60, deadline=None)
# found by hypothesis: unpaired depth left queued after flush once its RGB partners were dropped
@example(n=5, period=0.033, offset=0.0, jitter=[0.0] * 80, drop_rgb={3, 4}, drop_depth=set(),
         dup=set(), shuffle_seed=3, reorder=True)
@given(
    n=st.integers(5, 40),
    period=st.sampled_from([0.033, 0.05, 0.1]),
    offset=st.floats(-0.008, 0.008),
    jitter=st.lists(st.floats(-0.003, 0.003), min_size=80, max_size=80),
    drop_rgb=st.sets(st.integers(0, 39), max_size=6),
    drop_depth=st.sets(st.integers(0, 39), max_size=6),
    dup=st.sets(st.integers(0, 39), max_size=4),
    shuffle_seed=st.integers(0, 2**16),
    reorder=st.booleans(),
)
def test_sync_properties(n, period, offset, jitter, drop_rgb, drop_depth, dup, shuffle_seed,
                         reorder) -> None:
    import random

    slop = 0.015
    rgb = [round(1000 + k * period + jitter[k], 6) for k in range(n)]
    depth = [round(1000 + k * period + offset + jitter[40 + k], 6) for k in range(n)]
    arrivals = []
    for k in range(n):
        if k not in drop_rgb:
            arrivals.append((rgb[k] + 0.001, 0, rgb[k]))
            if k in dup:
                arrivals.append((rgb[k] + 0.002, 0, rgb[k]))
        if k not in drop_depth:
            arrivals.append((depth[k] + 0.004, 1, depth[k]))
    arrivals.sort()
    if reorder:  # swap some neighbours: bounded out-of-order delivery across and within topics
        rng = random.Random(shuffle_seed)
        for i in range(len(arrivals) - 1):
            if rng.random() < 0.2:
                arrivals[i], arrivals[i + 1] = arrivals[i + 1], arrivals[i]
    sync = ApproximateTimeSynchronizer(2, queue_size=8, slop=slop)
    out = collect(sync)
    for _, index, t in arrivals:
        sync.add(stamped(t), index)
    sync.flush()
    # every set is within slop, uses each message once, and is strictly increasing per stream
    for a, b in out:
        assert abs(a - b) <= slop + 1e-9
    for stream in (0, 1):
        values = [s[stream] for s in out]
        assert values == sorted(set(values))
    if not reorder:
        # in-order delivery recovers exactly the frames both streams kept
        expected = [(rgb[k], depth[k]) for k in range(n) if k not in drop_rgb | drop_depth]
        assert out == expected
    else:
        assert len(out) >= len([k for k in range(n) if k not in drop_rgb | drop_depth]) - 2 * 8
    # flush leaves nothing that could still pair: any two queued messages of the two streams
    # are farther apart than the slop, or one is older than what its stream already delivered
    slop_ns = round(slop * 1e9)
    last = [v if v is not None else -1 for v in sync._last]
    for a in sync._stamps[0]:
        for b in sync._stamps[1]:
            assert abs(a - b) > slop_ns or a <= last[0] or b <= last[1]


def test_constructor_accepts_the_smallest_settings_and_names_bad_ones() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=1, slop=0)
    assert (sync.queue_size, sync.slop, sync.allow_headerless) == (1, 0.0, False)
    assert isinstance(sync.slop, float)
    out = collect(sync)
    sync.add(stamped(1.0), 0)
    sync.add(stamped(1.0), 1)  # slop 0 is inclusive: equal stamps make a set
    sync.flush()
    assert out == [(1.0, 1.0)]
    with pytest.raises(ValueError, match='queue_size must be >= 1, got 0'):
        ApproximateTimeSynchronizer(2, queue_size=0, slop=0.1)
    with pytest.raises(ValueError, match=r'slop must be >= 0 seconds, got -0.1'):
        ApproximateTimeSynchronizer(2, queue_size=3, slop=-0.1)


def test_input_index_and_filter_count_are_checked_with_a_message() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=3, slop=0.1)
    with pytest.raises(IndexError, match='input index 2 out of range for 2 inputs'):
        sync.add(stamped(1.0), 2)
    with pytest.raises(ValueError, match='expected 2 filters, got 3'):
        sync.connectInput([object(), object(), object()])


def test_every_drop_counter_counts_each_message() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=2, slop=0.01)
    out = collect(sync)
    for t in (1.0, 1.0, 1.0):  # the second and third replace the first: two duplicates
        sync.add(stamped(t), 0)
    for t in (2.0, 3.0, 4.0):  # queue of 2: 1.0 and 2.0 pushed out
        sync.add(stamped(t), 0)
    headerless = SimpleNamespace(t=0.0)
    sync.add(headerless, 1)
    sync.add(headerless, 1)
    assert sync.stats.duplicates == [2, 0]
    assert sync.stats.overflow == [2, 0]
    assert sync.stats.headerless == [0, 2]
    for t in (3.0, 4.0, 5.0):
        sync.add(stamped(t), 1)
    sync.flush()
    assert out == [(3.0, 3.0), (4.0, 4.0)] and sync.stats.sets == 2
    sync.add(stamped(3.5), 0)  # older than what was emitted on input 0
    sync.add(stamped(4.0), 0)  # equal to the last emitted: stale too
    assert sync.stats.stale == [2, 0]
    assert sync.stats.dropped == 2 + 2 + 2 + sum(sync.stats.unmatched)


def test_an_explicit_stamp_overrides_the_header_and_clear_forgets_the_order() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=5, slop=0.01)
    out = []
    sync.registerCallback(lambda a, b: out.append((a.tag, b.tag)))
    sync.add(stamped(50.0, 'a'), 0, stamp=1.0)
    sync.add(stamped(1.0, 'b'), 1)
    sync.flush()
    assert out == [('a', 'b')]
    sync.clear()
    assert sync.queued() == [0, 0]
    sync.add(stamped(0.5, 'c'), 0)  # older than before the clear: accepted again
    sync.add(stamped(0.5, 'd'), 1)
    sync.flush()
    assert out[-1] == ('c', 'd') and sync.stats.stale == [0, 0]


def test_headerless_messages_can_be_stamped_on_arrival() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=5, slop=1e6, allow_headerless=True)
    out = []
    sync.registerCallback(lambda a, b: out.append((a.tag, b.tag)))
    now = time.time()
    sync.add(SimpleNamespace(tag='x'), 0)
    sync.add(SimpleNamespace(tag='y'), 0)
    sync.add(stamped(now, 'z'), 1)
    sync.flush()
    assert out and out[-1][1] == 'z' and sync.stats.headerless == [0, 0]


def test_unmatched_counts_every_anchor_dropped_without_a_partner() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.01)
    out = collect(sync)
    for t in (1.0, 2.0, 3.0):
        sync.add(stamped(t), 0)
    sync.add(stamped(3.0), 1)  # 1.0 and 2.0 can never find a partner within 10 ms
    sync.flush()
    assert out == [(3.0, 3.0)] and sync.stats.unmatched == [2, 0]


@pytest.mark.parametrize(('later', 'emitted', 'unmatched'), [
    (1.04, (1.00, 1.02), [0, 0]),  # 1.00 and 1.04 are 20 ms from depth 1.02: the tie keeps 1.00
    (1.02, (1.02, 1.02), [1, 0]),  # 1.02 is closer: 1.00 is dropped, the exact set is final
])
def test_a_later_message_replaces_the_anchor_only_when_strictly_closer(
        later: float, emitted: tuple[float, float], unmatched: list[int]) -> None:
    """The set is emitted by the depth message's own add, not held until the next message."""
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.05)
    out = collect(sync)
    sync.add(stamped(1.00), 0)
    sync.add(stamped(later), 0)
    sync.add(stamped(1.02), 1)
    assert out == [emitted]
    sync.flush()
    assert out == [emitted] and sync.stats.unmatched == unmatched


def test_a_callback_that_completes_a_set_re_entrantly_sees_the_sets_in_order() -> None:
    # the nested add queues set 2.0; it is delivered after every callback of set 1.0 ran
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.01)
    events: list[tuple[str, float]] = []

    def first(a: SimpleNamespace, b: SimpleNamespace) -> None:
        events.append(('first', a.t))
        if a.t == 1.0:
            sync.add(stamped(2.0), 0)
            sync.add(stamped(2.0), 1)

    sync.registerCallback(first)
    sync.registerCallback(lambda a, b: events.append(('second', a.t)))
    sync.add(stamped(1.0), 0)
    sync.add(stamped(1.0), 1)
    assert events == [('first', 1.0), ('second', 1.0), ('first', 2.0), ('second', 2.0)]


def test_a_failing_callback_reaches_the_caller_and_later_sets_still_arrive() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=10, slop=0.01)

    def fail(a: SimpleNamespace, b: SimpleNamespace) -> None:
        if a.t == 1.0:
            raise RuntimeError('callback failed')

    sync.registerCallback(fail)
    out = collect(sync)
    sync.add(stamped(1.0), 0)
    with pytest.raises(RuntimeError, match='callback failed'):
        sync.add(stamped(1.0), 1)
    sync.add(stamped(2.0), 0)
    sync.add(stamped(2.0), 1)
    assert out == [(2.0, 2.0)]
