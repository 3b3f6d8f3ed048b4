"""`servoflow preview`: printed figures match the closed form, PNG output, argument errors."""
from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import pytest

from servoflow.daemon.cli.main import main
from servoflow.daemon.motion.follower import SecondOrderFollower, critical_timestep
from servoflow.daemon.cli.preview_cmd import time_axis
from servoflow.daemon.motion.response import step_metrics


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(["preview", *args])
    out, err = capsys.readouterr()
    return code, out, err


def seconds(text: str) -> float:
    value, unit = re.fullmatch(r"([\d.]+) (ms|s)", text.strip()).groups()  # type: ignore[union-attr]
    return float(value) * (1e-3 if unit == "ms" else 1.0)


def field(out: str, name: str) -> str:
    match = re.search(rf"^  {re.escape(name)}\s{{2,}}(.+)$", out, re.MULTILINE)
    assert match, f"{name!r} not in output:\n{out}"
    return match.group(1)


@pytest.mark.parametrize(("f", "zeta", "r"), [(2.0, 0.5, 2.0), (5.0, 1.0, 0.0), (1.0, 0.2, -1.0), (3.0, 2.0, 1.0)])
def test_printed_metrics_match_step_metrics(capsys: pytest.CaptureFixture[str], f: float, zeta: float, r: float) -> None:
    code, out, _ = run(capsys, "--f", str(f), "--zeta", str(zeta), "--r", str(r), "--color", "never")
    assert code == 0
    m = step_metrics(f, zeta, r)
    overshoot = float(field(out, "overshoot").split("%")[0])
    assert overshoot == pytest.approx(m.overshoot * 100, abs=0.051)
    rise = seconds(field(out, "rise time (10-90 %)"))
    assert rise == pytest.approx(m.rise_time, rel=0.01)
    settle = seconds(field(out, "settling time (2 %)").split("  ")[0])
    assert settle == pytest.approx(m.settling_time, rel=0.01)
    if m.undershoot > 0:
        assert float(field(out, "undershoot").split("%")[0]) == pytest.approx(m.undershoot * 100, abs=0.051)
    else:
        assert "undershoot" not in out
    slope = float(re.search(r"r\*zeta\*w = (\S+) /s", out).group(1))  # type: ignore[union-attr]
    assert slope == pytest.approx(r * zeta * 2 * math.pi * f, rel=0.01, abs=1e-12)


