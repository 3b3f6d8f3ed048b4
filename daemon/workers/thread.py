"""One thread per bus: takes the latest goals from a single-slot mailbox and talks to the bus.

The control loop must never wait for a serial port, and buses on different ports must not
wait for each other, so each bus gets a worker. Every tick the loop posts a goal snapshot
into the worker's :class:`GoalMailbox`; posting copies a handful of numbers under a lock and
never blocks on the bus. If the bus is slower than the loop, the worker simply takes the
newest snapshot when it comes back (intermediate goals are superseded, counted as
``superseded``), which is what a position servo wants.

Between writes the worker reads present positions (with velocity and load, as the bus's
``feedback`` asks: one span per servo, see drivers/feedback.py) at ``feedback_hz`` and, spread
over each second, every servo's hardware error status and temperature (and voltage, unless
the feedback span already carries both). A read on the wire when the next
goals arrive would hold that write up by the read's whole duration (1-5 ms measured on the
emulator), so reads are budgeted: the worker knows how long reads of each size took
(:class:`ReadCost`) and when the next goals that matter are due -- the next tick, or, when
the loop predicts the next input sample (a periodic stream), the tick that will carry it:
the ticks in between only repeat the follower's smooth motion, and delaying one of them by a
read is harmless. After a write it reads as many servos as fit before then; a round that
does not fit whole is spread over several ticks. A read or status check half a period
overdue goes ahead anyway (whole: on a pty or a USB adapter a transaction's fixed cost
dominates, so a smaller read would not be much shorter), so feedback keeps its rate on a bus
too slow for the budget.
"""
from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from servoflow.drivers.errors import BusError, PortGone, ServoHardwareError, UnknownRegister

from ..base.clock import set_thread_realtime
from ..base.wakeup import Wakeup
from ..base.ratelimit import RateLimitedLog
from ..base.latency import LatencyStats

log = logging.getLogger(__name__)

ERROR_CHECK_INTERVAL = 1.0   # seconds between two hardware-error reads of the same servo
# Seconds between two temperature reads of a servo whose joint the daemon protects from heat
# (2.5 Hz: at least the 2 Hz the protection needs, with room for a read that had to wait).
TEMPERATURE_INTERVAL = 0.4
# Present Input Voltage is in units of 0.1 V on Dynamixel (1.0 and 2.0) and Feetech alike.
VOLTS_PER_UNIT = 0.1
IDLE_READ_AFTER = 0.05      # seconds without goals after which the worker reads anyway
PORT_RETRY_MIN = 0.1         # back-off while a port is gone
PORT_RETRY_MAX = 2.0
# How much earlier than the next expected goals a budgeted read must be done: the loop posts
# a little after its deadline, but the worker's wake-up from a read is not free either.
READ_MARGIN = 0.0002


class ReadCost:
    """Conservative duration estimates of a bus transaction by size (servos read at once).

    Per size an average that follows a longer read at once and a shorter one slowly, so it
    sits near the top of the recent durations (a read that overruns its budget delays a
    write; one that is skipped only waits a tick). Sizes never measured are interpolated
    between measured ones; below the smallest measured size the smallest one's estimate is
    the bound, above the largest there is no estimate (``inf``).
    """

    RISE = 0.5
    DECAY = 0.05

    def __init__(self, n: int) -> None:
        self.seconds = np.full(max(n, 1) + 1, np.nan)   # index = servos read at once

    def record(self, size: int, duration: float) -> None:
        old = self.seconds[size]
        if old != old:
            self.seconds[size] = duration
        else:
            self.seconds[size] = old + (self.RISE if duration > old else self.DECAY) * (duration - old)

    @property
    def known(self) -> bool:
        return bool(np.isfinite(self.seconds).any())

    def predict(self, size: int) -> float:
        sizes = np.flatnonzero(np.isfinite(self.seconds))
        if sizes.size == 0 or size > sizes[-1]:
            return math.inf
        if size <= sizes[0]:
            return float(self.seconds[sizes[0]])
        return float(np.interp(size, sizes, self.seconds[sizes]))

    def largest_fitting(self, limit: int, budget: float) -> int:
        """The most servos (up to ``limit``) a read of which is expected within ``budget``
        seconds; 0 when not even one fits."""
        for size in range(limit, 0, -1):
            if self.predict(size) <= budget:
                return size
        return 0


