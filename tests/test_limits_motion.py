"""Motion at the joint limits, on MockBus with a simulated clock: a joint found outside its
limits is brought inside at its approach speed (start, reconnect), and an acceleration cap
holds all the way into a limit."""
from __future__ import annotations

import concurrent.futures
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from servoflow.config.loader import ConfigError, load_config
from servoflow.config.schema import DEFAULT_APPROACH_DEG_S
from servoflow.daemon.loop.targets import TargetMessage

from service_rig import ROBOT_TOML, Rig, joint, make_rig, rig_for

RATE = 250.0
PERIOD = 1.0 / RATE


def commanded_run(rig: Rig, seconds: float, k: int = 0, each=None) -> np.ndarray:
    """Tick for ``seconds``; the commanded angle of joint ``k`` after every tick."""
    out = []
    end = rig.clock.monotonic() + seconds
    while rig.clock.monotonic() < end:
        if each is not None:
            each()
        rig.loop.tick()
        out.append(float(rig.loop.commanded[k]))
    return np.array(out)


def assert_approach(path: np.ndarray, start: float, limit: float, speed: float, period: float) -> None:
    """Monotonic from ``start`` into ``limit``, no step above ``speed * period``, and there."""
    steps = np.diff(np.concatenate(([start], path)))
    direction = np.sign(limit - start)
    assert (steps * direction >= -1e-12).all(), "moved back"
    assert np.abs(steps).max() <= speed * period * (1 + 1e-9), np.abs(steps).max() / period
    assert path[-1] == pytest.approx(limit, abs=1e-9)


# -- item: a joint outside its limits ----------------------------------------------------------

def test_start_outside_the_limits_closes_in_at_the_default_approach_speed() -> None:
    rig = make_rig((joint("a0", 1, min=20.0, max=90.0), joint("a1", 2, min=-90.0, max=-30.0)),
                   positions={"a": {1: 2048, 2: 2048}})          # both at 0 degrees
    path0, path1 = [], []

    def record() -> None:
        path0.append(float(rig.loop.commanded[0]))
        path1.append(float(rig.loop.commanded[1]))

    commanded_run(rig, 2.0, each=record)
    record()
    # the first write was the present position, then a bounded approach from below and above
    assert rig.goal_ticks("a0")[0] == 2048 and rig.goal_ticks("a1")[0] == 2048
    assert_approach(np.array(path0[1:]), 0.0, 20.0, DEFAULT_APPROACH_DEG_S, PERIOD)
    assert_approach(np.array(path1[1:]), 0.0, -30.0, DEFAULT_APPROACH_DEG_S, PERIOD)
    # taking about 1 s for 20 degrees (not one write), and then it holds there
    reached = int(np.argmax(np.abs(np.array(path0) - 20.0) < 1e-9))
    assert reached * PERIOD == pytest.approx(20.0 / DEFAULT_APPROACH_DEG_S, abs=3 * PERIOD)
    assert rig.loop.limits.lo[0] == 20.0 and rig.loop.limits.hi[1] == -30.0
    assert not rig.loop.limits.ramps.active


def test_approach_speed_is_configurable_and_never_above_max_velocity() -> None:
    rig = make_rig((joint("a0", 1, min=20.0, max=90.0, approach_velocity=50.0),
                    joint("a1", 2, min=20.0, max=90.0, max_velocity=8.0)),
                   positions={"a": {1: 2048, 2: 2048}})
    assert rig.loop.limits.approach.tolist() == [50.0, 8.0]
    paths = np.array([commanded_run(rig, 3.0, k=0)])
    assert_approach(paths[0], 0.0, 20.0, 50.0, PERIOD)
    assert abs(np.diff(paths[0])).max() == pytest.approx(50.0 * PERIOD)
    # the capped joint runs at its max_velocity (8 deg/s): 2.5 s for 20 degrees
    assert rig.loop.commanded[1] == pytest.approx(min(20.0, 8.0 * (rig.loop.ticks - 1) * PERIOD), abs=0.1)


def test_approach_accelerates_and_brakes_within_max_acceleration() -> None:
    rig = make_rig((joint("a0", 1, min=20.0, max=90.0, approach_velocity=40.0, max_acceleration=100.0),),
                   positions={"a": {1: 2048}})
    path = commanded_run(rig, 3.0)
    assert_approach(path[1:], 0.0, 20.0, 40.0, PERIOD)
    v = np.diff(np.concatenate(([0.0], path))) / PERIOD
    assert np.abs(np.diff(v)).max() / PERIOD <= 100.0 * (1 + 1e-9)
    assert v.max() == pytest.approx(40.0)                      # it did reach its speed


