"""SIGHUP reloads on MockBus with simulated time: validate first, apply live without a jump,
name what needs a restart, keep the old config when the new file is bad."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from servoflow.config.loader import load_config
from servoflow.config.schema import DEFAULT_APPROACH_DEG_S
from servoflow.daemon.service.reload import ReloadOutcome, Reloader

from service_rig import ROBOT_TOML, Rig, max_goal_step, rig_for

ROBOT = ROBOT_TOML


@pytest.fixture
def robot(tmp_path: Path) -> tuple[Path, Rig, Reloader]:
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT)
    rig = rig_for(load_config(path))
    reloader = Reloader(path, lambda: rig.loop, on_reconfigure=rig.supervisor.reconfigure)
    return path, rig, reloader


def reload(rig: Rig, reloader: Reloader) -> ReloadOutcome:
    """Reload on a helper thread (as SIGHUP does) while this thread ticks the loop."""
    out: list[ReloadOutcome] = []
    t = threading.Thread(target=lambda: out.append(reloader.reload_now()), daemon=True)
    t.start()
    for _ in range(20000):
        if not t.is_alive():
            break
        rig.loop.tick()
        t.join(0.0005)
    assert out, "reload did not finish"
    return out[0]


def edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))


def test_tuning_applies_live_without_a_jump(robot) -> None:
    path, rig, reloader = robot
    rig.send({"shoulder": 40.0, "elbow": 40.0})
    rig.run(0.3)                                   # mid-move: position and velocity non-zero
    edit(path, "f = 2.0\nzeta = 0.7", "f = 4.0\nzeta = 0.3")   # shoulder only (first match)
    n = len(rig.goal_ticks("shoulder"))
    outcome = reload(rig, reloader)
    assert outcome.ok, outcome
    assert set(outcome.applied) == {"joint 'shoulder'.f", "joint 'shoulder'.zeta"}
    assert outcome.restart_needed == ()
    assert rig.loop.joint_params("shoulder") == {"f": 4.0, "zeta": 0.3, "r": 0.0}
    assert rig.loop.joint_params("elbow")["f"] == 2.0
    rig.run(0.3)
    ticks = rig.goal_ticks("shoulder")
    before = max_goal_step(ticks[:n])
    # the velocity carries over: no step around the retune bigger than the motion itself
    assert max_goal_step(ticks[n - 5:n + 5]) <= before + 2
    assert rig.loop.config.joint("shoulder").f == 4.0


def test_limit_inside_the_position_closes_in_gradually(robot) -> None:
    path, rig, reloader = robot
    rig.send({"shoulder": 60.0})
    rig.run(2.5)
    assert abs(rig.loop.commanded[0] - 60.0) < 0.5
    edit(path, "max = 90.0", "max = 30.0")
    n = len(rig.goal_ticks("shoulder"))
    outcome = reload(rig, reloader)
    assert outcome.ok and "joint 'shoulder'.max" in outcome.applied
    rig.run(2.5)
    ticks = rig.goal_ticks("shoulder")[n - 1:]
    per_tick = DEFAULT_APPROACH_DEG_S / 250 * rig.loop.units_of("shoulder").ticks_per_unit
    assert max_goal_step(ticks) <= per_tick + 2          # carried along, no snap
    assert rig.loop.commanded[0] <= 30.0 + 1e-9 and rig.loop.limits.hi[0] == 30.0
    rig.send({"shoulder": 80.0})                          # the new limit holds
    rig.run(1.0)
    assert rig.loop.commanded[0] <= 30.0 + 1e-9


def test_restart_only_changes_are_named_not_applied(robot) -> None:
    path, rig, reloader = robot
    edit(path, 'port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB1"')
    edit(path, "rate_hz = 250", "rate_hz = 500")
    edit(path, "max = 90.0", "max = 80.0")
    outcome = reload(rig, reloader)
    assert outcome.ok
    assert set(outcome.restart_needed) == {"bus 'a'.port", "daemon.rate_hz"}
    assert "joint 'shoulder'.max" in outcome.applied
    assert "need a restart" in outcome.summary and "bus 'a'.port" in outcome.summary
    assert rig.loop.config.bus("a").port == "/dev/ttyUSB0"      # not half-applied
    assert rig.loop.config.daemon.rate_hz == 250
    assert rig.loop.limits.hi[0] == 80.0
    assert any("port" in c for c in reloader.pending_restart)


def test_invalid_file_keeps_the_running_config(robot, caplog: pytest.LogCaptureFixture) -> None:
    path, rig, reloader = robot
    before = rig.loop.config
    edit(path, "max = 90.0", "max = -100.0")
    outcome = reload(rig, reloader)
    assert not outcome.ok
    assert "joint[0].max" in (outcome.error or "") or "max" in (outcome.error or "")
    assert rig.loop.config is before and rig.loop.limits.hi[0] == 90.0
    assert "running config stays" in caplog.text
    path.write_text("this is [not toml")
    outcome = reload(rig, reloader)
    assert not outcome.ok and rig.loop.config is before
    path.unlink()
    outcome = reload(rig, reloader)
    assert not outcome.ok and "robot.toml" in (outcome.error or "")
    assert reloader.failures == 3


def test_safety_policy_and_stale_after_apply_live(robot) -> None:
    path, rig, reloader = robot
    edit(path, 'on_stale = "hold"', 'on_stale = "park"\npark_after = 1.0')
    edit(path, "stale_after = 0.5", "stale_after = 0.2")
    outcome = reload(rig, reloader)
    assert outcome.ok, outcome
    assert rig.loop.stale_after == 0.2
    rig.send({"shoulder": 30.0})
    rig.run(3.0)
    assert rig.supervisor.joints[0].stale_parked            # the new policy is in force
    assert abs(rig.loop.commanded[0]) < 1.0


def test_unchanged_file_is_a_no_op(robot) -> None:
    _, rig, reloader = robot
    outcome = reload(rig, reloader)
    assert outcome.ok and outcome.summary == "reloaded: no changes"


def test_requests_coalesce(robot) -> None:
    path, rig, reloader = robot
    edit(path, "f = 2.0", "f = 3.0")
    for _ in range(5):
        reloader.request()
    # The validation runs on a helper thread, the swap between two ticks: tick until it has
    # been applied and the helper is done (real time bounds it, not a tick count: on a loaded
    # machine the simulated ticks outrun the helper), then once more for a second, coalesced
    # reload the helper may have queued meanwhile.
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        rig.loop.tick()
        if reloader.reloads >= 1 and (reloader._thread is None or not reloader._thread.is_alive()):
            break
    reloader.join(2.0)
    rig.loop.tick()
    assert 1 <= reloader.reloads <= 2
    assert rig.loop.joint_params("shoulder")["f"] == 3.0
    assert np.isfinite(rig.loop.commanded).all()
