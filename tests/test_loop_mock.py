"""The control loop on MockBus with a simulated clock: deterministic, no sleeping.

Everything here runs the loop with ``threaded=False`` (bus workers serviced inside the tick)
except the bus-isolation test, which needs real threads and a real clock.
"""
from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from servoflow.config.schema import BusConfig, DaemonConfig, GroupConfig, JointConfig, RobotConfig
from servoflow.daemon.base.clock import Jitter, RealClock, SimClock
from servoflow.daemon.loop.gcpolicy import GcPolicy
from servoflow.daemon.loop.loop import ControlLoop, StartupError
from servoflow.daemon.loop.startup import START_READ_PATIENCE_S
from servoflow.daemon.motion.orientation import euler_to_quat
from servoflow.daemon.loop.targets import TargetInbox, TargetMessage, TargetSchema
from servoflow.drivers.sim.mock import MockBus
from servoflow.drivers.control_table import get_model
from servoflow.drivers.units import JointUnits

MODEL = "XL430-W250"


def joint(name: str, id: int, bus: str = "a", **kw: object) -> JointConfig:
    base: dict[str, object] = dict(name=name, bus=bus, id=id, model=MODEL, min=-90.0, max=90.0,
                                   f=2.0, zeta=0.7, r=0.0)
    base.update(kw)
    return JointConfig(**base)  # type: ignore[arg-type]


@dataclass
class Rig:
    loop: ControlLoop
    clock: SimClock
    buses: dict[str, MockBus]
    inbox: TargetInbox
    config: RobotConfig
    units: dict[str, JointUnits] = field(default_factory=dict)

    def send(self, targets: dict[str, float] | None = None, velocities: dict[str, float] | None = None,
             orientations: dict[str, tuple[float, float, float, float]] | None = None) -> None:
        self.inbox.put(TargetMessage(targets or {}, velocities or {}, orientations or {},
                                     self.clock.monotonic(), "test"))

    def run(self, seconds: float) -> None:
        end = self.clock.monotonic() + seconds
        while self.clock.monotonic() < end:
            self.loop.tick()

    def goals(self, bus: str = "a") -> list[dict[int, int]]:
        return [dict(w.values) for w in self.buses[bus].sync_writes()]

    def angle(self, name: str, ticks: int) -> float:
        return self.units[name].from_ticks(ticks)


def make_rig(joints: tuple[JointConfig, ...], *, rate: float = 500.0, jitter: Jitter | None = None,
             positions: dict[str, dict[int, int]] | None = None, groups: tuple[GroupConfig, ...] = (),
             daemon: dict[str, object] | None = None) -> Rig:
    clock = SimClock(start=100.0, jitter=jitter)
    bus_names = sorted({j.bus for j in joints})
    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=rate, **(daemon or {})),  # type: ignore[arg-type]
        buses=tuple(BusConfig(name=b, protocol="dynamixel2", port=f"mock-{b}", baudrate=1_000_000)
                    for b in bus_names),
        joints=joints,
        groups=groups,
    )
    buses = {
        b: MockBus({j.id: j.model for j in joints if j.bus == b}, "dynamixel2", clock=clock.monotonic,
                   positions=(positions or {}).get(b))
        for b in bus_names
    }
    inbox = TargetInbox(TargetSchema.from_config(cfg))
    loop = ControlLoop(cfg, buses, inbox, clock=clock, threaded=False)
    units = {j.name: JointUnits(get_model(MODEL, "dynamixel2"), j.offset, j.invert) for j in joints}
    return Rig(loop, clock, buses, inbox, cfg, units)


# -- start-up -----------------------------------------------------------------------------------