def test_a_target_inside_is_followed_from_where_the_joint_is() -> None:
    rig = make_rig((joint("a0", 1, min=20.0, max=90.0, f=2.0, zeta=1.0),), positions={"a": {1: 2048}})
    rig.send({"a0": 60.0})
    path = commanded_run(rig, 3.0)
    # the follower takes it from 0 (no jump to 20 first), never back below where it was
    assert abs(path[0]) < 0.1 and (np.diff(path) >= -1e-9).all()
    assert path[-1] == pytest.approx(60.0, abs=0.1)
    assert rig.loop.limits.lo[0] == 20.0 and not rig.loop.limits.ramps.active


def late_jobs(rig: Rig, bus: str, ticks: int) -> Callable[[], None]:
    """Make ``bus``'s worker start every job ``ticks`` ticks after it was asked for (as a
    busy worker, or one in a process of its own, does); returns what to call before each
    tick."""
    worker = rig.loop.workers[bus]
    original = worker.call
    waiting: list[list[Any]] = []       # [fn, ticks left, the future the caller holds]

    def call(fn: Callable[[Any], Any]) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        waiting.append([fn, ticks, fut])
        return fut

    def pass_on(inner: concurrent.futures.Future[Any], outer: concurrent.futures.Future[Any]) -> None:
        exc = inner.exception()
        if exc is None:
            outer.set_result(inner.result())
        else:
            outer.set_exception(exc)

    def before_tick() -> None:
        for item in list(waiting):
            item[1] -= 1
            if item[1] < 0:
                waiting.remove(item)
                original(item[0]).add_done_callback(lambda f, outer=item[2]: pass_on(f, outer))

    worker.call = call  # type: ignore[method-assign]
    return before_tick


def test_reconnect_outside_the_limits_waits_for_the_rearm_then_closes_in() -> None:
    """Its bus comes back with the servo moved outside the limits (by hand, while away).
    The re-arm (goal := present, torque on) runs late, here three ticks: the loop must not
    command the joint meanwhile, or its goals reach the servo first and the re-arm's
    goal := present pulls it back. Then it closes in at the approach speed."""
    rig = make_rig((joint("a0", 1, min=20.0, max=90.0), joint("a1", 2)))
    rig.send({"a0": 30.0, "a1": 0.0})
    rig.run(3.0)
    bus = rig.buses["a"]
    bus.unplugged = True
    rig.run(0.5)
    assert rig.state("a0") == "offline"
    servo = rig.servo("a0")
    servo.registers["torque_enable"] = 0
    servo.move_by_hand(2048)                      # 0 degrees: 20 below its lower limit
    before_tick = late_jobs(rig, "a", 3)
    n = len(bus.writes)
    bus.unplugged = False
    commanded_run(rig, 3.0, each=before_tick)
    goals = [w.values[1] for w in bus.writes[n:] if w.register == "goal_position" and 1 in w.values]
    assert rig.state("a0") == "ok" and goals, "never commanded again"
    assert goals[0] == 2048, goals[:8]            # the re-arm's goal := present comes first
    assert (np.diff(goals) >= 0).all(), f"back and forth: {goals[:12]}"
    assert goals[-1] == 2276                      # 20 degrees
    per_tick = DEFAULT_APPROACH_DEG_S * PERIOD * rig.loop.units_of("a0").ticks_per_unit
    assert np.diff(goals).max() <= per_tick + 1   # + 1: rounding to whole ticks
    assert servo.registers["torque_enable"] == 1


# -- item: braking into a limit within max_acceleration ------------------------------------------

LIVELY = dict(min=-90.0, max=90.0, max_velocity=200.0, max_acceleration=2000.0, f=3.0, zeta=0.1, r=2.0)
# The three streams: a feed-forward velocity carrying the joint into its limit, a ringing
# follower overshooting its target into it, the same to the lower limit.
INTO_LIMIT = [(89.0, 150.0, 90.0), (89.0, None, 90.0), (-89.0, -40.0, -90.0)]


