"""Scheduler, clocks and latency statistics (simulated time only, no sleeping)."""
from __future__ import annotations

import math
import os
import threading

import numpy as np
import pytest

from servoflow.daemon.base.clock import Jitter, RealClock, SimClock, service_priority, realtime_inherited
from servoflow.daemon.base.latency import LatencyStats
from servoflow.daemon.loop.scheduler import Scheduler


def test_no_drift_under_jitter() -> None:
    clock = SimClock(start=5.0, jitter=Jitter(base=20e-6, mean_extra=100e-6, seed=3))
    sched = Scheduler(0.002, clock, start=5.0)
    for _ in range(100_000):
        sched.wait()
    # 100k ticks at 2 ms with up to ~1 ms of jitter per wake-up: the schedule is anchored,
    # so the last deadline is exactly where integer arithmetic puts it.
    assert sched.overruns == 0
    assert sched.deadline == pytest.approx(5.0 + 99_999 * 0.002, abs=1e-9)
    assert sched.lateness < 0.002
    # the measured T averages to the period even though every tick is late
    assert (sched.now - 5.0) / (sched.ticks - 1) == pytest.approx(0.002, rel=1e-5)


def test_measured_T_is_the_real_interval() -> None:
    clock = SimClock(start=0.0, jitter=Jitter(mean_extra=300e-6, seed=1))
    sched = Scheduler(0.001, clock, start=0.0)
    prev = None
    for _ in range(1000):
        T = sched.wait()
        if prev is not None:
            assert T == pytest.approx(sched.now - prev, abs=1e-12)
        else:
            assert T == 0.0
        prev = sched.now


def test_stall_is_counted_not_replayed() -> None:
    clock = SimClock(start=0.0)
    sched = Scheduler(0.001, clock, start=0.0)
    for _ in range(10):
        sched.wait()
    clock.stall_next(0.0105)        # wake 10.5 periods late
    T = sched.wait()
    assert sched.overruns == 10
    assert T == pytest.approx(0.0115)
    assert sched.lateness == pytest.approx(0.0005)
    # the next ticks resume on the grid, one period apart: no burst of catch-up ticks
    times = []
    for _ in range(5):
        times.append(sched.wait())
    assert times == pytest.approx([0.0005] + [0.001] * 4)
    assert sched.overruns == 10


def test_work_longer_than_a_period_skips_to_next_future_deadline() -> None:
    clock = SimClock(start=0.0)
    sched = Scheduler(0.001, clock, start=0.0)
    sched.wait()
    clock.advance(0.0025)       # the tick's work took 2.5 periods
    sched.wait()
    # the deadline at 1 ms was missed; the tick runs at once and serves the 2 ms deadline
    assert sched.overruns == 1
    assert sched.lateness == pytest.approx(0.0005)
    assert sched.deadline == pytest.approx(0.002)
    sched.wait()
    assert sched.deadline == pytest.approx(0.003)
    assert sched.now == pytest.approx(0.003)


def test_bad_period_rejected() -> None:
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="period"):
            Scheduler(bad, SimClock())


def test_jitter_is_seeded_and_validated() -> None:
    a = Jitter(mean_extra=1e-4, stall_probability=0.01, stall=0.01, seed=7)
    b = Jitter(mean_extra=1e-4, stall_probability=0.01, stall=0.01, seed=7)
    assert [a.sample() for _ in range(200)] == [b.sample() for _ in range(200)]
    with pytest.raises(ValueError, match="stall_probability"):
        Jitter(stall_probability=2.0)
    with pytest.raises(ValueError, match="mean_extra"):
        Jitter(mean_extra=-1.0)


def test_rare_stalls_are_counted() -> None:
    clock = SimClock(start=0.0, jitter=Jitter(stall_probability=0.001, stall=0.05, seed=11))
    sched = Scheduler(0.001, clock, start=0.0)
    for _ in range(20_000):
        sched.wait()
    stalls = sched.overruns / 50
    assert 5 <= stalls <= 60          # ~0.1 % of ~20k ticks, each skipping 50 deadlines
    # a stall lands somewhere within a period: lateness stays below one period
    assert sched.lateness_stats.max < 0.001


def test_latency_percentiles_match_numpy() -> None:
    rng = np.random.default_rng(0)
    samples = rng.lognormal(mean=math.log(50e-6), sigma=0.8, size=50_000)
    stats = LatencyStats()
    for s in samples:
        stats.record(float(s))
    for q in (50.0, 99.0):
        exact = float(np.percentile(samples, q))
        assert stats.percentile(q) == pytest.approx(exact, rel=0.03)
    assert stats.max == pytest.approx(samples.max())
    assert stats.count == samples.size
    summary = stats.summary()
    assert summary.mean == pytest.approx(samples.mean())
    assert summary.as_dict(1e3)["max"] == pytest.approx(samples.max() * 1e3)


def test_merged_latency_is_the_pooled_samples() -> None:
    rng = np.random.default_rng(1)
    runs = [rng.lognormal(mean=math.log(m), sigma=0.5, size=5_000) for m in (40e-6, 60e-6, 200e-6)]
    pooled = LatencyStats()
    for run in runs:
        stats = LatencyStats()
        for s in run:
            stats.record(float(s))
        pooled.merge(stats)
    every = np.concatenate(runs)
    assert pooled.count == every.size and pooled.max == pytest.approx(every.max())
    assert pooled.percentile(99.0) == pytest.approx(float(np.percentile(every, 99.0)), rel=0.03)
    twin = pooled.copy()
    twin.record(1.0)
    assert twin.count == pooled.count + 1 and pooled.max < 1.0


