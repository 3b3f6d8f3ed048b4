"""Feedback reads are budgeted so they do not sit in front of a goal write that matters.

Simulated time: a fake bus advances the clock by a read's and a write's duration, the test
posts goals at each tick of a 500 Hz loop, and a 100 Hz input stream is predicted by the
loop (``quiet_until``). Deterministic: no threads, no sleeping.
"""
from __future__ import annotations

import math

import numpy as np

from servoflow.daemon.workers.thread import BusWorker, ReadCost
from servoflow.drivers.bus import PositionRead

PERIOD = 0.002
READ_S = 0.003     # longer than a tick: a read right before a write delays it
WRITE_S = 0.0001
STREAM = 0.011    # not a multiple of the feedback period: no lucky phase


class FakeBus:
    def __init__(self, now: list[float]) -> None:
        self.now = now
        self.reads: list[tuple[float, float]] = []   # (start, end)
        self.writes: list[float] = []                 # start times

    def write_positions(self, goals: dict[int, int]) -> None:
        self.writes.append(self.now[0])
        self.now[0] += WRITE_S

    def read_positions(self, ids: tuple[int, ...]) -> PositionRead:
        start = self.now[0]
        self.now[0] += READ_S
        self.reads.append((start, self.now[0]))
        return PositionRead({i: 2048 for i in ids})

    def read_hardware_error(self, servo_id: int) -> object:
        raise AssertionError("no status checks in this test")


def run(*, predicted: bool, seconds: float = 2.0) -> tuple[BusWorker, FakeBus, list[float]]:
    now = [100.0]
    bus = FakeBus(now)
    worker = BusWorker("arm", bus, [1, 2, 3], feedback_hz=50.0, clock=lambda: now[0], period=PERIOD,
                       error_check_interval=math.inf)
    worker.prime(now[0])
    goals, active = np.full(3, 2048), np.ones(3, dtype=bool)
    input_ticks = []
    for k in range(int(seconds / PERIOD)):
        tick = 100.0 + k * PERIOD
        now[0] = max(now[0], tick)
        arrival = 100.0 + STREAM * math.floor((tick - 100.0) / STREAM)
        fresh = arrival > tick - PERIOD       # this tick is the first after a sample arrived
        if fresh:
            input_ticks.append(tick)
        quiet = arrival + STREAM if predicted else math.nan
        worker.mailbox.post(goals, active, arrival if fresh else math.nan, tick, quiet)
        worker.service()
    return worker, bus, input_ticks


def test_reads_stay_out_of_the_way_of_the_writes_carrying_input() -> None:
    worker, bus, input_ticks = run(predicted=True)
    reads = bus.reads[1:]   # the first, calibrating read goes ahead whatever the budget
    assert len(bus.reads) >= 0.95 * 2.0 * 50.0   # feedback keeps its rate
    for start, end in reads:
        # no read still on the wire when a tick carrying new input posts its goals
        assert not any(start < t < end for t in input_ticks), (start, end)
    # every write that carries input goes out at its tick
    on_time = [w for w in bus.writes if any(abs(w - t) < 1e-12 for t in input_ticks)]
    assert len(on_time) >= len(input_ticks) - 1


def test_without_a_prediction_overdue_reads_still_keep_the_rate() -> None:
    # A read never fits in one tick: it waits until half a feedback period overdue, then goes.
    _, bus, _ = run(predicted=False)
    assert 0.95 * 2.0 * 50.0 <= len(bus.reads) <= 2.0 * 50.0 + 1


def test_read_cost_estimates() -> None:
    cost = ReadCost(6)
    assert cost.predict(3) == math.inf and not cost.known
    cost.record(6, 0.002)
    cost.record(1, 0.001)
    assert cost.predict(1) == 0.001 and cost.predict(6) == 0.002
    assert math.isclose(cost.predict(2), 0.0012)
    cost.record(6, 0.004)           # follows a longer read at once (half way) ...
    assert math.isclose(cost.predict(6), 0.003)
    cost.record(6, 0.0)             # ... and a shorter one slowly
    assert cost.predict(6) > 0.0028
    assert cost.largest_fitting(6, 0.0015) == 2 and cost.largest_fitting(6, 0.0005) == 0
