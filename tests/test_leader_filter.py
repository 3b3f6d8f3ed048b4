"""The leader prefilter (``[[leader]] smoothing``): the filter alone, its config key, and a
detented leader step through the real loop on the emulator (simulated clock, lock step)."""
from __future__ import annotations

import math
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from servoflow.config.schema import BusConfig, DaemonConfig, JointConfig, LeaderConfig, RobotConfig
from servoflow.config.settings import LEADER_SMOOTHING_S
from servoflow.daemon.base.clock import SimClock
from servoflow.daemon.loop.leader_filter import LeaderFilter
from servoflow.daemon.loop.loop import ControlLoop
from servoflow.daemon.loop.targets import TargetInbox, TargetSchema
from servoflow.drivers.bus import open_bus
from servoflow.drivers.sim.emulator import EmulatedRobot

from test_config import SOURCE, only_problem, parse
from test_leader import with_leader

TAU = 0.025
DETENT = 360.0 / 29


def run(f: LeaderFilter, times: np.ndarray, value: float, k: int = 0) -> np.ndarray:
    return np.array([f.update(k, value, float(t)) for t in times])


def exact_step(t: np.ndarray, tau: float) -> np.ndarray:
    """Unit step response of the critically damped second-order low-pass from rest."""
    return 1.0 - (1.0 + t / tau) * np.exp(-t / tau)


# -- the filter -------------------------------------------------------------------------------

def test_step_response_is_the_critically_damped_one_with_no_overshoot() -> None:
    f = LeaderFilter([TAU], [None])
    assert f.update(0, 0.0, 10.0) == 0.0                  # the first reading passes: at rest there
    times = 10.0 + np.arange(1, 200) * 0.004
    out = run(f, times, 1.0)
    assert out == pytest.approx(exact_step(times - 10.0, TAU), abs=1e-12)
    assert np.all(np.diff(out) > 0.0) and out.max() < 1.0
    # its rate starts at zero: the first interval moves it far less than the reading's step
    assert out[0] < 0.02


def test_irregular_read_intervals_give_the_same_path_as_regular_ones() -> None:
    rng = np.random.default_rng(3)
    times = 10.0 + np.cumsum(rng.uniform(0.0005, 0.012, 150))
    f = LeaderFilter([TAU], [None])
    f.update(0, 0.0, 10.0)
    assert run(f, times, 1.0) == pytest.approx(exact_step(times - 10.0, TAU), abs=1e-12)


def test_a_reading_at_the_same_time_or_earlier_moves_nothing() -> None:
    f = LeaderFilter([TAU], [None])
    f.update(0, 0.0, 10.0)
    x = f.update(0, 5.0, 10.01)
    assert f.update(0, 50.0, 10.01) == x
    assert f.update(0, 50.0, 10.0) == x


def test_reset_starts_at_the_reading_at_rest() -> None:
    f = LeaderFilter([TAU], [None])
    f.update(0, 0.0, 10.0)
    run(f, 10.0 + np.arange(1, 10) * 0.004, 30.0)         # moving
    assert f.reset(0, -20.0, 11.0) == -20.0
    assert f.v[0] == 0.0
    assert f.update(0, -20.0, 11.004) == -20.0            # at rest there, not carrying the old rate


def test_zero_smoothing_passes_readings_as_they_are() -> None:
    f = LeaderFilter([0.0, TAU], [None, None])
    for t, value in ((10.0, 0.0), (10.004, 12.4), (10.008, -3.0)):
        assert f.update(0, value, t) == value


def test_a_wrapping_joint_is_filtered_the_short_way_round() -> None:
    f = LeaderFilter([TAU], [360.0])
    f.update(0, 175.0, 10.0)
    out = run(f, 10.0 + np.arange(1, 100) * 0.004, -175.0)   # 10 deg on, across +-180
    # given near the reading (175 is -185 a turn down), rising through -180, never back via 0
    assert out[0] == pytest.approx(-185.0 + 10.0 * exact_step(np.array([0.004]), TAU)[0], abs=1e-9)
    assert np.all(np.diff(out) > 0.0)
    assert out[-1] == pytest.approx(-175.0, abs=1e-3)


def test_no_input_makes_it_produce_nan() -> None:
    rng = np.random.default_rng(7)
    f = LeaderFilter([TAU, 1e-9, 1.0], [None, 360.0, None])
    t = 10.0
    for _ in range(3000):
        t += float(rng.choice([0.0, 1e-12, 0.004, 0.2, 1e6]))
        value = float(rng.uniform(-1e6, 1e6))
        for k in range(3):
            assert math.isfinite(f.update(k, value, t))


