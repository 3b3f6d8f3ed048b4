"""Leader arms as a target input: leader servo readings in, joint targets into the inbox.

Every ``[[leader]]`` entry names a hand-moved servo on a leader bus and the joint it drives.
At start each leader bus is brought up (models known or asked by ping, present positions read,
torque off) and given a worker: a :class:`~..workers.leader.LeaderWorker` thread, or, where
the bus's ``worker`` setting resolves to a process as a follower bus's would, a
:class:`~..workers.leader_process.LeaderProcessWorker` whose readings the loop thread takes
at the start of each tick (:meth:`LeaderInput.poll`). From then on each of its reads becomes
one target message, timestamped with the read's time, put into the same inbox as every
other input. So the follower, limits, caps, stale handling and groups treat a leader
like any stream: a leader servo that stops answering sends nothing, its joint goes stale and
holds; when it answers again the joint moves from where it is along its dynamics.

A leader angle is the leader servo's calibrated angle (its own ``offset``, ``invert``),
taken 1:1 as the joint's target, or, with ``range = [a, b]``, mapped linearly so that ``a``
is the joint's ``min`` and ``b`` its ``max`` (and held at the ends beyond them). With
``[daemon] leader_priority`` a joint whose leader answered within ``stale_after`` takes no
target from another input (:meth:`TargetInbox.claim`).

Between the reading and the inbox sits the leader's ``smoothing`` prefilter
(:mod:`.leader_filter`): range mapping, then the joint's limits, then the filter, so what the
inbox gets is within the limits and smooth. ``status``/``values`` show the leader's mapped
angle before the filter: what the hand did, the action a recorder pairs with the follower's
observation; the follower's own commanded angle shows the smoothing.
"""
from __future__ import annotations

import logging
import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from servoflow.config.schema import LeaderConfig, RobotConfig
from servoflow.drivers.errors import BusError

from ..workers.factory import WorkerSetup, worker_priority
from ..workers.leader import LeaderWorker, ReadOnlyBus
from ..workers.leader_process import LeaderProcessWorker
from .leader_filter import LeaderFilter
from .startup import START_READ_ATTEMPTS, StartupError, joint_units
from .targets import TargetInbox, TargetMessage

log = logging.getLogger(__name__)

# Sync reads timed at start to learn how fast the wire lets a leader bus be read.
RATE_PROBES = 5
# How long past its deadline a tick waits for the reading a worker process timed for it
# (a share of the period, at most LATE_WAIT_MAX): a read that ends that little late costs
# its lateness instead of the period until the next tick. On the 2-core bench host half of
# the reads that missed their tick at 500 Hz did so by under 0.4 ms (bench/README.md,
# "Leader-arm teleoperation"); the wait delays that tick's goals by as much, so it is short.
LATE_WAIT_SHARE = 0.25
LATE_WAIT_MAX = 0.0005


def map_angle(angle: float, span: tuple[float, float] | None, lo: float, hi: float) -> float:
    """A leader angle as its joint's target: 1:1 (``span`` None) or ``span`` onto [lo, hi]."""
    if span is None:
        return angle
    a, b = span
    u = min(max((angle - a) / (b - a), 0.0), 1.0)
    return lo + u * (hi - lo)


class LeaderBus:
    """One leader bus: its entries, their joints (indices) and servo ids, and its worker."""

    def __init__(self, name: str, entries: Sequence[LeaderConfig], joints: Sequence[int]) -> None:
        self.name = name
        self.entries = tuple(entries)
        self.joints = np.array(joints, dtype=np.intp)
        self.ids = tuple(e.id for e in entries)
        self.units: list[Any] = []
        self.worker: LeaderWorker | LeaderProcessWorker | None = None
        self.read_s = math.nan          # one sync read's duration, measured at start
        self.rate_hz = math.nan         # the read rate that allows