def test_start_at_present_position_without_jump_and_hold() -> None:
    rig = make_rig((joint("a0", 1), joint("a1", 2, invert=True, offset=10.0)),
                   positions={"a": {1: 2500, 2: 1700}})
    rig.loop.start()
    bus = rig.buses["a"]
    kinds = [(w.kind, w.register) for w in bus.writes]
    first_goal = kinds.index(("sync_write", "goal_position"))
    torque = [i for i, k in enumerate(kinds) if k == ("write", "torque_enable")]
    profile = [i for i, k in enumerate(kinds) if k[1] in ("profile_velocity", "profile_acceleration")]
    # the servo's own profile is zeroed and the goal set to the present position before torque
    assert len(profile) == 4 and max(profile) < first_goal < min(torque)
    assert rig.goals()[0] == {1: 2500, 2: 1700}
    rig.run(0.5)   # no target yet: hold exactly where the servos were
    assert all(g == {1: 2500, 2: 1700} for g in rig.goals())
    assert rig.loop.commanded == pytest.approx([rig.angle("a0", 2500), rig.angle("a1", 1700)])
    status = rig.loop.status()
    assert status["joints"][0]["target"] is None and status["loop"]["stale"] is True


def test_servo_profile_kept_when_configured() -> None:
    rig = make_rig((joint("a0", 1),), daemon={"servo_profile": True})
    rig.loop.start()
    assert not [w for w in rig.buses["a"].writes if w.register.startswith("profile")]


def test_start_refuses_when_a_servo_does_not_answer() -> None:
    rig = make_rig((joint("a0", 1), joint("a1", 2)))
    rig.buses["a"].silent_ids.add(2)
    begin = rig.clock.monotonic()
    with pytest.raises(StartupError, match=r"servo\(s\) 2 \(joints a1\)"):
        rig.loop.start()
    assert not rig.buses["a"].sync_writes()   # nothing was commanded
    # it kept asking for its patience on the loop's clock (simulated here, so no real wait)
    assert rig.clock.monotonic() - begin >= START_READ_PATIENCE_S


def test_start_waits_out_a_servo_that_misses_its_first_replies() -> None:
    """A servo still booting (or a reply missed on a loaded host) answers after a few quick
    attempts: start-up keeps asking for a while instead of giving up after five tries."""
    rig = make_rig((joint("a0", 1), joint("a1", 2)))
    bus = rig.buses["a"]
    bus.silent_ids.add(2)
    real_read = bus.read_positions
    calls = 0

    def read_positions(ids: object) -> object:
        nonlocal calls
        calls += 1
        if calls == 8:
            bus.silent_ids.discard(2)
        return real_read(ids)

    bus.read_positions = read_positions  # type: ignore[method-assign]
    rig.loop.start()
    assert calls == 8


def test_one_sync_write_per_bus_per_tick() -> None:
    rig = make_rig((joint("a0", 1, bus="a"), joint("a1", 2, bus="a"), joint("b0", 1, bus="b")))
    rig.loop.start()
    rig.send({"a0": 10.0, "b0": -10.0})
    for _ in range(250):
        rig.loop.tick()
    for name in ("a", "b"):
        assert len(rig.buses[name].sync_writes()) == 251   # start + one per tick
    assert set(rig.goals("a")[-1]) == {1, 2} and set(rig.goals("b")[-1]) == {1}


def test_vectorised_ticks_match_joint_units() -> None:
    joints = (joint("a0", 1), joint("a1", 2, invert=True, offset=-12.5), joint("a2", 3, offset=33.3))
    rig = make_rig(joints)
    rig.loop.start()
    rng = np.random.default_rng(1)
    for _ in range(200):
        angles = rng.uniform(-200.0, 200.0, size=3)   # beyond the servo's range too: clamped
        rig.loop._to_ticks(angles)
        expected = [rig.units[j.name].to_ticks(float(a)) for j, a in zip(joints, angles)]
        assert rig.loop.ticks_out.tolist() == expected


# -- timing ---------------------------------------------------------------------------------------

def _step_run(jitter: Jitter | None) -> tuple[np.ndarray, np.ndarray]:
    rig = make_rig((joint("a0", 1, f=2.0, zeta=0.6, r=0.0),), jitter=jitter)
    rig.loop.start()
    times, values = [], []
    sent = False
    t_step = rig.clock.monotonic() + 0.1
    while rig.clock.monotonic() < t_step + 1.5:
        if not sent and rig.clock.monotonic() >= t_step:
            rig.send({"a0": 30.0})
            sent = True
        rig.loop.tick()
        times.append(rig.loop.scheduler.now - t_step)  # type: ignore[union-attr]
        values.append(rig.loop.commanded[0])
    return np.array(times), np.array(values)


