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

import threading
import time
from array import array
from typing import Any

import numpy as np


class TickProbe:
    """Tick count and loop-thread CPU time at every tick, from :meth:`attach` to :meth:`detach`.

    ``mark()`` returns the number of ticks recorded so far, to bound a window of ticks read
    later with :meth:`cpu_per_tick`, which other threads may call while recording goes on.
    """

    def __init__(self) -> None:
        self.times = array("d")     # the loop clock's tick time
        self.cpu = array("d")       # the loop thread's CPU time after the tick, seconds
        self.ticks = 0
        self.thread: int | None = None

    def on_tick(self, now: float) -> None:
        self.times.append(now)
        self.cpu.append(time.thread_time())
        self.thread = threading.get_ident()
        self.ticks += 1

    def attach(self, loop: Any, timeout: float = 5.0) -> TickProbe:
        """Start recording (added on the loop thread, between two ticks)."""
        loop.submit(lambda: loop.tick_observers.append(self.on_tick)).result(timeout)
        return self

    def detach(self, loop: Any, timeout: float = 5.0) -> None:
        loop.submit(lambda: loop.tick_observers.remove(self.on_tick)).result(timeout)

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
