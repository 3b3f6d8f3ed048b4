"""A bus worker in a process of its own, so bus I/O never holds the control loop's GIL.

A :class:`~.thread.BusWorker` thread in the daemon's process runs its drivers' Python
(packet framing, reply parsing, bookkeeping) under the same interpreter lock as the control
loop: a loop thread waking for its deadline waits until the worker reaches a blocking system
call or the switch interval expires. At 500-1000 Hz with two buses that wait dominated the
loop's tick lateness (bench/loop.py). :class:`ProcessBusWorker` has the same surface as the
thread worker for the loop, the safety supervisor, status and tuning, and runs the unchanged
``BusWorker`` in a child that opens its own connection to the port, forked on request by the
daemon's single-threaded fork server (daemon/workers/forkserver.py), never by the daemon itself.

Three socketpairs per bus, so the kernel orders everything (no shared memory whose stores a
weakly ordered CPU, e.g. a Raspberry Pi's, could show out of order):

* goals, loop -> child: one fixed-size datagram per tick (SOCK_SEQPACKET), sent without
  blocking (a full socket means a stuck child: the snapshot is dropped and counted, the
  loop never waits). The child drains what is queued and writes the newest, as the thread
  worker's single-slot mailbox does;
* reports, child -> loop: one fixed-size record (present positions, health, counters)
  after each read or status check, when the port goes or returns, and ten times a second
  otherwise. The *loop thread* takes the newest after posting its goals (one non-blocking
  ``recv`` per tick): a receiving thread would hold the interpreter lock at moments the
  loop cannot choose, which is the very cost this module removes;
* control, both ways: pickled tuples, rare. Daemon -> child: bus calls of jobs, stats and
  trace requests, fault resets, stop. Child -> daemon: replies, start-up success or
  failure, and texts (last error, fault names) when they change.

Jobs (``call(fn)``: torque, reboot, a register) keep their form: ``fn`` runs on a job thread
in the daemon with a :class:`RemoteBus` whose methods run on the child's bus between two
rounds, exactly where the thread worker runs its jobs.

The child ignores SIGINT, SIGTERM and SIGHUP: a terminal's Ctrl-C and systemd's stop reach
every process of the service, and the stop policy (a park) still needs the bus. It stops
when told, and when the daemon's end of the control channel closes (the daemon died).
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import copy
import dataclasses
import gc
import importlib
import logging
import math
import pickle
import select
import signal
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from types import MappingProxyType
from typing import Any

import numpy as np

from .thread import BusCounters, BusWorker, ServoHealth
from .forkserver import ForkServer, WorkerProcess, close_inherited
from ..base.latency import LatencyStats

log = logging.getLogger(__name__)

READY_TIMEOUT = 20.0        # seconds for a child to import, open its port and answer
CALL_TIMEOUT = 10.0         # seconds a bus call of a job may take (a reboot probe is long)
STATS_MAX_AGE = 0.05        # seconds a fetched stats snapshot is reused (status asks thrice)
STATE_INTERVAL = 0.1        # seconds between two counter updates from the child
#: Bus methods a job may call (everything jobs use; an attribute outside the list is an error,
#: not a silent proxy of a property).
BUS_METHODS = frozenset({
    "read_positions", "read_feedback", "write_positions", "set_torque", "read_register", "write_register",
    "read_hardware_error", "reboot", "ping",
})


@dataclass(frozen=True)
class BusSpec:
    """How a child opens its own connection to a bus (what ``open_bus`` takes)."""

    protocol: str
    port: str
    baudrate: int
    models: Mapping[int, str] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)


def goal_dtype(n: int) -> np.dtype:
    """One goal datagram: input stamp, posted at, quiet until (see GoalMailbox.post)."""
    return np.dtype([("head", "<f8", (3,)), ("goals", "<i8", (n,)), ("active", "u1", (n,))])


class Record:
    """One preallocated fixed-size datagram of ``dtype``: ``raw`` is what is sent and
    received in place, and every field is an attribute of the same name, a view on the
    datagram (no allocation per use; subclasses declare them for the type checker)."""

    def __init__(self, dtype: np.dtype) -> None:
        self.array = np.zeros(1, dtype=dtype)
        self.raw = self.array.view(np.uint8)
        for name in dtype.names or ():
            setattr(self, name, self.field(name))

    def field(self, name: str) -> np.ndarray:
        return self.array[name][0]


class GoalRecord(Record):
    """A goal datagram with views on its fields."""

    head: np.ndarray
    goals: np.ndarray
    active: np.ndarray

    def __init__(self, n: int) -> None:
        super().__init__(goal_dtype(n))


COUNTERS = ("writes", "write_errors", "reads", "read_errors", "missing_replies", "error_checks", "port_gone")


def report_dtype(n: int) -> np.dtype:
    """One report, child -> daemon: everything numeric the daemon shows or acts on."""
    return np.dtype([
        ("present", "<i8", (n,)), ("present_at", "<f8", (n,)),
        ("velocity", "<f8", (n,)), ("load", "<f8", (n,)),
        ("temperature", "<f8", (n,)), ("voltage", "<f8", (n,)), ("checked_at", "<f8", (n,)),
        ("hardware_error", "<i8", (n,)), ("pending_error", "<i8", (n,)),
        ("counters", "<i8", (len(COUNTERS),)),
        ("scalars", "<f8", (3,)),        # up, superseded, last_write_at
    ])


class ReportRecord(Record):
    """A report with views on its fields."""

    present: np.ndarray
    present_at: np.ndarray
    velocity: np.ndarray
    load: np.ndarray
    temperature: np.ndarray
    voltage: np.ndarray
    checked_at: np.ndarray
    hardware_error: np.ndarray
    pending_error: np.ndarray
    counters: np.ndarray
    scalars: np.ndarray

    def __init__(self, n: int) -> None:
        super().__init__(report_dtype(n))


# -- errors across the process boundary ------------------------------------------------------
def _pack_error(exc: BaseException) -> tuple[str, str, str, dict[str, Any]]:
    attrs = {k: v for k, v in vars(exc).items() if _picklable(v)}
    return type(exc).__module__, type(exc).__qualname__, str(exc), attrs


def _picklable(value: Any) -> bool:
    return isinstance(value, (int, float, str, bytes, tuple, list, type(None), frozenset))


def portable(value: Any) -> Any:
    """``value`` in a form pickle takes: read-only mappings inside results (PositionRead's
    ``positions``) become dicts; the type of a dataclass result is kept."""
    if isinstance(value, MappingProxyType):
        return {k: portable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = copy.copy(value)
        for f in dataclasses.fields(value):
            object.__setattr__(out, f.name, portable(getattr(value, f.name)))
        return out
    if isinstance(value, (list, tuple)):
        return type(value)(portable(v) for v in value)
    return value


def unpack_error(packed: tuple[str, str, str, dict[str, Any]]) -> BaseException:
    """Rebuild an exception raised in the child with its type and attributes (BusError
    subclasses take keyword-specific constructors, so plain pickling would fail)."""
    module, qualname, message, attrs = packed
    cls: Any = None
    with contextlib.suppress(Exception):
        cls = importlib.import_module(module)
        for part in qualname.split("."):
            cls = getattr(cls, part)
    if not (isinstance(cls, type) and issubclass(cls, BaseException)):
        from servoflow.drivers.errors import BusError
        return BusError(f"{qualname}: {message}")
    exc = cls.__new__(cls)
    BaseException.__init__(exc, message)
    with contextlib.suppress(Exception):
        exc.__dict__.update(attrs)
    return exc


# -- the daemon's side ---------------------------------------------------------------------
class GoalPoster:
    """The loop's end of the goal channel: same ``post`` as GoalMailbox, never blocks."""

    def __init__(self, sock: socket.socket, n: int) -> None:
        self._sock = sock
        self._rec = GoalRecord(n)
        self.superseded = 0      # reported by the child
        self.dropped = 0         # socket full or gone: the child is not taking goals
        self.closed = False

    def post(self, goals: np.ndarray, active: np.ndarray, stamp: float, posted_at: float,
             quiet_until: float = math.nan) -> None:
        rec = self._rec
        head = rec.head
        head[0] = stamp
        head[1] = posted_at
        head[2] = quiet_until
        np.copyto(rec.goals, goals)
        np.copyto(rec.active, active)
        try:
            self._sock.send(rec.raw)
        except OSError:     # BlockingIOError included: never wait for the child
            self.dropped += 1

    def close(self) -> None:
        self.closed = True


