"""`servoflow tune` against a daemon on the emulator: live values, bad values, steps, saving."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.cli import main as cli
from servoflow.daemon.cli.errors import EXIT_BROKEN_PIPE
from servoflow.daemon.motion.params import PRESETS, Params, checked
from servoflow.daemon.loop.targets import TargetMessage

from tune_daemon import TuneRobot, robot  # noqa: F401 (robot is a fixture)

PNG = b"\x89PNG\r\n\x1a\n"



def tune(robot: TuneRobot, capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(["tune", *argv, "--socket", robot.socket])
    out, err = capsys.readouterr()
    return code, out, err


def test_presets_need_no_daemon(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["tune", "--presets"]) == 0
    out = capsys.readouterr().out
    for p in PRESETS:
        assert p.name in out and f"f = {p.params.f:g} Hz" in out
    assert any(0x2800 < ord(ch) <= 0x28FF for ch in out)  # the braille previews
    assert "wind-up" in out  # the anticipating preset winds up first


def test_daemon_not_running(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sock = tmp_path / "none.sock"
    assert cli.main(["tune", "elbow", "--f", "3", "--socket", str(sock)]) == 3
    err = capsys.readouterr().err.strip()
    assert err == (f"servoflow tune: no daemon answering on {sock} "
                   "(is `servoflow run --config robot.toml` running?)")


def test_show_then_tune_takes_effect_without_a_jump(robot: TuneRobot, capsys) -> None:
    code, out, _ = tune(robot, capsys, "shoulder")
    assert code == 0 and "joint shoulder: f = 1.5 Hz, zeta = 0.7, r = 0" in out
    assert "overshoot" in out and "settling time (2 %)" in out
    loop = robot.daemon.loop
    k = loop.names.index("shoulder")
    before = float(loop.commanded[k])
    code, out, err = tune(robot, capsys, "shoulder", "--f", "3", "--zeta", "0.4", "--r", "0.5")
    assert code == 0, err
    assert "shoulder: f 1.5 -> 3 Hz, zeta 0.7 -> 0.4, r 0 -> 0.5" in out
    new = checked("shoulder", Params(3.0, 0.4, 0.5))
    assert f"{new.overshoot * 100:.1f} %" in out
    # the daemon reports them and its follower runs them
    assert robot.call("get", name="shoulder")["params"] == {"f": 3.0, "zeta": 0.4, "r": 0.5}
    assert robot.follower_params("shoulder") == (3.0, 0.4, 0.5)
    status = robot.call("status")["status"]
    assert next(j for j in status["joints"] if j["name"] == "shoulder")["f"] == 3.0
    assert abs(float(loop.commanded[k]) - before) < 1e-6  # holding still: retuning moved nothing


@pytest.mark.parametrize(("args", "request_fields", "message"), [
    (["--f", "-1"], {"f": -1.0}, "elbow: f must be finite and > 0 (got -1.0)"),
    (["--f", "0"], {"f": 0.0}, "elbow: f must be finite and > 0 (got 0.0)"),
    (["--zeta", "-0.1"], {"zeta": -0.1}, "elbow: zeta must be finite and >= 0 (got -0.1)"),
    (["--r", "nan"], {"r": math.nan}, "elbow: r must be finite (got nan)"),
    (["--f", "inf"], {"f": math.inf}, "elbow: f must be finite and > 0 (got inf)"),
])
def test_bad_values_refused_alike_by_cli_and_daemon(robot: TuneRobot, capsys, args, request_fields, message) -> None:
    before = robot.follower_params("elbow")
    code, _, err = tune(robot, capsys, "elbow", *args)
    assert code == 2 and err.strip() == f"servoflow tune: {message}"
    # the daemon, asked directly (json.dumps writes NaN/Infinity, which Python's json reads)
    reply = robot.call("tune", name="elbow", **request_fields)
    assert reply == {"ok": False, "error": message}
    assert robot.follower_params("elbow") == before


def test_wrong_types_and_unknown_names(robot: TuneRobot, capsys) -> None:
    assert robot.call("tune", name="elbow", f="fast") == {"ok": False, "error": "f: expected a number, got 'fast'"}
    assert robot.call("tune", name="elbow", zeta=True)["error"] == "zeta: expected a number, got True"
    assert robot.call("tune", name="elbow", gain=2)["error"].startswith("gain: not a tuning value")
    assert robot.call("tune", name="elbow")["error"].startswith("nothing to change")
    code, _, err = tune(robot, capsys, "knee", "--f", "2")
    assert code == 2
    assert err.strip() == ("servoflow tune: unknown joint or group 'knee' (joints: shoulder, elbow, wrist, "
                           "neck_yaw, neck_pitch, neck_roll; groups: head)")
    assert robot.call("tune", name="knee", f=2.0)["error"] == err.strip().removeprefix("servoflow tune: ")
    code, _, err = tune(robot, capsys, "elbow", "--preset", "bouncy")
    assert code == 2 and "unknown preset 'bouncy'" in err and "springy" in err


def test_group_tunes_the_same_way(robot: TuneRobot, capsys) -> None:
    code, out, err = tune(robot, capsys, "head", "--preset", "springy", "--zeta", "0.3")
    assert code == 0, err
    assert "head: f 1.2 -> 2.5 Hz, zeta 0.6 -> 0.3, r 0" in out
    assert robot.call("get", name="head")["params"] == {"f": 2.5, "zeta": 0.3, "r": 0.0}
    group = robot.daemon.loop.groups.groups[0]
    assert float(group.follower._inner.f[0]) == 2.5 and float(group.follower._inner.zeta[0]) == 0.3
    # while the group drives its joints, tuning one of them says where the values would go
    loop = robot.daemon.loop
    robot.daemon.inbox.put(TargetMessage(targets={}, velocities={}, orientations={"head": (1.0, 0.0, 0.0, 0.0)},
                                         received=loop.clock.monotonic(), source="test"))
    deadline = time.monotonic() + 2.0
    while not group.active and time.monotonic() < deadline:
        time.sleep(0.01)
    code, out, err = tune(robot, capsys, "neck_yaw", "--r", "0.1")
    assert code == 0, err
    assert "note: group 'head' drives neck_yaw now" in out


def test_step_measures_the_follower_and_the_servo(robot: TuneRobot, capsys, tmp_path: Path) -> None:
    png = tmp_path / "step.png"
    # (not the wrist: its max_velocity cap would shape the step)
    code, out, err = tune(robot, capsys, "shoulder", "--f", "4", "--zeta", "0.5", "--r", "0",
                          "--step", "20", "--hold", "0.45", "--out", str(png))
    assert code == 0, err
    assert png.read_bytes()[:8] == PNG
    predicted = checked("shoulder", Params(4.0, 0.5, 0.0))
    report = out[out.index("shoulder step +20 deg"):]
    row = next(line for line in report.splitlines() if line.strip().startswith("overshoot"))
    cells = row.split()  # overshoot P % C % P %
    assert float(cells[1]) == pytest.approx(predicted.overshoot * 100, abs=0.1)
    assert float(cells[3]) == pytest.approx(predicted.overshoot * 100, abs=1.0)  # commanded tracks the maths
    lag_line = next(line for line in report.splitlines() if "servo lag" in line)
    lag_ms = float(lag_line.split()[2])
    assert 0.0 < lag_ms < 60.0  # the emulated servo moves at its model speed, read at 50 Hz
    assert "tracking error" in out and "RMS" in out


def test_a_step_piped_into_a_closed_reader_ends_quietly(robot: TuneRobot) -> None:
    # `servoflow tune ... --step 10 | head -1`: the reader is gone by the time the report is
    # written (closed before the command starts, so the pipe's buffer size cannot matter).
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run([sys.executable, "-m", "servoflow.daemon.cli", "tune", "shoulder", "--step", "10",
                               "--hold", "0.3", "--socket", robot.socket], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=60, check=False)
    finally:
        os.close(write_end)
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr
    assert done.returncode == EXIT_BROKEN_PIPE


def test_step_in_the_terminal_and_refusals(robot: TuneRobot, capsys) -> None:
    code, out, err = tune(robot, capsys, "elbow", "--step", "-15", "--hold", "0.3", "--color", "never")
    assert code == 0, err
    assert "elbow step -15 deg and back" in out and "━━ commanded" in out
    code, _, err = tune(robot, capsys, "elbow", "--step", "500")
    assert code == 2 and "outside its limits -120..120" in err
    # a stream feeding the joint: a step would be overwritten, so it is refused
    loop = robot.daemon.loop
    robot.daemon.inbox.put(TargetMessage(targets={"elbow": 0.0}, velocities={}, orientations={},
                                         received=loop.clock.monotonic(), source="test"))
    code, _, err = tune(robot, capsys, "elbow", "--step", "10")
    assert code == 2 and "targets are streaming to elbow" in err
    assert robot.call("step", name="elbow", delta=0)["error"].startswith("delta: expected a finite, non-zero")


def test_save_keeps_comments_and_changes_only_the_tuned_keys(robot: TuneRobot, capsys) -> None:
    before = robot.path.read_text()
    code, out, err = tune(robot, capsys, "elbow", "--f", "2.75", "--save", "--config", str(robot.path))
    assert code == 0, err
    assert f"saved elbow: f = 2.75 in {robot.path}" in out
    after = robot.path.read_text()
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines()) if a != b]
    assert len(before.splitlines()) == len(after.splitlines())
    assert changed == [("f = 2.0", "f = 2.75")]
    assert "zeta = 0.5                        # springy: watch it overshoot in the status view" in after
    assert load_config(robot.path).joint("elbow").f == 2.75
    # the group: its keys, not the joints'
    tune(robot, capsys, "head", "--f", "1.7", "--zeta", "0.6", "--r", "0")
    code, out, err = tune(robot, capsys, "head", "--save", "--config", str(robot.path))
    assert code == 0, err
    cfg = load_config(robot.path)
    assert (cfg.group("head").f, cfg.group("head").zeta) == (1.7, 0.6)
    assert cfg.joint("neck_yaw").f == 1.2
    # saving again: nothing to do
    code, out, _ = tune(robot, capsys, "head", "--save", "--config", str(robot.path))
    assert code == 0 and "nothing to write" in out


def test_save_without_config_uses_the_daemons_file(robot: TuneRobot, capsys) -> None:
    code, out, err = tune(robot, capsys, "neck_roll", "--r", "0.25", "--save")
    assert code == 0, err
    assert str(robot.path) in out and load_config(robot.path).joint("neck_roll").r == 0.25


def test_failed_save_leaves_the_file_intact(robot: TuneRobot, capsys, monkeypatch) -> None:
    before = robot.path.read_bytes()

    def disk_full(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", disk_full)
    code, _, err = tune(robot, capsys, "neck_pitch", "--f", "1.9", "--save", "--config", str(robot.path))
    assert code == 1
    assert "cannot save to" in err and "No space left on device" in err and "unchanged" in err
    assert robot.path.read_bytes() == before
    assert not [p for p in robot.path.parent.iterdir() if p.name.endswith(".tmp")]
    assert robot.follower_params("neck_pitch")[0] == 1.9  # the live change stands; only the save failed


def test_trace_command_is_bounded_and_validated(robot: TuneRobot) -> None:
    first = robot.call("trace", names=["elbow"])
    assert first["ok"] and first["next"] == first["end"]
    time.sleep(0.2)
    more = robot.call("trace", names=["elbow"], since=first["next"], max=10)
    assert len(more["t"]) == 10 and more["next"] == first["next"] + 10
    assert np.all(np.diff(more["t"]) > 0)
    assert set(more["joints"]["elbow"]) == {"target", "commanded", "present", "present_at"}
    assert robot.call("trace", names=["head"])["error"].startswith("names: 'head' is a group")
    assert robot.call("trace", since=-1)["error"].startswith("since:")
    future = robot.call("trace", names=["elbow"], since=10**12)  # from an earlier daemon's run
    assert future["ok"] and future["next"] <= future["end"] < 10**12
    assert robot.call("trace", max=10**9)["error"].startswith("max:")


def test_step_trace_starts_just_before_the_step(robot: TuneRobot) -> None:
    """Whether or not the trace was recording before, the step's trace holds about a
    quarter second of rest before the step and nothing from an earlier session."""
    from servoflow.daemon.cli.control_client import ControlClient
    from servoflow.daemon.cli.tune_cmd import run_step

    result = run_step(ControlClient(robot.socket), "neck_roll", 5.0, 0.3)
    assert 0.2 <= result.out_at <= 0.32
    assert result.back_at - result.out_at == pytest.approx(0.3, abs=0.02)
    j = result.trace.joints["neck_roll"]
    assert j.t[0] == 0.0 and j.t[-1] < result.done_at + 0.3
    assert np.all(np.diff(j.t) < 0.05)  # contiguous ticks