def test_jitter_does_not_change_the_motion() -> None:
    t0, y0 = _step_run(None)
    t1, y1 = _step_run(Jitter(base=30e-6, mean_extra=400e-6, stall_probability=0.002, stall=0.02, seed=5))
    # the follower integrates the measured T, so the jittered samples lie on the same curve
    ref = np.interp(t1, t0, y0)
    after = t1 > 0.05
    assert np.max(np.abs(y1[after] - ref[after])) < 0.3    # degrees, on a 30 degree step
    assert y1[-1] == pytest.approx(30.0, abs=0.1)


def test_no_drift_overruns_counted_not_replayed() -> None:
    rig = make_rig((joint("a0", 1),), jitter=Jitter(mean_extra=200e-6, seed=2))
    rig.loop.start()
    sched = rig.loop.scheduler
    assert sched is not None
    start = sched.next_deadline
    for _ in range(1000):
        rig.loop.tick()
    rig.clock.stall_next(0.0501)          # the process stalls for 25 periods
    rig.loop.tick()
    assert sched.overruns == 25
    assert sched.T == pytest.approx(0.0501 + 0.002, abs=0.002)
    for _ in range(999):
        rig.loop.tick()
    # 2000 ticks, 25 deadlines skipped: the last tick serves deadline 2024 exactly
    assert sched.deadline == pytest.approx(start + 2024 * 0.002, abs=1e-9)
    assert len(rig.buses["a"].sync_writes()) == 2001      # no burst of catch-up writes
    assert rig.loop.status()["loop"]["overruns"] == 25


# -- limits, caps, wind-up ----------------------------------------------------------------------

def test_clamp_never_beyond_limit_and_no_windup() -> None:
    rig = make_rig((joint("a0", 1, min=-30.0, max=30.0, f=2.0, zeta=0.1, r=1.5),))
    rig.loop.start()
    hi_tick = rig.units["a0"].to_ticks(30.0)
    rig.send({"a0": 29.0})                # a ringing follower overshoots 30 by far
    rig.run(1.0)
    assert rig.loop.limits.clamp_hits[0] > 0
    assert max(g[1] for g in rig.goals()) <= hi_tick
    # at the limit the follower state sits on the limit, not beyond it
    assert rig.loop.follower.y[0] <= 30.0 + 1e-9
    rig.send({"a0": -20.0})
    commanded = []
    for _ in range(10):
        rig.loop.tick()
        commanded.append(rig.loop.commanded[0])
    # leaves the limit on the next ticks: nothing to unwind first
    assert commanded[2] < 29.9 and commanded[-1] < commanded[2]


def test_target_beyond_limit_is_clamped() -> None:
    rig = make_rig((joint("a0", 1, min=-30.0, max=30.0),))
    rig.loop.start()
    rig.send({"a0": 250.0})
    rig.run(2.0)
    assert rig.loop.target[0] == 30.0
    assert rig.loop.commanded[0] == pytest.approx(30.0, abs=0.05)
    assert max(g[1] for g in rig.goals()) <= rig.units["a0"].to_ticks(30.0)


def test_velocity_cap_with_consistent_follower_state() -> None:
    rig = make_rig((joint("a0", 1, f=4.0, zeta=1.0, r=2.0, max_velocity=60.0),))
    rig.loop.start()
    rig.send({"a0": 40.0})
    prev = rig.loop.commanded[0]
    worst = 0.0
    for _ in range(1000):
        rig.loop.tick()
        T = rig.loop.scheduler.T  # type: ignore[union-attr]
        if T == 0.0:
            continue
        speed = abs(rig.loop.commanded[0] - prev) / T
        worst = max(worst, speed)
        prev = rig.loop.commanded[0]
        if rig.loop.limits.cap_hits[0] and abs(speed - 60.0) < 1e-6:
            # the follower continues from what was commanded: no wind-up
            assert rig.loop.follower.y[0] == pytest.approx(rig.loop.commanded[0])
            assert rig.loop.follower.yd[0] == pytest.approx(rig.loop.commanded_velocity[0])
    assert worst <= 60.0 + 1e-6
    assert rig.loop.limits.cap_hits[0] > 100
    assert rig.loop.commanded[0] == pytest.approx(40.0, abs=0.5)
    # critically damped, capped and not wound up: it does not overshoot and snap back
    assert max(rig.angle("a0", g[1]) for g in rig.goals()) <= 40.0 + 0.2


