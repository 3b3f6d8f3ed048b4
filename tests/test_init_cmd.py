"""``servoflow init`` against the emulator: a scan becomes a config that loads."""
from __future__ import annotations

import io
from pathlib import Path

import pytest

from servoflow.config import load_config
from servoflow.daemon.cli import main as cli
from servoflow.daemon.cli.init_cmd import one_bus
from servoflow.drivers.bus import PingInfo
from servoflow.drivers.sim.emulator import EmulatedBus
from servoflow.drivers.scan import Found
from servoflow.drivers.control_table import get_model


def init(*argv: str) -> tuple[int, str, str]:
    args = cli.build_parser().parse_args(["init", *argv])
    out, err = io.StringIO(), io.StringIO()
    code = args.func(args, stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def test_mixed_dynamixel_models_become_joints_with_their_own_limits(tmp_path: Path) -> None:
    out_file = tmp_path / "robot.toml"
    with EmulatedBus("dynamixel2", [(1, "XL430-W250"), (4, "XM430-W350")], baudrate=57_600) as eb:
        eb.servo(4).registers["min_position_limit"] = 1024
        eb.servo(4).registers["max_position_limit"] = 3072
        code, out, err = init("--port", eb.port, "--protocol", "dynamixel2", "--baud", "57600",
                              "--out", str(out_file))
    assert code == 0, err
    assert "XL430-W250" in out and "XM430-W350" in out and f"wrote {out_file}" in out
    config = load_config(out_file)
    (bus,) = config.buses
    assert (bus.protocol, bus.baudrate, bus.port) == ("dynamixel2", 57_600, eb.port)
    j1, j4 = config.joints
    assert (j1.name, j1.id, j1.model) == ("j1", 1, "XL430-W250")
    assert (j4.name, j4.id, j4.model) == ("j4", 4, "XM430-W350")
    assert (j4.min, j4.max) == (-90.0, 90.0)             # 1024..3072 ticks
    assert (j1.min, j1.max) == (-180.0, 179.91)          # factory 0..4095
    assert config.daemon.rate_hz == 100                  # 57600 bps cannot carry 250 Hz
    text = out_file.read_text()
    assert "# id 4: XM430-W350 (model number 1020" in text and "servoflow calibrate" in text


def test_feetech_bus_in_radians(tmp_path: Path) -> None:
    # (Finding servos at an unknown rate, --baud all, is the same sweep `servoflow setup`
    # uses by default; tests/test_setup_cmd.py runs it.)
    out_file = tmp_path / "head.toml"
    with EmulatedBus("feetech-sts", [(3, "STS3215")], baudrate=500_000) as eb:
        code, _out, err = init("--port", eb.port, "--protocol", "feetech-sts", "--baud", "500000",
                               "--out", str(out_file), "--units", "rad")
    assert code == 0, err
    config = load_config(out_file)
    assert config.buses[0].baudrate == 500_000 and config.daemon.units == "rad"
    (j3,) = config.joints
    assert (j3.model, j3.id) == ("STS3215", 3)
    assert -3.1416 <= j3.min < -3.14 and 3.13 < j3.max <= 3.1416


def test_refuses_to_overwrite_unless_forced(tmp_path: Path) -> None:
    out_file = tmp_path / "robot.toml"
    out_file.write_text("# my robot, hand-tuned\n")
    with EmulatedBus("feetech-sts", [(1, "STS3215")]) as eb:
        code, _out, err = init("--port", eb.port, "--protocol", "feetech-sts", "--out", str(out_file))
        assert code == 1 and "exists" in err and "--force" in err and "Traceback" not in err
        assert out_file.read_text() == "# my robot, hand-tuned\n"
        code, _out, err = init("--port", eb.port, "--protocol", "feetech-sts", "--out", str(out_file), "--force")
    assert code == 0, err
    assert load_config(out_file).joint_names == ("j1",)


def test_no_servo_at_that_baud_suggests_baud_all(tmp_path: Path) -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=57_600) as eb:
        code, _out, err = init("--port", eb.port, "--protocol", "dynamixel2", "--out", str(tmp_path / "r.toml"))
    assert code == 1
    assert "no servo answered" in err and "--baud all" in err
    assert not (tmp_path / "r.toml").exists()


def test_missing_port_is_a_message_not_a_traceback(tmp_path: Path) -> None:
    code, _out, err = init("--port", str(tmp_path / "ttyUSB0"), "--protocol", "dynamixel2",
                           "--out", str(tmp_path / "r.toml"))
    assert code == 2
    assert err.startswith("servoflow init: cannot open") and "no such device" in err


def test_servos_at_different_bauds_are_not_one_bus() -> None:
    xl = get_model("XL430-W250")
    found = [Found("dynamixel2", PingInfo(1, xl.number, xl, 46), 57_600),
             Found("dynamixel2", PingInfo(2, xl.number, xl, 46), 1_000_000)]
    assert one_bus(found[:1]) == ("dynamixel2", 57_600)
    with pytest.raises(Exception, match="do not share one protocol and baud rate.*servoflow setup"):
        one_bus(found)


def test_init_is_a_servoflow_command(tmp_path: Path) -> None:
    with EmulatedBus("feetech-sts", [(2, "STS3215")]) as eb:
        assert cli.main(["init", "--port", eb.port, "--protocol", "feetech-sts",
                         "--out", str(tmp_path / "r.toml")]) == 0
    assert load_config(tmp_path / "r.toml").joint("j2").model == "STS3215"
