"""Clocks for the control loop: the real monotonic clock and a simulated one for tests.

The loop only ever asks two things of time: "what time is it" and "wake me at t". Both go
through a :class:`Clock`, so tests replace the wall clock with :class:`SimClock` and get
deterministic jitter and stalls without sleeping.

Measured on the development machine (2 cores, Linux, 1 kHz deadlines, 2000 ticks):

    plain time.sleep(deadline - now)            lateness p50 64 us, p99 80 us
    + timer slack 1 us (prctl PR_SET_TIMERSLACK) lateness p50 14 us, p99 35 us
    + two-stage (coarse sleep, then re-measure
      and sleep the short rest)                  lateness p50 12 us, p99 31 us

Linux rounds every sleep of a normal thread up by its timer slack (50 us by default), which
dominates the lateness; lowering it for the loop thread is the single biggest gain. The
second, short sleep corrects the error of the first without spinning, but it is a second
wake-up every tick, and a wake-up is not free: on a 2-core VM (2026-12-18, load average
about 1.8, 1 kHz deadlines, 3 x 2000 ticks each, SCHED_FIFO) the two stages took 27-34 us of
CPU per tick, one sleep 15-18 us, for the same lateness within the runs' spread (p50 20 us
against 14-25 us, p99 41-320 us against 48-57 us). A fleet of robots on one host pays that
per robot and per tick, so one sleep is the default (``margin=0``); the two stages remain
available as ``RealClock(margin=...)``.

On a loaded machine the loop thread also waits for a CPU after its timer fired. Where the
process may (root, CAP_SYS_NICE, or systemd's ``CPUSchedulingPolicy=fifo``), the loop thread
runs under SCHED_FIFO at a low real-time priority: it sleeps most of every period, so it
cannot starve the machine, and the kernel's real-time throttling bounds it anyway. Without
the privilege it silently stays a normal thread.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import os
import random
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

log = logging.getLogger(__name__)

_PR_SET_TIMERSLACK = 29


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds and an absolute-deadline sleep."""

    def monotonic(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


def _fifo(priority: int, native_id: int = 0) -> OSError | ValueError | None:
    """Put a thread under SCHED_FIFO at ``priority``: None when it took effect, else why not.
    Quiet, as the loop thread's hot path needs it (:meth:`RealClock.below_workers`)."""
    setter = getattr(os, "sched_setscheduler", None)
    policy = getattr(os, "SCHED_FIFO", None)
    if setter is None or policy is None:
        return OSError("no per-thread real-time scheduling here")
    # Threads and processes started from the loop thread later (inputs, an emulator) must
    # not inherit the real-time policy.
    policy |= getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        setter(native_id, policy, os.sched_param(priority))
    except (OSError, ValueError) as exc:   # EPERM without the privilege
        return exc
    return None


def set_thread_realtime(priority: int, native_id: int = 0) -> bool:
    """Put a thread (``native_id``; 0 = the calling one) under SCHED_FIFO at ``priority``
    (Linux: scheduling policy is per thread); returns whether it took effect."""
    refused = _fifo(priority, native_id)
    name = threading.current_thread().name
    if refused is not None:
        log.debug("thread %s stays a normal thread (SCHED_FIFO %d refused: %s)", name, priority, refused)
        return False
    log.debug("thread %s runs under SCHED_FIFO priority %d", name, priority)
    return True


def set_thread_normal(native_id: int) -> None:
    """Back to the normal policy for a thread raised by :func:`set_thread_realtime`."""
    try:
        os.sched_setscheduler(native_id, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, ValueError):  # gone already, or never raised
        pass


def service_priority(clock: object) -> int | None:
    """The real-time priority of the daemon's other threads (inputs, Zenoh's session, the
    state, the control socket): two below the loop's, under the bus workers' (None: the loop
    has none)."""
    own = getattr(clock, "realtime_priority", None)
    return None if own is None else max(1, own - 2)


@contextmanager
def realtime_inherited(priority: int | None) -> Iterator[bool]:
    """Run the block with the calling thread under SCHED_FIFO ``priority`` in a form threads
    inherit: every thread started inside it, a library's own included (Zenoh's Rust runtime
    starts its workers when the session opens, and they start theirs), gets the same policy.
    The calling thread's own policy is back afterwards. Yields whether it took effect (not
    without the privilege; a no-op for ``priority`` None)."""
    if priority is None or not hasattr(os, "sched_getscheduler"):
        yield False
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:   # EPERM without the privilege
        log.debug("threads started now stay normal (SCHED_FIFO %d refused: %s)", priority, exc)
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, policy, param)


