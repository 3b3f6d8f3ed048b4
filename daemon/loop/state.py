"""The joint state out: one message per period, encoded once, for every subscriber.

Each tick the loop asks the :class:`StateFeed` (a tick observer, run after the tick's goals
are posted) whether a subscriber is due; only then it copies what the state needs into a
:class:`Snapshot` -- one block of numbers, nothing converted -- which is turned into the
state message (angles, velocities, loads in the config's units) and written as JSON once
(:mod:`.state_json`), the same bytes for every subscriber that is due. A subscriber's sink
never blocks (stream clients keep a bounded backlog, outputs send a datagram without
waiting).

Who encodes follows who serves the socket inputs (``input_service``):

* the loop thread, when it serves the inputs too (400 Hz and up by default): right after
  the tick's post, in the slack before the next deadline. No other thread of the daemon
  then runs Python at moments the loop cannot choose, so none holds the interpreter lock
  when the loop's deadline comes, and a state goes out in the tick it reports;
* a publisher thread otherwise: the loop hands it the snapshot in one slot, newest wins (a
  publisher that falls behind skips states, counted as ``superseded``), and never waits.

``seq`` counts the states produced (+1 each); ``time`` is the Unix time of the newest
feedback read the state reports. Every subscription is due on one grid of times (multiples
of its period from a common start), so subscribers whose rates divide each other share
their states: one at the fastest rate sees every ``seq``, a slower one every k-th.

Other parts of the daemon reach the state through the feed: :meth:`StateFeed.subscribe`
with a sink and a rate, :meth:`StateFeed.latest` / :meth:`StateFeed.latest_state_json` for
the newest state, :meth:`StateFeed.get` for a fresh one.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from servoflow.drivers.feedback import load_percent_per_unit, velocity_dps_per_unit

from ..base.errors import RequestError
from .state_json import NO_LIMITS, NUMBER_FIELDS, StateJson, leader_field, limits_fields, tail

log = logging.getLogger(__name__)

# A servo whose last read is older than this many feedback periods counts as offline.
OFFLINE_AFTER_PERIODS = 3.0
# ... but never sooner than this (a slow feedback rate on a loaded machine).
OFFLINE_AFTER_MIN = 0.25


class StateUnavailable(RequestError, RuntimeError):
    """No state yet: the control loop has not started (or has stopped)."""


class EncodedState:
    """One state message: ``json`` is the value under "state" (``{"seq": ..., ...}``),
    ``line`` the whole ``{"state": ...}`` message with its newline, ``doc`` the decoded value
    (decoded on first use, read-only by convention: shared by every subscriber)."""

    __slots__ = ("seq", "time", "tick", "json", "line", "_doc")

    def __init__(self, seq: int, time: float | None, tick: float, json: bytes, line: bytes) -> None:
        self.seq = seq
        self.time = time
        self.tick = tick       # the loop's clock at the tick the snapshot was taken
        self.json = json
        self.line = line
        self._doc: dict[str, Any] | None = None

    @property
    def doc(self) -> dict[str, Any]:
        # Most subscribers want the bytes only; two threads decoding at once get equal values.
        doc = self._doc
        if doc is None:
            doc = self._doc = json.loads(self.json)
        return doc

    def __repr__(self) -> str:
        return f"EncodedState(seq={self.seq}, time={self.time}, tick={self.tick})"


#: takes one state without blocking (and counts it in its subscription's ``sent`` once it
#: went out)
Sink = Callable[[EncodedState], None]


class Subscription:
    """One subscriber: its ``sink``, rate and counters (read by ``status``)."""

    __slots__ = ("name", "sink", "rate_hz", "period", "next_due", "offered", "sent", "active", "once")

    def __init__(self, name: str, sink: Sink, rate_hz: float, now: float, *, once: bool = False) -> None:
        self.name = name
        self.once = once        # one state, then the subscription ends (a "get")
        self.sink = sink
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.next_due = now
        # Each written by one thread only: offered by the one that encodes, sent by whoever
        # owns the sink (a stream client's selector thread, an output's sink).
        self.offered = 0        # states handed to the sink
        self.sent = 0           # states the sink sent on
        self.active = True

    @property
    def skipped(self) -> int:
        """States offered but not sent: newer ones replaced them (latest wins)."""
        return max(0, self.offered - self.sent)


class LoopView(Protocol):
    """What the feed reads of a control loop (``ControlLoop`` has it all)."""

    config: Any
    names: tuple[str, ...]
    n: int
    period: float
    target: np.ndarray
    received_first: np.ndarray
    commanded: np.ndarray
    groups: Any
    leaders: Any                # LeaderInput: per joint, the target its leader gives

    @property
    def plans(self) -> Sequence[Any]: ...

    @property
    def workers(self) -> Any: ...

    def units_of(self, joint: str) -> Any: ...


# Rows of a snapshot's ``values``: the message's numbers (NUMBER_FIELDS) as read, before
# conversion (present in ticks, present_at the loop clock, velocity and load in register units).
_TARGET, _COMMANDED, _PRESENT, _PRESENT_AT, _VELOCITY, _LOAD, _TEMPERATURE, _VOLTAGE = range(len(NUMBER_FIELDS))


@dataclass(frozen=True)
class Snapshot:
    """What one state reports, copied on the loop thread into one block the snapshot owns."""

    tick: float
    values: np.ndarray         # (len(NUMBER_FIELDS), joints), NaN: not known (yet)
    up: np.ndarray             # the joint's bus answers
    faults: tuple[tuple[str, ...], ...]
    leader: np.ndarray         # the target the joint's leader gives, NaN: none, or silent
    due: tuple[Subscription, ...]
    protection: tuple[str, ...] = ()   # per joint, its load/heat limit members (see limits_fields)


class _Scales:
    """Per row of a snapshot's values and joint, ``(value - offset) * scale`` gives it in
    the config's units: present ticks -> angle, velocity and load register units -> units/s
    and percent (NaN where the model has none)."""

    def __init__(self, loop: LoopView) -> None:
        shape = (len(NUMBER_FIELDS), loop.n)
        self.offset = np.zeros(shape)
        self.scale = np.ones(shape)
        self.scale[_VELOCITY] = self.scale[_LOAD] = np.nan
        # wheels: target and commanded are velocities, and so is what "present" reports
        self.wheels = [k for k, j in enumerate(loop.config.joints) if j.wheel]
        to_units = 1.0 if loop.config.daemon.units == "deg" else math.pi / 180.0
        for k, name in enumerate(loop.names):
            units = loop.units_of(name)
            sign = float(units.sign)
            self.offset[_PRESENT, k] = units.zero_tick
            self.scale[_PRESENT, k] = sign / units.ticks_per_unit     # signed by invert
            dps = velocity_dps_per_unit(units.model)
            if dps is not None:
                self.scale[_VELOCITY, k] = sign * dps * to_units
            pct = load_percent_per_unit(units.model)
            if pct is not None:
                self.scale[_LOAD, k] = sign * pct


class StateFeed:
    """The daemon's joint state for subscribers, outputs and other publishers (see the
    module docstring). ``wall`` is the Unix clock (injectable for tests). ``threaded``: a
    publisher thread encodes and delivers; else :meth:`on_tick` does, on the loop thread
    (the daemon's choice when the loop serves the inputs, and deterministic tests on a
    simulated clock)."""

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time,
                 threaded: bool = True,
                 below_workers: Callable[[], AbstractContextManager[None]] = nullcontext) -> None:
        self.wall = wall
        self.threaded = threaded
        # where the loop thread encodes: the scope it does so in (RealClock.below_workers)
        self._below_workers = below_workers
        self._loop: LoopView | None = None
        self._clock = clock
        self._epoch = clock()       # the subscriptions' common grid starts here
        self._wall_offset = 0.0
        self._scales: _Scales | None = None
        self._text: StateJson | None = None
        self._block: np.ndarray | None = None
        self._stale_for: Any = None    # the config self._stale was computed for
        self._stale = np.empty(0)
        self._no_leader = np.empty(0)
        self._tails_key: tuple[Any, ...] | None = None   # what self._tails was made from
        self._tails: list[str] = []
        self._lock = threading.Lock()
        self._subs: tuple[Subscription, ...] = ()
        self._slot: Snapshot | None = None
        self._event = threading.Event()
        self._thread: threading.Thread | None = None
        self._running = False
        self._latest: EncodedState | None = None
        self._seq = 0
        self._half_tick = 0.0
        # counters for status
        self.states = 0            # states produced
        self.superseded = 0        # snapshots the publisher never encoded (it was behind)
        self.dropped = 0           # subscribers dropped for not keeping up
        self.sink_errors = 0
        self._gone_sent = 0        # sent/skipped of subscriptions that have ended
        self._gone_skipped = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def attach(self, loop: LoopView) -> None:
        """Start reporting ``loop`` (started: its units are known), whose clock is the
        feed's. Registers the feed as a tick observer."""
        self._scales = _Scales(loop)
        self._text = StateJson(loop.names)
        # encoded where it is copied: one block, reused
        self._block = None if self.threaded else np.empty((len(NUMBER_FIELDS), loop.n))
        # Unix time = loop clock + this offset, taken once: successive states' times then
        # order as their reads did (the wall clock may be stepped meanwhile).
        self._wall_offset = self.wall() - self._clock()
        self._half_tick = 0.5 * loop.period
        self._no_leader = np.full(loop.n, np.nan)      # read-only by convention, as a snapshot's
        self._loop = loop
        loop.tick_observers.append(self.on_tick)  # type: ignore[attr-defined]
        if self.threaded and self._thread is None:
            self._running = True
            self._thread = threading.Thread(target=self._run, name="servoflow-state", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._running = False
        self._event.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._loop = None

    @property
    def rate_limit(self) -> float | None:
        """The highest rate a subscriber may ask for: the loop's (None before it starts)."""
        loop = self._loop
        return None if loop is None else 1.0 / loop.period

    # -- subscribers -------------------------------------------------------------------------
    def subscribe(self, sink: Sink, rate_hz: float, name: str = "") -> Subscription:
        """A new subscriber: ``sink(state)`` is called with every state due at ``rate_hz``
        (from the thread that encodes, the loop's or the publisher's: it must not block)."""
        sub = Subscription(name, sink, rate_hz, 0.0)
        sub.next_due = self._on_grid(sub.period, self._clock())
        with self._lock:
            self._subs = (*self._subs, sub)
        return sub

    def set_rate(self, sub: Subscription, rate_hz: float) -> None:
        sub.rate_hz = float(rate_hz)
        sub.period = 1.0 / sub.rate_hz
        sub.next_due = self._on_grid(sub.period, self._clock())

    def _on_grid(self, period: float, now: float) -> float:
        """The first multiple of ``period`` after the feed's epoch that is not before ``now``."""
        return self._epoch + math.ceil((now - self._epoch) / period - 1e-9) * period

    def unsubscribe(self, sub: Subscription, *, dropped: bool = False, keep: bool = False) -> None:
        """End ``sub`` (``dropped``: it was dropped for not keeping up, and counted;
        ``keep``: it still gets the state already due, a one-shot's)."""
        with self._lock:
            if sub not in self._subs:
                return
            sub.active = keep
            self._subs = tuple(s for s in self._subs if s is not sub)
            self._gone_sent += sub.sent
            self._gone_skipped += sub.skipped
            if dropped:
                self.dropped += 1

    @property
    def subscribers(self) -> tuple[Subscription, ...]:
        return self._subs

    # -- the tick (loop thread) ----------------------------------------------------------------
    def on_tick(self, now: float) -> None:
        subs = self._subs
        if not subs:
            return
        due: list[Subscription] | None = None
        edge = now + self._half_tick
        for sub in subs:
            if edge >= sub.next_due:
                if sub.once:
                    self.unsubscribe(sub, keep=True)
                sub.next_due += sub.period
                if sub.next_due < now:        # fell behind (a stalled loop): no burst
                    sub.next_due = self._on_grid(sub.period, now)
                if due is None:
                    due = []
                due.append(sub)
        if due is None:
            return
        # Below the bus workers' priority only where one runs in a process of its own: a
        # worker thread needs the interpreter lock this thread holds, so it cannot go first
        # anyway, and lowering and restoring the priority cost two system calls and a
        # preemption by that thread per state (about 15 us a tick at 200 Hz, 50 Hz states).
        lower = getattr(self._loop, "workers_in_processes", True)
        with self._below_workers() if lower else nullcontext():
            snap = self._snapshot(now, tuple(due))
            if snap is None:
                return
            if not self.threaded:
                self._publish(snap)
                return
        with self._lock:
            old = self._slot
            if old is not None:
                self.superseded += 1
                merged = old.due + tuple(s for s in snap.due if s not in old.due)
                snap = dataclasses.replace(snap, due=merged)
            self._slot = snap
        wake_later = getattr(self._loop, "wake_after_tick", None)
        if wake_later is not None:
            wake_later(self._event.set)     # after the bus workers' (ControlLoop.wake_after_tick)
        else:
            self._event.set()

    def _snapshot(self, now: float, due: tuple[Subscription, ...]) -> Snapshot | None:
        loop = self._loop
        if loop is None:
            return None
        # Handed to the publisher thread, a snapshot's block is its own; else the loop
        # thread encodes it before the next tick and reuses it.
        values = self._block if self._block is not None else np.empty((len(NUMBER_FIELDS), loop.n))
        values[_TARGET] = loop.target
        np.copyto(values[_TARGET], np.nan, where=~loop.received_first)
        values[_COMMANDED] = loop.commanded
        values[_PRESENT_AT:] = np.nan
        up = np.zeros(loop.n, dtype=bool)
        faults: list[tuple[str, ...]] = [()] * loop.n
        workers = loop.workers
        for plan in loop.plans:
            w = workers.get(plan.name)
            if w is None:
                continue
            idx = plan.joints
            values[_PRESENT, idx] = w.present
            values[_PRESENT_AT, idx] = w.present_at
            values[_VELOCITY, idx] = w.velocity
            values[_LOAD, idx] = w.load
            up[idx] = w.up
            # one list per row: a numpy item assignment per joint costs more than the joint's text
            health = w.health
            values[_TEMPERATURE, idx] = [h.temperature for h in health]
            values[_VOLTAGE, idx] = [h.voltage for h in health]
            for pos, h in enumerate(health):
                if h.faults:
                    faults[idx[pos]] = tuple(h.faults)
        guard = getattr(loop, "protection", None)     # None: no joint asks for it
        limits = tuple(limits_fields(guard.joint(k)) for k in range(loop.n)) if guard is not None else ()
        leader = loop.leaders.values(now) if loop.leaders else self._no_leader
        return Snapshot(now, values, up, tuple(faults), leader, due, limits)

    # -- publishing (publisher thread, or the loop thread) -------------------------------------------------------------
    def _run(self) -> None:
        while self._running:
            self._event.wait(0.5)
            self._event.clear()
            with self._lock:
                snap, self._slot = self._slot, None
            if snap is not None:
                try:
                    self._publish(snap)
                except Exception:   # a bug here must not end the state for everyone
                    log.exception("state publisher failed")

    def _publish(self, snap: Snapshot) -> None:
        enc = self._encode(snap)
        for sub in snap.due:
            if not sub.active:
                continue
            sub.offered += 1
            try:
                sub.sink(enc)
            except Exception:
                self.sink_errors += 1
                if self.sink_errors <= 10:
                    log.exception("state subscriber %s failed", sub.name or "?")

    def _encode(self, snap: Snapshot) -> EncodedState:
        loop, scales = self._loop, self._scales
        if loop is None or scales is None or self._text is None:
            raise StateUnavailable("the control loop is not running")
        with self._lock:
            self._seq += 1
            seq = self._seq
            self.states += 1
        v = snap.values            # the snapshot's own: converted in place
        newest = float(np.fmax.reduce(v[_PRESENT_AT]))     # NaN: nothing read yet
        stamp = round(newest + self._wall_offset, 6) if math.isfinite(newest) else None
        groups = {g.cfg.name: {"quat": list(loop.groups.quat_of(i, v[_COMMANDED]))}
                  for i, g in enumerate(loop.groups.groups)}
        unread = np.isnan(v[_PRESENT_AT])
        v -= scales.offset          # (x - offset) * scale: every row in the config's units
        v *= scales.scale
        np.subtract(snap.tick, v[_PRESENT_AT], out=v[_PRESENT_AT])      # its age
        np.copyto(v[_PRESENT], np.nan, where=unread)
        if scales.wheels:
            v[_PRESENT, scales.wheels] = v[_VELOCITY, scales.wheels]
        # Six decimals: microseconds of age, far below any servo's resolution in either unit.
        np.round(v, 6, out=v)
        np.copyto(v, np.nan, where=np.isinf(v))
        online = snap.up & (v[_PRESENT_AT] <= self._stale_after(loop))
        tails = self._tails_for(online, snap.faults, snap.protection)
        if loop.leaders:
            tails = list(tails)
            for k in np.flatnonzero(loop.leaders.driven):
                tails[k] += leader_field(snap.leader[k])
        text = self._text.encode(seq, stamp, loop.config.daemon.units, v.T, tails, groups)
        enc = EncodedState(seq, stamp, snap.tick, text, b'{"state":' + text + b"}\n")
        self._latest = enc
        return enc

    def _tails_for(self, online: np.ndarray, faults: tuple[tuple[str, ...], ...],
                   protection: tuple[str, ...]) -> list[str]:
        """Per joint, the text after its numbers ("online" up to the load-limit members):
        made again only when one of them changed, which is rare from one state to the next."""
        key = (online.tobytes(), faults, protection)
        if key != self._tails_key:
            base = [tail(ok, f) for ok, f in zip(online.tolist(), faults)]
            self._tails = [b + p for b, p in zip(base, protection or (NO_LIMITS,) * len(base))]
            self._tails_key = key
        return self._tails

    def _stale_after(self, loop: LoopView) -> np.ndarray:
        """Per joint, the age of its last read beyond which it counts as offline (cached
        per config: a reload may change the buses' feedback rates)."""
        config = loop.config
        if self._stale_for is not config:
            rate = {b.name: b.feedback_hz for b in config.buses}
            self._stale = np.array([max(OFFLINE_AFTER_PERIODS / rate.get(j.bus, 1.0), OFFLINE_AFTER_MIN)
                                    for j in config.joints])
            self._stale_for = config
        return self._stale

    # -- the newest state (any thread) ---------------------------------------------------------------
    def latest(self) -> EncodedState | None:
        """The newest state produced, or None before the first."""
        return self._latest

    def fresh(self, max_age: float | None = None) -> EncodedState | None:
        """The newest state if it is as fresh as the subscriptions make states (no older
        than the fastest one's period, or a loop period when nobody subscribes), or than
        ``max_age`` seconds when given, else None."""
        loop, latest = self._loop, self._latest
        if loop is None or latest is None:
            return None
        if max_age is None:
            period = min((s.period for s in self._subs if not s.once), default=loop.period)
            max_age = max(period, loop.period) + self._half_tick
        if self._clock() - latest.tick <= max_age:
            return latest
        return None

    def request(self, sink: Sink, name: str = "", max_age: float | None = None) -> None:
        """``sink`` gets one state: the fresh one now (see :meth:`fresh`), else the one the
        loop produces at its next tick. A state produced for it is one more ``seq`` for
        everyone; a fresh one is shared, so a subscriber asking in between sees no gap.
        StateUnavailable before the loop runs."""
        loop = self._loop
        if loop is None:
            raise StateUnavailable("the control loop is not running yet")
        latest = self.fresh(max_age)
        if latest is not None:
            sink(latest)
            return
        sub = Subscription(name, sink, 1.0 / loop.period, -math.inf, once=True)
        with self._lock:
            self._subs = (*self._subs, sub)

    def get(self, timeout: float = 1.0, max_age: float | None = None) -> EncodedState:
        """A state, waiting at most ``timeout`` for the next tick's (see :meth:`request`).
        Not from the loop thread, which would wait for itself. StateUnavailable before the
        loop runs or when no tick came."""
        got: list[EncodedState] = []
        done = threading.Event()

        def take(state: EncodedState) -> None:
            got.append(state)
            done.set()

        self.request(take, "get", max_age)
        if not done.wait(timeout):
            raise StateUnavailable(f"no state within {timeout:g} s: the control loop is not ticking")
        return got[0]

    def latest_state_json(self, max_age: float | None = None) -> bytes | None:
        """The JSON of a fresh state (the value under "state", see :meth:`get`); None before
        the loop runs. Not from the loop thread."""
        try:
            return self.get(max_age=max_age).json
        except StateUnavailable:
            return None

    # -- status ---------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        subs = self._subs
        return {
            "subscribers": sum(1 for s in subs if not s.once),
            "states": self.states,
            "sent": self._gone_sent + sum(s.sent for s in subs),
            "skipped": self._gone_skipped + sum(s.skipped for s in subs),
            "dropped": self.dropped,
            "superseded": self.superseded,
        }


def check_rate(value: object, limit: float | None) -> float:
    """``value`` as a subscription rate, 1 .. ``limit`` (the loop rate) states per second;
    ValueError saying why not (the caller names the field)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"expected a number of states per second, got {json.dumps(value)}")
    top = limit if limit is not None else math.inf
    if not 1.0 <= value <= top:
        raise ValueError(f"must be between 1 and the loop rate ({top:g}), got {value!r}")
    return float(value)
