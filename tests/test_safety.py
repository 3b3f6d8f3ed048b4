"""The safety policy: pure decisions, then the supervisor on MockBus with simulated time."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from servoflow.config.schema import SafetyConfig, TemperatureLimits, VoltageLimits
from servoflow.daemon.service.control_socket import ControlError
from servoflow.daemon.service.reboot import handle_reboot
from servoflow.daemon.service.runtime import require_running
from servoflow.daemon.service.safety import (
    FAULTED, LIMITED, OFFLINE, OK, check_temperature, check_voltage, park_settled, stale_park_due,
    stop_plan, threshold_cleared,
)

from service_rig import config, joint, make_rig, max_goal_step

# -- pure decisions -------------------------------------------------------------------------


def test_temperature_levels() -> None:
    lim = TemperatureLimits(warn=55.0, limit=65.0, action="release")
    assert check_temperature(lim, 40.0).level == "ok"
    v = check_temperature(lim, 56.0)
    assert v.level == "warn" and "55" in v.reason
    v = check_temperature(lim, 65.0)
    assert v.level == "limit" and v.action == "release" and "65" in v.reason
    assert check_temperature(lim, math.nan).level == "ok"
    assert check_temperature(TemperatureLimits(warn=None, limit=None), 99.0).level == "ok"


def test_voltage_levels() -> None:
    lim = VoltageLimits(warn_below=11.0, limit_below=10.0, warn_above=13.0, limit_above=14.0)
    assert check_voltage(lim, 12.0).level == "ok"
    assert check_voltage(lim, 10.9).level == "warn"
    assert check_voltage(lim, 10.0).level == "limit"
    assert check_voltage(lim, 13.2).level == "warn"
    assert check_voltage(lim, 14.5).level == "limit"
    assert check_voltage(VoltageLimits(), 3.0).level == "ok"     # off unless configured


def test_threshold_cleared_has_hysteresis() -> None:
    j = joint("a", 1, temperature=TemperatureLimits(warn=55.0, limit=65.0))
    assert not threshold_cleared(j, 60.0, math.nan)     # below the limit, above the warning
    assert threshold_cleared(j, 54.0, math.nan)
    assert not threshold_cleared(j, math.nan, math.nan)  # unknown reading: stay limited
    j2 = joint("b", 2, temperature=TemperatureLimits(warn=None, limit=65.0))
    assert not threshold_cleared(j2, 62.0, math.nan) and threshold_cleared(j2, 59.0, math.nan)
    j3 = joint("c", 3, temperature=TemperatureLimits(warn=None, limit=None),
               voltage=VoltageLimits(limit_below=10.0))
    assert not threshold_cleared(j3, 30.0, 10.2) and threshold_cleared(j3, 30.0, 10.5)


def test_stop_plan_and_stale_policy() -> None:
    joints = (joint("a", 1, park=10.0), joint("b", 2))
    assert stop_plan(config(joints)).action == "hold"
    assert not stop_plan(config(joints)).releases
    plan = stop_plan(config(joints, safety=SafetyConfig(on_stop="park", park_timeout=1.2)))
    assert plan.action == "park" and plan.pose == (10.0, None) and plan.timeout == 1.2 and plan.releases
    assert stop_plan(config(joints, safety=SafetyConfig(on_stop="release"))).releases
    s = SafetyConfig(on_stale="park", park_after=3.0)
    assert not stale_park_due(s, 10.0, 8.0) and stale_park_due(s, 10.0, 6.9)
    assert not stale_park_due(SafetyConfig(on_stale="hold"), 100.0, 0.0)


def test_park_settled() -> None:
    pose = np.array([10.0, 0.0])
    mask = np.array([True, False])
    assert park_settled(np.array([10.2, 50.0]), np.array([0.1, 9.0]), pose, mask, 0.5)
    assert not park_settled(np.array([11.0, 0.0]), np.zeros(2), pose, mask, 0.5)
    assert not park_settled(np.array([10.0, 0.0]), np.array([5.0, 0.0]), pose, mask, 0.5)
    assert park_settled(np.zeros(2), np.ones(2), pose, np.zeros(2, dtype=bool), 0.5)


# -- the supervisor ---------------------------------------------------------------------------
TWO = (joint("shoulder", 1), joint("elbow", 2))


def test_hardware_error_faults_one_joint_the_other_keeps_tracking() -> None:
    rig = make_rig(TWO)
    rig.send({"shoulder": 0.0, "elbow": 0.0})
    rig.run(0.5)
    rig.buses["a"].set_hardware_error(2, ["overload"])
    rig.run(2.5)            # the once-a-second status check finds it, twice in a row
    assert rig.state("elbow") == FAULTED and "overload" in rig.supervisor.joints[1].reason
    assert not rig.loop.active[1]
    n_elbow = len(rig.goal_ticks("elbow"))
    rig.send({"shoulder": 30.0, "elbow": 40.0})
    rig.run(3.0)
    assert len(rig.goal_ticks("elbow")) == n_elbow          # no more goals for the faulted joint
    assert abs(rig.present("shoulder") - 30.0) < 1.0        # the healthy one tracks
    st = rig.supervisor.status()
    assert st["faulted"] == ["elbow"] and st["counters"]["faults"] == 1
    assert rig.supervisor.joint_status(1)["state"] == FAULTED


def _start_reboot(rig, name: str) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def call() -> None:
        try:
            out["reply"] = handle_reboot(rig.loop, rig.supervisor, {"cmd": "reboot", "joint": name},
                                         sleep=lambda s: None)
        except ControlError as exc:
            out["error"] = str(exc)

    t = threading.Thread(target=call, daemon=True)
    t.start()
    return t, out


def _tick_until_done(rig, t: threading.Thread) -> None:
    for _ in range(20000):
        if not t.is_alive():
            return
        rig.loop.tick()
        t.join(0.0005)
    pytest.fail("reboot did not finish")


def test_reboot_clears_the_fault_and_restarts_from_present() -> None:
    rig = make_rig(TWO)
    rig.send({"shoulder": 0.0, "elbow": 20.0})
    rig.run(2.0)
    rig.buses["a"].set_hardware_error(2, ["overheating"])   # XL430: shutdown -> torque off
    rig.run(2.5)
    assert rig.state("elbow") == FAULTED
    assert rig.servo("elbow").registers["torque_enable"] == 0
    rig.servo("elbow").move_by_hand(2048 + 300)              # limp: someone moved it
    rig.send({"elbow": -40.0})                               # the stream wants it elsewhere
    rig.run(0.2)
    t, out = _start_reboot(rig, "elbow")
    _tick_until_done(rig, t)
    assert "reply" in out, out
    assert out["reply"]["rebooted"] is True
    assert rig.state("elbow") == OK
    assert rig.servo("elbow").registers["torque_enable"] == 1
    present = rig.angle("elbow", 2048 + 300)
    assert abs(out["reply"]["present"] - present) < 0.2
    n = len(rig.goal_ticks("elbow"))
    rig.run(0.1)
    after = rig.goal_ticks("elbow")[n:]
    # the first goals after the restart start at the present position, not at -40
    assert abs(rig.angle("elbow", after[0]) - present) < 0.5
    assert max_goal_step([2048 + 300, *after]) <= 3


def test_reboot_refuses_while_the_cause_persists() -> None:
    rig = make_rig(TWO)
    rig.run(0.2)
    rig.buses["a"].servo(2).set_hardware_error(["overload"], persistent=True)
    rig.run(2.5)
    t, out = _start_reboot(rig, "elbow")
    _tick_until_done(rig, t)
    assert "still reports" in out.get("error", ""), out
    assert rig.state("elbow") == FAULTED


def test_bus_loss_keeps_running_and_restarts_from_present() -> None:
    joints = (joint("shoulder", 1, bus="a"), joint("wrist", 1, bus="b"))
    rig = make_rig(joints)
    rig.send({"shoulder": 10.0, "wrist": 10.0})
    rig.run(2.0)
    bus = rig.buses["a"]
    bus.unplugged = True
    rig.run(0.5)
    assert rig.state("shoulder") == OFFLINE and rig.state("wrist") == OK
    # while it is gone: the stream moves on, the servo loses power and is moved by hand
    rig.send({"shoulder": 60.0, "wrist": -20.0})
    servo = bus._servos[1]
    servo.registers["torque_enable"] = 0
    servo.move_by_hand(2048 - 400)
    rig.run(1.0)
    assert abs(rig.present("wrist") + 20.0) < 1.0      # the other bus is unaffected
    n = len(rig.goal_ticks("shoulder"))
    bus.unplugged = False
    rig.run(3.0)                                       # back-off retry, then restart
    assert rig.state("shoulder") == OK
    rec = rig.supervisor.recoveries[-1]
    assert rec.joint == "shoulder" and rec.present_ticks == 2048 - 400
    after = rig.goal_ticks("shoulder")[n:]
    assert after, "no goals after the bus came back"
    # never a jump to the stale command (60): it holds where it was found
    assert abs(rig.angle("shoulder", after[0]) - rec.present) < 0.5
    assert max_goal_step([2048 - 400, *after]) <= 3
    assert bus._servos[1].registers["torque_enable"] == 1
    # and the next target is followed smoothly from there
    rig.send({"shoulder": 0.0})
    rig.run(3.0)
    assert abs(rig.present("shoulder")) < 1.0
    assert max_goal_step(rig.goal_ticks("shoulder")[n:]) < 40


def test_silent_servo_goes_offline_and_comes_back_from_present() -> None:
    rig = make_rig(TWO)
    rig.send({"shoulder": 0.0, "elbow": 0.0})
    rig.run(1.0)
    rig.buses["a"].silent_ids.add(2)
    rig.run(1.0)
    assert rig.state("elbow") == OFFLINE and rig.state("shoulder") == OK
    rig.send({"shoulder": 25.0, "elbow": 50.0})
    rig.run(2.0)
    assert abs(rig.present("shoulder") - 25.0) < 1.0
    rig.buses["a"].silent_ids.clear()
    rig.run(0.5)
    assert rig.state("elbow") == OK
    assert abs(rig.supervisor.recoveries[-1].present) < 0.5   # it stayed where it was


def test_temperature_limit_releases_then_recovers() -> None:
    hot = TemperatureLimits(warn=55.0, limit=65.0, action="release")
    rig = make_rig((joint("shoulder", 1), joint("elbow", 2, temperature=hot)))
    rig.run(0.5)
    rig.servo("elbow").pin("present_temperature", 58)
    rig.run(2.5)
    assert rig.state("elbow") == OK and "58" in (rig.supervisor.joint_status(1)["warning"] or "")
    rig.servo("elbow").pin("present_temperature", 70)
    rig.run(2.5)
    assert rig.state("elbow") == LIMITED
    assert rig.servo("elbow").registers["torque_enable"] == 0        # action = release
    rig.servo("elbow").pin("present_temperature", 60)                 # cooler, not cool enough
    rig.run(2.5)
    assert rig.state("elbow") == LIMITED
    rig.servo("elbow").pin("present_temperature", 50)
    rig.run(2.5)
    assert rig.state("elbow") == OK
    assert rig.servo("elbow").registers["torque_enable"] == 1


def test_voltage_limit_holds() -> None:
    low = VoltageLimits(warn_below=11.0, limit_below=10.0, action="hold")
    rig = make_rig((joint("shoulder", 1, voltage=low), joint("elbow", 2)))
    rig.run(0.5)
    rig.servo("shoulder").pin("present_input_voltage", 95)       # 9.5 V
    rig.run(2.5)
    assert rig.state("shoulder") == LIMITED and "9.5 V" in rig.supervisor.joints[0].reason
    assert rig.servo("shoulder").registers["torque_enable"] == 1  # hold keeps torque
    n = len(rig.goal_ticks("shoulder"))
    rig.send({"shoulder": 45.0})
    rig.run(1.0)
    assert len(rig.goal_ticks("shoulder")) == n


def test_stale_stream_parks_after_park_after_then_follows_again() -> None:
    safety = SafetyConfig(on_stale="park", park_after=2.0)
    rig = make_rig((joint("shoulder", 1, park=-30.0), joint("elbow", 2)), safety=safety)
    rig.send({"shoulder": 20.0, "elbow": 20.0})
    rig.run(1.5)
    assert abs(rig.present("shoulder") - 20.0) < 2.0
    rig.run(4.0)
    assert rig.supervisor.joints[0].stale_parked
    assert abs(rig.present("shoulder") + 30.0) < 1.0       # parked
    assert abs(rig.present("elbow") - 20.0) < 1.0          # no park pose: holds
    assert max_goal_step(rig.goal_ticks("shoulder")) < 20   # got there through the follower
    rig.send({"shoulder": 5.0})
    rig.run(1.5)                                            # less than park_after again
    assert not rig.supervisor.joints[0].stale_parked
    assert abs(rig.present("shoulder") - 5.0) < 1.0
    rig.run(1.0)                                            # and stale again: parks again
    assert rig.supervisor.joints[0].stale_parked and rig.supervisor.counters.stale_parks == 2


def test_stop_park_then_release_within_timeout() -> None:
    safety = SafetyConfig(on_stop="park", park_timeout=1.5)
    rig = make_rig((joint("shoulder", 1, park=0.0, f=3.0, zeta=1.0), joint("elbow", 2, park=15.0, f=3.0, zeta=1.0)),
                   safety=safety)
    rig.send({"shoulder": 40.0, "elbow": -40.0})
    rig.run(2.0)
    rig.send({"shoulder": 80.0})          # arrives just before the stop: must not win
    t0 = rig.clock.monotonic()
    assert rig.supervisor.park()
    assert rig.clock.monotonic() - t0 <= 1.5
    assert abs(rig.loop.commanded[0]) < 0.5 and abs(rig.loop.commanded[1] - 15.0) < 0.5
    rig.loop.stop()
    assert rig.supervisor.release_all() == []
    assert all(rig.servo(n).registers["torque_enable"] == 0 for n in ("shoulder", "elbow"))


def test_park_timeout_bounds_the_move() -> None:
    safety = SafetyConfig(on_stop="park", park_timeout=0.3)
    rig = make_rig((joint("shoulder", 1, park=80.0, f=0.5, zeta=1.0),), safety=safety)
    rig.run(0.2)
    t0 = rig.clock.monotonic()
    assert rig.supervisor.park() is False
    assert rig.clock.monotonic() - t0 < 0.35


def test_one_bogus_temperature_reading_does_not_limit() -> None:
    rig = make_rig((joint("shoulder", 1), joint("elbow", 2)))
    rig.run(0.5)
    health = rig.loop.workers["a"].health[1]
    seen = health.checked_at
    rig.servo("elbow").pin("present_temperature", 114)   # a late reply read as a temperature
    while not (math.isfinite(health.checked_at) and health.checked_at != seen):
        rig.loop.tick()
    assert health.temperature == 114
    rig.servo("elbow").pin("present_temperature", 31)
    rig.run(3.0)
    assert rig.state("elbow") == OK and rig.supervisor.counters.limits == 0


def test_reboot_of_a_servo_that_never_comes_back(monkeypatch: pytest.MonkeyPatch) -> None:
    from servoflow.daemon.service import reboot

    monkeypatch.setattr(reboot, "REBOOT_WAIT", 0.3)
    rig = make_rig(TWO)
    rig.run(0.2)
    bus = rig.buses["a"]
    original = bus.reboot

    def reboot_and_die(servo_id: int) -> None:
        original(servo_id)
        bus.silent_ids.add(servo_id)       # it never boots again

    monkeypatch.setattr(bus, "reboot", reboot_and_die)
    t, out = _start_reboot(rig, "elbow")
    _tick_until_done(rig, t)
    assert "did not answer" in out.get("error", ""), out
    rig.run(0.1)
    assert rig.state("elbow") == FAULTED and "reboot failed" in rig.supervisor.joints[1].reason
    assert rig.state("shoulder") == OK


def test_reboot_refuses_unknown_joints_and_a_stopped_daemon() -> None:
    rig = make_rig(TWO)
    with pytest.raises(ControlError, match="unknown joint"):
        handle_reboot(rig.loop, rig.supervisor, {"joint": "knee"})
    with pytest.raises(ControlError, match="daemon is stopping, not running yet"):
        require_running("stopping", rig.loop)
    assert require_running("running", rig.loop) is rig.loop


def test_a_failed_rearm_is_retried_from_a_fresh_present(monkeypatch: pytest.MonkeyPatch) -> None:
    from servoflow.drivers.errors import BusTimeout

    rig = make_rig(TWO)
    rig.run(0.5)
    bus = rig.buses["a"]
    bus.silent_ids.add(2)
    rig.run(1.0)
    assert rig.state("elbow") == OFFLINE
    original, failures = bus.write_register, []

    def flaky(servo_id: int, name: str, value: int) -> None:
        if servo_id == 2 and not failures:
            failures.append(name)
            raise BusTimeout([2], "write", 0.005)
        original(servo_id, name, value)

    monkeypatch.setattr(bus, "write_register", flaky)
    bus.silent_ids.clear()
    rig.run(1.0)
    assert failures == ["goal_position"]
    assert rig.state("elbow") == OK
    assert rig.supervisor.counters.recoveries == 2 and rig.supervisor.counters.job_errors == 1
    assert bus.servo(2).registers["torque_enable"] == 1