class GoalMailbox:
    """Single-slot, latest-wins hand-over of one bus's goals (ticks) from loop to worker."""

    def __init__(self, n: int) -> None:
        self._lock = threading.Lock()
        self._event = Wakeup()
        self._goals = np.zeros(n, dtype=np.int64)
        self._active = np.zeros(n, dtype=bool)
        self._stamp = math.nan
        self._posted_at = math.nan
        self._quiet = math.nan
        self.quiet_until = math.nan    # of the snapshot taken last (see post)
        self.seq = 0
        self._taken = 0
        self.superseded = 0
        self.closed = False
        #: the poster wakes the worker itself, later (:meth:`wake`), instead of every post
        self.defer_wake = False

    def post(self, goals: np.ndarray, active: np.ndarray, stamp: float, posted_at: float,
             quiet_until: float = math.nan) -> None:
        """Publish a snapshot (copied). ``stamp`` is the receive time of the newest input the
        goals reflect for the first time (NaN when none), for end-to-end latency;
        ``quiet_until`` the earliest time the next input is expected (NaN: unknown)."""
        with self._lock:
            if self.seq != self._taken:
                self.superseded += 1
                # keep the older input stamp: its datagram is first reflected by this write
                if self._stamp == self._stamp:
                    stamp = self._stamp
            np.copyto(self._goals, goals)
            np.copyto(self._active, active)
            self._stamp = stamp
            self._posted_at = posted_at
            self._quiet = quiet_until
            self.seq += 1
        if not self.defer_wake:
            self._event.set()

    def take(self, goals: np.ndarray, active: np.ndarray, timeout: float | None) -> tuple[float, float] | None:
        """Wait up to ``timeout`` for a snapshot newer than the last one taken.

        Copies it into ``goals``/``active`` and returns (input stamp, posted at), or None."""
        if not self._event.wait(timeout):     # taking the signal clears it
            return None
        with self._lock:
            if self.seq == self._taken:
                return None
            self._taken = self.seq
            self.quiet_until = self._quiet
            np.copyto(goals, self._goals)
            np.copyto(active, self._active)
            return self._stamp, self._posted_at

    def wake(self) -> None:
        """Wake the worker: for goals posted with :attr:`defer_wake`, or without new goals
        (a job is waiting)."""
        self._event.set()

    def close(self) -> None:
        self.closed = True
        self._event.set()


@dataclass
class BusCounters:
    writes: int = 0
    write_errors: int = 0
    reads: int = 0
    read_errors: int = 0
    missing_replies: int = 0
    error_checks: int = 0
    port_gone: int = 0
    last_error: str = ""


@dataclass
class ServoHealth:
    """What the worker last learned about one servo besides its position."""

    temperature: float = math.nan    # degrees Celsius
    voltage: float = math.nan        # volts
    hardware_error: int = 0          # confirmed (see BusWorker._check_one)
    pending_error: int = 0           # seen once, awaiting confirmation
    faults: tuple[str, ...] = ()
    checked_at: float = math.nan
    #: when a feedback read last carried temperature and voltage (their span reaches them)
    fed_at: float = math.nan


