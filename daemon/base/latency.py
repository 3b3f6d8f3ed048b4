"""Streaming latency statistics with a fixed memory footprint.

The control loop records one lateness sample per tick, at up to a few kHz, for months. A
log-spaced histogram keeps p50/p99 to within one bin (about 2.3 % relative, 100 bins per
decade) from 1 us to 100 s in a few kilobytes, and recording a sample allocates nothing but
the index arithmetic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_LO = 1e-6           # samples below 1 us land in the first bin
_DECADES = 8         # 1 us .. 100 s
_PER_DECADE = 100
_NBINS = _DECADES * _PER_DECADE + 1   # + one overflow bin


@dataclass(frozen=True)
class LatencySummary:
    """A point-in-time view of a :class:`LatencyStats` (seconds)."""

    count: int
    mean: float
    p50: float
    p99: float
    max: float

    def as_dict(self, scale: float = 1.0) -> dict[str, float | int]:
        """JSON-friendly, values multiplied by ``scale`` (1e3 for milliseconds)."""
        return {
            "count": self.count,
            "mean": self.mean * scale,
            "p50": self.p50 * scale,
            "p99": self.p99 * scale,
            "max": self.max * scale,
        }


class LatencyStats:
    """Counts of non-negative durations in log-spaced bins, plus exact count/sum/max."""

    __slots__ = ("_counts", "count", "total", "max", "_log_lo", "_scale")

    def __init__(self) -> None:
        self._counts = np.zeros(_NBINS, dtype=np.int64)
        self.count = 0
        self.total = 0.0
        self.max = 0.0
        self._log_lo = math.log10(_LO)
        self._scale = float(_PER_DECADE)

    def record(self, value: float) -> None:
        """Add one sample; negative values count as zero, NaN is ignored."""
        if not value > 0.0:          # also false for NaN
            if value != value:
                return
            value = 0.0
            index = 0
        elif value <= _LO:
            index = 0
        else:
            index = int((math.log10(value) - self._log_lo) * self._scale) + 1
            if index >= _NBINS:
                index = _NBINS - 1
        self._counts[index] += 1
        self.count += 1
        self.total += value
        if value > self.max:
            self.max = value

    def merge(self, other: LatencyStats) -> None:
        """Add ``other``'s samples to these (pooling runs: the percentiles of the union, not
        a median of per-run percentiles)."""
        self._counts += other._counts
        self.count += other.count
        self.total += other.total
        self.max = max(self.max, other.max)

    def copy(self) -> LatencyStats:
        twin = LatencyStats()
        twin.merge(self)
        return twin

    def reset(self) -> None:
        self._counts[:] = 0
        self.count = 0
        self.total = 0.0
        self.max = 0.0

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100), reported as the upper edge of its bin, capped at max."""
        if not 0.0 <= q <= 100.0:
            raise ValueError(f"percentile must be within 0..100, got {q!r}")
        if self.count == 0:
            return 0.0
        rank = max(1, math.ceil(self.count * q / 100.0))
        index = int(np.searchsorted(np.cumsum(self._counts), rank))
        if index >= _NBINS - 1:
            return self.max
        if index == 0:
            upper = _LO
        else:
            upper = _LO * 10.0 ** (index / self._scale)
        return min(upper, self.max)

    def summary(self) -> LatencySummary:
        mean = self.total / self.count if self.count else 0.0
        return LatencySummary(self.count, mean, self.percentile(50.0), self.percentile(99.0), self.max)


class WindowedLatency:
    """Lateness of the last complete window (e.g. a minute) next to the all-time figures.

    A daemon that runs for months wants "how is it doing now", which all-time percentiles
    stop answering after the first day. Two fixed histograms alternate; nothing allocates.
    """

    __slots__ = ("window", "current", "previous", "_ends")

    def __init__(self, window: float = 60.0) -> None:
        if not (math.isfinite(window) and window > 0.0):
            raise ValueError(f"window must be a finite number of seconds > 0, got {window!r}")
        self.window = window
        self.current = LatencyStats()
        self.previous = LatencyStats()
        self._ends = math.nan

    def record(self, value: float, now: float) -> None:
        if not now < self._ends:          # also true on the first sample (NaN)
            if self._ends == self._ends:
                self.current, self.previous = self.previous, self.current
            self.current.reset()
            self._ends = now + self.window
        self.current.record(value)

    def summary(self) -> LatencySummary:
        """The last complete window, or the current one until a window has completed."""
        return (self.previous if self.previous.count else self.current).summary()
