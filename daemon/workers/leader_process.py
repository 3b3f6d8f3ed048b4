"""A leader bus's worker in a process of its own, so its reads never hold the loop's GIL.

The thread form (:class:`~.leader.LeaderWorker` on a thread of the daemon) runs the driver's
Python for every sync read under the interpreter lock the control loop needs, at the very
moment it is timed for: just before the loop's deadline. At 500 Hz the read and the tick
then slow each other down and a reading that misses its tick waits a whole period
(bench/README.md, "Leader-arm teleoperation"). :class:`LeaderProcessWorker` runs the same
``LeaderWorker`` in a child forked by the daemon's fork server (daemon/workers/forkserver.py),
which opens its own connection to the port and holds only a
:class:`~.leader.ReadOnlyBus` of it: the child cannot write a goal any more than the
thread can.

The child times its reads to the loop's deadlines from the schedule it is given once the
loop's scheduler exists (its start and period: deadline k is ``start + k * period`` on
CLOCK_MONOTONIC, which both processes share). Two socketpairs:

* reports, child -> loop (SOCK_SEQPACKET): one fixed-size record after every read cycle
  (the positions that answered, the read's time and duration, counters, port up, read rate).
  The *loop thread* drains them at the start of each tick, before it takes targets, with
  non-blocking ``recv`` calls (:meth:`LeaderProcessWorker.poll`): each reading goes through
  ``on_read`` into the inbox in the tick it arrived, and no daemon thread wakes for it.
  When the reading timed for a tick has not come yet, the tick may wait a little for it
  (``wait``; see :mod:`..loop.leaders` for how long): a read that ends a fraction of a
  millisecond late then costs that fraction, not the whole period until the next tick;
* control, both ways (pickled tuples, rare): daemon -> child the schedule and stop; child ->
  daemon ready or failed at start and the last error when it changes. A thread of the
  daemon waits on it, blocked in ``recv`` nearly always; it is also what sees the child end.

A child that ends unasked is logged and shown (the bus down, its exit code as the last
error); it sends no more readings, so its joints go stale and hold like any silent input.
A thread of the daemon then forks a new one after RESTART_FIRST seconds (doubling up to
RESTART_MAX while the new ones fail to start), given the same schedule; its first read of
each servo is followed by torque off, as for a servo back from an absence, since whatever
killed the child may have reset the servos too. Its joints then move from where they held,
along their dynamics, as when an unplugged leader comes back.
Like the follower's worker processes, the child ignores the stop signals sent to the whole
service and ends when told or when the daemon's end of the control channel closes.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import gc
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from ..base.clock import set_thread_timer_slack
from ..base.latency import LatencyStats
from .forkserver import ForkServer, WorkerProcess
from .leader import LeaderCounters, LeaderWorker, OnRead, ReadOnlyBus
from .process import BusSpec, ChildHandle, Record, _pack_error, settle_child, unpack_error

log = logging.getLogger(__name__)

TIMER_SLACK_NS = 1000      # the child's, as the loop thread's (RealClock)
# The time allowed for a read here: a higher percentile of the recent durations than the
# thread's (READ_QUANTILE). The thread's early start slowed its read down by the interpreter
# lock it then shared with the tick and the goal write; here only the CPU is shared, and
# fewer readings miss their tick (bench/README.md, "Leader-arm teleoperation").
PROCESS_READ_QUANTILE = 90.0
RESTART_FIRST = 1.0        # s from a child's unasked end to the first new one
RESTART_MAX = 30.0         # s between attempts at most, while new children fail to start
#: LeaderCounters fields a report carries (last_error travels as text on the control channel).
COUNTERS = ("reads", "read_errors", "missing_replies", "torque_offs", "port_gone")


def report_dtype(n: int) -> np.dtype:
    """One report: positions and which answered, then at, duration, up, rate."""
    return np.dtype([("positions", "<i8", (n,)), ("answered", "u1", (n,)),
                     ("counters", "<i8", (len(COUNTERS),)), ("scalars", "<f8", (4,))])


class LeaderReport(Record):
    """A report with views on its fields."""

    positions: np.ndarray
    answered: np.ndarray
    counters: np.ndarray
    scalars: np.ndarray

    def __init__(self, n: int) -> None:
        super().__init__(report_dtype(n))


# -- the daemon's side ---------------------------------------------------------------------
class LeaderProcessWorker(ChildHandle):
    """A leader bus read by a child process (see the module docstring). The attributes
    status shows (``counters``, ``up``, ``rate``, ``read_time``, ``present``/``present_at``)
    are those of :class:`~.leader.LeaderWorker`, kept current from the child's reports."""

    def __init__(self, name: str, spec: BusSpec, ids: Sequence[int], *, period: float, on_read: OnRead,
                 realtime_priority: int | None = None, forkserver: ForkServer | None = None,
                 log_level: int | None = None) -> None:
        self.name = name
        self.what = f"leader bus {name}"
        self.spec = spec
        self.ids = tuple(int(i) for i in ids)
        n = len(self.ids)
        self.period = float(period)
        self.on_read = on_read
        self.realtime_priority = realtime_priority
        self.log_level = logging.getLogger("servoflow").getEffectiveLevel() if log_level is None else log_level
        self.counters = LeaderCounters()
        self.read_time = LatencyStats()
        self.present = np.zeros(n, dtype=np.int64)
        self.present_at = np.full(n, math.nan)
        self.up = True
        self.rate = 0.0
        self.reports = 0
        self.late_taken = 0              # ticks that waited for their reading and got it
        self.late_missed = 0             # ticks that waited for it in vain
        self._expecting = False          # the last tick had a reading: this one should too
        # None: the worker starts a fork server of its own and ends it with itself
        self.forkserver = forkserver
        self._own_server = forkserver is None
        self.proc: WorkerProcess | None = None
        self._ctl: Connection | None = None
        self._reports: socket.socket | None = None
        self._report = LeaderReport(n)
        self._send_lock = threading.Lock()
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._receiver: threading.Thread | None = None
        self._stopped = False
        self._gone = False               # the child ended unasked
        self.restarts = 0                # new children that came up after one ended unasked
        self.restarted_at = math.nan     # when the newest of them was told to read (monotonic)
        self._schedule: tuple[float, float] | None = None
        self._carried = [0] * len(COUNTERS)    # the counts of the children before this one
        self._life = threading.Lock()          # a restart and a stop, one at a time
        self._stopping = threading.Event()
        self._restarter: threading.Thread | None = None

    # -- lifecycle --------------------------------------------------------------------
    def launch(self, *, torque_off_first: bool = False) -> None:
        """Have the fork server fork the child (returns once it exists; :meth:`wait_ready`).
        ``torque_off_first``: the child switches each servo's torque off after its first
        read of it (a restart)."""
        setup = {
            "name": self.name, "protocol": self.spec.protocol, "port": self.spec.port,
            "baudrate": self.spec.baudrate, "models": dict(self.spec.models),
            "options": dict(self.spec.options), "ids": self.ids, "period": self.period,
            "realtime_priority": self.realtime_priority, "log_level": self.log_level,
            "torque_off_first": torque_off_first,
            "entry": f"{__name__}:child_main", "prepare": "servoflow.daemon.workers.process:import_driver",
        }
        (self._reports,) = self._fork(setup, 1, self.log_level, f"servoflow-leader-{self.name}-rx")

    def begin(self, start: float, period: float) -> None:
        """Start reading, each read timed to end before a deadline ``start + k * period``."""
        self._schedule = (float(start), float(period))
        self._send(("schedule", float(start), float(period)))

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the child (it closes its port) and wait for it; killed when it does not end.
        No new child is started after this."""
        self._stopping.set()
        # a restart waiting for its new child to come up gives up now, not when its wait would run out
        with contextlib.suppress(concurrent.futures.InvalidStateError):
            self._ready.set_exception(RuntimeError(f"{self.what}: stopped"))
        with self._life:
            self._end_child(timeout)
        self._close_own_server()

    def _end_child(self, timeout: float) -> None:
        """Stop this child (when it still runs) and close what joins us to it."""
        if self._stopped:
            return
        self._stopped = True
        with contextlib.suppress(OSError, ValueError, AssertionError):
            self._send(("stop",))
        if self.proc is not None and self.proc.wait(timeout + 1.0) is None:
            log.warning("leader bus %s: worker process still busy after %.1f s; killing it",
                        self.name, timeout + 1.0)
            self.proc.kill()
        if self._ctl is not None:
            with contextlib.suppress(OSError):
                self._ctl.close()
        if self._receiver is not None:
            self._receiver.join(1.0)
        if self._reports is not None:
            with contextlib.suppress(OSError):
                self._reports.close()
            self._reports = None

    # -- what the child reports ----------------------------------------------------------
    def poll(self, wait: float = 0.0) -> None:
        """Every report queued since the last call, in order, each reading handed to
        ``on_read`` (the loop thread, at the start of a tick). When none has come and the
        previous call had one, wait up to ``wait`` seconds for it: after a call that waited
        in vain there is no more waiting until a reading comes (a child that stopped
        reading, a port gone), so a silent bus costs the loop one wait, not one a tick."""
        got = self._drain()
        if not got and wait > 0.0 and self._expecting and self._reports is not None:
            try:
                ready, _, _ = select.select((self._reports,), (), (), wait)
            except (InterruptedError, OSError, ValueError):
                ready = []
            got = bool(ready) and self._drain()
            if got:
                self.late_taken += 1
            else:
                self.late_missed += 1
        self._expecting = got

    def _drain(self) -> bool:
        """Take the queued reports; whether there was one."""
        sock = self._reports
        if sock is None:
            return False
        rec = self._report
        got = False
        while True:
            try:
                size = sock.recv_into(rec.raw)
            except (BlockingIOError, InterruptedError):
                return got
            except OSError:
                size = 0
            if size == 0:        # the child's end closed: nothing more will come from it
                if self._reports is sock:      # (a restart may have put a new one in)
                    self._reports = None
                with contextlib.suppress(OSError):
                    sock.close()
                return got
            self._take(rec)
            got = True

    def _take(self, rec: LeaderReport) -> None:
        self.reports += 1
        c = self.counters
        for i, name in enumerate(COUNTERS):
            setattr(c, name, self._carried[i] + int(rec.counters[i]))
        at, duration, up, rate = (float(v) for v in rec.scalars)
        # a report still queued when the child died must not show its bus up again
        self.up = up > 0.0 and not self._gone
        self.rate = rate
        if duration == duration:
            self.read_time.record(duration)
        positions: dict[int, int] = {}
        for k in np.flatnonzero(rec.answered):
            value = int(rec.positions[k])
            positions[self.ids[k]] = value
            self.present[k] = value
            self.present_at[k] = at
        self.on_read(positions, at)

    def _ended(self, unasked: bool, code: int | None) -> None:
        if not unasked:
            return
        # no more readings: the joints go stale and hold until a new child reads
        self._gone = True
        self.up = False
        self.counters.last_error = f"worker process ended (exit code {'?' if code is None else code})"
        restarting = self._restarter is not None and self._restarter.is_alive()
        if self._schedule is not None and not self._stopping.is_set() and not restarting:
            # (a new child that fails to start ends here too: the restarter tries again)
            self._restarter = threading.Thread(target=self._restart, daemon=True,
                                               name=f"servoflow-leader-{self.name}-restart")
            self._restarter.start()

    def _restart(self) -> None:
        """A new child in place of the one that ended, until one comes up or a stop."""
        delay = RESTART_FIRST
        while not self._stopping.wait(delay):
            with self._life:
                # the new child's future before the check: a stop from here on fails it (and
                # ends the wait for the child), one before it is seen here
                self._ready = concurrent.futures.Future()
                if self._stopping.is_set():
                    return
                try:
                    self._relaunch()
                except Exception as exc:
                    log.error("leader bus %s: new worker process failed: %s; next try in %.0f s",
                              self.name, exc, min(delay * 2.0, RESTART_MAX))
                    self.counters.last_error = f"worker process restart: {exc}"
                else:
                    log.info("leader bus %s: new worker process reading", self.name)
                    return
            delay = min(delay * 2.0, RESTART_MAX)

    def _relaunch(self) -> None:
        assert self._schedule is not None
        self._end_child(0.0)               # reap the one that ended, close its channels
        self._carried = [getattr(self.counters, name) for name in COUNTERS]
        self._stopped = False
        self.launch(torque_off_first=True)
        self.wait_ready(on_fail=lambda: self._end_child(1.0))    # (a stop ends the wait)
        self.restarted_at = time.monotonic()
        self.begin(*self._schedule)
        self._gone = False
        self.restarts += 1

    def _apply(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "text":
            self.counters.last_error = str(msg[1])
        elif kind == "ready":
            if not self._ready.done():
                self._ready.set_result(None)
        elif kind == "failed" and not self._ready.done():
            self._ready.set_exception(unpack_error(msg[1]))


# -- the child's side --------------------------------------------------------------------------
class _ChildLeaderWorker(LeaderWorker):
    """The unchanged read cycle, on the child's main thread: it waits on its control
    channel between reads and reports every cycle to the daemon."""

    def __init__(self, ctl: Connection, reports: socket.socket, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, on_read=self._report, read_quantile=PROCESS_READ_QUANTILE, **kwargs)
        self.ctl = ctl
        self.reports = reports
        self.record = LeaderReport(len(self.ids))
        self.start_at = math.nan       # the loop's schedule, once given
        self._text = ""

    def schedule_deadline(self) -> float:
        """The first of the loop's deadlines not yet passed."""
        # (less a hair: a clock reading exactly on a deadline must not round past it)
        k = max(0, math.ceil((self.clock() - self.start_at) / self.period - 1e-9))
        return self.start_at + k * self.period

    def wait_for_schedule(self) -> bool:
        """Block until the daemon sends the loop's schedule; False when told to stop first."""
        while self.start_at != self.start_at:
            if self._pause(math.inf):
                return False
        return True

    def _pause(self, seconds: float) -> bool:
        end = self.clock() + max(seconds, 0.0)      # math.inf: until a message comes
        while True:
            left = end - self.clock()
            timeout = None if left == math.inf else max(left, 0.0)
            try:
                ready, _, _ = select.select((self.ctl,), (), (), timeout)
            except InterruptedError:
                ready = []
            if ready and self._on_control():
                return True
            if self._stop.is_set():
                return True
            if not ready or timeout is None or timeout == 0.0:
                return False

    def _on_control(self) -> bool:
        """Handle the queued control messages; True on a stop (or the daemon gone)."""
        while True:
            try:
                if not self.ctl.poll(0):
                    return False
                msg = self.ctl.recv()
            except (EOFError, OSError):
                self._stop.set()
                return True
            if msg[0] == "stop":
                self._stop.set()
                return True
            if msg[0] == "schedule":
                self.start_at, self.period = float(msg[1]), float(msg[2])
                self.deadline = self.schedule_deadline

    def _report(self, positions: Mapping[int, int], at: float) -> None:
        rec = self.record
        for k, servo_id in enumerate(self.ids):
            value = positions.get(servo_id)
            rec.answered[k] = value is not None
            rec.positions[k] = 0 if value is None else value
        c = self.counters
        for i, name in enumerate(COUNTERS):
            rec.counters[i] = getattr(c, name)
        rec.scalars[:] = (at, self.last_read_s, 1.0 if self.up else 0.0, self.rate)
        try:
            self.reports.send(rec.raw)
        except (BlockingIOError, InterruptedError):
            pass        # the loop is not taking them (stalled): a later reading follows
        except OSError:
            self._stop.set()
        if c.last_error != self._text:
            self._text = c.last_error
            with contextlib.suppress(OSError, ValueError):
                self.ctl.send(("text", self._text))


