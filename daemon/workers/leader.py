"""The worker of a leader bus: hand-moved servos, read once a loop period, never commanded.

A leader bus (``role = "leader"``) carries servos a person moves by hand; their angles are
targets for the follower's joints (:mod:`..loop.leaders`). Its worker is a thread of its own,
or the same class run in a process of its own (:mod:`.leader_process`), like any bus's, but
it has no goal mailbox and no write path: it only ever holds a
:class:`ReadOnlyBus`, which lets it do two things, a sync read of present positions and
torque off. A leader servo that was away (the port gone, the servo silent) gets torque off
again the first time it answers, since a servo powered up anew may come back with torque on.

Each read is timed to finish just before the control loop's next deadline, so a reading is
taken by the very next tick: the move-to-goal latency is then one period at most plus the
read's own duration. The time allowed for a read is the median of the recent ones
(:class:`ReadAllowance`), not a conservative bound: a read started earlier overlaps the
previous tick and the follower's goal write, which share the CPU and (the loop) the
interpreter lock with this thread, so it comes out slower and ends after the deadline more
often, and a reading that misses its tick waits a whole period (bench/README.md,
"Leader-arm teleoperation", has the measurements; the process form, which shares no
interpreter lock, allows a higher percentile). When one read takes longer than a period,
the next starts as soon as it is done: the bus is read as fast as its wire allows.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from servoflow.drivers.errors import BusError, PortGone

from ..base.background import BackgroundThread
from ..base.clock import set_thread_realtime
from ..base.latency import LatencyStats
from ..base.ratelimit import RateLimitedLog
from .thread import PORT_RETRY_MAX, PORT_RETRY_MIN

log = logging.getLogger(__name__)

# How long before the loop's deadline a read should be done: the reading still has to be
# turned into targets and put into the inbox before the tick drains it.
READ_LEAD = 0.0003
# The time allowed for a read: this percentile of the last READ_WINDOW reads' durations
# (about a second at 250 Hz), worked out again every READ_REFRESH reads.
READ_QUANTILE = 50.0
READ_WINDOW = 256
READ_REFRESH = 16

#: Called after every read cycle with the positions that answered (servo id -> ticks; empty
#: when the read failed) and the time the read returned.
OnRead = Callable[[Mapping[int, int], float], None]


class ReadOnlyBus:
    """All a leader bus's worker can ask of the bus: present positions and torque off.

    Holding this instead of the bus is what makes a goal write from the worker impossible
    rather than merely absent: there is no method to reach one.
    """

    __slots__ = ("_bus",)

    def __init__(self, bus: Any) -> None:
        self._bus = bus

    def read_positions(self, ids: Sequence[int]) -> Any:
        return self._bus.read_positions(ids)

    def torque_off(self, ids: Sequence[int]) -> None:
        self._bus.set_torque(ids, False)


class ReadAllowance:
    """How long to allow for one read: ``quantile`` (percent) of the recent durations (the
    longest so far until READ_REFRESH reads are in); :attr:`known` once one read is in."""

    def __init__(self, quantile: float = READ_QUANTILE) -> None:
        self.quantile = float(quantile)
        self._window = np.full(READ_WINDOW, np.nan)
        self._n = 0
        self.seconds = math.nan

    @property
    def known(self) -> bool:
        return self._n > 0

    def record(self, duration: float) -> None:
        self._window[self._n % READ_WINDOW] = duration
        self._n += 1
        if self._n < READ_REFRESH:
            if not self.seconds >= duration:      # the longest so far (NaN before the first)
                self.seconds = duration
        elif self._n % READ_REFRESH == 0:
            self.seconds = float(np.nanpercentile(self._window, self.quantile))


@dataclass
class LeaderCounters:
    reads: int = 0
    read_errors: int = 0
    missing_replies: int = 0
    torque_offs: int = 0       # torque-off transactions after a servo or the port came back
    port_gone: int = 0
    last_error: str = ""


class LeaderWorker:
    """Reads one leader bus on its own thread (see the module docstring).

    ``deadline`` gives the control loop's next deadline (None: read every ``period`` from
    whenever the worker runs). ``present``/``present_at`` are per servo, in the order of
    ``ids``: the last position read (ticks) and when (the worker's clock, NaN before).
    """

    def __init__(self, name: str, bus: ReadOnlyBus, ids: Sequence[int], *, period: float,
                 on_read: OnRead, clock: Callable[[], float] = time.monotonic,
                 deadline: Callable[[], float] | None = None,
                 realtime_priority: int | None = None, read_quantile: float = READ_QUANTILE) -> None:
        if not isinstance(bus, ReadOnlyBus):
            raise TypeError("a leader worker takes a ReadOnlyBus: it must never write a goal")
        self.name = name
        self.bus = bus
        self.ids = tuple(int(i) for i in ids)
        n = len(self.ids)
        self.period = float(period)
        self.on_read = on_read
        self.clock = clock
        self.deadline = deadline
        self.realtime_priority = realtime_priority
        self.counters = LeaderCounters()
        self.read_time = LatencyStats()
        self.allowance = ReadAllowance(read_quantile)
        self.present = np.zeros(n, dtype=np.int64)
        self.present_at = np.full(n, math.nan)
        self.up = True
        self.rate = 0.0                      # reads per second, over about the last second
        self.last_read_s = math.nan          # the last read's duration (NaN: it failed)
        self._rate_t0 = math.nan
        self._rate_n = 0
        self._absent: set[int] = set()       # servos that did not answer the last read
        self._torque_due: set[int] = set()   # servos back after an absence: torque off first
        self._served = -math.inf             # the loop deadline the last read was for
        self._retry_at = -math.inf
        self._backoff = PORT_RETRY_MIN
        self._runner = BackgroundThread(self._run, f"servoflow-leader-{self.name}")
        self._stop = self._runner.stopping
        self._rlog = RateLimitedLog(log, clock, interval=5.0)

    # -- lifecycle ------------------------------------------------------------------------
    def assume_away(self) -> None:
        """Take every servo as back from an absence: the first read that reaches each is
        followed by torque off (a worker that starts in place of one that died)."""
        self._absent = set(self.ids)

    def start(self) -> None:
        self._runner.start()

    def stop(self, timeout: float = 1.0) -> None:
        if not self._runner.stop(timeout):
            log.warning("leader bus %s: worker still busy after %.1f s", self.name, timeout)

    @property
    def alive(self) -> bool:
        return self._runner.alive

    def _run(self) -> None:
        if self.realtime_priority is not None:
            set_thread_realtime(self.realtime_priority)
        while not self._stop.is_set():
            if self._pause(self.next_start() - self.clock()):
                break
            self.cycle()

    def _pause(self, seconds: float) -> bool:
        """Wait ``seconds`` (none when not positive); True when told to stop meanwhile.
        The worker process's form also serves its control channel here."""
        return self._stop.wait(seconds) if seconds > 0 else self._stop.is_set()

    def next_start(self) -> float:
        """When the next read should begin: early enough to be done :data:`READ_LEAD`
        before the loop deadline after the one read for last (at once when that has passed,
        or when the port is gone: then after its back-off)."""
        if self.deadline is None:
            due = self._served + self.period
        else:
            # the loop may not have ticked the deadline read for last yet
            due = max(self.deadline(), self._served + self.period)
        cost = self.allowance.seconds if self.allowance.known else 0.0
        return max(due - cost - READ_LEAD, self._retry_at)

    def service(self) -> None:
        """One cycle now (loops that tick the workers by hand, on a simulated clock)."""
        self.cycle()

    # -- one cycle ------------------------------------------------------------------------
    def cycle(self) -> None:
        """One sync read of every leader servo, handed to ``on_read``; torque off for the
        servos that just came back."""
        start = self.clock()
        self._served = self.deadline() if self.deadline is not None else start
        try:
            result = self.bus.read_positions(self.ids)
        except BusError as exc:
            # nobody answered: whoever answers next gets torque off first
            self._absent = set(self.ids)
            self.last_read_s = math.nan
            self._failed("read", exc)
            self.on_read({}, self.clock())
            return
        now = self.clock()
        self.last_read_s = now - start
        self.allowance.record(self.last_read_s)
        self.read_time.record(self.last_read_s)
        self.counters.reads += 1
        self._count_rate(now)
        self._ok()
        positions: Mapping[int, int] = result.positions
        for k, servo_id in enumerate(self.ids):
            value = positions.get(servo_id)
            if value is None:
                continue
            self.present[k] = value
            self.present_at[k] = now
            if servo_id in self._absent:
                self._torque_due.add(servo_id)
        missing = set(result.missing)
        if missing:
            self.counters.missing_replies += len(missing)
            self._rlog.log(logging.WARNING, "missing", "leader bus %s: no position from servo(s) %s",
                           self.name, ", ".join(map(str, sorted(missing))))
        self._absent = missing
        # before the reading goes on: the follower takes it up once the leader is free to
        # move by hand again, and the worker process's report already counts the torque off
        if self._torque_due:
            self._torque_off()
        self.on_read(positions, now)

    def _torque_off(self) -> None:
        ids = sorted(self._torque_due)
        try:
            self.bus.torque_off(ids)
        except BusError as exc:
            self._failed("torque off", exc)   # tried again after the next read
            return
        self.counters.torque_offs += 1
        log.info("leader bus %s: servo(s) %s back, torque off", self.name, ", ".join(map(str, ids)))
        self._torque_due.clear()

    def _count_rate(self, now: float) -> None:
        if self._rate_t0 != self._rate_t0:
            self._rate_t0, self._rate_n = now, self.counters.reads
        elif now - self._rate_t0 >= 1.0:
            self.rate = (self.counters.reads - self._rate_n) / (now - self._rate_t0)
            self._rate_t0, self._rate_n = now, self.counters.reads

    def _ok(self) -> None:
        if not self.up:
            log.info("leader bus %s: port is back", self.name)
        self.up = True
        self._backoff = PORT_RETRY_MIN
        self._retry_at = -math.inf

    def _failed(self, what: str, exc: BusError) -> None:
        self.counters.last_error = f"{what}: {exc}"
        self.counters.read_errors += what == "read"
        if isinstance(exc, PortGone):
            self.counters.port_gone += 1
            if self.up:
                log.error("leader bus %s: %s", self.name, exc)
            self.up = False
            self._retry_at = self.clock() + self._backoff
            self._backoff = min(self._backoff * 2.0, PORT_RETRY_MAX)
            return
        self._rlog.log(logging.WARNING, type(exc).__name__, "leader bus %s: %s failed: %s",
                       self.name, what, exc)
