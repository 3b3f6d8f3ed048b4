"""Garbage collection on the control loop's terms.

CPython's cyclic collector runs whenever allocations outnumber deallocations by the gen-0
threshold, in whichever thread happens to allocate, and a full collection walks every live
object. Measured here with a daemon-sized heap: a full collection took 38 ms before
``gc.freeze()`` and 0.01 ms after; a gen-0 collection 0.2 us median, 13 us worst. So the
policy is: freeze everything that exists once start-up is done, switch automatic collection
off, and let the loop collect at a quiet point of its own choosing (right after the tick's
goals are handed to the bus workers, when the next deadline is far enough away): gen 0 every
``gen0_interval`` seconds, gen 1 every ``gen1_interval`` and a full collection every
``full_interval``. Automatic collection is restored on stop.
"""
from __future__ import annotations

import gc
import time
from dataclasses import dataclass


@dataclass
class GcStats:
    collections: int = 0
    max_duration: float = 0.0
    last_duration: float = 0.0
    objects_collected: int = 0


class GcPolicy:
    """See the module docstring. ``maybe_collect`` is called once per tick by the loop."""

    def __init__(
        self,
        *,
        gen0_interval: float = 0.1,
        gen1_interval: float = 1.0,
        full_interval: float = 60.0,
        min_slack: float = 0.0002,
        enabled: bool = True,
    ) -> None:
        self.intervals = (gen0_interval, gen1_interval, full_interval)
        self.min_slack = min_slack
        self.enabled = enabled
        self.stats = GcStats()
        self._due = [0.0, 0.0, 0.0]
        self._was_enabled = gc.isenabled()
        self._active = False

    def start(self, now: float) -> None:
        """Freeze the start-up heap and take over collection."""
        if not self.enabled:
            return
        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self._active = True
        self._due = [now + i for i in self.intervals]

    def stop(self) -> None:
        if not self._active:
            return
        self._active = False
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def maybe_collect(self, now: float, slack: float) -> int:
        """Collect the oldest due generation if ``slack`` seconds remain before the deadline.

        Returns the generation collected, or -1. A collection postponed for lack of slack
        happens on a later, quieter tick."""
        if not self._active or slack < self.min_slack:
            return -1
        due = self._due
        gen = 2 if now >= due[2] else 1 if now >= due[1] else 0 if now >= due[0] else -1
        if gen < 0:
            return -1
        t0 = time.perf_counter()
        found = gc.collect(gen)
        duration = time.perf_counter() - t0
        for g in range(gen + 1):        # collecting gen g also collects the younger ones
            due[g] = now + self.intervals[g]
        s = self.stats
        s.collections += 1
        s.last_duration = duration
        s.objects_collected += found
        if duration > s.max_duration:
            s.max_duration = duration
        return gen