class BusWorker:
    """Owns one bus on its own thread; see the module docstring.

    ``ids`` are the servo ids of this bus's joints, in the order the goal arrays use.
    ``present`` (ticks, NaN-free int64) and ``present_at`` (monotonic, NaN until read) are
    written by the worker and read by the loop and the status snapshot.
    """

    def __init__(
        self,
        name: str,
        bus: object,
        ids: Sequence[int],
        *,
        feedback_hz: float,
        clock: Callable[[], float] = time.monotonic,
        error_check_interval: float = ERROR_CHECK_INTERVAL,
        period: float | None = None,
        realtime_priority: int | None = None,
        feedback: Sequence[str] = ("position",),
        temperature_ids: Sequence[int] = (),
    ) -> None:
        self.name = name
        self.bus = bus
        self.ids = tuple(int(i) for i in ids)
        n = len(self.ids)
        # Servos whose temperature is read every TEMPERATURE_INTERVAL (positions into ids),
        # unless their feedback span carries it anyway.
        self.temperature_ids = tuple(int(i) for i in temperature_ids)
        self._hot = [self.ids.index(i) for i in self.temperature_ids if i in self.ids]
        self._next_temperature = 0.0
        self._temperature_index = 0
        # What each feedback read carries besides the position (drivers/feedback.py).
        self.feedback = tuple(feedback)
        self._position_only = set(self.feedback) <= {"position"}
        self.mailbox = GoalMailbox(n)
        self.feedback_period = 1.0 / feedback_hz if feedback_hz > 0 else math.inf
        # The loop's tick period: goals arrive this long after the previous ones, which is
        # the budget of the reads between them (None: no budget, read whenever due).
        self.period = math.inf if period is None else float(period)
        # SCHED_FIFO priority of the worker thread where permitted (see clock.py): a goal
        # write waits for a woken worker to get a CPU, on a loaded machine for milliseconds.
        self.realtime_priority = realtime_priority
        self.read_cost = ReadCost(n)      # present-position sync reads, by servo count
        self.check_cost = ReadCost(1)     # one servo's status check
        self.error_check_interval = error_check_interval
        self.clock = clock
        self.counters = BusCounters()
        self.health = [ServoHealth() for _ in self.ids]
        self.present = np.zeros(n, dtype=np.int64)
        self.present_at = np.full(n, math.nan)
        # Present velocity and load in register units, NaN where not read (or not reported).
        self.velocity = np.full(n, math.nan)
        self.load = np.full(n, math.nan)
        self._index = {servo_id: k for k, servo_id in enumerate(self.ids)}
        self.last_goals = np.zeros(n, dtype=np.int64)
        self.last_write_at = math.nan
        self.write_time = LatencyStats()     # duration of one sync write
        self.read_time = LatencyStats()      # duration of one present-position sync read
        self.e2e = LatencyStats()            # input received -> its goals written
        # Optional (input stamp, written at) pairs for benches and recorders: a deque with
        # a maxlen, set by whoever wants them.
        self.trace: deque[tuple[float, float]] | None = None
        self.up = True
        self._goals = np.zeros(n, dtype=np.int64)
        self._active = np.zeros(n, dtype=bool)
        self._goal_map: dict[int, int] = {}
        self._next_feedback = 0.0
        self._feedback_todo: list[int] = []   # positions (into ids) of this round still unread
        self._next_check = 0.0
        self._check_index = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._retry_at = 0.0
        self._backoff = PORT_RETRY_MIN
        self._rlog = RateLimitedLog(log, clock, interval=5.0)
        self._jobs: deque[tuple[Callable[[Any], Any], concurrent.futures.Future[Any]]] = deque()

    # -- lifecycle --------------------------------------------------------------------
    def prime(self, now: float) -> None:
        """Schedule the first feedback read now and spread the status checks from here."""
        self._next_feedback = now
        self._next_check = now + self.error_check_interval / max(1, len(self.ids))

    def start(self) -> None:
        self.prime(self.clock())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"servoflow-bus-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self.mailbox.close()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("bus %s: worker still busy after %.1f s (a slow transaction)", self.name, timeout)
            self._thread = None
        for _fn, fut in self._jobs:
            fut.cancel()
        self._jobs.clear()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def call(self, fn: Callable[[Any], Any]) -> concurrent.futures.Future[Any]:
        """Run ``fn(bus)`` on this worker's thread, between two rounds, so bus I/O that is not
        a goal write (torque, a reboot, a register) never blocks the loop or another bus."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if self._stop.is_set():
            fut.set_exception(RuntimeError(f"bus {self.name}: worker stopped"))
            return fut
        self._jobs.append((fn, fut))
        self.mailbox.wake()
        return fut

    def forget_fault(self, pos: int) -> None:
        """A fault cleared from outside (a reboot, a re-arm): the next check starts afresh."""
        h = self.health[pos]
        h.hardware_error, h.pending_error, h.faults = 0, 0, ()

    def enable_trace(self, maxlen: int) -> None:
        """Keep the last ``maxlen`` (input stamp, written at) pairs (benches, recorders)."""
        self.trace = deque(maxlen=maxlen)

    def take_trace(self) -> list[tuple[float, float]]:
        """The traced pairs so far, oldest first; the trace starts over."""
        if self.trace is None:
            return []
        out = list(self.trace)
        self.trace.clear()
        return out

    def _run_jobs(self) -> None:
        while self._jobs:
            fn, fut = self._jobs.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(self.bus))
            except Exception as exc:  # handed to the caller through the future
                fut.set_exception(exc)

    # -- one round of work ----------------------------------------------------------------
    def _run(self) -> None:
        if self.realtime_priority is not None:
            set_thread_realtime(self.realtime_priority)
        while not self._stop.is_set():
            got = self.mailbox.take(self._goals, self._active, IDLE_READ_AFTER)
            if self._stop.is_set():
                break
            if self._jobs:
                got = self._jobs_first(got)
            self._round(got)

    def service(self) -> None:
        """One round without waiting (the loop's synchronous mode for simulated time)."""
        got = self.mailbox.take(self._goals, self._active, 0.0)
        if self._jobs:
            got = self._jobs_first(got)
        self._round(got)

    def _jobs_first(self, got: tuple[float, float] | None) -> tuple[float, float] | None:
        """Run the queued jobs; goals the loop posted meanwhile supersede ``got``: after a
        long job (a reboot probe) the old goals would make the servos jump by its duration."""
        self._run_jobs()
        newer = self.mailbox.take(self._goals, self._active, 0.0)
        return newer if newer is not None else got

    def _round(self, got: tuple[float, float] | None) -> None:
        # Reads and status checks go right after a write, when the most time is left before
        # the loop posts the next goals, and only as much as fits before the goals that
        # matter (see the module docstring). Without writes (a stalled loop) they still run
        # every IDLE_READ_AFTER, with no budget.
        now = self.clock()
        if now < self._retry_at:
            return
        if got is not None:
            self._write(got[0])
            now = self.clock()
            budget = self._budget_end(got[1], self.mailbox.quiet_until) - READ_MARGIN - now
        elif now - self.last_write_at < IDLE_READ_AFTER:
            return
        else:
            budget = math.inf               # no goals coming: nothing to hold up
        if now >= self._next_feedback:
            self._feedback_round(now, budget)
        elif now >= self._next_check and self.ids:
            step = self.error_check_interval / len(self.ids)
            overdue = now >= self._next_check + 0.5 * step
            if overdue or self.check_cost.predict(1) <= budget or not self.check_cost.known:
                self._next_check = max(self._next_check + step, now)
                t0 = self.clock()
                self._check_one()
                self.check_cost.record(1, self.clock() - t0)
        elif self._hot and now >= self._next_temperature:
            step = TEMPERATURE_INTERVAL / len(self._hot)
            overdue = now >= self._next_temperature + 0.5 * step
            if overdue or self.check_cost.predict(1) <= budget or not self.check_cost.known:
                self._next_temperature = max(self._next_temperature + step, now)
                self._read_temperature()

    def _budget_end(self, posted_at: float, quiet_until: float) -> float:
        """When the next goals that should not wait for a read are posted: the next tick's,
        or, with a predicted input, those of the first tick after it arrives."""
        end = posted_at + self.period
        if quiet_until > end and math.isfinite(self.period):
            end = posted_at + self.period * math.ceil((quiet_until - posted_at) / self.period)
        return end

    def _feedback_round(self, now: float, budget: float) -> None:
        """Read what fits of the due feedback round; schedule the next once all was read."""
        todo = self._feedback_todo
        if not todo:
            todo.extend(range(len(self.ids)))
        if not self.read_cost.known:
            size = len(todo)            # the very first read: whole, and it calibrates
        else:
            size = self.read_cost.largest_fitting(len(todo), budget)
            if size == 0 and now >= self._next_feedback + 0.5 * self.feedback_period:
                size = len(todo)        # overdue: the rest at once (see the module docstring)
        if size == 0:
            return
        chunk = todo[:size]
        del todo[:size]
        t0 = self.clock()
        self.read_feedback([self.ids[k] for k in chunk])
        self.read_cost.record(size, self.clock() - t0)
        if not todo:
            self._next_feedback = max(self._next_feedback + self.feedback_period, now)

    def _write(self, stamp: float) -> None:
        goal_map = self._goal_map
        goal_map.clear()
        # Python lists: indexing the arrays element by element makes a numpy scalar each time.
        for servo_id, goal, active in zip(self.ids, self._goals.tolist(), self._active.tolist()):
            if active:
                goal_map[servo_id] = goal
        if not goal_map:
            return
        t0 = self.clock()
        try:
            self.bus.write_positions(goal_map)  # type: ignore[attr-defined]
        except BusError as exc:
            self._failed("write", exc)
            self.counters.write_errors += 1
            return
        t1 = self.clock()
        self._ok()
        self.counters.writes += 1
        self.write_time.record(t1 - t0)
        np.copyto(self.last_goals, self._goals, where=self._active)
        self.last_write_at = t1
        if stamp == stamp:
            self.e2e.record(t1 - stamp)
            if self.trace is not None:
                self.trace.append((stamp, t1))

    def read_feedback(self, ids: Sequence[int] | None = None) -> bool:
        """One feedback sync read of ``ids`` (default: all of this bus's servos): present
        positions, and the velocity and load the worker's ``feedback`` asks for; True when
        every one answered."""
        ids = self.ids if ids is None else tuple(ids)
        t0 = self.clock()
        try:
            if self._position_only:
                result = self.bus.read_positions(ids)  # type: ignore[attr-defined]
            else:
                result = self.bus.read_feedback(ids, self.feedback)  # type: ignore[attr-defined]
        except BusError as exc:
            self._failed("read", exc)
            self.counters.read_errors += 1
            return False
        self._ok()
        self.counters.reads += 1
        now = self.clock()
        self.read_time.record(now - t0)
        positions = result.positions
        for k, servo_id in enumerate(self.ids):
            value = positions.get(servo_id)
            if value is not None:
                self.present[k] = value
                self.present_at[k] = now
        values = getattr(result, "values", None)
        if values:
            self._take_values(values, now)
        if result.missing:
            self.counters.missing_replies += len(result.missing)
            self._rlog.log(logging.WARNING, "missing", "bus %s: no position from servo(s) %s",
                           self.name, ", ".join(map(str, sorted(result.missing))))
            return False
        return True

    def _take_values(self, values: Any, now: float) -> None:
        """Velocity, load and (where the span reached them) temperature and voltage."""
        index = self._index
        for servo_id, regs in values.items():
            k = index.get(servo_id)
            if k is None:
                continue
            self.velocity[k] = regs.get("present_velocity", math.nan)
            load = regs.get("present_load")
            self.load[k] = regs.get("present_current", math.nan) if load is None else load
            temperature = regs.get("present_temperature")
            voltage = regs.get("present_input_voltage")
            if temperature is not None and voltage is not None:
                h = self.health[k]
                h.temperature = float(temperature)
                h.voltage = float(voltage) * VOLTS_PER_UNIT
                h.fed_at = now

    def _check_one(self) -> None:
        k = self._check_index % len(self.ids)
        self._check_index += 1
        servo_id = self.ids[k]
        health = self.health[k]
        self.counters.error_checks += 1
        try:
            status = self.bus.read_hardware_error(servo_id)  # type: ignore[attr-defined]
            bits = int(status.bits)
            words = tuple(status.words)
            # A fault counts once two checks in a row agree: a reply that arrives late on a
            # busy bus can be taken for the next request's, and one such read must not mark
            # a joint faulted. Clearing takes one clean read.
            if bits and bits != health.hardware_error:
                if bits == health.pending_error:
                    log.error("bus %s: servo %d hardware error 0x%02X: %s", self.name, servo_id,
                              bits, ", ".join(words) or "unknown")
                    health.hardware_error = bits
                    health.faults = words
                else:
                    log.debug("bus %s: servo %d reports 0x%02X, confirming", self.name, servo_id, bits)
                health.pending_error = bits
            elif not bits:
                if health.hardware_error:
                    log.info("bus %s: servo %d hardware error cleared", self.name, servo_id)
                health.hardware_error = health.pending_error = 0
                health.faults = ()
            # Feedback reads that carry temperature and voltage keep them fresher than this
            # rotation would; two reads fewer per check.
            if not self.clock() - health.fed_at < self.error_check_interval:
                self._monitor_health(servo_id, health)
            health.checked_at = self.clock()
            self._ok()
        except BusError as exc:
            self.counters.read_errors += 1
            self._failed(f"status of servo {servo_id}", exc)

    def _read_temperature(self) -> None:
        """The next protected servo's temperature, unless a feedback read brought it lately."""
        k = self._hot[self._temperature_index % len(self._hot)]
        self._temperature_index += 1
        health = self.health[k]
        now = self.clock()
        if now - health.fed_at < TEMPERATURE_INTERVAL:
            return
        try:
            health.temperature = float(self._monitor_read(self.ids[k], "present_temperature"))
            self._ok()
        except UnknownRegister:
            self._hot.remove(k)     # a model without a temperature sensor: nothing to watch
        except BusError as exc:
            self.counters.read_errors += 1
            self._failed(f"temperature of servo {self.ids[k]}", exc)

    def _monitor_health(self, servo_id: int, health: ServoHealth) -> None:
        try:
            health.temperature = float(self._monitor_read(servo_id, "present_temperature"))
        except UnknownRegister:
            pass  # a model without a temperature sensor
        try:
            health.voltage = float(self._monitor_read(servo_id, "present_input_voltage")) * VOLTS_PER_UNIT
        except UnknownRegister:
            pass

    def _monitor_read(self, servo_id: int, name: str) -> int:
        """A monitoring register, read even while the servo flags a hardware error: the
        fault is tracked above, and a faulted servo is exactly the one whose temperature
        and voltage must keep updating (Protocol 2.0 still returns the data with Alert)."""
        try:
            return int(self.bus.read_register(servo_id, name))  # type: ignore[attr-defined]
        except ServoHardwareError as exc:
            if exc.value is None:
                raise
            return int(exc.value)

    def _ok(self) -> None:
        if not self.up:
            log.info("bus %s: port is back", self.name)
        self.up = True
        self._backoff = PORT_RETRY_MIN

    def _failed(self, what: str, exc: BusError) -> None:
        self.counters.last_error = f"{what}: {exc}"
        if isinstance(exc, PortGone):
            self.counters.port_gone += 1
            if self.up:
                log.error("bus %s: %s", self.name, exc)
            self.up = False
            self._retry_at = self.clock() + self._backoff
            self._backoff = min(self._backoff * 2.0, PORT_RETRY_MAX)
            return
        self._rlog.log(logging.WARNING, type(exc).__name__, "bus %s: %s failed: %s", self.name, what, exc)
