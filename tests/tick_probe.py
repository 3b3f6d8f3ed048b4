"""What a live daemon's control loop did, tick by tick, recorded on the loop thread itself.

Tests of "a client cannot stop or slow the loop" used to compare the loop's achieved rate with
the wall clock, and failed whenever another job shared the machine's cores: a loop that waits
for a CPU misses deadlines through no fault of the daemon. A :class:`TickProbe` is a tick
observer, so it runs on the loop thread after every tick and records what no neighbour can
change: how many ticks ran, and the loop thread's own CPU time (``time.thread_time``: time
spent waiting for a CPU, or asleep until the next deadline, does not count). The loop's work
per tick then says whether the loop could keep its rate, independently of how busy the host
is; tick counts say that it kept going while a client did its worst.
"""
from __future__ import annotations

import os
import time
from array import array
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np


class TickProbe:
    """Tick count and loop-thread CPU time at every tick, from :meth:`attach` to :meth:`detach`.

    ``mark()`` returns the number of ticks recorded so far, to bound a window of ticks read
    later with :meth:`cpu_per_tick`, which other threads may call while recording goes on.
    """

    def __init__(self) -> None:
        self.cpu = array("d")       # the loop thread's CPU time after each tick, seconds
        self.ticks = 0
        self._outside = 0.0         # CPU time of the loop thread that is not the daemon's

    def on_tick(self, now: float) -> None:
        self.cpu.append(time.thread_time() - self._outside)
        self.ticks += 1

    def attach(self, loop: Any, timeout: float = 5.0) -> TickProbe:
        """Start recording (added on the loop thread, between two ticks)."""
        loop.submit(lambda: loop.tick_observers.append(self.on_tick)).result(timeout)
        return self

    def detach(self, loop: Any, timeout: float = 5.0) -> None:
        loop.submit(lambda: loop.tick_observers.remove(self.on_tick)).result(timeout)

    @contextmanager
    def outside(self) -> Iterator[None]:
        """Leave the loop thread's CPU time in the block out of the ticks' (a bench's own
        sampling, run on the loop thread between ticks)."""
        t0 = time.thread_time()
        try:
            yield
        finally:
            self._outside += time.thread_time() - t0

    def mark(self) -> int:
        return self.ticks

    def cpu_per_tick(self, start: int = 0, end: int | None = None) -> np.ndarray:
        """The loop thread's CPU time of each tick recorded between marks ``start`` and
        ``end``: everything the thread did from one tick's end to the next one's (its input
        pass, the tick, the other observers, a collection in the slack)."""
        # a slice is a copy: a buffer exported from the array would make the loop thread's
        # next append fail
        cpu = np.array(self.cpu[max(0, start - 1): self.ticks if end is None else end])
        return np.diff(cpu)


class BlockedMeter:
    """How long the loop thread was off its CPU for reasons of its own, between its sleeps.

    Made on the loop thread and put in place of the loop's scheduler clock: it passes every
    call on to ``clock``, and around each ``sleep_until`` reads the thread's scheduler statistics
    (Linux ``/proc/thread-self/schedstat``: CPU time and time spent runnable, waiting for a
    CPU). Between the end of one sleep and the start of the next, the thread's wall time minus
    both is time it spent blocked: in a system call that waited, on a lock, or for the
    interpreter lock. Waiting for a CPU, which is what a busy host adds, is not part of it;
    the loop's own sleep until its deadline is not either. :attr:`blocked` holds it per awake
    stretch, in seconds (a late tick does not sleep, so a stretch may span several ticks).
    """

    PATH = "/proc/thread-self/schedstat"

    def __init__(self, clock: Any) -> None:
        self._clock = clock
        self._fd = os.open(self.PATH, os.O_RDONLY)   # this thread's: opened on the loop thread
        self.blocked = array("d")
        self._awake_at = self._read()

    @classmethod
    def available(cls) -> bool:
        return os.path.exists(cls.PATH)

    def close(self) -> None:
        os.close(self._fd)

    def _read(self) -> tuple[float, float, float]:
        wall = time.monotonic()
        run_ns, wait_ns, _slices = os.pread(self._fd, 128, 0).split()
        return wall, int(run_ns) * 1e-9, int(wait_ns) * 1e-9

    def monotonic(self) -> float:
        return self._clock.monotonic()

    def sleep_until(self, t: float) -> None:
        wall, run, wait = self._read()
        wall0, run0, wait0 = self._awake_at
        self.blocked.append((wall - wall0) - (run - run0) - (wait - wait0))
        self._clock.sleep_until(t)
        self._awake_at = self._read()

    def blocked_times(self) -> np.ndarray:
        return np.array(self.blocked[:])