@pytest.mark.parametrize("tau", [-0.1, math.nan, math.inf])
def test_a_bad_time_constant_is_refused(tau: float) -> None:
    with pytest.raises(ValueError):
        LeaderFilter([tau], [None])


# -- config ---------------------------------------------------------------------------------------

def test_smoothing_defaults_on_and_zero_turns_it_off() -> None:
    leader = {"joint": "elbow", "bus": "hand", "id": 1}
    assert parse(with_leader(leader)).leaders[0].smoothing == LEADER_SMOOTHING_S > 0.0
    assert parse(with_leader({**leader, "smoothing": 0})).leaders[0].smoothing == 0.0


@pytest.mark.parametrize("value, reason", [(-0.01, "between 0 and 1"), (2.0, "between 0 and 1"), ("fast", "number"),
                                           (True, "number")])
def test_a_bad_smoothing_is_refused_naming_file_and_key(value: object, reason: str) -> None:
    p = only_problem(with_leader({"joint": "elbow", "bus": "hand", "id": 1, "smoothing": value}))
    assert p.file == SOURCE and p.key == "leader[0] 'elbow'.smoothing"
    assert reason in p.reason


# -- a detented leader step through the loop, on the emulator -------------------------------------

RATE = 250.0


def goals_after_a_detent_step(tmp: Path, smoothing: float) -> np.ndarray:
    """The follower's commanded angle at every tick, a leader at rest stepping one detent."""
    config = RobotConfig(
        daemon=DaemonConfig(rate_hz=RATE, stale_after=0.2),
        buses=(BusConfig(name="arm", protocol="feetech-sts", port=str(tmp / "arm"), baudrate=1_000_000),
               BusConfig(name="hand", protocol="feetech-sts", port=str(tmp / "hand"), baudrate=1_000_000,
                         role="leader")),
        joints=(JointConfig(name="elbow", bus="arm", id=1, model="STS3215", min=-90.0, max=90.0,
                            f=3.0, zeta=1.0, r=0.0),),
        leaders=(LeaderConfig(joint="elbow", bus="hand", id=1, model="STS3215", smoothing=smoothing),))
    clock = SimClock(start=100.0)
    robot = EmulatedRobot(config, clock=clock.monotonic).start()
    clock.before_advance.append(robot.settle)          # lock step: the same figures every run
    buses = {b.name: open_bus(b.protocol, b.port, b.baudrate, models={1: "STS3215"}, margin_s=0.25)
             for b in config.buses}
    loop = ControlLoop(config, buses, TargetInbox(TargetSchema.from_config(config)), clock=clock,
                       threaded=False)
    hand = robot.buses["hand"]
    try:
        loop.start()
        units = loop.leaders.buses[0].units[0]
        out = []
        for k in range(round(1.5 * RATE)):
            if k == round(0.3 * RATE):
                with hand.lock:
                    assert hand.servo(1).move_by_hand(units.to_ticks(DETENT))
            loop.tick()
            out.append(float(loop.commanded[0]))
        return np.array(out)
    finally:
        loop.stop()
        for bus in buses.values():
            bus.close()
        robot.stop()


@pytest.fixture
def tmp() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="sf-leader-") as d:    # short: pty link paths
        yield Path(d)


def test_a_detent_step_reaches_the_follower_with_continuous_acceleration(tmp: Path) -> None:
    smooth = goals_after_a_detent_step(tmp, LEADER_SMOOTHING_S)
    plain = goals_after_a_detent_step(tmp, 0.0)
    for goals in (smooth, plain):
        assert goals[0] == pytest.approx(0.0, abs=0.1)
        assert goals[-1] == pytest.approx(DETENT, abs=0.3)              # both get there
    jerk_smooth = np.abs(np.diff(smooth, 3)).max() * RATE ** 3
    jerk_plain = np.abs(np.diff(plain, 3)).max() * RATE ** 3
    # without the filter the acceleration jumps by (2 pi f)^2 * step within one tick
    assert jerk_plain > 0.5 * (2 * math.pi * 3.0) ** 2 * DETENT * RATE
    # with it the jerk stays near what the cascade gives continuously (4e4 deg/s^3 here)
    assert jerk_smooth < 6.0e4 < jerk_plain / 10