class RemoteBus:
    """What a job's ``fn(bus)`` gets in the daemon: each call runs on the child's bus."""

    def __init__(self, worker: ProcessBusWorker) -> None:
        self._worker = worker

    def __getattr__(self, name: str) -> Callable[..., Any]:
        if name not in BUS_METHODS:
            raise AttributeError(f"{name!r} is not available to bus jobs (only {', '.join(sorted(BUS_METHODS))})")
        worker = self._worker

        def call(*args: Any, **kwargs: Any) -> Any:
            return worker.request("bus", name, args, kwargs).result(CALL_TIMEOUT)
        return call


class ChildHandle:
    """The daemon's hold on a worker process, whatever its work (a follower bus's, a leader
    bus's): the child by pid, its control channel, the fork server that forked it (its own
    when none was given) and the receiver thread that waits on the channel. ``what`` names
    it in messages ("bus arm")."""

    what: str
    proc: WorkerProcess | None
    forkserver: ForkServer | None
    _own_server: bool
    _ctl: Connection | None
    _send_lock: threading.Lock
    _ready: concurrent.futures.Future[None]
    _receiver: threading.Thread | None
    _stopped: bool

    def stop(self, timeout: float = 1.0) -> None:
        raise NotImplementedError

    def _fork(self, setup: Mapping[str, Any], datagrams: int, log_level: int,
              thread_name: str) -> list[socket.socket]:
        """Fork the child with a control channel and ``datagrams`` SEQPACKET channels (their
        child ends go along, in that order), start the receiver thread ``thread_name`` on the
        control channel; returns this side's ends of the datagram channels."""
        ctl_parent, ctl_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(datagrams)]
        ours = [ctl_parent, *(p for p, _c in pairs)]
        theirs = [ctl_child, *(c for _p, c in pairs)]
        if self.forkserver is None:
            self.forkserver = worker_fork_server(log_level=log_level)
        try:
            self.proc = self.forkserver.fork_worker(setup, [end.fileno() for end in theirs])
        except BaseException:
            for end in ours:
                end.close()
            self._close_own_server()
            raise
        finally:
            for end in theirs:
                end.close()
        self._ctl = Connection(ctl_parent.detach())
        self._receiver = threading.Thread(target=self._receive, name=thread_name, daemon=True)
        self._receiver.start()
        for end in ours[1:]:
            end.setblocking(False)
        return ours[1:]

    def wait_ready(self, timeout: float = READY_TIMEOUT, on_fail: Callable[[], None] | None = None) -> None:
        """Block until the child has opened its port; raises when it cannot, after
        ``on_fail`` (default: :meth:`stop`)."""
        give_up = self.stop if on_fail is None else on_fail
        try:
            self._ready.result(timeout)
        except concurrent.futures.TimeoutError:
            give_up()
            raise RuntimeError(f"{self.what}: worker process did not start within {timeout:g} s") from None
        except BaseException:
            give_up()
            raise

    def _close_own_server(self) -> None:
        if self._own_server and self.forkserver is not None:
            self.forkserver.close()

    @property
    def alive(self) -> bool:
        return (self.proc is not None and self.proc.poll() is None and self._receiver is not None
                and self._receiver.is_alive())

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def _send(self, msg: tuple[Any, ...]) -> None:
        assert self._ctl is not None
        with self._send_lock:
            self._ctl.send(msg)

    def _receive(self) -> None:
        """The receiver thread: every control message to :meth:`_apply` until the channel
        ends, then :meth:`_ended` (the child's exit code when it ended unasked)."""
        ctl = self._ctl
        assert ctl is not None
        try:
            while True:
                try:
                    msg = ctl.recv()
                except (EOFError, OSError, TypeError):   # TypeError: closed by stop()
                    break
                try:
                    self._apply(msg)
                except Exception:   # a malformed message must not end the channel
                    log.exception("%s: bad message from the worker process", self.what)
        finally:
            unasked = not self._stopped
            code = self.proc.poll() if self.proc is not None else None
            if unasked:
                log.error("%s: worker process ended (exit code %s)", self.what, "?" if code is None else code)
            if not self._ready.done():
                self._ready.set_exception(RuntimeError(f"{self.what}: worker process ended"))
            self._ended(unasked, code)

    def _apply(self, msg: tuple[Any, ...]) -> None:
        raise NotImplementedError

    def _ended(self, unasked: bool, code: int | None) -> None:
        """The control channel ended (``unasked``: not by a stop)."""