def set_thread_timer_slack(ns: int) -> bool:
    """Set the calling thread's timer slack (Linux only); returns whether it took effect."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):  # no libc / no prctl: keep the default slack
        return False


class RealClock:
    """``time.monotonic`` with a precise, spin-free sleep to an absolute deadline.

    ``margin`` (0: one sleep, see the module docstring) is how early a first, coarse sleep
    wakes; the remainder is then re-measured and slept again, which absorbs the scheduler's
    rounding without burning CPU in a spin loop.
    ``timer_slack_ns`` (when not None) is applied to the thread that first sleeps, and
    ``realtime_priority`` (when not None and permitted) makes it a SCHED_FIFO thread.
    """

    def __init__(self, *, margin: float = 0.0, timer_slack_ns: int | None = 1000,
                 realtime_priority: int | None = 10) -> None:
        if not (margin >= 0.0 and math.isfinite(margin)):
            raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
        self.margin = margin
        self._slack_ns = timer_slack_ns
        self.realtime_priority = realtime_priority
        self._slack_threads: set[int] = set()
        self._raised: list[int] = []        # native ids of the threads made real-time

    def monotonic(self) -> float:
        return time.monotonic()

    def prepare_thread(self) -> None:
        """Lower the timer slack of the calling thread and raise its scheduling priority
        where permitted (once per thread)."""
        ident = threading.get_ident()
        if ident in self._slack_threads:
            return
        self._slack_threads.add(ident)
        if self._slack_ns is not None and not set_thread_timer_slack(self._slack_ns):
            log.debug("timer slack unchanged (not supported here)")
        if self.realtime_priority is not None and set_thread_realtime(self.realtime_priority):
            self._raised.append(threading.get_native_id())

    @contextmanager
    def below_workers(self) -> Iterator[None]:
        """Run the block two real-time priorities below the thread's own, under the bus
        workers' (one below the loop's): work the loop thread does after handing its goals
        over (the joint state for subscribers) then never keeps a bus worker from the CPU
        it needs to write them. Back at the thread's priority afterwards. A no-op for a
        thread :meth:`prepare_thread` did not make real-time."""
        own = self.realtime_priority
        if own is None or threading.get_native_id() not in self._raised:
            yield
            return
        lowered = _fifo(max(1, own - 2)) is None
        try:
            yield
        finally:
            if lowered:
                _fifo(own)

    def release_threads(self) -> None:
        """Return the threads :meth:`prepare_thread` made real-time to the normal policy
        (the loop stopped: what its thread does next is no business for a real-time one)."""
        for native_id in self._raised:
            set_thread_normal(native_id)
        self._raised.clear()
        self._slack_threads.clear()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining <= 0.0:
            return
        if remaining > self.margin:
            time.sleep(remaining - self.margin)
            remaining = t - time.monotonic()
            if remaining <= 0.0:
                return
        time.sleep(remaining)


@dataclass
class Jitter:
    """Seeded model of how late a sleeping thread wakes up.

    Every wake-up is late by ``base`` plus an exponential extra with mean ``mean_extra``;
    with probability ``stall_probability`` it is late by ``stall`` seconds more (a stalled
    process: swapping, a GC pause, a noisy neighbour).
    """

    base: float = 0.0
    mean_extra: float = 0.0
    stall_probability: float = 0.0
    stall: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("base", "mean_extra", "stall_probability", "stall"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"Jitter.{name} must be a finite number >= 0, got {value!r}")
        if self.stall_probability > 1.0:
            raise ValueError(f"Jitter.stall_probability must be <= 1, got {self.stall_probability!r}")
        self._rng = random.Random(self.seed)

    def sample(self) -> float:
        late = self.base
        if self.mean_extra > 0.0:
            late += self._rng.expovariate(1.0 / self.mean_extra)
        if self.stall_probability > 0.0 and self._rng.random() < self.stall_probability:
            late += self.stall
        return late


class SimClock:
    """Simulated monotonic time: ``sleep_until`` advances time instead of waiting.

    Wake-ups are late by what the injected :class:`Jitter` says; ``advance`` models time
    spent working; ``stall_next`` makes the next wake-up late by an exact amount (tests of
    overrun handling want a known stall, not a probable one).

    ``before_advance``: callables run before time moves. A simulated peer served by its own
    thread (the byte-level emulator) registers one that returns once it has handled
    everything sent so far, so it acts at the time things were sent and a run repeats
    exactly, whatever the thread scheduling (lock step).
    """

    def __init__(self, start: float = 1000.0, jitter: Jitter | None = None) -> None:
        self._now = float(start)
        self.jitter = jitter if jitter is not None else Jitter()
        self._pending_stall = 0.0
        self.sleeps = 0
        self.before_advance: list[Callable[[], None]] = []

    def monotonic(self) -> float:
        return self._now

    def sleep_until(self, t: float) -> None:
        self.sleeps += 1
        wake = max(self._now, t) + self.jitter.sample() + self._pending_stall
        self._pending_stall = 0.0
        self._move_to(wake)

    def advance(self, dt: float) -> None:
        if dt < 0.0 or not math.isfinite(dt):
            raise ValueError(f"cannot advance a monotonic clock by {dt!r}")
        self._move_to(self._now + dt)

    def _move_to(self, t: float) -> None:
        if t != self._now:
            for hook in self.before_advance:
                hook()
        self._now = t

    def stall_next(self, seconds: float) -> None:
        self._pending_stall += seconds
