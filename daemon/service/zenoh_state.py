"""The state publication of a Zenoh link: the daemon's state, at ``state_hz``, latest wins.

The publisher is a subscriber of the daemon's state feed at ``state_hz``: the feed makes a
state for it on its grid (the feed's rate rules: no burst after a stall, one state shared
with every other subscriber due at that tick) and hands it over on the thread that encodes
states, the feed's or the loop's. Handing over only keeps the newest state and wakes the
publisher's thread, which sleeps until then and does the Zenoh put. So no thread polls, and
nothing of Zenoh runs on the loop thread when it is the one that encodes. A state that
arrives before the previous one went out replaces it (``superseded``): a subscriber wants the
newest state, not a queue. Where the feed encodes on a thread of its own (``threaded``), that
thread does the put itself and the publisher needs none: one thread hand-over per state less
(a fleet of robots on one host counts them).
"""
from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any, Protocol

from ..base.background import BackgroundThread
from ..base.wakeup import Wakeup

log = logging.getLogger(__name__)


class StateFeedLike(Protocol):
    """What the publisher needs of the daemon's state feed (daemon/loop/state.py)."""

    threaded: bool      # encodes on a thread of its own, not the loop's

    def subscribe(self, sink: Callable[[Any], None], rate_hz: float, name: str = "") -> Any: ...

    def unsubscribe(self, sub: Any) -> None: ...


class StatePublisher:
    """Publishes the states ``feed()`` makes at ``hz`` through ``publish`` (the state's JSON).

    ``feed`` returns the state feed, or None while the daemon has none (before the loop
    runs). :meth:`start` subscribes and starts the publishing thread; :meth:`offer` is the
    subscription's sink, :meth:`publish_pending` one publication (tests call both directly).
    """

    def __init__(self, feed: Callable[[], StateFeedLike | None], publish: Callable[[bytes], None],
                 hz: float) -> None:
        if not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"state_hz must be a positive number, got {hz!r}")
        self.hz = float(hz)
        self._feed = feed
        self._publish = publish
        self._lock = threading.Lock()
        self._pending: bytes | None = None
        self._wake = Wakeup()
        self._runner = BackgroundThread(self.run, "servoflow-zenoh-state")
        self._subscribed: tuple[StateFeedLike, Any] | None = None
        self.published = 0
        self.superseded = 0     # states replaced by a newer one before they went out
        self.errors = 0

    def offer(self, state: Any) -> None:
        """The feed's sink (a state with its ``json``): keep it, wake the thread. Never blocks."""
        payload = state.json
        with self._lock:
            if self._pending is not None:
                self.superseded += 1
            self._pending = payload
        self._wake.set()

    def publish_pending(self) -> bool:
        """Publish the newest state offered, if there is one not yet published: True if it
        went out. Never raises."""
        with self._lock:
            payload, self._pending = self._pending, None
        if payload is None:
            return False
        try:
            self._publish(payload)
        except Exception:
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.exception("zenoh: publishing the state failed (%d times)", self.errors)
            return False
        self.published += 1
        return True

    def offer_and_publish(self, state: Any) -> None:
        """The sink on the feed's own encoding thread: the put right there."""
        self.offer(state)
        self.publish_pending()

    def start(self) -> None:
        """Subscribe to the feed (none yet: nothing to publish) and start the thread, unless
        the feed's own thread publishes."""
        feed = self._feed()
        if feed is not None and self._subscribed is None:
            if feed.threaded:
                self._subscribed = (feed, feed.subscribe(self.offer_and_publish, self.hz, "zenoh"))
                return
            self._subscribed = (feed, feed.subscribe(self.offer, self.hz, "zenoh"))
        self._runner.start()

    def stop(self, timeout: float = 2.0) -> None:
        if self._subscribed is not None:
            feed, sub = self._subscribed
            self._subscribed = None
            feed.unsubscribe(sub)
        self._runner.stopping.set()
        self._wake.set()            # the thread sleeps until woken: wake it to see the stop
        self._runner.stop(timeout)

    def run(self) -> None:
        """Publish each state as it is offered, until stopped (the publisher's thread)."""
        stopping = self._runner.stopping
        while not stopping.is_set():
            self._wake.wait(None)
            if stopping.is_set():
                return
            self.publish_pending()

    def stats(self) -> dict[str, Any]:
        return {"state_hz": self.hz, "published": self.published,
                "superseded": self.superseded, "errors": self.errors}