def test_acceleration_cap() -> None:
    rig = make_rig((joint("a0", 1, f=3.0, zeta=0.5, r=1.0, max_acceleration=200.0),))
    rig.loop.start()
    rig.send({"a0": 45.0})
    velocities = []
    for _ in range(1500):
        rig.loop.tick()
        velocities.append(rig.loop.commanded_velocity[0])
    dv = np.abs(np.diff(velocities)) / 0.002
    assert dv.max() <= 200.0 * 1.0 + 1e-6
    assert rig.loop.commanded[0] == pytest.approx(45.0, abs=1.0)


# -- the stream -----------------------------------------------------------------------------------

def test_stale_stream_holds_last_target() -> None:
    rig = make_rig((joint("a0", 1, f=3.0, zeta=0.8, r=1.0),), daemon={"stale_after": 0.3})
    rig.loop.start()
    # a 50 Hz ramp, then silence: the shaper must not keep extrapolating the ramp
    value = 0.0
    for k in range(25):
        value = 20.0 * k / 25
        rig.send({"a0": value})
        rig.run(0.02)
    assert rig.loop.stale is False
    rig.run(0.5)
    assert rig.loop.stale is True
    assert rig.loop.target[0] == pytest.approx(value)
    rig.run(2.0)
    assert rig.loop.commanded[0] == pytest.approx(value, abs=0.1)
    assert max(rig.angle("a0", g[1]) for g in rig.goals()) < value + 1.5


def test_partial_updates_keep_other_targets() -> None:
    rig = make_rig((joint("a0", 1), joint("a1", 2), joint("a2", 3)))
    rig.loop.start()
    start = rig.loop.commanded.copy()
    rig.send({"a0": 20.0})
    rig.run(0.5)
    rig.send({"a1": -15.0})
    rig.run(3.0)
    assert rig.loop.target.tolist() == pytest.approx([20.0, -15.0, start[2]])
    assert rig.loop.commanded == pytest.approx([20.0, -15.0, start[2]], abs=0.1)


@pytest.mark.parametrize("r", [1.0, 2.0])
def test_ramp_tracking_matches_theory(r: float) -> None:
    # a 50 Hz stream of a 30 deg/s ramp, sent with its velocity: the steady-state lag of the
    # follower is v zeta (2 - r) / w, so r = 2 tracks a ramp without lag
    rig = make_rig((joint("a0", 1, f=2.0, zeta=1.0, r=r),))
    rig.loop.start()
    t0 = rig.clock.monotonic()
    for _ in range(150):
        t = rig.clock.monotonic() - t0
        rig.send({"a0": 30.0 * t}, {"a0": 30.0})
        rig.run(0.02)
    sched = rig.loop.scheduler
    assert sched is not None
    lag = 30.0 * (sched.now - t0) - rig.loop.commanded[0]
    assert lag == pytest.approx(30.0 * (2.0 - r) / (2 * math.pi * 2.0), abs=0.1)


def test_live_retune_is_continuous() -> None:
    rig = make_rig((joint("a0", 1, f=1.0, zeta=0.7),))
    rig.loop.start()
    rig.send({"a0": 60.0})
    rig.run(0.3)
    fut = rig.loop.submit(lambda: rig.loop.set_params("a0", f=5.0, zeta=0.3))
    before = rig.loop.commanded[0]
    rig.loop.tick()
    assert fut.result(timeout=0) == {"f": 5.0, "zeta": 0.3, "r": 0.0}
    assert abs(rig.loop.commanded[0] - before) < 1.0    # same state, new dynamics
    assert rig.loop.joint_params("a0")["f"] == 5.0
    bad = rig.loop.submit(lambda: rig.loop.set_params("a0", f=-1.0))
    rig.loop.tick()
    with pytest.raises(ValueError):
        bad.result(timeout=0)