def test_latency_edge_values() -> None:
    stats = LatencyStats()
    assert stats.percentile(99) == 0.0
    stats.record(-1e-3)          # early: counts as zero
    stats.record(math.nan)       # ignored
    stats.record(1e6)            # beyond the last bin: overflow bin, max still exact
    assert stats.count == 2
    assert stats.max == 1e6
    assert stats.percentile(100) == 1e6
    stats.reset()
    assert stats.count == 0 and stats.max == 0.0
    with pytest.raises(ValueError):
        stats.percentile(101)


def test_real_clock_sleep_until_returns_at_or_after_deadline() -> None:
    clock = RealClock()
    clock.prepare_thread()
    t = clock.monotonic() + 0.002
    clock.sleep_until(t)
    assert clock.monotonic() >= t
    clock.sleep_until(t - 1.0)      # a past deadline returns at once
    clock.release_threads()
    with pytest.raises(ValueError):
        RealClock(margin=-1.0)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no per-thread scheduling policy here")
def test_real_clock_realtime_thread_is_released_and_not_inherited() -> None:
    """Where permitted the prepared thread runs SCHED_FIFO, threads it starts do not, and
    release_threads returns it to normal; where not permitted nothing changes, silently."""
    seen: dict[str, int] = {}

    def loop_thread() -> None:
        clock = RealClock(realtime_priority=10)
        clock.prepare_thread()
        seen["prepared"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        child = threading.Thread(target=lambda: seen.__setitem__("child", os.sched_getscheduler(0)))
        child.start()
        child.join()
        clock.release_threads()
        seen["released"] = os.sched_getscheduler(0)

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    assert seen["prepared"] in (os.SCHED_FIFO, os.SCHED_OTHER)     # FIFO when permitted
    assert seen["child"] == os.SCHED_OTHER
    assert seen["released"] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER              # the test's own thread


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no per-thread scheduling policy here")
def test_work_below_the_workers_runs_two_priorities_lower_then_returns() -> None:
    seen: dict[str, object] = {}

    def loop_thread() -> None:
        clock = RealClock(realtime_priority=10)
        clock.prepare_thread()
        raised = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
        seen["raised"] = raised
        with clock.below_workers():
            seen["inside"] = os.sched_getparam(0).sched_priority
        seen["after"] = os.sched_getparam(0).sched_priority
        clock.release_threads()
        with clock.below_workers():         # not real-time (any more): nothing changes
            seen["normal"] = os.sched_getscheduler(0)

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    if seen["raised"]:
        assert (seen["inside"], seen["after"]) == (8, 10)
    else:                                   # not permitted here: the block just runs
        assert (seen["inside"], seen["after"]) == (0, 0)
    assert seen["normal"] == os.SCHED_OTHER


def test_the_other_threads_run_two_priorities_below_the_loop() -> None:
    assert service_priority(RealClock(realtime_priority=10)) == 8
    assert service_priority(RealClock(realtime_priority=2)) == 1       # never below 1
    assert service_priority(RealClock(realtime_priority=None)) is None
    assert service_priority(SimClock()) is None                       # no priority at all


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no per-thread scheduling policy here")
def test_threads_started_in_a_realtime_inherited_block_keep_its_priority() -> None:
    """Where permitted a thread started inside the block runs SCHED_FIFO at its priority, and
    so do the threads it starts later (as a library's runtime does); the caller has its own
    policy back afterwards, a real-time one included. Not permitted, nothing changes."""
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    seen: dict[str, object] = {}

    def policy() -> tuple[int, int]:
        return os.sched_getscheduler(0) & ~reset, os.sched_getparam(0).sched_priority

    def library_thread() -> None:
        seen["started"] = policy()
        later = threading.Thread(target=lambda: seen.__setitem__("its own", policy()))
        later.start()
        later.join()

    def caller() -> None:
        clock = RealClock(realtime_priority=10)
        clock.prepare_thread()                  # the loop thread, real-time where permitted
        seen["before"] = policy()
        with realtime_inherited(8) as took:
            seen["took"] = took
            t = threading.Thread(target=library_thread)
            t.start()
        t.join()
        seen["after"] = policy()
        later = threading.Thread(target=lambda: seen.__setitem__("after's", policy()))
        later.start()
        later.join()
        with realtime_inherited(None) as took:  # no priority: a plain block
            seen["none"] = took
        clock.release_threads()

    t = threading.Thread(target=caller)
    t.start()
    t.join()
    assert seen["none"] is False
    assert seen["after"] == seen["before"]
    assert seen["after's"] == (os.SCHED_OTHER, 0)      # reset-on-fork is back with the policy
    if seen["took"]:
        assert seen["started"] == seen["its own"] == (os.SCHED_FIFO, 8)
    else:                                              # not permitted here
        assert seen["started"] == seen["its own"] == (os.SCHED_OTHER, 0)


def test_windowed_latency_reports_the_last_complete_window() -> None:
    from servoflow.daemon.base.latency import WindowedLatency

    w = WindowedLatency(10.0)
    for k in range(100):
        w.record(0.001, now=float(k) * 0.05)      # 5 s of 1 ms
    assert w.summary().max == pytest.approx(0.001)   # no complete window yet: the current one
    for k in range(300):
        w.record(0.010, now=5.0 + k * 0.05)       # then 15 s of 10 ms
    # the last complete window (0-10 s) holds 100 samples of each
    assert w.summary().max == pytest.approx(0.010)
    assert w.summary().count == 200
    with pytest.raises(ValueError):
        WindowedLatency(0.0)