def test_critical_step_against_the_loop_rate(capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _ = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--color", "never")
    t_crit = critical_timestep(2.0, 0.5)
    line = field(out, "semi-implicit step")
    match = re.fullmatch(r"T = ([\d.]+ m?s) < T_crit = ([\d.]+ m?s): stable \(([\d.]+)x margin\)", line)
    assert match, line
    assert seconds(match.group(1)) == pytest.approx(1 / 500)
    assert seconds(match.group(2)) == pytest.approx(t_crit, rel=0.005)
    _, out, _ = run(capsys, "--f", "20", "--zeta", "0.5", "--r", "2", "--rate", "20", "--color", "never")
    assert "T = 50.0 ms >= T_crit = 9.8 ms: UNSTABLE for the unclamped scheme" in out


def test_undamped_rings_forever(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "--f", "2", "--zeta", "0", "--r", "1", "--color", "never")
    assert code == 0
    assert field(out, "settling time (2 %)").startswith("never")
    assert field(out, "overshoot").startswith("100.0 %")


def test_terminal_plot_has_axes_legend_and_respects_colour(capsys: pytest.CaptureFixture[str]) -> None:
    _, plain, _ = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--rate", "20", "--color", "never")
    assert "\x1b[" not in plain
    assert any(0x2800 < ord(c) <= 0x28FF for c in plain)  # Braille curve
    assert "┤" in plain and "└" in plain and "time (s)" in plain
    assert "target" in plain and "continuous" in plain and "exact at 20 Hz" in plain
    _, coloured, _ = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--rate", "20", "--color", "always")
    assert "\x1b[36m" in coloured and "\x1b[0m" in coloured
    assert re.sub(r"\x1b\[[0-9;]*m", "", coloured) == plain


@pytest.mark.parametrize("integrator", SecondOrderFollower.INTEGRATORS)
def test_every_integrator_previews(capsys: pytest.CaptureFixture[str], integrator: str) -> None:
    code, out, _ = run(capsys, "--f", "10", "--zeta", "0.7", "--r", "1", "--rate", "50",
                       "--integrator", integrator, "--color", "never")
    assert code == 0
    line = field(out, f"{integrator} at 50 Hz")
    if integrator == "exact":
        assert line.startswith("its ticks lie exactly on")
    else:
        gap = float(re.match(r"up to ([\d.e+-]+) %", line).group(1))  # type: ignore[union-attr]
        assert 0.0 < gap < 100.0
    # integrators that are stable only at a fixed T say so
    warned = "WARNING: " + integrator + " is stable only at a fixed T" in out
    assert warned == (integrator not in SecondOrderFollower.JITTER_SAFE)


def test_png_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out_file = tmp_path / "step.png"
    code, out, err = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--out", str(out_file))
    assert code == 0, err
    data = out_file.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (1200, 675)
    assert len(data) > 20_000  # a real picture, not an empty canvas
    assert f"wrote {out_file}" in out
    assert "overshoot" in out


def test_png_write_failure_is_a_message(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--out", str(tmp_path / "no" / "dir.png"))
    assert code == 1
    assert "cannot write" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--f", "0", "--zeta", "0.5", "--r", "2"], "--f: frequency must be > 0"),
        (["--f", "-1", "--zeta", "0.5", "--r", "2"], "--f: frequency must be > 0"),
        (["--f", "nan", "--zeta", "0.5", "--r", "2"], "--f: expected a finite number"),
        (["--f", "two", "--zeta", "0.5", "--r", "2"], "--f: expected a number"),
        (["--f", "2", "--zeta", "-0.1", "--r", "2"], "--zeta: damping must be >= 0"),
        (["--f", "2", "--zeta", "0.5", "--r", "inf"], "--r: expected a finite number"),
        (["--f", "2", "--zeta", "0.5", "--r", "2", "--rate", "0"], "--rate: loop rate must be > 0"),
        (["--f", "2", "--zeta", "0.5", "--r", "2", "--integrator", "rk4"], "--integrator: invalid choice"),
        (["--zeta", "0.5", "--r", "2"], "the following arguments are required: --f"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(capsys: pytest.CaptureFixture[str], args: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["preview", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err


def test_out_must_be_png(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--out", str(tmp_path / "step.jpg"))
    assert code == 2
    assert "expected a .png" in err


def test_too_many_ticks_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(capsys, "--f", "2", "--zeta", "0.5", "--r", "2", "--rate", "100000", "--duration", "10")
    assert code == 2
    assert "1000000 ticks" in err and "lower --rate" in err


def test_time_axis_follows_the_dynamics() -> None:
    m = step_metrics(2.0, 0.5, 2.0)
    assert time_axis(2.0, 0.5, m, 500.0) == pytest.approx(1.6 * m.settling_time)
    # undamped: four periods
    assert time_axis(2.0, 0.0, step_metrics(2.0, 0.0, 1.0), 500.0) == pytest.approx(2.0)
    # lightly damped rings for long: cut at ten damped periods
    light = step_metrics(2.0, 0.02, 0.0)
    assert time_axis(2.0, 0.02, light, 500.0) == pytest.approx(10.0 / (2.0 * math.sqrt(1 - 0.02**2)))
    # a slow loop still shows eight ticks
    assert time_axis(50.0, 1.0, step_metrics(50.0, 1.0, 0.0), 10.0) == pytest.approx(0.8)