# -- special joints ------------------------------------------------------------------------------

def test_orientation_group_drives_its_joints() -> None:
    joints = (joint("yaw", 1, min=-80.0, max=80.0), joint("pitch", 2, min=-30.0, max=40.0),
              joint("roll", 3, min=-20.0, max=20.0))
    head = GroupConfig(name="head", joints=("yaw", "pitch", "roll"), euler="zyx", f=2.0, zeta=0.9, r=0.0)
    # a long stale_after: joints must hold the group's last target on their own merits
    rig = make_rig(joints, groups=(head,), daemon={"stale_after": 30.0})
    rig.loop.start()
    q = euler_to_quat("zyx", [math.radians(35.0), math.radians(60.0), math.radians(5.0)])
    rig.send(orientations={"head": q})
    rig.run(3.0)
    # pitch 60 is beyond its limit 40: the target orientation is clamped into the limits
    assert rig.loop.target.tolist() == pytest.approx([35.0, 40.0, 5.0], abs=1e-6)
    assert rig.loop.commanded == pytest.approx([35.0, 40.0, 5.0], abs=0.2)
    # a per-joint target hands the group back to the per-joint followers, smoothly, and
    # the other joints of the group hold the group's last target (also while it is fresh)
    q2 = euler_to_quat("zyx", [math.radians(-20.0), math.radians(10.0), math.radians(-5.0)])
    rig.send(orientations={"head": q2})
    rig.run(2.0)
    before = rig.loop.commanded.copy()
    rig.send({"yaw": 0.0})
    rig.loop.tick()
    assert np.abs(rig.loop.commanded - before).max() < 0.5
    rig.run(3.0)
    assert rig.loop.commanded == pytest.approx([0.0, 10.0, -5.0], abs=0.2)


def test_wrapping_joint_takes_the_short_way() -> None:
    rig = make_rig((joint("turn", 1, min=-180.0, max=180.0, period=360.0, f=2.0, zeta=1.0),),
                   positions={"a": {1: 2048 + 1934}})          # about 170 degrees
    rig.loop.start()
    assert rig.loop.commanded[0] == pytest.approx(170.0, abs=0.1)
    rig.send({"turn": -170.0})
    seen = []
    for _ in range(1500):
        rig.loop.tick()
        seen.append(rig.loop.commanded[0])
    seen_a = np.array(seen)
    assert ((seen_a >= -180.0) & (seen_a < 180.0)).all()
    # through +-180, never through 0
    assert np.abs(seen_a).min() > 160.0
    assert seen_a[-1] == pytest.approx(-170.0, abs=0.2)


def test_wrapping_joint_away_from_its_seam_moves_exactly_like_a_bounded_one() -> None:
    """Taking the short way round costs no rounding: a continuous joint and a bounded twin
    fed the same targets (never near the seam, and above 0, where the follower's frame for
    the continuous joint, [0, 360), holds the same numbers as the loop's, [-180, 180)) get
    the same commands and velocities, bit for bit, with and without caps."""
    for caps in ({}, {"max_velocity": 40.0, "max_acceleration": 300.0}):
        twins = (joint("turn", 1, min=-180.0, max=180.0, period=360.0, **caps),
                 joint("bounded", 2, min=-180.0, max=180.0, **caps))
        rig = make_rig(twins, positions={"a": {1: 2100, 2: 2100}})
        rig.loop.start()
        for k in range(600):
            if k % 5 == 0:
                angle = 60.0 + 50.0 * math.sin(0.013 * k)
                rig.send({"turn": angle, "bounded": angle})
            rig.loop.tick()
            assert rig.loop.commanded[0] == rig.loop.commanded[1]
            assert rig.loop.commanded_velocity[0] == rig.loop.commanded_velocity[1], k


# -- faults and status ---------------------------------------------------------------------------

def test_hardware_error_shows_in_status() -> None:
    rig = make_rig((joint("a0", 1), joint("a1", 2)))
    rig.loop.start()
    rig.buses["a"].set_hardware_error(2, ["overheating"])
    rig.run(2.5)
    joints = {j["name"]: j for j in rig.loop.status()["joints"]}
    assert joints["a1"]["faults"] == ["overheating"]
    assert joints["a0"]["faults"] == []
    assert joints["a0"]["temperature"] is not None


