"""systemd's sd_notify protocol, spoken without libsystemd, and the loop's watchdog.

A ``Type=notify`` service tells systemd how it is doing by sending datagrams of
``KEY=value`` lines to the AF_UNIX socket named in ``$NOTIFY_SOCKET`` (a path, or an
abstract socket when it starts with ``@``)::

    READY=1                       start-up finished (buses up, follower initialised)
    WATCHDOG=1                    "still alive"; systemd kills the service when these stop
                                  for longer than WatchdogSec (``$WATCHDOG_USEC``)
    STATUS=...                    one line shown by ``systemctl status``
    RELOADING=1 + MONOTONIC_USEC  a reload started (systemd >= 253 wants the timestamp)
    STOPPING=1                    shutting down

Without ``$NOTIFY_SOCKET`` (a shell, a test) every call is a no-op. Sends are non-blocking
datagrams: a full socket buffer drops the message (counted) rather than stall a tick.

The watchdog is petted from the control loop, at half the interval, and only while the
loop is healthy -- ticks meet their deadlines and every bus worker is making progress (see
:class:`LoopHealth`). A wedged driver call or a starved loop thus stops the pets and lets
systemd restart the service, while an unplugged adapter, which the bus worker retries with
back-off, does not: the robot's other buses keep running.
"""
from __future__ import annotations

import errno
import logging
import math
import os
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

STATUS_EVERY = 5.0           # seconds between two STATUS= updates from the loop
# Of the deadlines in one watchdog half-interval: a loop that skips more deadlines than it
# meets is not keeping its rate, and a restart is the remedy. A loop that is merely late
# under load (measured in the CI soak on two busy cores: 22 % skipped in one 2.5 s window,
# the robot still smooth at ~390 of 500 Hz) is better left running than restarted.
MAX_OVERRUN_FRACTION = 0.5
WORKER_STALL = 5.0           # seconds without a finished bus transaction: a wedged worker


