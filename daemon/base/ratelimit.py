"""Token buckets per message source, and logging that cannot be flooded by hostile input."""
from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable, Hashable


class TokenBucket:
    """`rate` tokens per second, up to `burst`; one token per message."""

    __slots__ = ("rate", "burst", "tokens", "stamp")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        if rate <= 0 or burst < 1:
            raise ValueError(f"need rate > 0 and burst >= 1 (got rate={rate}, burst={burst})")
        self.rate = rate
        self.burst = burst
        self.tokens = burst
        self.stamp = now

    def _refill(self, now: float) -> None:
        elapsed = now - self.stamp
        if elapsed > 0:  # a clock that steps back never mints tokens
            self.tokens = min(self.burst, self.tokens + elapsed * self.rate)
            self.stamp = now

    def take(self, now: float) -> bool:
        self._refill(now)
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


    def spend(self, n: float, now: float) -> None:
        """Charge `n` tokens after the fact; the balance may go negative (debt)."""
        self._refill(now)
        self.tokens -= n

    def wait_time(self, now: float) -> float:
        """Seconds until the balance is positive again (0 if it is)."""
        self._refill(now)
        return 0.0 if self.tokens > 0 else (1e-9 - self.tokens) / self.rate


class SourceLimiter:
    """One bucket per source key, at most `max_sources` remembered (least recently seen evicted).

    The cap keeps memory bounded against a sender that rotates its source port; an evicted
    source starts again with a full bucket, which is the price of that bound.
    """

    def __init__(self, rate: float, burst: float, *, max_sources: int = 1024) -> None:
        TokenBucket(rate, burst, 0.0)  # validate once, up front
        self.rate = rate
        self.burst = burst
        self.max_sources = max_sources
        self._buckets: OrderedDict[Hashable, TokenBucket] = OrderedDict()

    def allow(self, source: Hashable, now: float) -> bool:
        bucket = self._buckets.get(source)
        if bucket is None:
            if len(self._buckets) >= self.max_sources:
                self._buckets.popitem(last=False)
            bucket = self._buckets[source] = TokenBucket(self.rate, self.burst, now)
        else:
            self._buckets.move_to_end(source)
        return bucket.take(now)

    def forget(self, source: Hashable) -> None:
        self._buckets.pop(source, None)

    def __len__(self) -> int:
        return len(self._buckets)


class RateLimitedLog:
    """At most one record per key per `interval` seconds; the next one says how many were dropped.

    Keys are few and chosen by the caller (input name + error code), never raw client data, and
    their number is capped too.
    """

    def __init__(self, logger: logging.Logger, clock: Callable[[], float], *,
                 interval: float = 5.0, max_keys: int = 256) -> None:
        self.logger = logger
        self.clock = clock
        self.interval = interval
        self.max_keys = max_keys
        self._last: OrderedDict[Hashable, tuple[float, int]] = OrderedDict()
        self.suppressed = 0  # total records dropped (for tests and status)

    def log(self, level: int, key: Hashable, msg: str, *args: object) -> bool:
        """Log unless `key` logged within the interval. True if a record was emitted."""
        if not self.logger.isEnabledFor(level):
            return False
        now = self.clock()
        entry = self._last.get(key)
        if entry is not None and now - entry[0] < self.interval:
            self._last[key] = (entry[0], entry[1] + 1)
            self.suppressed += 1
            return False
        dropped = entry[1] if entry is not None else 0
        if entry is None and len(self._last) >= self.max_keys:
            self._last.popitem(last=False)
        self._last[key] = (now, 0)
        self._last.move_to_end(key)
        if dropped:
            msg = msg + " (%d similar messages suppressed)"
            args = (*args, dropped)
        self.logger.log(level, msg, *args, stacklevel=2)
        return True
