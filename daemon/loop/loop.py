"""The control loop: targets in, smooth goal positions out, one sync write per bus per tick.

Per tick, on absolute deadlines (see :mod:`.scheduler`):

1. run commands queued by other threads (live tuning, signals) -- they never touch state
   while a tick is computing;
2. take what the inbox collected since the previous tick and clamp it to the joint limits;
3. feed the stream shaper (:mod:`.stream`, the stream-rate handling of the follower issue)
   and advance the follower by the measured T;
4. clamp the follower's output to the limits *without wind-up*: a clamped joint's follower
   state is moved onto the limit with its outward velocity removed, so it leaves the limit as
   soon as the target does instead of first unwinding an integrator that kept running;
5. apply the optional per-joint velocity and acceleration caps, writing what was actually
   commanded back into the follower state (again no wind-up); an acceleration-capped joint
   also brakes so as to stop on its limits within the cap. Then clamp once more -- the
   limits are the last word;
6. convert to ticks and post one goal snapshot per bus to that bus's worker thread
   (:mod:`.bus_worker`), which does the sync write; the loop never waits for a port.

Start-up reads every servo's present position and starts the follower there, holding it
until the first target arrives (no jump at start); a servo outside its joint's limits is
brought inside at the joint's approach speed (:mod:`.limit_ramps`), as after a reconnect.
A joint whose stream has been silent for ``stale_after`` seconds holds its last target.
"""
from __future__ import annotations

import concurrent.futures
import logging
import math
from collections import deque
from dataclasses import replace
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from servoflow.config.schema import (
    LOOP_INPUTS_HZ, PROCESS_WORKER_HZ, BusConfig, DaemonConfig, JointConfig, RobotConfig,
    default_approach_velocity,
)
from servoflow.drivers.errors import BusError, UnknownRegister

from ..workers.process import BusSpec, ProcessBusWorker
from ..workers.thread import BusWorker
from ..base.clock import Clock, RealClock
from ..base.errors import StartError
from ..motion.follower import SecondOrderFollower
from ..workers.forkserver import ForkServer
from .gcpolicy import GcPolicy
from .groups import OrientationGroups
from .limit_ramps import LimitRamps, stopping_speed
from .scheduler import Scheduler
from ..motion.shaper import TargetShaper
from .targets import TargetInbox

log = logging.getLogger(__name__)

START_READ_ATTEMPTS = 5
# Share of a period the loop thread may spend serving socket inputs in one tick (when it
# serves them): decoding and checking a message of 12 targets takes about 0.04 ms.
INPUT_PASS_SHARE = 0.25
# Share of a joint's acceleration cap that braking into its limits plans with. The rest
# absorbs tick jitter: the cap is checked per tick, and a tick shorter than the one before
# leaves less room to brake than planned; with 10 % kept, a tick up to 22 % shorter than
# its predecessor still brakes within the cap.
BRAKE_SHARE = 0.9
# Registers that give a servo its own motion profile, zeroed at start (0 = unlimited) unless
# the config keeps them: Dynamixel 2.0 profile velocity/acceleration, Dynamixel 1.0 moving
# speed, Feetech goal speed and acceleration.
PROFILE_REGISTERS: tuple[str, ...] = (
    "profile_velocity", "profile_acceleration", "moving_speed", "goal_speed", "acceleration",
)


class StartupError(StartError, RuntimeError):
    """The loop cannot start safely (a servo does not answer, an unknown model...)."""


class _BusPlan:
    """One bus's slice of the robot, with the buffers its per-tick snapshot is built in."""

    def __init__(self, name: str, joints: Sequence[int], ids: Sequence[int]) -> None:
        self.name = name
        self.joints = np.array(joints, dtype=np.intp)  # indices into the robot's joint order
        self.ids = tuple(int(i) for i in ids)
        m = len(self.ids)
        self.goals = np.zeros(m, dtype=np.int64)
        self.active = np.zeros(m, dtype=bool)
        self.received = np.zeros(m)
        self.fresh = np.zeros(m, dtype=bool)