def child_main(keep: Sequence[int], cfg: Mapping[str, Any]) -> int:
    """The child's life, from the fork server's fork (see LeaderProcessWorker.launch);
    returns its exit code."""
    settle_child(keep, f"{cfg['name']} (leader)", cfg["log_level"])
    ctl_fd, rep_fd = keep
    ctl = Connection(ctl_fd)
    reports = socket.socket(fileno=rep_fd)
    reports.setblocking(False)
    bus: Any = None
    try:
        from servoflow.drivers.bus import open_bus

        bus = open_bus(cfg["protocol"], cfg["port"], cfg["baudrate"], models=cfg["models"], **cfg["options"])
        worker = _ChildLeaderWorker(ctl, reports, cfg["name"], ReadOnlyBus(bus), cfg["ids"],
                                    period=cfg["period"], clock=time.monotonic,
                                    realtime_priority=cfg["realtime_priority"])
        if cfg["torque_off_first"]:
            worker.assume_away()
    except Exception as exc:
        with contextlib.suppress(OSError, ValueError):
            ctl.send(("failed", _pack_error(exc)))
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()
        return 1
    try:
        ctl.send(("ready",))
        gc.collect()
        gc.freeze()    # the set-up's objects are never garbage: keep collections short
        # a read is timed to a fraction of a millisecond: the default 50 us of slack on
        # every wake-up would be a good part of the margin
        set_thread_timer_slack(TIMER_SLACK_NS)
        if worker.wait_for_schedule():
            worker._run()
    finally:
        with contextlib.suppress(Exception):
            bus.close()
    return 0