def monotonic_usec() -> int:
    """CLOCK_MONOTONIC in microseconds, the clock systemd compares MONOTONIC_USEC with."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


def _address(value: str) -> str | bytes:
    # An abstract socket is written with a leading '@' in the environment and a leading
    # NUL byte on the wire.
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


class Notifier:
    """Sends sd_notify messages; ``address`` None disables it (every call returns False)."""

    def __init__(self, address: str | None, *, watchdog_usec: int | None = None) -> None:
        self.address = address or None
        self.watchdog_interval: float | None = watchdog_usec / 1e6 if watchdog_usec else None
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None
        self._warned = False
        if self.address is not None:
            if not (self.address.startswith("/") or self.address.startswith("@")):
                log.warning("NOTIFY_SOCKET=%r is neither a path nor an abstract socket; "
                            "not notifying systemd", self.address)
                self.address = None
                return
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
            self._target = _address(self.address)

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None, pid: int | None = None) -> Notifier:
        """Read ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` (honouring ``WATCHDOG_PID``)."""
        env = os.environ if environ is None else environ
        usec: int | None = None
        raw = env.get("WATCHDOG_USEC", "")
        watchdog_pid = env.get("WATCHDOG_PID", "")
        mine = str(os.getpid() if pid is None else pid)
        if raw:
            try:
                usec = int(raw)
            except ValueError:
                log.warning("WATCHDOG_USEC=%r is not an integer; watchdog disabled", raw)
            else:
                if usec <= 0:
                    usec = None
            if watchdog_pid and watchdog_pid != mine:
                usec = None  # the watchdog is meant for another process (e.g. our parent)
        return cls(env.get("NOTIFY_SOCKET") or None, watchdog_usec=usec)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, **fields: Any) -> bool:
        """One datagram of ``KEY=value`` lines; True when it left. Never blocks, never raises."""
        if self._sock is None:
            return False
        lines = []
        for key, value in fields.items():
            text = str(value).replace("\n", " ")  # a value is one line by the protocol
            lines.append(f"{key}={text}")
        try:
            self._sock.sendto("\n".join(lines).encode(), self._target)
        except OSError as exc:
            self.dropped += 1
            if not self._warned or exc.errno not in (errno.EAGAIN, errno.ENOBUFS):
                log.warning("sd_notify to %s failed: %s", self.address, exc)
                self._warned = True
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send(READY=1, **({"STATUS": status} if status else {}))

    def reloading(self, status: str | None = None) -> bool:
        return self.send(RELOADING=1, MONOTONIC_USEC=monotonic_usec(),
                         **({"STATUS": status} if status else {}))

    def stopping(self, status: str | None = None) -> bool:
        return self.send(STOPPING=1, **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.send(STATUS=text)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class LoopHealth:
    """The watchdog's health predicate over one :class:`~.loop.ControlLoop`.

    Called once per pet: returns None when healthy, else the reason. Unhealthy means: more
    than ``max_overrun_fraction`` of the deadlines since the previous call were missed, or
    a bus worker thread died or has not finished (or failed) a transaction for ``stall``
    seconds. A bus whose port is gone is *not* unhealthy: its worker is alive and retrying
    (see the module docstring).
    """

    def __init__(self, loop: Any, *, max_overrun_fraction: float = MAX_OVERRUN_FRACTION,
                 stall: float = WORKER_STALL) -> None:
        self.loop = loop
        self.max_overrun_fraction = max_overrun_fraction
        self.stall = stall
        self._overruns = -1
        self._ticks = 0
        self._progress: dict[str, tuple[tuple[int, ...], float]] = {}

    def __call__(self, now: float) -> str | None:
        loop = self.loop
        sched = loop.scheduler
        overruns = sched.overruns if sched is not None else 0
        ticks = loop.ticks
        d_over, d_ticks = overruns - self._overruns, ticks - self._ticks
        first = self._overruns < 0      # the first call only takes the baseline
        self._overruns, self._ticks = overruns, ticks
        if not first and d_over > 0 and d_over > self.max_overrun_fraction * (d_over + d_ticks):
            return f"{d_over} of {d_over + d_ticks} deadlines missed"
        if loop.threaded:
            for name, worker in loop.workers.items():
                if not worker.alive:
                    return f"bus {name}: worker thread is not running"
                # Progress = any transaction finished or failed. A worker retrying a lost
                # port fails an attempt at least every PORT_RETRY_MAX (2 s) and so progresses;
                # one stuck inside a driver call does not.
                c = worker.counters
                sig = (c.writes, c.write_errors, c.reads, c.read_errors, c.error_checks, c.port_gone)
                seen = self._progress.get(name)
                if seen is None or seen[0] != sig:
                    self._progress[name] = (sig, now)
                elif now - seen[1] > self.stall:
                    return f"bus {name}: worker stuck for {now - seen[1]:.1f} s (no transaction finished)"
        return None


@dataclass
class WatchdogStats:
    pets: int = 0
    withheld: int = 0        # pet times at which the loop was unhealthy
    misses: int = 0          # gaps between pets longer than the interval: systemd would kill
    longest_gap: float = 0.0
    last_problem: str = ""


class Watchdog:
    """Pets the systemd watchdog from the loop thread (:meth:`on_tick`, a tick observer).

    ``interval`` defaults to the notifier's WatchdogSec; with neither (not under systemd)
    nothing is sent, but an explicit interval still keeps :attr:`stats` -- the soak bench
    counts the intervals in which systemd would have killed the service.
    Every :data:`STATUS_EVERY` seconds it also sends ``STATUS=`` from ``status_line``.
    """

    def __init__(self, notifier: Notifier, health: Callable[[float], str | None], *,
                 interval: float | None = None, status_line: Callable[[], str] | None = None,
                 status_every: float = STATUS_EVERY) -> None:
        self.notifier = notifier
        self.health = health
        self.interval = interval if interval is not None else notifier.watchdog_interval
        self.status_line = status_line
        self.status_every = status_every
        self.stats = WatchdogStats()
        self._next_pet = -math.inf
        self._last_pet = math.nan
        self._next_status = -math.inf

    def on_tick(self, now: float) -> None:
        """Cheap when nothing is due: two float comparisons."""
        if self.interval is not None and now >= self._next_pet:
            self._pet(now)
        if self.status_line is not None and now >= self._next_status and self.notifier.enabled:
            self._next_status = now + self.status_every
            try:
                self.notifier.status(self.status_line())
            except Exception:  # an observer must never raise into the loop
                log.exception("building the STATUS line failed")

    def _pet(self, now: float) -> None:
        assert self.interval is not None
        self._next_pet = now + self.interval / 2.0
        problem = self.health(now)
        stats = self.stats
        if problem is not None:
            stats.withheld += 1
            if problem != stats.last_problem:
                log.error("watchdog not petted: %s", problem)
            stats.last_problem = problem
            return
        if stats.last_problem:
            log.info("watchdog: healthy again")
            stats.last_problem = ""
        last = self._last_pet
        if last == last:
            gap = now - last
            stats.longest_gap = max(stats.longest_gap, gap)
            if gap > self.interval:
                stats.misses += 1
        self._last_pet = now
        stats.pets += 1
        self.notifier.watchdog()

    def finish(self, now: float) -> None:
        """Count a trailing gap (the run ended while pets were withheld)."""
        if self.interval is not None and self._last_pet == self._last_pet and now - self._last_pet > self.interval:
            self.stats.misses += 1