def test_one_spurious_status_read_does_not_mark_a_fault() -> None:
    from servoflow.drivers.bus import HardwareStatus

    rig = make_rig((joint("a0", 1),))
    bus = rig.buses["a"]
    real = bus.read_hardware_error
    calls = {"n": 0}

    def flaky(servo_id: int) -> HardwareStatus:
        calls["n"] += 1
        if calls["n"] == 2:      # a late reply to another request, taken for this one
            return HardwareStatus(servo_id, 0xE2, ("angle_sensor", "overload", "bit6", "bit7"))
        return real(servo_id)

    bus.read_hardware_error = flaky  # type: ignore[method-assign]
    rig.loop.start()
    rig.run(4.5)
    assert calls["n"] >= 4
    assert rig.loop.status()["joints"][0]["faults"] == []


def test_port_gone_is_counted_and_the_loop_keeps_its_rate() -> None:
    rig = make_rig((joint("a0", 1),))
    rig.loop.start()
    rig.buses["a"].unplugged = True
    rig.run(0.5)
    status = rig.loop.status()
    bus = status["buses"][0]
    assert bus["up"] is False and "port gone" in bus["last_error"]
    assert status["loop"]["ticks"] == pytest.approx(250, abs=2) and status["loop"]["overruns"] == 0
    rig.buses["a"].unplugged = False
    rig.run(3.0)
    assert rig.loop.status()["buses"][0]["up"] is True


# -- threads ---------------------------------------------------------------------------------------

class SlowBus(MockBus):
    """A bus whose sync write takes 30 ms (a saturated or retrying port)."""

    def _sync_write(self, address, size, items):  # type: ignore[no-untyped-def]
        time.sleep(0.03)
        super()._sync_write(address, size, items)


def test_buses_do_not_wait_for_each_other() -> None:
    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=200.0),
        buses=(BusConfig(name="fast", protocol="dynamixel2", port="m1", baudrate=1_000_000),
               BusConfig(name="slow", protocol="dynamixel2", port="m2", baudrate=1_000_000)),
        joints=(joint("f0", 1, bus="fast"), joint("s0", 1, bus="slow")),
    )
    buses = {"fast": MockBus({1: MODEL}, "dynamixel2"), "slow": SlowBus({1: MODEL}, "dynamixel2")}
    inbox = TargetInbox(TargetSchema.from_config(cfg))
    loop = ControlLoop(cfg, buses, inbox, clock=RealClock(), threaded=True,
                       gc_policy=GcPolicy(enabled=False))
    loop.start()
    inbox.put(TargetMessage({"f0": 20.0, "s0": 20.0}, {}, {}, time.monotonic(), "t"))
    try:
        for _ in range(100):                  # 0.5 s
            loop.tick()
    finally:
        loop.stop()
    fast = len(buses["fast"].sync_writes())
    slow = len(buses["slow"].sync_writes())
    assert fast >= 90                         # about every tick
    assert slow <= 25                         # about every 30 ms, newest goals only
    assert loop.workers["slow"].mailbox.superseded > 50
    assert loop.scheduler is not None and loop.scheduler.overruns <= 5