# -- in the leader input: comeback, short misses, range and limits ------------------------------

def test_a_leader_back_after_going_stale_starts_its_filter_at_the_reading() -> None:
    from test_leader import Teleop

    t = Teleop(stale_after=0.2)
    filt = t.loop.leaders.filter
    t.move_leader(40.0)
    t.run(1.0)
    assert filt.x[0] == pytest.approx(40.0, abs=0.1)
    t.hand.silent_ids.add(7)
    t.move_leader(-40.0)
    t.run(0.5)                                    # longer than stale_after
    t.hand.silent_ids.clear()
    t.run(1.0 / 100.0)                            # one read back
    assert filt.x[0] == pytest.approx(-40.0, abs=0.1) and filt.v[0] == 0.0


def test_a_short_miss_keeps_the_filter_going_over_the_longer_interval() -> None:
    from test_leader import Teleop

    t = Teleop(stale_after=0.2)
    filt = t.loop.leaders.filter
    t.run(0.5)
    t.hand.silent_ids.add(7)
    t.move_leader(40.0)
    t.run(0.05)                                   # shorter than stale_after
    t.hand.silent_ids.clear()
    t.run(1.0 / 100.0)
    # filtered over the whole gap from the last reading, not reset to the new one
    assert 0.0 < filt.x[0] < 40.0 * exact_step(np.array([0.07]), filt.tau[0])[0] + 1e-6


@pytest.mark.parametrize("span, far", [((0.0, 50.0), 80.0), (None, 120.0)])
def test_smoothing_comes_after_range_and_the_limits(span: tuple[float, float] | None, far: float) -> None:
    rig = LeaderInputRig(span)
    rig.read(-far, 10.0)
    for k in range(1, 300):
        # a fast sweep up into the joint's max (90) and held beyond it: the filter would
        # overshoot a moving input's end, the target never passes the limit
        rig.read(min(far, -far + 2 * far * k / 40), 10.0 + 0.004 * k)
    assert rig.targets[0] == -90.0
    assert max(rig.targets) <= 90.0
    assert rig.targets[-1] == pytest.approx(90.0, abs=1e-3)
    assert np.all(np.diff(rig.targets) >= 0.0)


class LeaderInputRig:
    """A LeaderInput on its own: readings straight into on_read, targets out of the inbox."""

    def __init__(self, span: tuple[float, float] | None) -> None:
        from servoflow.daemon.loop.leaders import LeaderInput
        from servoflow.drivers.control_table import get_model
        from servoflow.drivers.units import JointUnits

        config = RobotConfig(
            daemon=DaemonConfig(rate_hz=RATE),
            buses=(BusConfig(name="arm", protocol="feetech-sts", port="a", baudrate=1_000_000),
                   BusConfig(name="hand", protocol="feetech-sts", port="h", baudrate=1_000_000, role="leader")),
            joints=(JointConfig(name="j", bus="arm", id=1, model="STS3215", min=-90.0, max=90.0, f=3.0,
                                zeta=1.0, r=0.0),),
            leaders=(LeaderConfig(joint="j", bus="hand", id=1, model="STS3215", range=span),))
        self.inbox = TargetInbox(TargetSchema.from_config(config))
        self.input = LeaderInput(config, self.inbox, period=1.0 / RATE)
        self.bus = self.input.buses[0]
        self.bus.units = [JointUnits(get_model("STS3215", "feetech-sts"), 0.0, False)]
        self.targets: list[float] = []

    def read(self, deg: float, at: float) -> None:
        self.input.on_read(self.bus, {1: int(self.bus.units[0].to_ticks(deg))}, at)
        self.targets.append(float(self.inbox.drain().targets[0]))


# -- the leader worker's read timing ----------------------------------------------------------------

def test_the_time_allowed_for_a_read_is_the_median_of_the_recent_ones() -> None:
    from servoflow.daemon.workers.leader import READ_REFRESH, READ_WINDOW, ReadAllowance

    a = ReadAllowance()
    assert not a.known
    a.record(0.001)
    a.record(0.003)
    assert a.known and a.seconds == 0.003             # the longest until there are enough
    for k in range(READ_WINDOW):
        a.record(0.001 if k % 4 else 0.004)           # a slow read in four
    assert a.seconds == pytest.approx(0.001)
    for _ in range(READ_REFRESH):
        a.record(0.009)                               # one refresh of slow reads moves it little
    assert a.seconds == pytest.approx(0.001)
