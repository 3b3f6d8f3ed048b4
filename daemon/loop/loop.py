"""The control loop: targets in, smooth goal positions out, one sync write per bus per tick.

:meth:`ControlLoop.tick` runs on absolute deadlines (:mod:`.scheduler`) and reads top to
bottom:

1. run what other threads queued (live tuning, signals: they never touch state while a
   tick is computing), and serve the socket inputs when the loop thread serves them;
2. move the limits that close in on a joint found outside them (:mod:`.limit_ramps`);
3. take the targets the inbox collected since the previous tick (leader arms' readings
   among them, :mod:`.leaders`), clamped to the limits; a joint whose stream has been
   silent for ``stale_after`` seconds holds its last target (a wheel, whose target is a
   velocity, slows to 0 instead);
4. shape them: the target shaper (:mod:`.stream`) gives this tick's target and velocity;
5. advance the follower (and the orientation groups) by the measured T;
6. limit: clamp, cap and brake, without wind-up (:mod:`.limits`), then the load and heat
   protection of the joints that ask for it (:mod:`.protection`);
7. post: goal ticks, one snapshot per bus to that bus's worker (:mod:`..workers.factory`),
   which does the sync write; the loop never waits for a port;
8. account: tick count and rate, the tick observers, garbage collection in the slack.

Start-up (:mod:`.startup`) reads every servo's present position and starts the follower
there, holding it until the first target arrives (no jump at start); a servo outside its
joint's limits is brought inside at the joint's approach speed, as after a reconnect.
"""
from __future__ import annotations

import concurrent.futures
import logging
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from servoflow.config.schema import LOOP_INPUTS_HZ, DaemonConfig, RobotConfig, default_approach_velocity

from ..workers.bus_plan import bus_plans
from ..workers.process import BusSpec, ProcessBusWorker
from ..workers.thread import GoalMailbox
from ..base.clock import Clock, RealClock
from ..motion.follower import SecondOrderFollower
from ..workers.forkserver import ForkServer
from .gcpolicy import GcPolicy
from .goal_ticks import GoalTicks
from .groups import OrientationGroups
from .leaders import LeaderInput
from .limits import Correction, JointLimits
from .protection import Protection
from .loop_status import loop_status, present_angles
from .scheduler import Scheduler
from .startup import StartupError, hold_with_torque
from .startup import present_angles as read_present_angles
from ..motion.shaper import TargetShaper
from .targets import InboxSnapshot, TargetInbox
from ..workers.factory import Worker, WorkerSetup, WorkerStartError, start_workers, worker_priority
from ..motion.wrap import Periods

__all__ = ["INPUT_PASS_SHARE", "ControlLoop", "StartupError", "inputs_in_loop"]

log = logging.getLogger(__name__)

# Share of a period the loop thread may spend serving socket inputs in one tick (when it
# serves them): decoding and checking a message of 12 targets takes about 0.04 ms.
INPUT_PASS_SHARE = 0.25