def test_worker_threads_are_woken_at_the_end_of_the_tick_before_later_wakes() -> None:
    """A worker thread would only wait for the interpreter lock the loop thread holds: its
    goals are posted without a wake-up, which comes once the tick's work is done; a thread
    asking to be woken after the tick (the state's) comes after the workers."""
    cfg = RobotConfig(daemon=DaemonConfig(rate_hz=200.0),
                      buses=(BusConfig(name="a", protocol="dynamixel2", port="m1", baudrate=1_000_000),),
                      joints=(joint("a0", 1),))
    buses = {"a": MockBus({1: MODEL}, "dynamixel2")}
    inbox = TargetInbox(TargetSchema.from_config(cfg))
    loop = ControlLoop(cfg, buses, inbox, clock=RealClock(realtime_priority=None), threaded=True,
                       gc_policy=GcPolicy(enabled=False))
    loop.start()
    events: list[str] = []
    mailbox = loop.workers["a"].mailbox
    post, wake = mailbox.post, mailbox.wake

    def posting(*args: object) -> None:
        post(*args)     # type: ignore[arg-type]
        events.append("post" if mailbox.seq != mailbox._taken else "post, taken at once")

    def waking() -> None:
        events.append("worker woken")
        wake()

    mailbox.post, mailbox.wake = posting, waking    # type: ignore[method-assign]
    loop.tick_observers.append(lambda now: (events.append("observer"),
                                            loop.wake_after_tick(lambda: events.append("state woken"))))
    written = len(buses["a"].sync_writes())
    try:
        assert mailbox.defer_wake
        for _ in range(3):
            loop.tick()
    finally:
        loop.stop()
    assert events[:8] == ["post", "observer", "worker woken", "state woken"] * 2
    assert len(buses["a"].sync_writes()) > written   # the woken worker wrote


def test_gc_policy_takes_over_and_gives_back() -> None:
    assert gc.isenabled()
    policy = GcPolicy(gen0_interval=0.1, gen1_interval=1.0, full_interval=10.0)
    policy.start(0.0)
    try:
        assert not gc.isenabled()
        assert policy.maybe_collect(0.05, slack=1.0) == -1     # not due yet
        assert policy.maybe_collect(0.2, slack=0.0) == -1      # due, but no slack: later
        assert policy.maybe_collect(0.2, slack=1.0) == 0
        assert policy.maybe_collect(1.5, slack=1.0) == 1
        assert policy.maybe_collect(11.0, slack=1.0) == 2
        assert policy.stats.collections == 3
    finally:
        policy.stop()
    assert gc.isenabled()


def test_replace_keeps_config_frozen() -> None:
    # the loop never mutates the config it was given (a reload compares old and new)
    rig = make_rig((joint("a0", 1),))
    before = replace(rig.config)
    rig.loop.start()
    rig.loop.submit(lambda: rig.loop.set_params("a0", f=3.0))
    rig.loop.tick()
    assert rig.config == before


def test_mailbox_latest_wins_and_keeps_the_older_input_stamp() -> None:
    from servoflow.daemon.workers.thread import GoalMailbox

    box = GoalMailbox(2)
    goals, active = np.zeros(2, dtype=np.int64), np.zeros(2, dtype=bool)
    assert box.take(goals, active, 0.0) is None
    box.post(np.array([1, 2]), np.array([True, True]), 5.0, 5.1)
    box.post(np.array([3, 4]), np.array([True, False]), math.nan, 5.2)   # before the worker woke
    assert box.take(goals, active, 0.0) == (5.0, 5.2)   # newest goals, carrying the input of 5.0
    assert goals.tolist() == [3, 4] and active.tolist() == [True, False]
    assert box.superseded == 1
    assert box.take(goals, active, 0.0) is None


def test_model_detected_by_ping_when_not_configured() -> None:
    rig = make_rig((joint("a0", 1),))
    cfg = replace(rig.config, joints=(replace(rig.config.joints[0], model=None),))
    loop = ControlLoop(cfg, rig.buses, rig.inbox, clock=rig.clock, threaded=False)
    loop.start()
    assert loop._units["a0"].model.name == MODEL
    assert any(w.register == "torque_enable" for w in rig.buses["a"].writes)


# -- hooks for the safety policy, reloads and tuning ---------------------------------------------