def stream_into_limit(rig: Rig, target: float, velocity: float | None, seconds: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A 50 Hz stream of ``target`` (with ``velocity``) for ``seconds``: every tick's time and
    commanded angle."""
    due = [rig.clock.monotonic()]

    def send() -> None:
        now = rig.clock.monotonic()
        if now >= due[0]:
            rig.inbox.put(TargetMessage({"j1": target}, {} if velocity is None else {"j1": velocity}, {},
                                        now, "test"))
            due[0] += 0.02

    times = []
    path = commanded_run(rig, seconds, each=lambda: (send(), times.append(rig.clock.monotonic())))
    assert rig.loop.scheduler is not None
    times = times[1:] + [rig.loop.scheduler.now]
    return np.array(times), path


def peak_acceleration(times: np.ndarray, path: np.ndarray) -> float:
    T = np.diff(times)
    v = np.diff(path) / T
    return float(np.abs(np.diff(v) / T[1:]).max())


@pytest.mark.parametrize("rate", [250.0, 1000.0])
@pytest.mark.parametrize("target,velocity,limit", INTO_LIMIT)
def test_acceleration_cap_holds_into_the_limit(rate: float, target: float, velocity: float | None,
                                               limit: float) -> None:
    rig = make_rig((joint("j1", 1, **LIVELY),), rate=rate)
    times, path = stream_into_limit(rig, target, velocity)
    # constant ticks: the cap holds exactly (the tolerance is floating-point rounding only)
    assert peak_acceleration(times, path) <= 2000.0 * (1 + 1e-6)
    assert np.abs(path).max() <= 90.0
    if velocity is not None:
        assert path[-1] == limit                  # carried all the way there, not short of it


def test_braking_into_a_limit_under_tick_jitter() -> None:
    """Ticks that wake up late by 0.2 ms on average (5 % of the period, exponentially
    distributed). The cap is checked per tick, and a tick shorter than the one before it
    leaves less room to brake than was planned: braking needs a change of velocity of
    ``a (T_prev + T) / 2`` where the tick allows ``a T``. The brake plans with BRAKE_SHARE of
    the cap, which covers a tick up to 22 % shorter than its predecessor; beyond that the
    excess is exactly that ratio, and no more (no wind-up, no clamp stop at the limit)."""
    from servoflow.daemon.base.clock import Jitter
    from servoflow.daemon.loop.limits import BRAKE_SHARE

    shortest = 1.0
    for seed in range(3):
        rig = make_rig((joint("j1", 1, **LIVELY),), jitter=Jitter(mean_extra=0.05 * PERIOD, seed=seed))
        for target, velocity, _limit in INTO_LIMIT:
            times, path = stream_into_limit(rig, target, velocity, seconds=1.5)
            T = np.diff(times)
            v = np.diff(path) / T
            accel = np.abs(np.diff(v) / T[1:])
            allowed = 2000.0 * np.maximum(1.0, BRAKE_SHARE * (T[:-1] + T[1:]) / (2.0 * T[1:]))
            assert (accel <= allowed * (1 + 1e-6)).all(), (seed, target, (accel / allowed).max())
            shortest = min(shortest, float((T[1:] / T[:-1]).min()))
    assert shortest < 0.7            # the jitter did produce ticks much shorter than the last


def test_without_caps_the_limit_is_still_the_clamp() -> None:
    rig = make_rig((joint("j1", 1, min=-90.0, max=90.0, f=3.0, zeta=0.1, r=2.0),))
    times, path = stream_into_limit(rig, 89.0, 150.0)
    v = np.diff(path) / np.diff(times)
    assert path.max() == 90.0 and np.abs(v).max() > 300.0    # uncapped, as before
    assert rig.loop.limits.clamp_hits[0] > 0


# -- the config key ------------------------------------------------------------------------------

def test_approach_velocity_is_validated_and_applies_live(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT_TOML.replace("park = 0.0", "park = 0.0\napproach_velocity = 5.0", 1))
    cfg = load_config(path)
    assert cfg.joint("shoulder").approach_velocity == 5.0 and cfg.joint("elbow").approach_velocity is None
    for bad, why in (("approach_velocity = 0.0", "must be greater than 0"),
                     ("approach_velocity = 50.0\nmax_velocity = 40.0", "must be at most max_velocity (40)")):
        path.write_text(ROBOT_TOML.replace("park = 0.0", f"park = 0.0\n{bad}", 1))
        with pytest.raises(ConfigError, match=r"joint\[0\] 'shoulder'\.approach_velocity") as err:
            load_config(path)
        assert why in str(err.value)
    from servoflow.config.diff import diff_configs

    path.write_text(ROBOT_TOML.replace("park = 0.0", "park = 0.0\napproach_velocity = 7.5", 1))
    diff = diff_configs(cfg, load_config(path))
    assert [c.key for c in diff.live] == ["joint 'shoulder'.approach_velocity"] and not diff.restart
    # applied by a reload, and used by the next limits that close in
    from servoflow.daemon.service.reload import Reloader
    from test_reload import reload

    rig = rig_for(cfg)
    assert rig.loop.limits.approach.tolist() == [5.0, DEFAULT_APPROACH_DEG_S]
    outcome = reload(rig, Reloader(path, lambda: rig.loop))
    assert outcome.ok and rig.loop.limits.approach.tolist() == [7.5, DEFAULT_APPROACH_DEG_S]
    rig.loop.set_caps(0, 3.0, None)               # a lower max_velocity caps it
    assert rig.loop.limits.approach[0] == 3.0