class ProcessBusWorker(ChildHandle):
    """A bus worker in a child process; the attributes the daemon reads are kept current by
    a receiver thread from the child's messages (see the module docstring)."""

    def __init__(
        self,
        name: str,
        spec: BusSpec,
        ids: Sequence[int],
        *,
        feedback_hz: float,
        period: float | None = None,
        realtime_priority: int | None = None,
        log_level: int | None = None,
        forkserver: ForkServer | None = None,
        feedback: Sequence[str] = ("position",),
        temperature_ids: Sequence[int] = (),
    ) -> None:
        self.name = name
        self.what = f"bus {name}"
        self.spec = spec
        self.temperature_ids = tuple(int(i) for i in temperature_ids)
        self.ids = tuple(int(i) for i in ids)
        n = len(self.ids)
        self.feedback_hz = feedback_hz
        self.feedback = tuple(feedback)
        self.period = period
        self.realtime_priority = realtime_priority
        self.log_level = logging.getLogger("servoflow").getEffectiveLevel() if log_level is None else log_level
        self.counters = BusCounters()
        self.health = [ServoHealth() for _ in self.ids]
        self.present = np.zeros(n, dtype=np.int64)
        self.present_at = np.full(n, math.nan)
        self.velocity = np.full(n, math.nan)
        self.load = np.full(n, math.nan)
        self.last_goals = np.zeros(n, dtype=np.int64)
        self.last_write_at = math.nan
        self.up = True
        # None: the worker starts a fork server of its own and ends it with itself
        self.forkserver = forkserver
        self._own_server = forkserver is None
        self.proc: WorkerProcess | None = None
        self._ctl: Connection | None = None
        self.mailbox: GoalPoster | None = None  # type: ignore[assignment]
        self._send_lock = threading.Lock()
        self._pending: dict[int, concurrent.futures.Future[Any]] = {}
        self._next_id = 0
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._receiver: threading.Thread | None = None
        self._jobs: concurrent.futures.ThreadPoolExecutor | None = None
        self._bus = RemoteBus(self)
        self._stats: tuple[float, tuple[LatencyStats, LatencyStats, LatencyStats]] | None = None
        self._stopped = False
        self._reports: socket.socket | None = None
        self._report = ReportRecord(n)
        self.reports = 0

    # -- lifecycle --------------------------------------------------------------------
    def launch(self) -> None:
        """Have the fork server fork the child and hand it its set-up (returns once the
        child exists; see :meth:`wait_ready`).

        A fork, not a fresh interpreter per bus: the child shares the server's imported pages
        (numpy, the drivers, the SDKs) copy-on-write and starts in milliseconds. Not a fork
        of the daemon either, which runs threads (daemon/workers/forkserver.py). The child keeps only
        its three channel ends and the standard streams open, logs through a handler of its
        own, freezes the inherited heap (no collection touches the shared pages) and leaves
        with ``os._exit``."""
        setup = {
            "name": self.name, "protocol": self.spec.protocol, "port": self.spec.port,
            "baudrate": self.spec.baudrate, "models": dict(self.spec.models),
            "options": dict(self.spec.options), "ids": self.ids, "feedback_hz": self.feedback_hz,
            "feedback": self.feedback, "temperature_ids": self.temperature_ids,
            "period": self.period, "realtime_priority": self.realtime_priority,
            "log_level": self.log_level, "present": self.present.tolist(),
            "last_goals": self.last_goals.tolist(),
            "entry": f"{__name__}:child_main", "prepare": f"{__name__}:import_driver",
        }
        goal_parent, rep_parent = self._fork(setup, 2, self.log_level, f"servoflow-bus-{self.name}-rx")
        self._reports = rep_parent
        self.mailbox = GoalPoster(goal_parent, len(self.ids))
        self._jobs = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"servoflow-bus-{self.name}-job")

    def start(self) -> None:
        self.launch()
        self.wait_ready()

    def stop(self, timeout: float = 1.0) -> None:
        if self._stopped:
            return
        # the final figures, for status and benches after the stop
        with contextlib.suppress(Exception):
            if self._ctl is not None and self.alive:
                self._stats = (math.inf, self.request("stats").result(timeout))
        self._stopped = True
        with contextlib.suppress(OSError, ValueError):
            self._send(("stop",))
        if self.proc is not None:
            if self.proc.wait(timeout + 1.0) is None:
                log.warning("bus %s: worker process still busy after %.1f s; killing it", self.name, timeout + 1.0)
                self.proc.kill()
        if self._ctl is not None:
            with contextlib.suppress(OSError):
                self._ctl.close()
        if self._receiver is not None:
            self._receiver.join(1.0)
        if self._jobs is not None:
            self._jobs.shutdown(wait=False, cancel_futures=True)
        if self.mailbox is not None:
            self.mailbox.close()
            with contextlib.suppress(OSError):
                self.mailbox._sock.close()
        if self._reports is not None:
            self.poll()          # the child's last report (sent as it stopped)
            with contextlib.suppress(OSError):
                self._reports.close()
        self._fail_pending(RuntimeError(f"bus {self.name}: worker stopped"))
        self._close_own_server()

    # -- requests ------------------------------------------------------------------------
    def request(self, kind: str, *args: Any) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._send_lock:
            self._next_id += 1
            rid = self._next_id
            self._pending[rid] = fut
        if self._stopped or self._ctl is None:
            self._pending.pop(rid, None)
            fut.set_exception(RuntimeError(f"bus {self.name}: worker stopped"))
            return fut
        try:
            self._send(("req", rid, kind, args))
        except (OSError, ValueError) as exc:
            self._pending.pop(rid, None)
            fut.set_exception(RuntimeError(f"bus {self.name}: worker process gone ({exc})"))
        return fut

    def call(self, fn: Callable[[Any], Any]) -> concurrent.futures.Future[Any]:
        """Run ``fn(bus)`` on a job thread of the daemon; its bus calls run in the child
        between two rounds (never blocking the loop or another bus)."""
        if self._stopped or self._jobs is None:
            fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
            fut.set_exception(RuntimeError(f"bus {self.name}: worker stopped"))
            return fut
        return self._jobs.submit(fn, self._bus)

    def forget_fault(self, pos: int) -> None:
        """A cleared fault (after a reboot / re-arm): here and in the child's own record."""
        h = self.health[pos]
        h.hardware_error, h.pending_error, h.faults = 0, 0, ()
        self.request("forget", pos).result(CALL_TIMEOUT)

    def _latency(self) -> tuple[LatencyStats, LatencyStats, LatencyStats]:
        now = time.monotonic()
        if self._stats is None or (not self._stopped and now - self._stats[0] > STATS_MAX_AGE):
            try:
                stats = self.request("stats").result(CALL_TIMEOUT)
            except Exception:   # a gone child: the last known figures (or none)
                if self._stats is not None:
                    return self._stats[1]
                stats = (LatencyStats(), LatencyStats(), LatencyStats())
            self._stats = (now, stats)
        return self._stats[1]

    @property
    def write_time(self) -> LatencyStats:
        return self._latency()[0]

    @property
    def read_time(self) -> LatencyStats:
        return self._latency()[1]

    @property
    def e2e(self) -> LatencyStats:
        return self._latency()[2]

    def enable_trace(self, maxlen: int) -> None:
        self.request("trace", maxlen).result(CALL_TIMEOUT)

    def take_trace(self) -> list[tuple[float, float]]:
        return list(self.request("take_trace").result(CALL_TIMEOUT))

    # -- what the child reports ------------------------------------------------------------
    def _ended(self, unasked: bool, code: int | None) -> None:
        self._fail_pending(RuntimeError(f"bus {self.name}: worker process ended"))

    def poll(self) -> None:
        """Take the child's newest report (loop thread, every tick: one non-blocking recv
        when there is none)."""
        sock = self._reports
        if sock is None:
            return
        rec = self._report
        got = False
        while True:
            try:
                size = sock.recv_into(rec.raw)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if size == 0:       # the child's end closed
                break
            got = True
        if not got:
            return
        self.reports += 1
        np.copyto(self.present, rec.present)
        np.copyto(self.present_at, rec.present_at)
        np.copyto(self.velocity, rec.velocity)
        np.copyto(self.load, rec.load)
        for k, h in enumerate(self.health):
            h.temperature = float(rec.temperature[k])
            h.voltage = float(rec.voltage[k])
            h.checked_at = float(rec.checked_at[k])
            h.hardware_error = int(rec.hardware_error[k])
            h.pending_error = int(rec.pending_error[k])
        c = self.counters
        values = rec.counters
        for i, name in enumerate(COUNTERS):
            setattr(c, name, int(values[i]))
        up, superseded, last_write_at = rec.scalars
        self.up = bool(up)
        self.last_write_at = float(last_write_at)
        if self.mailbox is not None:
            self.mailbox.superseded = int(superseded)

    def _apply(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "text":
            _, last_error, faults = msg
            self.counters.last_error = last_error
            for h, words in zip(self.health, faults):
                h.faults = tuple(words)
        elif kind == "reply":
            _, rid, ok, payload = msg
            fut = self._pending.pop(rid, None)
            if fut is not None and not fut.done():
                if ok:
                    fut.set_result(payload)
                else:
                    fut.set_exception(unpack_error(payload))
        elif kind == "ready":
            if not self._ready.done():
                self._ready.set_result(None)
        elif kind == "failed":
            if not self._ready.done():
                self._ready.set_exception(unpack_error(msg[1]))

    def _fail_pending(self, exc: BaseException) -> None:
        with self._send_lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(exc)


# -- the child's side --------------------------------------------------------------------------
class _ChildMailbox:
    """The child's end of both channels, shaped like GoalMailbox for ``BusWorker._run``:
    ``take`` waits on the goal socket *and* the control channel (a job or a stop), and
    drains the goal socket to the newest snapshot."""

    def __init__(self, child: _Child, goals: socket.socket, n: int) -> None:
        self.child = child
        self.sock = goals
        self.rec = GoalRecord(n)
        self.quiet_until = math.nan
        self.superseded = 0
        self.closed = False

    def take(self, goals: np.ndarray, active: np.ndarray, timeout: float | None) -> tuple[float, float] | None:
        ctl = self.child.ctl
        try:
            ready, _, _ = select.select((self.sock, ctl), (), (), timeout)
        except InterruptedError:
            return None
        if ctl in ready:
            self.child.on_control()
        if self.sock not in ready:
            return None
        rec = self.rec
        count = 0
        stamp = math.nan
        while True:
            try:
                size = self.sock.recv_into(rec.raw, 0, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                size = 0
            if size == 0:          # the daemon's end closed
                self.child.quit()
                break
            count += 1
            if stamp != stamp:    # the oldest input not yet written is the one to time
                stamp = float(rec.head[0])
        if count == 0:
            return None
        self.superseded += count - 1
        np.copyto(goals, rec.goals)
        np.copyto(active, rec.active, casting="unsafe")
        self.quiet_until = float(rec.head[2])
        return stamp, float(rec.head[1])

    def wake(self) -> None:
        """Jobs are queued from this same thread; nothing to wake."""

    def close(self) -> None:
        self.closed = True


class _Child:
    """The child process: one BusWorker, run on the main thread, reporting to the daemon."""

    def __init__(self, ctl: Connection, goals: socket.socket, reports: socket.socket) -> None:
        self.ctl = ctl
        self.goals = goals
        self.worker: BusWorker | None = None
        self.bus: Any = None
        self.reports = reports
        self.record: ReportRecord | None = None   # type: ignore[assignment]
        self._key: tuple[Any, ...] = ()
        self._state_at = 0.0
        self._text: tuple[Any, ...] = ("", ())

    def send(self, msg: tuple[Any, ...]) -> None:
        try:
            self.ctl.send(msg)
        except (OSError, ValueError):
            self.quit()

    def setup(self, cfg: Mapping[str, Any]) -> None:
        from servoflow.drivers.bus import open_bus

        self.bus = open_bus(cfg["protocol"], cfg["port"], cfg["baudrate"], models=cfg["models"],
                            **cfg["options"])
        worker = _ReportingWorker(self, cfg["name"], self.bus, cfg["ids"], feedback_hz=cfg["feedback_hz"],
                                  period=cfg["period"], realtime_priority=cfg["realtime_priority"],
                                  feedback=cfg["feedback"], temperature_ids=cfg["temperature_ids"])
        worker.mailbox = _ChildMailbox(self, self.goals, len(worker.ids))  # type: ignore[assignment]
        worker.present[:] = cfg["present"]
        worker.present_at[:] = time.monotonic()
        worker.last_goals[:] = cfg["last_goals"]
        worker.prime(time.monotonic())
        self.record = ReportRecord(len(worker.ids))
        self.worker = worker

    def run(self) -> None:
        assert self.worker is not None
        gc.collect()
        gc.freeze()    # the set-up's objects are never garbage: keep collections short
        self.worker._run()

    def quit(self) -> None:
        if self.worker is not None:
            self.worker._stop.set()

    def on_control(self) -> None:
        """Handle every queued control message (called from the mailbox's wait)."""
        while self.ctl.poll(0):
            try:
                msg = self.ctl.recv()
            except (EOFError, OSError):
                self.quit()
                return
            if msg[0] == "stop":
                self.quit()
                return
            if msg[0] == "req":
                self._request(*msg[1:])

    def _request(self, rid: int, kind: str, args: tuple[Any, ...]) -> None:
        worker = self.worker
        assert worker is not None
        try:
            if kind == "bus":
                method, a, kw = args
                fut = worker.call(lambda bus: getattr(bus, method)(*a, **kw))
                fut.add_done_callback(lambda f: self._reply(rid, f))
                return
            if kind == "stats":
                result: Any = (worker.write_time, worker.read_time, worker.e2e)
            elif kind == "trace":
                worker.enable_trace(int(args[0]))
                result = None
            elif kind == "take_trace":
                result = worker.take_trace()
            elif kind == "forget":
                worker.forget_fault(int(args[0]))
                # Queued ahead of the reply: once the daemon has the reply, the newest report
                # it can take no longer carries the fault (an older one would fault the joint again).
                self.report(worker, force=True)
                result = None
            else:
                raise ValueError(f"unknown request {kind!r}")
        except Exception as exc:
            self.send(("reply", rid, False, _pack_error(exc)))
            return
        self.send(("reply", rid, True, portable(result)))

    def _reply(self, rid: int, fut: concurrent.futures.Future[Any]) -> None:
        if fut.cancelled():
            self.send(("reply", rid, False, _pack_error(RuntimeError("cancelled"))))
            return
        exc = fut.exception()
        if exc is not None:
            self.send(("reply", rid, False, _pack_error(exc)))
            return
        try:
            self.send(("reply", rid, True, portable(fut.result())))
        except (TypeError, AttributeError, pickle.PicklingError) as err:  # a result pickle refuses
            self.send(("reply", rid, False, _pack_error(TypeError(f"result not transferable: {err}"))))

    def report(self, worker: BusWorker, *, force: bool = False) -> None:
        """After each round: a report when something the daemon acts on changed (a read, a
        status check, the port gone or back), else ten times a second (counters)."""
        c = worker.counters
        now = time.monotonic()
        key = (c.reads, c.read_errors, c.missing_replies, c.error_checks, c.port_gone, worker.up)
        if not force and key == self._key and now - self._state_at < STATE_INTERVAL:
            return
        self._key, self._state_at = key, now
        rec = self.record
        np.copyto(rec.present, worker.present)
        np.copyto(rec.present_at, worker.present_at)
        np.copyto(rec.velocity, worker.velocity)
        np.copyto(rec.load, worker.load)
        for k, h in enumerate(worker.health):
            rec.temperature[k] = h.temperature
            rec.voltage[k] = h.voltage
            rec.checked_at[k] = h.checked_at
            rec.hardware_error[k] = h.hardware_error
            rec.pending_error[k] = h.pending_error
        for i, name in enumerate(COUNTERS):
            rec.counters[i] = getattr(c, name)
        assert isinstance(worker.mailbox, _ChildMailbox)
        rec.scalars[0] = 1.0 if worker.up else 0.0
        rec.scalars[1] = worker.mailbox.superseded
        rec.scalars[2] = worker.last_write_at
        try:
            self.reports.send(rec.raw)
        except (BlockingIOError, InterruptedError):
            pass        # the daemon is not reading (a stalled loop): a later report follows
        except OSError:
            self.quit()
        text = (c.last_error, tuple(h.faults for h in worker.health))
        if text != self._text:
            self._text = text
            self.send(("text", *text))

    def close(self) -> None:
        if self.worker is not None and self.record is not None:
            self.report(self.worker, force=True)
        if self.bus is not None:
            with contextlib.suppress(Exception):
                self.bus.close()


class _ReportingWorker(BusWorker):
    def __init__(self, child: _Child, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._child = child

    def _round(self, got: tuple[float, float] | None) -> None:
        super()._round(got)
        self._child.report(self)


def worker_fork_server(*, log_level: int | None = None) -> ForkServer:
    """A fork server for bus worker processes: it imports this module and the bus drivers
    before it reports ready, so every worker shares them."""
    return ForkServer(log_level=log_level, preload=(__name__, "servoflow.drivers.bus"))


def import_driver(cfg: Mapping[str, Any]) -> None:
    """In the fork server, before a worker's fork: its protocol's driver and SDK."""
    from servoflow.drivers.bus import bus_class

    bus_class(str(cfg["protocol"]))


def child_main(keep: Sequence[int], cfg: Mapping[str, Any]) -> int:
    """The child's life, from the fork server's fork (see ProcessBusWorker.launch); returns
    its exit code."""
    settle_child(keep, cfg["name"], cfg["log_level"])
    ctl_fd, goal_fd, rep_fd = keep
    ctl = Connection(ctl_fd)
    goals = socket.socket(fileno=goal_fd)
    reports = socket.socket(fileno=rep_fd)
    reports.setblocking(False)
    child = _Child(ctl, goals, reports)
    try:
        child.setup(cfg)
    except Exception as exc:
        child.send(("failed", _pack_error(exc)))
        return 1
    child.send(("ready",))
    try:
        child.run()
    finally:
        child.close()
    return 0


def settle_child(keep: Sequence[int], name: str, level: int) -> None:
    """A worker child's first steps: the stop signals ignored (see the module docstring),
    every inherited descriptor but ``keep`` closed, logging of its own."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    with contextlib.suppress(ValueError):
        signal.set_wakeup_fd(-1)
    close_inherited(keep)
    _own_logging(name, level)


def _own_logging(name: str, level: int) -> None:
    """A fresh handler on fd 2: the inherited ones may write to closed descriptors, and a
    stream's lock held by another thread at the fork would never be released here."""
    stream = open(2, "w", buffering=1, closefd=False)   # noqa: SIM115 (lives as long as the process)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter(f"%(levelname)s servoflow bus {name}: %(message)s"))
    for logger in [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values()
                                          if isinstance(lg, logging.Logger))]:
        logger.handlers.clear()
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(level)