class ControlLoop:
    """One robot's control loop. See the module docstring.

    ``buses`` maps bus names to open :class:`servoflow.drivers.bus.Bus` objects (the loop
    uses them for start-up; ``bus_specs`` say how a worker process opens its own connection
    for a bus whose config asks for ``worker = "process"``); ``units``
    (joint name -> ``JointUnits``) is built from the models at :meth:`start` when not given.
    With ``threaded=False`` the bus workers are serviced synchronously inside :meth:`tick`
    (deterministic tests on a simulated clock); the daemon always runs them threaded.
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
        n = len(joints)
        self.n = n
        self.period = 1.0 / config.daemon.rate_hz
        self.stale_after = float(config.daemon.stale_after)
        self._units: dict[str, Any] = dict(units) if units is not None else {}
        # Limits and caps as arrays (config units); +inf where a cap is absent.
        self.lo = np.array([j.min for j in joints], dtype=float)
        self.hi = np.array([j.max for j in joints], dtype=float)
        self.vmax = np.array([_cap(j.max_velocity) for j in joints], dtype=float)
        self.amax = np.array([_cap(j.max_acceleration) for j in joints], dtype=float)
        self.has_caps = bool(np.isfinite(self.vmax).any() or np.isfinite(self.amax).any())
        self.wrap = np.array([j.period is not None for j in joints], dtype=bool)
        self.wrap_period = np.array([j.period if j.period is not None else 0.0 for j in joints])
        self.clamped_joints = ~self.wrap
        self._any_wrap = bool(self.wrap.any())
        # Bounds for clamping: +-inf for wrapping joints, which are never clamped.
        self._clip_lo = np.where(self.wrap, -np.inf, self.lo)
        self._clip_hi = np.where(self.wrap, np.inf, self.hi)
        self._lo_max = float(self._clip_lo.max())
        self._hi_min = float(self._clip_hi.min())
        # State (preallocated; the tick path only writes into these).
        self.target = np.zeros(n)
        self.target_velocity = np.full(n, np.nan)
        self.target_at = np.full(n, -np.inf)   # receive time of each joint's latest target
        self.commanded = np.zeros(n)
        self.commanded_velocity = np.zeros(n)
        self.ticks_out = np.zeros(n, dtype=np.int64)
        self.active = np.ones(n, dtype=bool)    # joints being commanded
        self.received_first = np.zeros(n, dtype=bool)
        self.clamp_hits = np.zeros(n, dtype=np.int64)
        self.cap_hits = np.zeros(n, dtype=np.int64)
        self._y = np.zeros(n)
        self._v = np.zeros(n)
        self._v_want = np.zeros(n)
        self._v_lo = np.zeros(n)
        self._v_hi = np.zeros(n)
        self._neg_vmax = -self.vmax
        self._amax_mask = np.isfinite(self.amax)
        self._has_amax = bool(self._amax_mask.any())
        self.amax_finite = np.where(self._amax_mask, self.amax, 0.0)
        self.brake_amax = self.amax_finite * BRAKE_SHARE
        self._b_d = np.zeros(n)
        self._b_rel = np.zeros(n)
        self._b_lim = np.zeros(n)
        self._b_mask = np.zeros(n, dtype=bool)
        self._b_over = np.zeros(n, dtype=bool)
        # Braking into the limits (joints with an acceleration cap that are clamped).
        self._lb_joints = self._amax_mask & self.clamped_joints
        self._lb_top = np.zeros(n)       # their limits, +-inf for the other joints
        self._lb_bottom = np.zeros(n)
        self._lb_weight = np.zeros(n)    # 1.0 for them, 0.0 for the others
        self._lb_off = np.zeros(n, dtype=bool)
        self._lb_bounds()
        self._lb_d = np.zeros(n)
        self._lb_s = np.zeros(n)
        self._lb_t1 = np.zeros(n)
        self._lb_t2 = np.zeros(n)
        self._lb_lo = np.zeros(n, dtype=bool)
        self._lb_hi = np.zeros(n, dtype=bool)
        # Approach speed into the limits from outside them: as configured (or the default),
        # never above max_velocity.
        default = default_approach_velocity(config.daemon.units)
        self._approach_set = np.array([default if j.approach_velocity is None else j.approach_velocity
                                       for j in joints], dtype=float)
        self.approach = np.minimum(self._approach_set, self.vmax)
        self.ramps = LimitRamps(self.lo, self.hi, self.approach, self.amax, self.brake_amax, self._amax_mask)
        self._fresh = np.zeros(n, dtype=bool)
        self._any_fresh = False
        self._stale = np.ones(n, dtype=bool)
        self._any_stale = True
        self._newest = -math.inf
        self._oldest = -math.inf
        self._inbox_seen = 0
        self._capped = np.zeros(n, dtype=bool)
        self._released = np.zeros(n, dtype=bool)
        self._hold = np.zeros(n, dtype=bool)     # targets set by the loop itself (hold_at)
        self._any_hold = False
        self._touched = np.zeros(n, dtype=bool)
        self._fy = np.zeros(n)
        self._fyd = np.zeros(n)
        self._tmp2 = np.zeros(n)
        self._tmp3 = np.zeros(n)
        self._tmp = np.zeros(n)
        self._mask_hi = np.zeros(n, dtype=bool)
        self._mask_lo = np.zeros(n, dtype=bool)
        self.follower = SecondOrderFollower(
            [j.f for j in joints], [j.zeta for j in joints], [j.r for j in joints], 0.0,
            integrator=config.daemon.integrator, period=[j.period for j in joints],
        )
        if config.daemon.integrator not in SecondOrderFollower.JITTER_SAFE:
            # The loop measures T every tick, so T always jitters; these schemes are only
            # stable at a fixed T (docs/design/follower.md, "Stability facts").
            log.warning("integrator %r is not bounded when the tick period jitters; "
                        "use one of %s on a robot", config.daemon.integrator,
                        ", ".join(SecondOrderFollower.JITTER_SAFE))
        self.groups = OrientationGroups(config.groups, self.names, units=config.daemon.units,
                                        lo=self.lo, hi=self.hi, integrator=config.daemon.integrator)
        self.shaper = TargetShaper(
            n, config.daemon.target_mode,  # type: ignore[arg-type]
            wrap=[j.period if j.period is not None else np.nan for j in joints],
        )
        self._plans = self._bus_plans(config)
        self.workers: dict[str, BusWorker | ProcessBusWorker] = {}
        self._process_workers: tuple[ProcessBusWorker, ...] = ()
        self.scheduler: Scheduler | None = None
        self._pending: deque[tuple[Callable[[], Any], concurrent.futures.Future[Any]]] = deque()
        # Called with the tick time after every tick, on the loop thread (safety supervisor,
        # watchdog, live tuning): they may change loop state without locks.
        self.tick_observers: list[Callable[[float], None]] = []
        self._observer_errors = 0
        # Socket inputs served here (InputManager.serve_pass), given this tick's budget in
        # seconds; None when a thread of their own serves them.
        self.input_pass: Callable[[float], int] | None = None
        self.input_budget = INPUT_PASS_SHARE * self.period
        self.input_pass_errors = 0
        self._started = False
        self._stopping = False
        self.ticks = 0
        self.rate = 0.0
        self._rate_t0 = 0.0
        self._rate_n = 0
        self.messages = 0
        self.stale = True
        self._ticks_f = np.zeros(n)
        self._tick_scale = np.zeros(n)
        self._tick_zero = np.zeros(n)
        self._tick_max = np.zeros(n)

    # -- construction helpers -----------------------------------------------------------
    @staticmethod
    def _bus_plans(config: RobotConfig) -> list[_BusPlan]:
        plans = []
        for bus in config.buses:
            idx = [k for k, j in enumerate(config.joints) if j.bus == bus.name]
            if idx:
                plans.append(_BusPlan(bus.name, idx, [config.joints[k].id for k in idx]))
        return plans

    def _joint_units(self, joint: JointConfig, bus: Any) -> Any:
        if joint.name in self._units:
            return self._units[joint.name]
        from servoflow.drivers.control_table import get_model
        from servoflow.drivers.units import JointUnits

        if joint.model is not None:
            model = get_model(joint.model, bus_family(self.config, joint.bus))
        else:
            info = bus.ping(joint.id)
            if info.model is None:
                raise StartupError(
                    f"joint {joint.name!r}: servo {joint.id} on bus {joint.bus!r} reports model "
                    f"number {info.model_number}, which servoflow has no table for; set model = "
                    "\"...\" in the config")
            model = info.model
            log.info("joint %s: detected %s on bus %s id %d", joint.name, model.name, joint.bus, joint.id)
        set_model = getattr(bus, "set_model", None)
        if set_model is not None:
            set_model(joint.id, model)
        units = JointUnits(model, joint.offset, joint.invert, units=self.config.daemon.units)
        self._units[joint.name] = units
        return units

    # -- start / stop ------------------------------------------------------------------------
    def start(self) -> None:
        """Read where every servo is, start the follower there, switch torque on, go."""
        if self._started:
            return
        cfg = self.config
        present = np.zeros(self.n)
        for plan in self._plans:
            bus = self.buses[plan.name]
            for k in plan.joints:
                self._joint_units(cfg.joints[k], bus)
            positions = self._read_start_positions(plan, bus)
            for k, servo_id in zip(plan.joints, plan.ids):
                present[k] = self._units[cfg.joints[k].name].from_ticks(positions[servo_id])
        units = [self._units[name] for name in self.names]
        self._tick_scale = np.array([u.sign * u.ticks_per_unit for u in units])
        self._tick_zero = np.array([u.zero_tick for u in units])
        self._tick_max = np.array([float(u.max_tick) for u in units])
        self.commanded[:] = present
        outside = self.clamped_joints & ((present < self.lo) | (present > self.hi))
        for k in np.flatnonzero(outside):
            self.approach_limits(int(k), float(self.lo[k]), float(self.hi[k]), "starts at")
        self.target[:] = np.where(self.wrap, present, np.clip(present, self.lo, self.hi))
        self.follower.reset(self.target, present, 0.0)
        self.groups.reset(present)
        self.shaper.reset(self.target, self.clock.monotonic())
        self._to_ticks(self.commanded)
        for plan in self._plans:
            bus = self.buses[plan.name]
            if not cfg.daemon.servo_profile:
                self._clear_profiles(plan, bus)
            # Goal = present before torque on: a servo holding an old goal would jump to it.
            bus.write_positions({sid: int(self.ticks_out[k]) for k, sid in zip(plan.joints, plan.ids)})
            bus.set_torque(plan.ids, True)
        now = self.clock.monotonic()
        # Workers one real-time step below the loop (where permitted): the loop's deadline
        # first, then the writes it posted.
        rt_priority = getattr(self.clock, "realtime_priority", None)
        launched: list[ProcessBusWorker] = []
        for plan in self._plans:
            bus_cfg = cfg.bus(plan.name)
            spec = self.bus_specs.get(plan.name)
            worker: BusWorker | ProcessBusWorker
            if self.threaded and spec is not None and uses_process(bus_cfg, cfg.daemon.rate_hz):
                models = {sid: self._units[cfg.joints[k].name].model.name
                          for k, sid in zip(plan.joints, plan.ids)}
                worker = ProcessBusWorker(plan.name, replace(spec, models=models), plan.ids,
                                          feedback_hz=bus_cfg.feedback_hz, period=self.period,
                                          realtime_priority=_below(rt_priority), forkserver=self.forkserver)
            else:
                worker = BusWorker(plan.name, self.buses[plan.name], plan.ids,
                                   feedback_hz=bus_cfg.feedback_hz, clock=self.clock.monotonic,
                                   period=self.period, realtime_priority=_below(rt_priority))
            worker.present[:] = self.ticks_out[plan.joints]
            worker.present_at[:] = now
            worker.last_goals[:] = self.ticks_out[plan.joints]
            self.workers[plan.name] = worker
            if isinstance(worker, ProcessBusWorker):
                worker.launch()          # all children import and open their ports at once
                launched.append(worker)
            elif self.threaded:
                worker.start()
            else:
                worker.prime(now)
        self._process_workers = tuple(launched)
        try:
            for worker in launched:
                worker.wait_ready()
        except BaseException as exc:
            for w in self.workers.values():
                w.stop()
            self.workers.clear()
            raise StartupError(f"bus worker process: {exc}") from exc
        prepare = getattr(self.clock, "prepare_thread", None)
        if prepare is not None:
            prepare()
        self.gc.start(self.clock.monotonic())    # the start-up heap is frozen from here
        self.scheduler = Scheduler(self.period, self.clock, start=self.clock.monotonic())
        self._rate_t0 = self.scheduler.next_deadline
        self._started = True
        log.info("control loop started: %d joints on %d bus(es) at %g Hz",
                 self.n, len(self._plans), cfg.daemon.rate_hz)

    def _read_start_positions(self, plan: _BusPlan, bus: Any) -> Mapping[int, int]:
        got: dict[int, int] = {}
        missing: set[int] = set(plan.ids)
        last_error: Exception | None = None
        for _ in range(START_READ_ATTEMPTS):
            try:
                result = bus.read_positions(sorted(missing))
            except BusError as exc:
                last_error = exc
                continue
            got.update(result.positions)
            missing = set(result.missing)
            if not missing:
                return got
        names = [self.config.joints[k].name for k, sid in zip(plan.joints, plan.ids) if sid in missing]
        why = f": {last_error}" if last_error is not None else ""
        raise StartupError(
            f"bus {plan.name!r}: no present position from servo(s) "
            f"{', '.join(map(str, sorted(missing)))} (joints {', '.join(names)}) after "
            f"{START_READ_ATTEMPTS} attempts{why}; refusing to start without knowing where they are")

    def _clear_profiles(self, plan: _BusPlan, bus: Any) -> None:
        for k, servo_id in zip(plan.joints, plan.ids):
            model = self._units[self.config.joints[k].name].model
            for reg in PROFILE_REGISTERS:
                if reg not in model.registers or not model.registers[reg].writable:
                    continue
                try:
                    bus.write_register(servo_id, reg, 0)
                except UnknownRegister:
                    continue
                except BusError as exc:
                    raise StartupError(
                        f"joint {self.config.joints[k].name!r}: could not clear {reg} on servo "
                        f"{servo_id} (bus {plan.name!r}): {exc}") from exc

    def stop(self) -> None:
        """Stop the workers (the last goals were written; torque stays on: hold)."""
        self._stopping = True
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
        lo, hi = self._clip_lo[list(joints)], self._clip_hi[list(joints)]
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
        ramps = self.ramps
        for k in idx:
            # found outside its limits (moved by hand while away): brought in, not snapped
            self.approach_limits(k, float(ramps.final_lo[k]), float(ramps.final_hi[k]), "restarts at")
        self.hold_at(idx, values)
        self.active[idx] = True

    def set_limits(self, joint: int, lo: float, hi: float) -> None:
        """New limits for one joint, at once. The target is clamped into them; the command
        follows through the follower (:meth:`approach_limits` closes in on a joint that
        sits outside the new ones instead)."""
        self._check_limits(joint, lo, hi)
        self.ramps.cancel(joint, lo, hi)
        self._apply_limits(joint, lo, hi)

    def approach_limits(self, joint: int, lo: float, hi: float, why: str = "at") -> None:
        """New limits for one joint (start, restart, a reload). When its command is outside
        them, they first widen to reach it and then close in at the joint's approach speed,
        carrying the joint (:mod:`.limit_ramps`) instead of clamping it inside in one write."""
        self._check_limits(joint, lo, hi)
        c = float(self.commanded[joint])
        if self.wrap[joint]:
            self.ramps.cancel(joint, lo, hi)
            self._apply_limits(joint, lo, hi)
            return
        now_lo, now_hi = self.ramps.begin(joint, lo, hi, c)
        self._apply_limits(joint, now_lo, now_hi)
        if (now_lo, now_hi) != (lo, hi):
            log.warning("joint %s: %s %.2f, outside its limits %g..%g: bringing it inside at %g/s",
                        self.names[joint], why, c, lo, hi, self.approach[joint])

    def _check_limits(self, joint: int, lo: float, hi: float) -> None:
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"joint {self.names[joint]}: limits must be finite with min < max, got {lo}..{hi}")

    def _apply_limits(self, joint: int, lo: float, hi: float) -> None:
        self.lo[joint], self.hi[joint] = lo, hi
        if not self.wrap[joint]:
            self._clip_lo[joint], self._clip_hi[joint] = lo, hi
            self.target[joint] = min(max(self.target[joint], lo), hi)
        self._lo_max = float(self._clip_lo.max())
        self._hi_min = float(self._clip_hi.min())
        self._lb_limits()

    def set_caps(self, joint: int, max_velocity: float | None, max_acceleration: float | None) -> None:
        """New velocity/acceleration caps for one joint (None = no cap)."""
        for name, value in (("max_velocity", max_velocity), ("max_acceleration", max_acceleration)):
            if value is not None and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"joint {self.names[joint]}: {name} must be > 0 or absent, got {value!r}")
        self.vmax[joint] = _cap(max_velocity)
        self.amax[joint] = _cap(max_acceleration)
        self._neg_vmax[joint] = -self.vmax[joint]
        self._amax_mask[joint] = math.isfinite(self.amax[joint])
        self.amax_finite[joint] = self.amax[joint] if self._amax_mask[joint] else 0.0
        self.brake_amax[joint] = self.amax_finite[joint] * BRAKE_SHARE
        self._has_amax = bool(self._amax_mask.any())
        self.has_caps = bool(np.isfinite(self.vmax).any() or self._has_amax)
        self._lb_joints[joint] = self._amax_mask[joint] and self.clamped_joints[joint]
        self._lb_bounds()
        self.approach[joint] = min(self._approach_set[joint], self.vmax[joint])

    def _lb_bounds(self) -> None:
        """The smallest and largest acceleration cap of the joints braked into their limits."""
        self._any_lb = bool(self._lb_joints.any())
        caps = self.brake_amax[self._lb_joints]
        self._lb_amax_lo = float(caps.min()) if self._any_lb else 0.0
        self._lb_amax_hi = float(caps.max()) if self._any_lb else 0.0
        np.copyto(self._lb_weight, self._lb_joints, casting="unsafe")
        np.logical_not(self._lb_joints, out=self._lb_off)
        self._lb_limits()

    def _lb_limits(self) -> None:
        self._lb_top.fill(math.inf)
        np.copyto(self._lb_top, self._clip_hi, where=self._lb_joints)
        self._lb_bottom.fill(-math.inf)
        np.copyto(self._lb_bottom, self._clip_lo, where=self._lb_joints)

    def set_approach(self, joint: int, approach_velocity: float | None) -> None:
        """New approach speed for one joint (None = the default), capped by its max_velocity."""
        if approach_velocity is None:
            value = default_approach_velocity(self.config.daemon.units)
        elif math.isfinite(approach_velocity) and approach_velocity > 0.0:
            value = float(approach_velocity)
        else:
            raise ValueError(f"joint {self.names[joint]}: approach_velocity must be > 0 or absent, "
                             f"got {approach_velocity!r}")
        self._approach_set[joint] = value
        self.approach[joint] = min(value, self.vmax[joint])

    # -- the tick --------------------------------------------------------------------------
    def tick(self) -> None:
        sched = self.scheduler
        if sched is None:
            raise RuntimeError("ControlLoop.tick() before start()")
        T = sched.wait()
        now = sched.now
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
        if self.ramps.active and T > 0.0:
            self._close_in(T)
        self._take_targets(now)
        self._advance(T, now)
        self._to_ticks(self.commanded)
        self._post(now)
        for worker in self._process_workers:
            worker.poll()       # their reports, read here: no other thread takes the lock for them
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

    def _take_targets(self, now: float) -> None:
        # Draining copies the inbox's arrays under its lock; skip it when nothing arrived.
        seen = self.inbox.counters.messages
        snap = self.inbox.drain() if seen != self._inbox_seen else None
        self._inbox_seen = seen
        if snap is not None and snap.messages:
            self.messages += snap.messages
            changed = snap.target_changed
            # Clamp to limits (wrapping joints keep any angle); the inbox already refused
            # values beyond one turn outside the limits.
            np.clip(snap.targets, self._clip_lo, self._clip_hi, out=self._tmp)
            np.copyto(self.target, self._tmp, where=changed)
            np.copyto(self.target_at, snap.target_received, where=changed)
            np.copyto(self.target_velocity, snap.velocities, where=snap.velocity_changed)
            np.copyto(self._fresh, changed)
            if self._any_hold and changed.any():
                self._hold &= ~changed
                self._any_hold = bool(self._hold.any())
            if self.groups.groups:
                if changed.any() and self.groups.release(changed, self._released):
                    # joints of a released group that got no target of their own hold the
                    # group's last target, not what the shaper had before the group took over
                    self._released &= ~changed
                    if self._released.any():
                        self.shaper.on_sample(self._released, self.target[self._released], now)
                if snap.orientation_changed.any():
                    self._take_orientations(snap)
            self._feed_shaper(changed, snap.target_received, now)
            self.received_first |= self._fresh
            self._any_fresh = bool(self._fresh.any())
            self._newest = float(self.target_at.max())
            self._oldest = float(self.target_at.min())
        elif self._any_fresh:
            self._fresh.fill(False)
            self._any_fresh = False
        # Stale: a joint whose last target is older than stale_after holds it, without the
        # feed-forward velocity it came with. Scalar checks cover the common cases (all
        # fresh, all stale) without touching the arrays.
        if now - self._oldest <= self.stale_after:
            if self._any_stale:
                self._stale.fill(False)
                self._any_stale = self.stale = False
        elif now - self._newest > self.stale_after:
            if not self.stale:
                self._stale.fill(True)
                self._any_stale = self.stale = True
        else:
            np.subtract(now, self.target_at, out=self._tmp)
            np.greater(self._tmp, self.stale_after, out=self._stale)
            self._any_stale = True
            self.stale = False

    def _take_orientations(self, snap: Any) -> None:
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

    def _advance(self, T: float, now: float) -> None:
        x, xd = self.shaper.at(now)
        if self._any_stale:
            # Stale joints hold their last target, without feed-forward.
            np.copyto(x, self.target, where=self._stale)
            np.copyto(xd, 0.0, where=self._stale)
        if self._any_hold:
            np.copyto(x, self.target, where=self._hold)
            np.copyto(xd, 0.0, where=self._hold)
        # An extrapolated target may overshoot the limits; the follower never chases past them.
        _clip(x, self._clip_lo, self._clip_hi)
        y = self.follower.update(T, x, xd)
        if self.groups.any_active:
            self.groups.update(T, y)
        self._limit(y, T, x, xd)

    def _close_in(self, T: float) -> None:
        """Move the limits that close in on joints outside them (:mod:`.limit_ramps`)."""
        self.ramps.step(T, self.lo, self.hi)
        np.copyto(self._clip_lo, self.lo, where=self.clamped_joints)
        np.copyto(self._clip_hi, self.hi, where=self.clamped_joints)
        _clip(self.target, self._clip_lo, self._clip_hi)
        self._lo_max = float(self._clip_lo.max())
        self._hi_min = float(self._clip_hi.min())
        if self._any_lb:
            self._lb_limits()

    def _brake(self, v: np.ndarray, x: np.ndarray, xd: np.ndarray, T: float) -> None:
        """Limit the approach speed so that an acceleration-capped joint can still stop at
        its target: |v - xd| <= min(sqrt(2 a d), d / T) while closing a distance d. Without
        it an acceleration cap far below what the follower asks for turns the follower into
        a saturated oscillator (measured: 25 % overshoot and a limit cycle at f = 3 Hz)."""
        d, rel, lim = self._b_d, self._b_rel, self._b_lim
        self._delta(x, self.commanded, d)
        np.subtract(v, xd, out=rel)
        closing = self._b_mask
        np.multiply(rel, d, out=lim)
        np.greater(lim, 0.0, out=closing)
        closing &= self._amax_mask
        if not closing.any():
            return
        np.abs(d, out=d)
        np.multiply(d, 2.0, out=lim)
        lim *= self.amax_finite
        np.sqrt(lim, out=lim)
        d /= T
        np.minimum(lim, d, out=lim)
        np.abs(rel, out=d)
        np.greater(d, lim, out=self._b_over)
        closing &= self._b_over
        if closing.any():
            np.sign(rel, out=d)
            d *= lim
            d += xd
            np.copyto(v, d, where=closing)

    def _brake_limits(self, v: np.ndarray, T: float) -> None:
        """Limit the speed toward a limit so that an acceleration-capped joint stops on it
        within its cap (:func:`.limit_ramps.stopping_speed`), whatever it is chasing: a
        feed-forward velocity or a ringing follower would otherwise carry it into the limit
        at speed and the final clamp would stop it in one tick. ``v`` has passed the
        acceleration clip, so a joint that keeps to this bound never needs more than its cap."""
        d, t1, hi, lo = self._lb_d, self._lb_t1, self._lb_hi, self._lb_lo
        c, mask = self.commanded, self._lb_joints
        np.subtract(self._lb_top, c, out=d)
        np.subtract(c, self._lb_bottom, out=t1)
        # Cheap way out when no joint can be within its braking distance (most ticks): the
        # bound is at least sqrt(2 a d) - a T / 2 at a distance d from the nearer limit.
        near = min(float(d.min()), float(t1.min()))
        np.abs(v, out=self._lb_t2)
        self._lb_t2 *= self._lb_weight
        fastest = float(self._lb_t2.max())
        if (fastest + 0.5 * self._lb_amax_hi * T) ** 2 <= 2.0 * self._lb_amax_lo * near:
            return
        # distance ahead: to the upper limit when moving up, to the lower one when moving down
        np.less(v, 0.0, out=lo)
        np.copyto(d, t1, where=lo)
        np.maximum(d, 0.0, out=d)
        np.copyto(d, 0.0, where=self._lb_off)     # their inf distances would make NaNs
        s = stopping_speed(d, self.brake_amax, T, self._lb_s, t1, self._lb_t2)
        lo &= mask
        np.greater(v, 0.0, out=hi)
        hi &= mask
        np.minimum(v, s, out=v, where=hi)
        np.negative(s, out=s)
        np.maximum(v, s, out=v, where=lo)

    def _limit(self, out: np.ndarray, T: float, x: np.ndarray, xd: np.ndarray) -> None:
        """Steps 4 and 5 of the module docstring: clamp, cap, clamp, with no wind-up.

        ``out`` (the follower's output, a fresh array) becomes what is commanded. Where it is
        changed, the follower state is moved to match through ``reset`` (its y and yd are
        read-only views), so the follower continues from what the servo was told.
        """
        f = self.follower
        fy, fyd, touched = self._fy, self._fyd, self._touched
        np.copyto(fy, out)
        np.copyto(fyd, f.yd)
        touched.fill(False)
        driven = self.groups.driven if self.groups.any_active else None
        if self._any_wrap:
            # continuous joints: command the angle within [min, min + period)
            np.subtract(out, self.lo, out=self._tmp)
            np.mod(self._tmp, self.wrap_period, out=self._tmp, where=self.wrap)
            self._tmp += self.lo
            np.copyto(out, self._tmp, where=self.wrap)
        self._clamp(out, fy, fyd, touched)
        v = self._v
        if T > 0.0:
            self._delta(out, self.commanded, v)
            v /= T
            if self.has_caps:
                want = self._v_want
                np.copyto(want, v)
                bound = self._tmp
                if self._has_amax:
                    self._brake(v, x, xd, T)
                np.multiply(self.amax, T, out=bound)
                np.subtract(self.commanded_velocity, bound, out=self._v_lo)
                np.add(self.commanded_velocity, bound, out=self._v_hi)
                _clip(v, self._v_lo, self._v_hi)
                if self._any_lb:
                    self._brake_limits(v, T)
                _clip(v, self._neg_vmax, self.vmax)
                capped = self._capped
                np.not_equal(v, want, out=capped)
                if capped.any():
                    # The follower continues from what was commanded, at the commanded
                    # velocity, so it cannot run ahead of the servo and snap back later.
                    self.cap_hits += capped
                    np.multiply(v, T, out=bound)
                    bound += self.commanded
                    np.copyto(out, bound, where=capped)
                    if self._any_wrap:
                        np.subtract(out, self.lo, out=bound)
                        np.mod(bound, self.wrap_period, out=bound, where=self.wrap)
                        bound += self.lo
                        np.copyto(out, bound, where=self.wrap)
                    np.copyto(fy, out, where=capped)
                    np.copyto(fyd, v, where=capped)
                    touched |= capped
                    if self._clamp(out, fy, fyd, touched):
                        self._delta(out, self.commanded, v)
                        v /= T
            if self.ramps.active:
                self.ramps.pin(out, v, fy, fyd, touched, x, self.lo, self.hi, self.commanded, T)
            np.copyto(self.commanded_velocity, v, where=self.active)
        if driven is not None:
            # group joints: the per-joint followers shadow what the group commands, so a
            # hand-over to per-joint targets continues smoothly
            np.copyto(fy, out, where=driven)
            np.copyto(fyd, self.commanded_velocity, where=driven)
            if (touched & driven).any():
                self.groups.clamped(touched, out)
            touched |= driven
        if touched.any():
            f.reset(f.x_prev, fy, fyd)
        np.copyto(self.commanded, out, where=self.active)

    def _delta(self, a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
        """out = a - b, the short way round for wrapping joints."""
        np.subtract(a, b, out=out)
        if self._any_wrap:
            half = self._tmp2
            np.multiply(self.wrap_period, 0.5, out=half)
            np.add(out, half, out=self._tmp3)
            np.mod(self._tmp3, self.wrap_period, out=self._tmp3, where=self.wrap)
            self._tmp3 -= half
            np.copyto(out, self._tmp3, where=self.wrap)

    def _clamp(self, out: np.ndarray, fy: np.ndarray, fyd: np.ndarray, touched: np.ndarray) -> bool:
        """Clamp ``out`` into the limits; move the follower state of clamped joints onto the
        limit with the outward velocity removed. Returns whether anything was clamped."""
        if not (out.max() > self._hi_min or out.min() < self._lo_max):
            return False        # nothing near a limit: two reductions instead of six ops
        hi, lo = self._mask_hi, self._mask_lo
        np.greater(out, self._clip_hi, out=hi)
        np.less(out, self._clip_lo, out=lo)
        if not (hi.any() or lo.any()):
            return False
        self.clamp_hits += hi
        self.clamp_hits += lo
        np.copyto(out, self.hi, where=hi)
        np.copyto(out, self.lo, where=lo)
        np.copyto(fy, out, where=hi)
        np.copyto(fy, out, where=lo)
        np.minimum(fyd, 0.0, out=fyd, where=hi)
        np.maximum(fyd, 0.0, out=fyd, where=lo)
        touched |= hi
        touched |= lo
        return True

    def _to_ticks(self, angles: np.ndarray) -> None:
        """Angles -> goal ticks for every joint at once: JointUnits' affine map, rounded
        half-to-even like its ``to_ticks`` and clamped into the servo's tick range."""
        t = self._ticks_f
        np.multiply(angles, self._tick_scale, out=t)
        t += self._tick_zero
        np.rint(t, out=t)
        _clip(t, 0.0, self._tick_max)
        np.copyto(self.ticks_out, t, casting="unsafe")

    def _post(self, now: float) -> None:
        any_fresh = self._any_fresh
        # When the next input sample is due (a stale stream predicts nothing): the workers
        # keep their feedback reads out of the way of the write that will carry it.
        quiet = math.nan if self.stale else self.shaper.next_arrival()
        for plan in self._plans:
            idx = plan.joints
            np.take(self.ticks_out, idx, out=plan.goals)
            np.take(self.active, idx, out=plan.active)
            stamp = math.nan
            if any_fresh:
                # End-to-end latency is measured from the newest target this write is the
                # first to carry.
                np.take(self._fresh, idx, out=plan.fresh)
                if plan.fresh.any():
                    np.take(self.target_at, idx, out=plan.received)
                    stamp = float(np.max(plan.received, where=plan.fresh, initial=-math.inf))
            worker = self.workers[plan.name]
            worker.mailbox.post(plan.goals, plan.active, stamp, now, quiet)
            if not self.threaded:
                worker.service()

    # -- status -------------------------------------------------------------------------------
    def present_angles(self) -> np.ndarray:
        out = np.full(self.n, np.nan)
        for plan in self._plans:
            worker = self.workers.get(plan.name)
            if worker is None:
                continue
            for pos, k in enumerate(plan.joints):
                if worker.present_at[pos] == worker.present_at[pos]:
                    out[k] = self._units[self.names[k]].from_ticks(int(worker.present[pos]))
        return out


    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the control socket (called from another thread: it only
        reads, and copies arrays before looking at them)."""
        target = self.target.copy()
        commanded = self.commanded.copy()
        present = self.present_angles()
        joints = []
        health_of: dict[int, Any] = {}
        for plan in self._plans:
            worker = self.workers.get(plan.name)
            for pos, k in enumerate(plan.joints):
                health_of[int(k)] = (worker, pos)
        params_f, params_z, params_r = self.follower.f, self.follower.zeta, self.follower.r
        now = self.clock.monotonic()
        for k, name in enumerate(self.names):
            jc = self.config.joints[k]
            worker, pos = health_of.get(k, (None, 0))
            health = worker.health[pos] if worker is not None else None
            pres = _num(present[k])
            age = now - self.target_at[k]
            joints.append({
                "name": name, "bus": jc.bus, "id": jc.id,
                "target": _num(target[k]) if self.received_first[k] else None,
                "commanded": _num(commanded[k]),
                "present": pres,
                "error": _num(commanded[k] - present[k]) if pres is not None else None,
                "temperature": _num(health.temperature) if health is not None else None,
                "voltage": _num(health.voltage) if health is not None else None,
                "faults": list(health.faults) if health is not None else [],
                "hardware_error": health.hardware_error if health is not None else 0,
                "target_age": _num(age) if math.isfinite(age) else None,
                "active": bool(self.active[k]),
                "clamp_hits": int(self.clamp_hits[k]), "cap_hits": int(self.cap_hits[k]),
                "f": float(params_f[k]), "zeta": float(params_z[k]), "r": float(params_r[k]),
                "min": float(self.lo[k]), "max": float(self.hi[k]),
            })
        sched = self.scheduler
        late = sched.lateness_stats.summary() if sched is not None else None
        buses = []
        for plan in self._plans:
            w = self.workers.get(plan.name)
            if w is None:
                continue
            c = w.counters
            buses.append({
                "name": plan.name, "up": w.up, "writes": c.writes, "write_errors": c.write_errors,
                "reads": c.reads, "read_errors": c.read_errors, "missing_replies": c.missing_replies,
                "superseded": w.mailbox.superseded, "last_error": c.last_error,
                "write_ms": w.write_time.summary().as_dict(1e3),
                "read_ms": w.read_time.summary().as_dict(1e3),
                "latency_ms": w.e2e.summary().as_dict(1e3),
            })
        return {
            "loop": {
                "rate_hz": self.config.daemon.rate_hz,
                "achieved_hz": self.rate,
                "ticks": self.ticks,
                "overruns": sched.overruns if sched is not None else 0,
                "lateness_ms": late.as_dict(1e3) if late is not None else None,
                "lateness_recent_ms": (sched.recent_lateness.summary().as_dict(1e3)
                                       if sched is not None else None),
                "stale": self.stale,
                "messages": self.messages,
                "gc": {"collections": self.gc.stats.collections,
                       "max_ms": self.gc.stats.max_duration * 1e3},
            },
            "joints": joints,
            "buses": buses,
        }


def _clip(a: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> None:
    """In-place clip with the bare ufuncs (np.clip's Python wrapper costs more than the
    clipping itself on a dozen joints)."""
    np.maximum(a, lo, out=a)
    np.minimum(a, hi, out=a)


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def bus_family(config: RobotConfig, bus: str) -> str:
    return config.bus(bus).protocol


def inputs_in_loop(daemon: DaemonConfig) -> bool:
    """Whether the loop thread serves the socket inputs (``input_service``, "auto": by rate)."""
    return daemon.input_service == "loop" or (daemon.input_service == "auto"
                                              and daemon.rate_hz >= LOOP_INPUTS_HZ)


def uses_process(bus: BusConfig, rate_hz: float) -> bool:
    """Whether a bus's worker runs in a process of its own (``worker``, "auto": by rate)."""
    return bus.worker == "process" or (bus.worker == "auto" and rate_hz >= PROCESS_WORKER_HZ)


def _below(priority: int | None) -> int | None:
    return None if priority is None else max(1, priority - 1)


def _cap(value: float | None) -> float:
    return math.inf if value is None else float(value)

