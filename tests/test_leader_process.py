"""The leader worker process's two halves without a fork: the child's read cycle on a fake
bus and an injected clock, its schedule and control messages, and its reports as the
daemon's side takes them (daemon/workers/leader_process.py). The process itself, on the
emulator, is in tests/test_leader_emulator.py."""
from __future__ import annotations

import math
import socket
from collections.abc import Iterator, Sequence
from multiprocessing.connection import Connection
from types import SimpleNamespace
from typing import Any

import pytest

from servoflow.daemon.workers.leader_process import LeaderProcessWorker, _ChildLeaderWorker
from servoflow.daemon.workers.process import BusSpec
from servoflow.daemon.workers.leader import ReadOnlyBus
from servoflow.drivers.errors import BusTimeout


class FakeBus:
    def __init__(self, clock: list[float]) -> None:
        self.clock = clock
        self.positions = {1: 2048, 2: 1000}
        self.fail = False
        self.calls: list[tuple[str, Any]] = []

    def read_positions(self, ids: Sequence[int]) -> Any:
        self.calls.append(("read", tuple(ids)))
        self.clock[0] += 0.0007                       # the read's duration
        if self.fail:
            raise BusTimeout(ids, "sync read")
        got = {i: self.positions[i] for i in ids if i in self.positions}
        return SimpleNamespace(positions=got, missing=tuple(i for i in ids if i not in got))

    def set_torque(self, ids: Sequence[int], on: bool) -> None:
        self.calls.append(("torque", (tuple(ids), on)))


class Halves:
    """A child worker and the daemon's side, joined by socketpairs as the fork would."""

    def __init__(self) -> None:
        self.now = [100.0]
        self.bus = FakeBus(self.now)
        ctl_parent, ctl_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        rep_parent, rep_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        rep_parent.setblocking(False)
        rep_child.setblocking(False)
        self.ctl = Connection(ctl_parent.detach())
        self.child = _ChildLeaderWorker(Connection(ctl_child.detach()), rep_child, "hand",
                                        ReadOnlyBus(self.bus), (1, 2), period=0.004,
                                        clock=lambda: self.now[0])
        self.readings: list[tuple[float, dict[int, int]]] = []
        self.parent = LeaderProcessWorker("hand", BusSpec("feetech-sts", "/dev/null", 1000000), (1, 2),
                                          period=0.004, on_read=lambda pos, at: self.readings.append((at, dict(pos))))
        self.parent._reports = rep_parent

    def close(self) -> None:
        for end in (self.ctl, self.child.ctl):
            end.close()
        self.child.reports.close()
        if self.parent._reports is not None:
            self.parent._reports.close()


@pytest.fixture
def halves() -> Iterator[Halves]:
    h = Halves()
    yield h
    h.close()


def test_the_child_times_its_reads_to_the_schedule_it_is_sent(halves: Halves) -> None:
    child = halves.child
    halves.ctl.send(("schedule", 100.002, 0.004))
    assert child.wait_for_schedule()
    assert child.schedule_deadline() == pytest.approx(100.002)
    halves.now[0] = 100.003
    assert child.schedule_deadline() == pytest.approx(100.006)
    halves.now[0] = 100.006
    assert child.schedule_deadline() == pytest.approx(100.006)     # not yet passed
    # a read for 100.006 done: the next is timed to end before 100.010
    child.cycle()
    start = child.next_start()
    assert start + child.allowance.seconds < 100.010 and start > 100.006


def test_a_stop_or_the_daemon_gone_ends_the_child(halves: Halves) -> None:
    halves.ctl.send(("stop",))
    assert not halves.child.wait_for_schedule()
    other = Halves()
    other.ctl.close()                      # the daemon's end closed
    assert other.child._pause(10.0)
    other.child.ctl.close()
    other.child.reports.close()
    assert other.parent._reports is not None
    other.parent._reports.close()


def test_readings_cross_intact_and_failures_carry_no_positions(halves: Halves) -> None:
    child, parent = halves.child, halves.parent
    child.cycle()
    del halves.bus.positions[2]            # servo 2 silent
    child.cycle()
    halves.bus.fail = True
    child.cycle()
    parent.poll()
    assert [r[1] for r in halves.readings] == [{1: 2048, 2: 1000}, {1: 2048}, {}]
    assert halves.readings[0][0] == pytest.approx(100.0007)
    assert parent.counters.reads == 2 and parent.counters.read_errors == 1
    assert parent.counters.missing_replies == 1
    assert parent.read_time.count == 2                         # the failed read has no duration
    assert list(parent.present) == [2048, 1000]
    assert parent.present_at[1] == pytest.approx(100.0007)    # servo 2's last answer
    assert parent.counters.last_error == ""                    # texts come by the control channel
    assert halves.ctl.poll(0) and halves.ctl.recv()[0] == "text"