class ControlLoop:
    """One robot's control loop. See the module docstring.

    ``buses`` maps bus names to open :class:`servoflow.drivers.bus.Bus` objects (the loop
    uses them for start-up; ``bus_specs`` say how a worker process opens its own connection
    for a bus whose config asks for ``worker = "process"``); ``units``
    (joint name -> ``JointUnits``) is built from the models at :meth:`start` when not given.
    With ``threaded=False`` the bus workers are serviced synchronously inside :meth:`tick`
    (deterministic tests on a simulated clock); the daemon always runs them threaded.
    :meth:`start` raises :class:`~.startup.StartupError` when it cannot start safely.
    """

    def __init__(
        self,
        config: RobotConfig,
        buses: Mapping[str, Any],
        inbox: TargetInbox,
        *,
        clock: Clock | None = None,
        units: Mapping[str, Any] | None = None,
        threaded: bool = True,
        gc_policy: GcPolicy | None = None,
        bus_specs: Mapping[str, BusSpec] | None = None,
        forkserver: ForkServer | None = None,
    ) -> None:
        self.config = config
        self.buses = dict(buses)
        # How a worker process reopens each bus; buses without one (objects handed in, a
        # mock) are worked by threads.
        self.bus_specs = dict(bus_specs or {})
        self.forkserver = forkserver    # shared by the worker processes (None: one each)
        self.inbox = inbox
        self.clock: Clock = clock if clock is not None else RealClock()
        self.threaded = threaded
        self.gc = gc_policy if gc_policy is not None else GcPolicy(enabled=threaded)
        joints = config.joints
        self.names: tuple[str, ...] = tuple(j.name for j in joints)
        if tuple(inbox.schema.joint_names) != self.names:
            raise ValueError("inbox schema joints differ from the config's joints (order matters)")
        n = self.n = len(joints)
        self.period = 1.0 / config.daemon.rate_hz
        self.stale_after = float(config.daemon.stale_after)
        self._units: dict[str, Any] = dict(units) if units is not None else {}
        self.periods = Periods.of([j.period for j in joints], n)
        self.limits = JointLimits(joints, self.periods, default_approach_velocity(config.daemon.units))
        # Per joint (preallocated; the tick path only writes into these).
        self.target = np.zeros(n)
        self.target_velocity = np.full(n, np.nan)
        self.target_at = np.full(n, -np.inf)      # receive time of each joint's latest target
        self.received_first = np.zeros(n, dtype=bool)
        self.commanded = np.zeros(n)
        self.commanded_velocity = np.zeros(n)
        self.active = np.ones(n, dtype=bool)      # joints being commanded
        self.ticks_out = np.zeros(n, dtype=np.int64)
        # Wheels: target and command are velocities, and a stale stream stops them.
        self.wheels = np.array([j.wheel for j in joints], dtype=bool)
        self._any_wheel = bool(self.wheels.any())
        self._stale_wheels = np.zeros(n, dtype=bool)
        #: joint name -> words, for servos whose own limits are narrower (found at start)
        self.servo_warnings: dict[str, str] = {}
        self._goal_ticks = GoalTicks(n)
        self._fix = Correction(n)
        self._init_target_state(n)
        self.follower, self.groups, self.shaper = self._motion(config)
        self.plans = bus_plans(config)
        self.workers: dict[str, Worker] = {}
        # The leader buses' readings, as targets into the inbox (.leaders).
        self.leaders = LeaderInput(config, inbox, period=self.period, clock=self.clock.monotonic)
        self._process_workers: tuple[ProcessBusWorker, ...] = ()
        self._deferred_wakes: tuple[GoalMailbox, ...] = ()    # of the thread workers (start)
        self._late_wakes: list[Callable[[], None]] = []        # wake_after_tick, this tick's
        self.scheduler: Scheduler | None = None
        self.protection: Protection | None = None   # set at start when a joint asks for it
        self._pending: deque[tuple[Callable[[], Any], concurrent.futures.Future[Any]]] = deque()
        # Called with the tick time after every tick, on the loop thread (safety supervisor,
        # watchdog, live tuning): they may change loop state without locks.
        self.tick_observers: list[Callable[[float], None]] = []
        # Socket inputs served here (InputManager.serve_pass), given this tick's budget in
        # seconds; None when a thread of their own serves them.
        self.input_pass: Callable[[float], int] | None = None
        self.input_budget = INPUT_PASS_SHARE * self.period
        self._started = False
        self._stopping = False
        self._init_counters()

    def _init_counters(self) -> None:
        self.ticks = 0
        self.rate = 0.0                    # ticks per second, over about the last second
        self._rate_t0 = 0.0
        self._rate_n = 0
        self.messages = 0                  # target messages taken from the inbox
        self.stale = True                  # every joint's stream is stale
        self.input_pass_errors = 0
        self._observer_errors = 0

    def _init_target_state(self, n: int) -> None:
        """Which joints got a target this tick, which are stale, which the loop holds."""
        self._inbox_seen = 0                      # the inbox's message count at the last drain
        self._fresh = np.zeros(n, dtype=bool)     # a new target this tick
        self._any_fresh = False
        self._stale = np.ones(n, dtype=bool)      # silent for longer than stale_after
        self._any_stale = True
        self._newest = -math.inf                  # newest and oldest of target_at
        self._oldest = -math.inf
        self._hold = np.zeros(n, dtype=bool)      # targets set by the loop itself (hold_at)
        self._any_hold = False
        self._released = np.zeros(n, dtype=bool)  # joints an orientation group let go
        self._clipped_targets = np.zeros(n)
        self._target_age = np.zeros(n)

    def _motion(self, config: RobotConfig) -> tuple[SecondOrderFollower, OrientationGroups, TargetShaper]:
        joints, integrator = config.joints, config.daemon.integrator
        follower = SecondOrderFollower(
            [j.f for j in joints], [j.zeta for j in joints], [j.r for j in joints], 0.0,
            integrator=integrator, period=[j.period for j in joints],
        )
        if integrator not in SecondOrderFollower.JITTER_SAFE:
            # The loop measures T every tick, so T always jitters; these schemes are only
            # stable at a fixed T (docs/design/follower.md, "Stability facts").
            log.warning("integrator %r is not bounded when the tick period jitters; "
                        "use one of %s on a robot", integrator, ", ".join(SecondOrderFollower.JITTER_SAFE))
        groups = OrientationGroups(config.groups, self.names, units=config.daemon.units,
                                   lo=self.limits.lo, hi=self.limits.hi, integrator=integrator)
        shaper = TargetShaper(
            self.n, config.daemon.target_mode,  # type: ignore[arg-type]
            wrap=[j.period if j.period is not None else np.nan for j in joints],
        )
        return follower, groups, shaper

    # -- start / stop ------------------------------------------------------------------------
    def start(self) -> None:
        """Read where every servo is, start the follower there, switch torque on, go."""
        if self._started:
            return
        self.leaders.prepare(self.buses)     # torque off, before a follower servo is touched
        present = read_present_angles(self.config, self.plans, self.buses, self._units, self.servo_warnings,
                                      clock=self.clock)
        self._goal_ticks.set_units([self._units[name] for name in self.names])
        self._start_from(present)
        self._to_ticks(self.commanded)
        hold_with_torque(self.config, self.plans, self.buses, self._units, self.ticks_out)
        setup = WorkerSetup(self.config, self.clock, self.period, self.threaded, self.bus_specs,
                            self.forkserver)
        try:
            self.workers = start_workers(setup, self.plans, self.buses,
                                         lambda k: str(self._units[self.names[k]].model.name), self.ticks_out)
        except WorkerStartError as exc:
            raise StartupError(str(exc)) from exc
        self._process_workers = tuple(w for w in self.workers.values() if isinstance(w, ProcessBusWorker))
        # A worker thread needs the interpreter's lock, which the loop thread holds until it
        # sleeps: woken at the post, it would only wait for the lock (two more context
        # switches a tick). Woken at the end of the tick,
        # it starts as the loop thread lets go, with the goals as early on the wire as before.
        self._deferred_wakes = tuple(w.mailbox for w in self.workers.values()
                                     if self.threaded and not isinstance(w, ProcessBusWorker))
        for mailbox in self._deferred_wakes:
            mailbox.defer_wake = True
        self.leaders.launch(setup)           # their processes up before the schedule starts
        self.protection = Protection.of(self)
        prepare = getattr(self.clock, "prepare_thread", None)
        if prepare is not None:
            prepare()
        self.gc.start(self.clock.monotonic())    # the start-up heap is frozen from here
        self.scheduler = Scheduler(self.period, self.clock, start=self.clock.monotonic())
        self._rate_t0 = self.scheduler.next_deadline
        sched = self.scheduler
        self.leaders.start(self.buses, threaded=self.threaded, deadline=lambda: sched.next_deadline,
                           schedule=(sched.next_deadline, self.period),
                           realtime_priority=worker_priority(self.clock))
        self._started = True
        log.info("control loop started: %d joints on %d bus(es) at %g Hz",
                 self.n, len(self.plans), self.config.daemon.rate_hz)

    def _start_from(self, present: np.ndarray) -> None:
        """Command, target, follower, groups and shaper all at the servos' ``present``
        positions; limits that do not hold a joint close in on it from there."""
        lim = self.limits
        self.commanded[:] = present
        outside = lim.clamped & ((present < lim.lo) | (present > lim.hi))
        for k in np.flatnonzero(outside):
            self.approach_limits(int(k), float(lim.lo[k]), float(lim.hi[k]), "starts at")
        self.target[:] = np.where(self.periods.wraps, present, np.clip(present, lim.lo, lim.hi))
        self.follower.reset(self.target, present, 0.0)
        self.groups.reset(present)
        self.shaper.reset(self.target, self.clock.monotonic())

    def stop(self) -> None:
        """Stop the workers (the last goals were written; torque stays on: hold)."""
        self._stopping = True
        self.leaders.stop()
        for worker in self.workers.values():
            worker.stop()
        self.gc.stop()
        release = getattr(self.clock, "release_threads", None)
        if release is not None:
            release()
        for _fn, fut in self._pending:
            fut.cancel()
        self._pending.clear()

    # -- commands from other threads -------------------------------------------------------
    def submit(self, fn: Callable[[], Any]) -> concurrent.futures.Future[Any]:
        """Run ``fn`` on the loop thread before the next tick; its result lands in the future."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if self._stopping:
            fut.set_exception(RuntimeError("the control loop is stopping"))
            return fut
        self._pending.append((fn, fut))
        return fut

    def _run_pending(self) -> None:
        pending = self._pending
        while pending:
            fn, fut = pending.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except Exception as exc:
                fut.set_exception(exc)

    def set_params(self, joint: str, *, f: float | None = None, zeta: float | None = None,
                   r: float | None = None) -> dict[str, float]:
        """Retune one joint live (call on the loop thread, e.g. via :meth:`submit`)."""
        k = self.index(joint)
        current = self.joint_params(joint)
        new = {"f": f, "zeta": zeta, "r": r}
        for key, value in new.items():
            if value is None:
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"{key}: expected a finite number, got {value!r}")
            current[key] = float(value)
        fvec, zvec, rvec = (np.array(self.follower.f, dtype=float, copy=True),
                            np.array(self.follower.zeta, dtype=float, copy=True),
                            np.array(self.follower.r, dtype=float, copy=True))
        fvec[k], zvec[k], rvec[k] = current["f"], current["zeta"], current["r"]
        self.follower.set_params(f=fvec, zeta=zvec, r=rvec)
        return current

    def joint_params(self, joint: str) -> dict[str, float]:
        k = self.index(joint)
        f = self.follower
        return {"f": float(f.f[k]), "zeta": float(f.zeta[k]), "r": float(f.r[k])}

    def index(self, joint: str) -> int:
        try:
            return self.names.index(joint)
        except ValueError:
            raise KeyError(f"unknown joint {joint!r} (joints: {', '.join(self.names)})") from None

    def units_of(self, joint: str) -> Any:
        """The joint's ``JointUnits`` (angle <-> ticks), known once the loop has started."""
        return self._units[joint]

    # -- hooks for the safety policy, reloads and tuning (loop thread only) -------------------
    def _mask_of(self, joints: Sequence[int]) -> np.ndarray:
        mask = np.zeros(self.n, dtype=bool)
        mask[list(joints)] = True
        return mask

    def deactivate(self, joints: Sequence[int]) -> None:
        """Stop commanding these joints: their goals are no longer written (the servos keep
        the last goal they got). :meth:`restart_joints` brings them back."""
        self.active[list(joints)] = False

    def hold_at(self, joints: Sequence[int], angles: Sequence[float]) -> None:
        """Make ``angles`` the targets of ``joints`` (clamped to the limits) until the stream
        sends them a new one; the follower takes them there as it would any target (a park
        pose, a stale stream). The shaper is told too, so a later stream sample is measured
        from here and not from what it held before."""
        mask = self._mask_of(joints)
        values = np.array(angles, dtype=float)
        lo, hi = self.limits.clip_lo[list(joints)], self.limits.clip_hi[list(joints)]
        self.target[list(joints)] = np.minimum(np.maximum(values, lo), hi)
        self.shaper.on_sample(mask, self.target[mask], self.clock.monotonic())
        if self.groups.groups:
            self.groups.release(mask, self._released)
        self._hold |= mask
        self._any_hold = True

    def restart_joints(self, joints: Sequence[int], angles: Sequence[float]) -> None:
        """Restart joints from where their servos are (``angles``, from a present-position
        read): follower state, command and target all there, at rest, and commanded again.
        Nothing the joints missed while inactive is replayed."""
        idx = list(joints)
        if not idx:
            return
        values = np.array(angles, dtype=float)
        f = self.follower
        x, y, yd = np.array(f.x_prev), np.array(f.y), np.array(f.yd)
        x[idx], y[idx], yd[idx] = values, values, 0.0
        f.reset(x, y, yd)
        self.commanded[idx] = values
        self.commanded_velocity[idx] = 0.0
        ramps = self.limits.ramps
        for k in idx:
            # found outside its limits (moved by hand while away): brought in, not snapped
            self.approach_limits(k, float(ramps.final_lo[k]), float(ramps.final_hi[k]), "restarts at")
        self.hold_at(idx, values)
        self.active[idx] = True

    def set_limits(self, joint: int, lo: float, hi: float) -> None:
        """New limits for one joint, at once. The target is clamped into them; the command
        follows through the follower (:meth:`approach_limits` closes in on a joint that
        sits outside the new ones instead)."""
        self.limits.set_limits(joint, lo, hi, self.target)

    def approach_limits(self, joint: int, lo: float, hi: float, why: str = "at") -> None:
        """New limits for one joint (start, restart, a reload). When its command is outside
        them, they first widen to reach it and then close in at the joint's approach speed,
        carrying the joint (:mod:`.limit_ramps`) instead of clamping it inside in one write."""
        c = float(self.commanded[joint])
        if self.limits.approach_limits(joint, lo, hi, c, self.target):
            log.warning("joint %s: %s %.2f, outside its limits %g..%g: bringing it inside at %g/s",
                        self.names[joint], why, c, lo, hi, self.limits.approach[joint])

    def set_caps(self, joint: int, max_velocity: float | None, max_acceleration: float | None) -> None:
        """New velocity/acceleration caps for one joint (None = no cap)."""
        self.limits.set_caps(joint, max_velocity, max_acceleration)

    def set_approach(self, joint: int, approach_velocity: float | None) -> None:
        """New approach speed for one joint (None = the default), capped by its max_velocity."""
        if approach_velocity is None:
            value = default_approach_velocity(self.config.daemon.units)
        elif math.isfinite(approach_velocity) and approach_velocity > 0.0:
            value = float(approach_velocity)
        else:
            raise ValueError(f"joint {self.names[joint]}: approach_velocity must be > 0 or absent, "
                             f"got {approach_velocity!r}")
        self.limits.set_approach(joint, value)

    # -- the tick --------------------------------------------------------------------------
    def tick(self) -> None:
        """One period: the steps of the module docstring, in that order."""
        sched = self.scheduler
        if sched is None:
            raise RuntimeError("ControlLoop.tick() before start()")
        T = sched.wait()
        now = sched.now
        self._run_commands()
        if self.leaders:
            # leader readings from worker processes (or, unthreaded, read now) enter the
            # inbox before this tick takes its targets
            self.leaders.poll(sched.deadline)
            if not self.threaded:
                self.leaders.service()
        self.limits.close_in(T, self.target)
        self._take_targets(now)
        x, xd = self._shape(now)
        y = self._advance(T, x, xd)
        self._limit(y, T, x, xd, now)
        self._post(now)
        self._account(now, sched)
        self._wake_threads()

    def wake_after_tick(self, wake: Callable[[], None]) -> None:
        """Have ``wake`` (a thread of this process waiting for work the tick made) called at
        the end of the tick, after the bus workers' wake-up: woken earlier, the thread would
        only wait for the interpreter's lock, and could take it before the goal write."""
        self._late_wakes.append(wake)

    def _wake_threads(self) -> None:
        for mailbox in self._deferred_wakes:
            mailbox.wake()
        if self._late_wakes:
            wakes, self._late_wakes = self._late_wakes, []
            for wake in wakes:
                wake()

    def _run_commands(self) -> None:
        if self._pending:
            self._run_pending()
        if self.input_pass is not None:
            # before taking targets, so a message that came in during the last period moves
            # the joints in this tick, as it would from the input thread
            try:
                self.input_pass(self.input_budget)
            except Exception:  # the inputs' own guard missed it; the robot's loop goes on
                self.input_pass_errors += 1
                if self.input_pass_errors <= 10:
                    log.exception("input pass failed")

    def _take_targets(self, now: float) -> None:
        # Draining copies the inbox's arrays under its lock; skip it when nothing arrived.
        seen = self.inbox.counters.messages
        snap = self.inbox.drain() if seen != self._inbox_seen else None
        self._inbox_seen = seen
        if snap is not None and snap.messages:
            self._take(snap, now)
        elif self._any_fresh:
            self._fresh.fill(False)
            self._any_fresh = False
        self._mark_stale(now)

    def _take(self, snap: InboxSnapshot, now: float) -> None:
        self.messages += snap.messages
        changed = snap.target_changed
        # Clamp to limits (wrapping joints keep any angle); the inbox already refused
        # values beyond one turn outside the limits.
        # np.clip's Python wrapper costs more than the clipping (limits.clip): the bare ufuncs
        np.maximum(snap.targets, self.limits.clip_lo, out=self._clipped_targets)
        np.minimum(self._clipped_targets, self.limits.clip_hi, out=self._clipped_targets)
        np.copyto(self.target, self._clipped_targets, where=changed)
        np.copyto(self.target_at, snap.target_received, where=changed)
        np.copyto(self.target_velocity, snap.velocities, where=snap.velocity_changed)
        np.copyto(self._fresh, changed)
        if self._any_hold and changed.any():
            self._hold &= ~changed
            self._any_hold = bool(self._hold.any())
        if self.groups.groups:
            self._take_for_groups(snap, now)
        self._feed_shaper(changed, snap.target_received, now)
        self.received_first |= self._fresh
        self._any_fresh = bool(self._fresh.any())
        self._newest = float(self.target_at.max())
        self._oldest = float(self.target_at.min())

    def _take_for_groups(self, snap: InboxSnapshot, now: float) -> None:
        changed = snap.target_changed
        if changed.any() and self.groups.release(changed, self._released):
            # joints of a released group that got no target of their own hold the group's
            # last target, not what the shaper had before the group took over
            self._released &= ~changed
            if self._released.any():
                self.shaper.on_sample(self._released, self.target[self._released], now)
        if snap.orientation_changed.any():
            for k in np.flatnonzero(snap.orientation_changed):
                g = self.groups.groups[k]
                self.groups.set_target(int(k), snap.orientations[k], self.target, self.commanded)
                self.target_at[g.joints] = snap.orientation_received[k]
                self._fresh[g.joints] = True

    def _feed_shaper(self, changed: np.ndarray, received: np.ndarray, now: float) -> None:
        """Hand the new targets to the shaper, each with its own arrival time (the messages
        drained in one tick may have arrived at different times)."""
        if not changed.any():
            return
        times = received[changed]
        first = times[0]
        if (times == first).all():
            self.shaper.on_sample(changed, self.target[changed], min(float(first), now),
                                  self.target_velocity[changed])
            return
        for t in np.unique(times):
            sel = changed & (received == t)
            self.shaper.on_sample(sel, self.target[sel], min(float(t), now), self.target_velocity[sel])

    def _mark_stale(self, now: float) -> None:
        """A joint whose last target is older than stale_after holds it, without the
        feed-forward velocity it came with. Scalar checks cover the common cases (all
        fresh, all stale) without touching the arrays."""
        if now - self._oldest <= self.stale_after:
            if self._any_stale:
                self._stale.fill(False)
                self._any_stale = self.stale = False
        elif now - self._newest > self.stale_after:
            if not self.stale:
                self._stale.fill(True)
                self._any_stale = self.stale = True
        else:
            np.subtract(now, self.target_at, out=self._target_age)
            np.greater(self._target_age, self.stale_after, out=self._stale)
            self._any_stale = True
            self.stale = False

    def _shape(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """This tick's target and target velocity for the follower."""
        x, xd = self.shaper.at(now)
        if self._any_stale:
            np.copyto(x, self.target, where=self._stale)
            np.copyto(xd, 0.0, where=self._stale)
            if self._any_wheel:  # a wheel does not hold its last velocity: it slows to a stop
                np.logical_and(self._stale, self.wheels, out=self._stale_wheels)
                np.copyto(x, 0.0, where=self._stale_wheels)
        if self._any_hold:
            np.copyto(x, self.target, where=self._hold)
            np.copyto(xd, 0.0, where=self._hold)
        # An extrapolated target may overshoot the limits; the follower never chases past them.
        self.limits.keep_inside(x)
        return x, xd

    def _advance(self, T: float, x: np.ndarray, xd: np.ndarray) -> np.ndarray:
        y = self.follower.update(T, x, xd)
        if self.groups.any_active:
            self.groups.update(T, y)
        return y

    def _limit(self, y: np.ndarray, T: float, x: np.ndarray, xd: np.ndarray, now: float) -> None:
        """The follower's output ``y`` (a fresh array), within the limits and caps, becomes
        what is commanded. Where it changed, the follower is moved to match through
        ``reset`` (its y and yd are read-only views), so it continues from what the servo
        was told."""
        f, fix = self.follower, self._fix
        fix.begin(y, f.yd)
        driven = self.groups.driven if self.groups.any_active else None
        v = self.limits.command(y, T, x, xd, self.commanded, self.commanded_velocity, fix)
        if v is not None:
            np.copyto(self.commanded_velocity, v, where=self.active)
        if driven is not None:
            # group joints: the per-joint followers shadow what the group commands, so a
            # hand-over to per-joint targets continues smoothly
            np.copyto(fix.y, y, where=driven)
            np.copyto(fix.yd, self.commanded_velocity, where=driven)
            if (fix.changed & driven).any():
                self.groups.clamped(fix.changed, y)
            fix.changed |= driven
        if self.protection is not None:
            self.protection.apply(now, y, fix, self.commanded_velocity)
        if fix.changed.any():
            f.reset(f.x_prev, fix.y, fix.yd)
        np.copyto(self.commanded, y, where=self.active)

    def _to_ticks(self, angles: np.ndarray) -> None:
        """Angles -> goal ticks (:attr:`ticks_out`) for every joint at once."""
        self._goal_ticks.convert(angles, self.ticks_out)

    def _post(self, now: float) -> None:
        self._to_ticks(self.commanded)
        any_fresh = self._any_fresh
        # When the next input sample is due (a stale stream predicts nothing): the workers
        # keep their feedback reads out of the way of the write that will carry it.
        quiet = math.nan if self.stale else self.shaper.next_arrival()
        for plan in self.plans:
            idx = plan.joints
            # ndarray.take, not np.take: the function is a Python wrapper around the method,
            # a measurable share of a 200 Hz tick with a handful of joints
            self.ticks_out.take(idx, out=plan.goals)
            self.active.take(idx, out=plan.active)
            stamp = math.nan
            if any_fresh:
                # End-to-end latency is measured from the newest target this write is the
                # first to carry.
                self._fresh.take(idx, out=plan.fresh)
                if plan.fresh.any():
                    self.target_at.take(idx, out=plan.received)
                    stamp = float(np.maximum.reduce(plan.received, where=plan.fresh, initial=-math.inf))
            worker = self.workers[plan.name]
            worker.mailbox.post(plan.goals, plan.active, stamp, now, quiet)
            if not self.threaded:
                worker.service()
        for proc in self._process_workers:
            proc.poll()       # their reports, read here: no other thread takes the lock for them

    def _account(self, now: float, sched: Scheduler) -> None:
        self.ticks += 1
        if now - self._rate_t0 >= 1.0:
            self.rate = (self.ticks - self._rate_n) / (now - self._rate_t0)
            self._rate_t0 = now
            self._rate_n = self.ticks
        for observer in self.tick_observers:
            try:
                observer(now)
            except Exception:  # an observer bug must not stop the robot's loop
                self._observer_errors += 1
                if self._observer_errors <= 10:
                    log.exception("tick observer %r failed", observer)
        self.gc.maybe_collect(now, sched.slack())

    # -- status (any thread) ----------------------------------------------------------------------
    @property
    def workers_in_processes(self) -> bool:
        """Whether a bus worker runs in a process of its own (the others share this
        interpreter's lock with the loop thread)."""
        return bool(self._process_workers)

    def present_angles(self) -> np.ndarray:
        return present_angles(self)

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the control socket (:mod:`.loop_status`)."""
        return loop_status(self)


def inputs_in_loop(daemon: DaemonConfig) -> bool:
    """Whether the loop thread serves the socket inputs (``input_service``, "auto": by rate)."""
    return daemon.input_service == "loop" or (daemon.input_service == "auto"
                                              and daemon.rate_hz >= LOOP_INPUTS_HZ)
