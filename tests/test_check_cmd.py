"""`servoflow check`: validate a robot file, open nothing; and the unit running it first."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from servoflow.config import example_config
from servoflow.daemon.cli.main import main

from test_config_files import ROBOT as ONE_JOINT

UNIT = Path(__file__).resolve().parent.parent / "config" / "deploy" / "servoflow.service"

# test_config_files' one-joint robot, with a second joint, two inputs and paths of its own
ROBOT = (ONE_JOINT.replace("rate_hz = 100", 'rate_hz = 250\ncontrol_socket = "run/control.sock"')
         .replace('"/dev/ttyUSB0"', '"/dev/serial/by-id/no-such-adapter"')
         + "\n" + ONE_JOINT[ONE_JOINT.index("[[joint]]"):].replace('"elbow"', '"wrist"')
         .replace("id = 1", "id = 2")
         + '\n[[input]]\ntype = "unix"\nbind = "run/targets.sock"\n'
         + '\n[[input]]\ntype = "udp"\nbind = "127.0.0.1:0"\n')


def check(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["check", "--config", str(path)])
    out, err = capsys.readouterr()
    return code, out, err


def test_good_file_checks_ok_and_opens_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT)
    (tmp_path / "run").mkdir()
    code, out, err = check(path, capsys)
    assert (code, out, err) == (0, f"{path}: OK: 2 joints, 1 bus, 2 inputs, 250 Hz\n", "")
    # the bus port does not exist and nothing was created where the sockets would be
    assert os.listdir(tmp_path / "run") == []


def test_every_problem_is_listed_with_file_key_and_reason(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT.replace("zeta = 0.8", "zetta = 0.8", 1)
                    .replace("rate_hz = 250", "rate_hz = 9000")
                    .replace('bind = "127.0.0.1:0"', 'bind = "0.0.0.0:9120"'))
    code, out, err = check(path, capsys)
    assert code == 2 and out == ""
    assert err.splitlines() == [
        f"{path}: daemon.rate_hz: must be between 1 and 2000, got 9000",
        f"{path}: joint[0] 'elbow'.zeta: missing required key",
        f"{path}: joint[0] 'elbow'.zetta: unknown key; did you mean 'zeta'?",
        f"{path}: input[1].bind: '0.0.0.0' is not a loopback address, so other machines could "
        "drive the robot; set allow_remote = true on this input if that is intended",
        f"servoflow check: {path}: refused, 4 problems",
    ]


def test_unreadable_and_unparsable_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = check(Path("/dev/zero"), capsys)
    assert code == 2 and err.startswith("/dev/zero: is a character device, not a regular file")
    broken = tmp_path / "robot.toml"
    broken.write_text("[daemon\n")
    code, out, err = check(broken, capsys)
    assert code == 2 and err.startswith(f"{broken}: line 1, column 8: TOML syntax error")
    code, out, err = check(tmp_path / "missing.toml", capsys)
    assert code == 2 and "missing.toml: cannot read: No such file or directory" in err


def test_remote_addresses_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT.replace('port = "/dev/serial/by-id/no-such-adapter"',
                                  'port = "rfc2217://10.9.8.7:2217"\nallow_remote = true'))
    code, out, err = check(path, capsys)
    assert code == 0 and out == f"{path}: OK: 2 joints, 1 bus, 2 inputs, 250 Hz\n"
    assert err == (f"servoflow check: {path}: warning: bus 'arm': port 'rfc2217://10.9.8.7:2217' "
                   "connects to 10.9.8.7: whoever controls that end drives the servos\n")


@pytest.mark.parametrize("name", ["arm-dynamixel", "head"])
def test_examples_check_ok(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = check(example_config(name), capsys)
    assert code == 0 and re.fullmatch(r".*: OK: \d+ joints, \d+ bus(es)?(, \d+ groups)?, \d+ inputs?, "
                                      r"\d+ Hz\n", out), out


def test_console_script_entry_point(tmp_path: Path) -> None:
    """The command as systemd runs it, in a process of its own."""
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT.replace("f = 2.0", "f = 0", 1))
    done = subprocess.run([sys.executable, "-m", "servoflow.daemon.cli", "check", "-c", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert f"{path}: joint[0] 'elbow'.f: must be greater than 0, got 0" in done.stderr


def unit_lines(key: str) -> list[str]:
    return [line.split("=", 1)[1] for line in UNIT.read_text().splitlines()
            if line.startswith(f"{key}=")]


def test_unit_checks_the_file_it_runs_before_starting() -> None:
    (start,) = unit_lines("ExecStart")
    (pre,) = unit_lines("ExecStartPre")
    program, command, *rest = start.split()
    assert command == "run"
    assert pre.split() == [program, "check", *rest]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_unit_passes_systemd_analyze(tmp_path: Path) -> None:
    # The unit names /usr/local/bin/servoflow, absent here: point it at a program that exists.
    unit = tmp_path / "servoflow.service"
    unit.write_text(UNIT.read_text().replace("/usr/local/bin/servoflow", "/bin/true"))
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)],
                          capture_output=True, text=True, timeout=60)
    problems = [line for line in done.stderr.splitlines()
                if "servoflow.service" in line and "Exec" in line]
    assert problems == [], done.stderr