class LeaderInput:
    """The config's leaders, from bring-up to their targets (see the module docstring)."""

    def __init__(self, config: RobotConfig, inbox: TargetInbox, *, period: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.inbox = inbox
        self.period = period
        self.clock = clock
        self.stale_after = float(config.daemon.stale_after)
        self.priority = bool(config.daemon.leader_priority)
        names = [j.name for j in config.joints]
        n = len(names)
        self.buses: list[LeaderBus] = []
        for bus in config.buses:
            entries = config.leaders_on(bus.name)
            if entries:
                self.buses.append(LeaderBus(bus.name, entries, [names.index(e.joint) for e in entries]))
        # Per joint (NaN / False where no leader drives it): the last leader target given,
        # when it was read, and whether the leader holds the joint (leader_priority).
        self.value = np.full(n, np.nan)
        self.read_at = np.full(n, np.nan)
        self.driven = np.zeros(n, dtype=bool)
        self._claimed = np.zeros(n, dtype=bool)
        for lb in self.buses:
            self.driven[lb.joints] = True
        self._processes: tuple[LeaderProcessWorker, ...] = ()   # the workers polled each tick
        self._waits: tuple[bool, ...] = ()        # per worker process: its bus reads at the loop rate
        self.late_wait = min(LATE_WAIT_SHARE * period, LATE_WAIT_MAX)
        self.poll_errors = 0
        self._lo = np.array([j.min for j in config.joints])
        self._hi = np.array([j.max for j in config.joints])
        self._wraps = np.array([j.period is not None for j in config.joints])
        smoothing = [0.0] * n
        for e in config.leaders:
            smoothing[names.index(e.joint)] = float(e.smoothing)
        self.filter = LeaderFilter(smoothing, [j.period for j in config.joints])

    def __bool__(self) -> bool:
        return bool(self.buses)

    # -- start / stop ---------------------------------------------------------------------
    def prepare(self, buses: Mapping[str, Any]) -> None:
        """Bring every leader bus up before any follower servo is touched: each servo's
        model, a first reading and torque off; StartupError when a leader does not answer.
        The read rate each bus allows is measured and stated."""
        for lb in self.buses:
            bus = buses[lb.name]
            known: dict[str, Any] = {}
            try:
                lb.units = [joint_units(self.config, _as_joint(e, self.config), bus, known)
                            for e in lb.entries]
            except BusError as exc:
                raise StartupError(f"leader bus {lb.name!r}: {exc}") from exc
            try:
                bus.set_torque(lb.ids, False)
            except BusError as exc:
                raise StartupError(f"leader bus {lb.name!r}: could not switch torque off: {exc}") from exc
            self._probe(lb, bus)

    def _probe(self, lb: LeaderBus, bus: Any) -> None:
        durations: list[float] = []
        missing: set[int] = set(lb.ids)
        for _ in range(max(START_READ_ATTEMPTS, RATE_PROBES)):
            t0 = self.clock()
            try:
                result = bus.read_positions(lb.ids)
            except BusError:
                continue
            durations.append(self.clock() - t0)
            missing = set(result.missing)
            if not missing and len(durations) >= RATE_PROBES:
                break
        if missing:
            joints = [e.joint for e in lb.entries if e.id in missing]
            raise StartupError(
                f"leader bus {lb.name!r}: no present position from servo(s) "
                f"{', '.join(map(str, sorted(missing)))} (leaders of {', '.join(joints)}); "
                "refusing to start with a leader that does not answer")
        lb.read_s = statistics.median(durations)
        rate = self.config.daemon.rate_hz
        lb.rate_hz = rate if lb.read_s <= self.period else 1.0 / lb.read_s
        if lb.rate_hz < rate:
            log.warning("leader bus %s: %d servo(s) read at about %.0f Hz, below the loop's %g Hz: "
                        "one sync read takes %.2f ms", lb.name, len(lb.ids), lb.rate_hz, rate, lb.read_s * 1e3)
        else:
            log.info("leader bus %s: %d servo(s) read at the loop rate, %g Hz (one sync read "
                     "takes %.2f ms)", lb.name, len(lb.ids), rate, lb.read_s * 1e3)

    def launch(self, setup: WorkerSetup) -> None:
        """Fork the worker processes of the leader buses that take one (the follower's
        rule, :meth:`WorkerSetup.takes_process`) and wait until each has its port open;
        before the loop's schedule starts, so their start-up makes no tick late. StartupError
        when one does not come up."""
        priority = worker_priority(setup.clock)
        launched: list[LeaderProcessWorker] = []
        waits: list[bool] = []
        for lb in self.buses:
            if not setup.takes_process(lb.name):
                continue
            spec = setup.specs[lb.name]
            models = {e.id: str(u.model.name) for e, u in zip(lb.entries, lb.units)}
            worker = LeaderProcessWorker(lb.name, replace(spec, models=models), lb.ids, period=self.period,
                                         on_read=lambda pos, at, lb=lb: self.on_read(lb, pos, at),
                                         realtime_priority=priority, forkserver=setup.forkserver)
            lb.worker = worker
            worker.launch()
            launched.append(worker)
            # a bus read slower than the loop has no reading timed for every tick to wait for
            waits.append(lb.rate_hz >= self.config.daemon.rate_hz)
        for worker in launched:
            try:
                worker.wait_ready()
            except BaseException as exc:
                raise StartupError(f"leader bus {worker.name!r}: worker process: {exc}") from exc
        self._processes = tuple(launched)
        self._waits = tuple(waits)

    def start(self, buses: Mapping[str, Any], *, threaded: bool, deadline: Callable[[], float] | None,
              schedule: tuple[float, float] | None = None, realtime_priority: int | None = None) -> None:
        """Every leader bus reading from now on, timed to the loop's deadlines: ``deadline``
        gives the next one to a thread worker, ``schedule`` (start, period) lets a worker
        process work them out (``threaded=False``: a thread worker reads only when
        :meth:`service` is called, once a tick)."""
        for lb in self.buses:
            if isinstance(lb.worker, LeaderProcessWorker):
                if schedule is None:
                    raise ValueError("a leader worker process needs the loop's schedule")
                lb.worker.begin(*schedule)
                continue
            worker = LeaderWorker(lb.name, ReadOnlyBus(buses[lb.name]), lb.ids, period=self.period,
                                  on_read=lambda pos, at, lb=lb: self.on_read(lb, pos, at),
                                  clock=self.clock, deadline=deadline if threaded else None,
                                  realtime_priority=realtime_priority)
            lb.worker = worker
            if threaded:
                worker.start()

    def poll(self, deadline: float = math.nan) -> None:
        """The readings the leader worker processes sent since the last tick, into the inbox
        (the loop thread, at the start of the tick for ``deadline``, before it takes
        targets); a reading timed for this tick and not yet come is waited for until
        :attr:`late_wait` past the deadline (none when ``deadline`` is NaN)."""
        for worker, waits in zip(self._processes, self._waits):
            wait = min(deadline + self.late_wait - self.clock(), self.late_wait) if waits else 0.0
            try:
                worker.poll(wait if wait > 0.0 else 0.0)
            except Exception:   # a reading that breaks the mapping must not stop the robot's loop
                self.poll_errors += 1
                if self.poll_errors <= 10:
                    log.exception("leader bus %s: a reading could not be taken", worker.name)

    def service(self) -> None:
        for lb in self.buses:
            if isinstance(lb.worker, LeaderWorker):
                lb.worker.service()

    def stop(self) -> None:
        for lb in self.buses:
            if lb.worker is not None:
                lb.worker.stop()

    # -- readings -> targets (a leader worker thread, or the loop thread for a process) ------
    def on_read(self, lb: LeaderBus, positions: Mapping[int, int], at: float) -> None:
        targets: dict[str, float] = {}
        clamped: list[str] = []
        for pos, e in enumerate(lb.entries):
            ticks = positions.get(e.id)
            if ticks is None:
                continue
            k = int(lb.joints[pos])
            angle = map_angle(lb.units[pos].from_ticks(int(ticks)), e.range, self._lo[k], self._hi[k])
            self.value[k] = angle
            # back after a silence the loop called stale: start the filter at the reading
            comeback = not (at - self.read_at[k] <= self.stale_after)
            self.read_at[k] = at
            if not self._wraps[k] and not self._lo[k] <= angle <= self._hi[k]:
                # the loop clamps it; clipped here it also stays within the inbox's one-turn rule
                angle = min(max(angle, self._lo[k]), self._hi[k])
                clamped.append(e.joint)
            angle = self.filter.reset(k, angle, at) if comeback else self.filter.update(k, angle, at)
            if not self._wraps[k]:
                # a filter moving fast towards a limit may overshoot it a little
                angle = min(max(angle, self._lo[k]), self._hi[k])
            targets[e.joint] = angle
        if self.priority:
            self._update_claims(lb, at)
        if targets:
            self.inbox.put(TargetMessage(targets, {}, {}, at, f"leader {lb.name}", tuple(clamped)),
                           leader=True)

    def _update_claims(self, lb: LeaderBus, now: float) -> None:
        """A joint is the leader's while its leader servo answered within stale_after."""
        idx = lb.joints
        online = (now - self.read_at[idx]) <= self.stale_after
        if (online != self._claimed[idx]).any():
            self._claimed[idx] = online
            self.inbox.claim(idx[online].tolist(), True)
            self.inbox.claim(idx[~online].tolist(), False)

    # -- status (any thread) ----------------------------------------------------------------
    def values(self, now: float) -> np.ndarray:
        """Per joint, the target its leader gives, NaN where no leader drives it or its
        leader has not answered within stale_after."""
        with np.errstate(invalid="ignore"):
            fresh = (now - self.read_at) <= self.stale_after
        return np.where(fresh, self.value, np.nan)

    def status(self, now: float) -> list[dict[str, Any]]:
        out = []
        for lb in self.buses:
            w = lb.worker
            for pos, e in enumerate(lb.entries):
                k = int(lb.joints[pos])
                at = self.read_at[k]
                age = now - at if at == at else None
                out.append({
                    "joint": e.joint, "bus": lb.name, "id": e.id,
                    "angle": _num(lb.units[pos].from_ticks(int(w.present[pos])))
                    if w is not None and w.present_at[pos] == w.present_at[pos] else None,
                    "target": _num(self.value[k]) if at == at else None,
                    "age": _num(age) if age is not None else None,
                    "online": age is not None and age <= self.stale_after,
                    "priority": bool(self._claimed[k]),
                })
        return out

    def buses_status(self) -> list[dict[str, Any]]:
        out = []
        for lb in self.buses:
            w = lb.worker
            if w is None:
                continue
            c = w.counters
            out.append({
                "name": lb.name, "role": "leader", "up": w.up, "reads": c.reads,
                "read_errors": c.read_errors, "missing_replies": c.missing_replies,
                "torque_offs": c.torque_offs, "last_error": c.last_error,
                "read_hz": round(w.rate, 1), "read_ms": w.read_time.summary().as_dict(1e3),
                "writes": 0,
            })
            if isinstance(w, LeaderProcessWorker):
                out[-1].update(late_taken=w.late_taken, late_missed=w.late_missed, restarts=w.restarts)
        return out


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _as_joint(e: LeaderConfig, config: RobotConfig) -> Any:
    """What :func:`~.startup.joint_units` needs of a servo, for a leader servo."""
    from servoflow.config.schema import JointConfig

    joint = config.joint(e.joint)
    return JointConfig(name=f"leader of {e.joint}", bus=e.bus, id=e.id, model=e.model, min=joint.min,
                       max=joint.max, offset=e.offset, invert=e.invert, f=joint.f, zeta=joint.zeta,
                       r=joint.r)
