"""Fixed-rate tick scheduling on absolute deadlines.

Deadline k is ``start + k * period``, computed from the integer k rather than accumulated,
so the schedule never drifts however long the loop runs and however late single ticks
are. A tick that wakes after one or more later deadlines have already passed does not
replay them in a burst: the missed deadlines are counted as overruns and the schedule
resumes at the next deadline still in the future. Each tick reports the measured time
since the previous one, which is what the follower integrates over.
"""
from __future__ import annotations

import math

from ..base.clock import Clock
from ..base.latency import LatencyStats, WindowedLatency


class Scheduler:
    """Wakes the caller once per period; see the module docstring.

    After :meth:`wait` returns, ``now`` is the wake-up time, ``T`` the measured time since
    the previous wake-up (0.0 on the first tick), ``lateness`` how far past its deadline
    the tick woke, ``deadline`` that deadline and ``ticks`` how many ticks have run.
    ``overruns`` counts deadlines skipped because the loop was too late to meet them.
    """

    def __init__(self, period: float, clock: Clock, *, start: float | None = None) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period must be a finite number > 0, got {period!r}")
        self.period = float(period)
        self.clock = clock
        self._start = clock.monotonic() if start is None else float(start)
        self._k = 0                   # index of the next deadline
        self.ticks = 0
        self.overruns = 0
        self.now = self._start
        self.T = 0.0
        self.lateness = 0.0
        self.deadline = self._start
        self._last: float | None = None
        self.lateness_stats = LatencyStats()          # since the start
        self.recent_lateness = WindowedLatency(60.0)  # the last complete minute

    @property
    def next_deadline(self) -> float:
        return self._start + self._k * self.period

    def wait(self) -> float:
        """Sleep until the next deadline; return the measured T of this tick."""
        clock = self.clock
        deadline = self._start + self._k * self.period
        now = clock.monotonic()
        if now < deadline:
            clock.sleep_until(deadline)
            now = clock.monotonic()
        # The deadline that this wake-up serves is the latest one not after `now`; every
        # earlier deadline since the previous tick was missed.
        k_now = math.floor((now - self._start) / self.period)
        if k_now > self._k:
            self.overruns += k_now - self._k
            self._k = k_now
            deadline = self._start + k_now * self.period
        self.deadline = deadline
        self.lateness = now - deadline
        self.lateness_stats.record(self.lateness)
        self.recent_lateness.record(self.lateness, now)
        self.T = 0.0 if self._last is None else now - self._last
        self._last = now
        self.now = now
        self._k += 1
        self.ticks += 1
        return self.T

    def slack(self) -> float:
        """Seconds left until the next deadline (negative when already late)."""
        return self.next_deadline - self.clock.monotonic()

    def rate(self, elapsed: float | None = None) -> float:
        """Ticks per second achieved since the start."""
        span = (self.now - self._start) if elapsed is None else elapsed
        return (self.ticks - 1) / span if span > 0.0 and self.ticks > 1 else 0.0

    def restart(self, start: float | None = None) -> None:
        """Re-anchor the schedule (after a deliberate pause such as a config reload)."""
        self._start = self.clock.monotonic() if start is None else float(start)
        self._k = 0
        self._last = None