def test_a_servo_back_gets_torque_off_and_nothing_else_is_written(halves: Halves) -> None:
    child = halves.child
    child.cycle()
    del halves.bus.positions[2]
    child.cycle()
    halves.bus.positions[2] = 1500
    child.cycle()
    halves.parent.poll()                   # the report of that read counts its torque off
    writes = [c for c in halves.bus.calls if c[0] != "read"]
    assert writes == [("torque", ((2,), False))]
    assert halves.parent.counters.torque_offs == 1


def test_the_daemon_sees_the_child_end_when_its_report_socket_closes(halves: Halves) -> None:
    halves.child.cycle()
    halves.child.reports.close()
    halves.parent.poll()
    assert len(halves.readings) == 1 and halves.parent._reports is None
    halves.parent.poll()                   # nothing more, no error
    assert math.isfinite(halves.readings[0][0])


def test_a_reading_that_breaks_the_mapping_does_not_stop_the_loop(halves: Halves) -> None:
    from servoflow.daemon.loop.leaders import LeaderInput

    leaders = LeaderInput.__new__(LeaderInput)      # only what poll uses
    leaders._processes = (halves.parent,)
    leaders._waits = (True,)
    leaders.late_wait = 0.0005
    leaders.clock = lambda: 100.0
    leaders.poll_errors = 0

    def broken(pos: Any, at: float) -> None:
        raise ValueError("bad reading")

    halves.parent.on_read = broken
    halves.child.cycle()
    leaders.poll()
    assert leaders.poll_errors == 1


def test_a_tick_waits_once_for_a_late_reading_and_takes_it(halves: Halves) -> None:
    child, parent = halves.child, halves.parent
    child.cycle()
    parent.poll(wait=5.0)                  # queued already: taken, no waiting
    assert len(halves.readings) == 1 and parent.late_taken == parent.late_missed == 0
    drain = parent._drain
    calls = []

    def late(*args: Any) -> bool:
        got = drain()
        calls.append(got)
        if len(calls) == 1:
            child.cycle()                  # the reading comes just after the tick looked
        return got

    parent._drain = late                   # type: ignore[method-assign]
    parent.poll(wait=5.0)
    assert calls == [False, True] and len(halves.readings) == 2
    assert parent.late_taken == 1 and parent.late_missed == 0


def test_a_silent_child_costs_the_loop_one_wait_not_one_a_tick(halves: Halves) -> None:
    parent = halves.parent
    halves.child.cycle()
    parent.poll()
    parent.poll(wait=0.001)                # nothing comes: one wait, in vain
    assert parent.late_missed == 1
    for _ in range(3):
        parent.poll(wait=5.0)              # no more waiting until a reading comes
    assert parent.late_missed == 1
    halves.child.cycle()
    parent.poll(wait=5.0)
    halves.child.cycle()
    parent.poll(wait=5.0)
    assert parent.late_missed == 1 and len(halves.readings) == 3


def test_the_wait_ends_a_share_of_the_period_past_the_tick_deadline() -> None:
    from servoflow.daemon.loop.leaders import LATE_WAIT_MAX, LeaderInput

    now = [100.0001]
    waits: list[float] = []
    worker = SimpleNamespace(poll=waits.append)
    leaders = LeaderInput.__new__(LeaderInput)
    leaders._processes = (worker, worker)
    leaders._waits = (True, False)                  # the second bus reads slower than the loop
    leaders.late_wait = LATE_WAIT_MAX
    leaders.clock = lambda: now[0]
    leaders.poll_errors = 0
    leaders.poll(100.0)
    assert waits == [pytest.approx(LATE_WAIT_MAX - 0.0001), 0.0]
    now[0] = 100.001                                # the tick itself woke later than that
    leaders.poll(100.0)
    leaders.poll()                                  # no deadline given: no waiting
    assert waits[2:] == [0.0, 0.0, 0.0, 0.0]


def test_a_child_that_ended_is_replaced_unless_the_worker_stops_first() -> None:
    import threading

    worker = LeaderProcessWorker("hand", BusSpec("feetech-sts", "/dev/null", 1000000), (1, 2),
                                 period=0.004, on_read=lambda pos, at: None)
    worker._ended(True, -9)                # before the schedule: nothing to restart into
    assert not worker.up and "exit code -9" in worker.counters.last_error
    assert not [t for t in threading.enumerate() if t.name.endswith("-restart")]
    worker._schedule = (0.0, 0.004)
    worker._ended(True, -9)
    restarter = next(t for t in threading.enumerate() if t.name == "servoflow-leader-hand-restart")
    worker.stop()                          # within the restart delay
    restarter.join(5.0)
    assert not restarter.is_alive()
    assert worker.forkserver is None and worker.restarts == 0     # no child was forked