def test_observers_deactivate_restart_and_bus_jobs() -> None:
    rig = make_rig((joint("a0", 1, f=2.0, zeta=0.7, r=1.5), joint("a1", 2)))
    seen: list[float] = []
    rig.loop.tick_observers.append(seen.append)
    rig.loop.tick_observers.append(lambda now: 1 / 0)      # a broken observer is contained
    rig.loop.start()
    rig.send({"a0": 30.0, "a1": 10.0})
    rig.run(0.2)
    assert len(seen) == rig.loop.ticks and seen[-1] == rig.loop.scheduler.now  # type: ignore[union-attr]
    rig.loop.deactivate([0])
    n = len(rig.goals())
    rig.run(0.2)
    assert all(set(g) == {2} for g in rig.goals()[n:])      # a0 no longer commanded
    # meanwhile the servo was moved to -20 degrees; restart from there: no jump, no kick
    units = rig.units["a0"]
    job = rig.loop.workers["a"].call(lambda bus: bus.read_positions([1]))
    rig.buses["a"].servo(1).move_by_hand(float(units.to_ticks(-20.0)))
    rig.loop.tick()
    assert job.result(timeout=0).missing == frozenset()
    rig.loop.restart_joints([0], [-20.0])
    rig.loop.tick()
    first = rig.angle("a0", rig.goals()[-1][1])
    assert first == pytest.approx(-20.0, abs=0.1)
    rig.run(1.0)
    # it holds where it was restarted until the stream speaks again
    assert rig.loop.commanded[0] == pytest.approx(-20.0, abs=0.05)
    rig.send({"a0": 0.0})
    rig.run(3.0)
    assert rig.loop.commanded[0] == pytest.approx(0.0, abs=0.1)


def test_hold_at_parks_through_the_follower() -> None:
    rig = make_rig((joint("a0", 1, f=2.0, zeta=1.0),))
    rig.loop.start()
    rig.send({"a0": 40.0})
    rig.run(3.0)
    rig.loop.hold_at([0], [5.0])
    steps = []
    for _ in range(1500):
        before = rig.loop.commanded[0]
        rig.loop.tick()
        steps.append(abs(rig.loop.commanded[0] - before))
    assert rig.loop.commanded[0] == pytest.approx(5.0, abs=0.1)
    assert max(steps) < 0.5                      # a smooth move, not a jump


def test_set_limits_and_caps_live() -> None:
    rig = make_rig((joint("a0", 1, f=3.0, zeta=1.0),))
    rig.loop.start()
    rig.send({"a0": 20.0})
    rig.run(2.0)
    rig.loop.set_limits(0, -90.0, 30.0)
    rig.loop.set_caps(0, 20.0, None)
    rig.send({"a0": 60.0})
    prev = rig.loop.commanded[0]
    for _ in range(500):
        rig.loop.tick()
        assert abs(rig.loop.commanded[0] - prev) <= 20.0 * 0.002 + 1e-9
        prev = rig.loop.commanded[0]
    assert rig.loop.target[0] == 30.0
    rig.run(2.0)
    assert rig.loop.commanded[0] == pytest.approx(30.0, abs=0.05)
    rig.loop.set_caps(0, None, None)
    assert not rig.loop.limits.has_caps
    with pytest.raises(ValueError, match="min < max"):
        rig.loop.set_limits(0, 10.0, 10.0)


# -- socket inputs served by the loop thread ----------------------------------------------------

def test_input_pass_runs_before_targets_are_taken_and_cannot_stop_the_loop() -> None:
    from servoflow.daemon.loop.loop import INPUT_PASS_SHARE, inputs_in_loop

    rig = make_rig((joint("a0", 1),), rate=1000.0)
    rig.loop.start()
    budgets: list[float] = []

    def pass_(budget: float) -> int:
        budgets.append(budget)
        if len(budgets) == 3:     # a message arrives during this pass: used in the same tick
            rig.send({"a0": 30.0})
        if len(budgets) == 5:
            raise RuntimeError("an input bug")
        return 0

    rig.loop.input_pass = pass_
    for _ in range(3):
        rig.loop.tick()
    assert rig.loop.target[0] == 30.0 and rig.loop.messages == 1
    for _ in range(7):
        rig.loop.tick()
    assert len(budgets) == 10 and rig.loop.input_pass_errors == 1 and rig.loop.ticks == 10
    assert budgets[0] == pytest.approx(INPUT_PASS_SHARE / 1000.0)
    # who serves them: "auto" by rate, or as configured
    assert inputs_in_loop(DaemonConfig(rate_hz=500.0)) and not inputs_in_loop(DaemonConfig(rate_hz=200.0))
    assert inputs_in_loop(DaemonConfig(rate_hz=50.0, input_service="loop"))
    assert not inputs_in_loop(DaemonConfig(rate_hz=1000.0, input_service="thread"))
