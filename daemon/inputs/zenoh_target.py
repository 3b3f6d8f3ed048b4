"""The target key of a Zenoh session: ``servoflow/<robot>/target``, one JSON message per sample.

Samples go through the same :class:`~.common.Intake` as a UDP datagram: size cap, rate limit
per source, decoding and validation, counters, rate-limited logs, then the inbox's
non-blocking put. Zenoh has no reply channel for a put, so a bad message is only counted and
logged. The source is the sending session's id when the sample carries one (a publisher that
sets ``source_info``); all other samples share one source, and so one rate budget.

This module never imports zenoh: it takes a session object that can declare a subscriber,
so its callers decide when the optional dependency is loaded.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Hashable
from typing import Any, Protocol

from servoflow.daemon.loop.targets import ErrorCode, InputError, TargetInbox, TargetSchema

from ..base.ratelimit import TokenBucket
from .common import Intake, TimeFn, json_decoder, log
from .manager import DEFAULT_MAX_TOTAL_RATE_HZ

ANONYMOUS = "zenoh"  # the source of samples that do not say which session sent them


class Subscribing(Protocol):
    """What this input uses of a Zenoh session."""

    def declare_subscriber(self, key_expr: str, handler: Callable[[Any], None]) -> Any: ...


class ZenohTargets:
    """Target messages from one Zenoh key into the inbox; counters as every input's."""

    kind = "zenoh"

    def __init__(self, key: str, schema: TargetSchema, inbox: TargetInbox, clock: TimeFn, *,
                 max_bytes: int, max_rate_hz: float, put_kind: object,
                 max_total_rate_hz: float = DEFAULT_MAX_TOTAL_RATE_HZ,
                 logger: logging.Logger = log, real_time: TimeFn = time.monotonic) -> None:
        self.key = key
        self.name = f"zenoh {key}"
        self.max_bytes = max_bytes
        self.put_kind = put_kind    # zenoh.SampleKind.PUT: any other kind is a delete
        self.intake = Intake(self.name, json_decoder(max_bytes), schema, inbox, clock,
                             max_rate_hz=max_rate_hz, logger=logger)
        self.counters = self.intake.counters
        # Zenoh may call back from several of its threads; the intake's counters and
        # buckets expect one writer at a time.
        self._lock = threading.Lock()
        # Real time, not the injected clock: this bounds the interpreter time a flood of
        # samples (from sources that each stay within their own budget) can take.
        self._real_time = real_time
        self._total = TokenBucket(max_total_rate_hz, max(10.0, max_total_rate_hz / 100.0),
                                  real_time())
        self._subscriber: Any = None
        self.handler_errors = 0

    def declare(self, session: Subscribing, handler: Callable[[Any], None] | None = None) -> None:
        """Subscribe to the key; ``handler`` wraps :meth:`on_sample` (a Zenoh handler object
        saying which thread runs it), or the bare method is passed."""
        if self._subscriber is None:
            self._subscriber = session.declare_subscriber(self.key, handler or self.on_sample)

    def undeclare(self) -> None:
        """No sample reaches the inbox after this returns (beyond one being handled)."""
        subscriber, self._subscriber = self._subscriber, None
        if subscriber is not None:
            try:
                subscriber.undeclare()
            except Exception as exc:  # the session may be closing already
                log.debug("%s: undeclare failed: %s", self.name, exc)

    def on_sample(self, sample: Any) -> None:
        """A Zenoh thread: one sample. Never raises (it would end up in Zenoh's logs only)."""
        try:
            with self._lock:
                if self._subscriber is None:
                    return      # undeclared while this sample was on its way
                self._take(sample)
        except Exception:
            self.handler_errors += 1
            log.exception("%s: handling a sample failed", self.name)

    def _take(self, sample: Any) -> None:
        intake = self.intake
        source_key, source = sample_source(sample)
        if not self._total.take(self._real_time()):
            self.counters.rate_limited += 1
            intake.reject(InputError("message", "rate limited (all Zenoh sources together "
                                     f"above {self._total.rate:g} messages/s)", ErrorCode.RATE),
                          source)
            return
        if sample.kind != self.put_kind:
            intake.reject(InputError("message", "a delete is not a target", ErrorCode.STRUCTURE),
                          source)
            return
        payload = sample.payload
        size = len(payload)
        if size > self.max_bytes:
            self.counters.bytes_in += size
            intake.reject(InputError("message", f"larger than {self.max_bytes} bytes",
                                     ErrorCode.SIZE), source)
            return
        intake.submit(payload.to_bytes(), source_key, source)

    def stats(self) -> dict[str, Any]:
        """As an input's entry in ``servoflow status``."""
        return {"name": self.name, "type": self.kind, "address": self.key,
                "served_by": "zenoh threads", **self.counters.as_dict(),
                "handler_errors": self.handler_errors}


def sample_source(sample: Any) -> tuple[Hashable, str]:
    """(rate-limit key, words for logs) of a sample's sender: its session id if it says."""
    info = getattr(sample, "source_info", None)
    entity = getattr(info, "source_id", None) if info is not None else None
    zid = getattr(entity, "zid", None) if entity is not None else None
    if zid is None:
        return ANONYMOUS, "a Zenoh session that does not name itself"
    return ("zid", str(zid)), f"Zenoh session {zid}"

