"""``servoflow setup`` against the emulator: id/baud of one servo, return delay of all."""
from __future__ import annotations

import io
from pathlib import Path

from test_bringup import assert_lock_sequence, host_writes

from servoflow.daemon.cli import main as cli
from servoflow.drivers.sim.emulator import EmulatedBus


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def setup(*argv: str, stdin: io.StringIO | None = None) -> tuple[int, str, str]:
    args = cli.build_parser().parse_args(["setup", *argv])
    out, err = io.StringIO(), io.StringIO()
    code = args.func(args, stdin=stdin or io.StringIO(""), stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def test_refuses_when_more_than_one_servo_answers() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250"), (2, "XM430-W350")]) as eb:
        code, _out, err = setup("--port", eb.port, "--protocol", "dynamixel2", "--id", "5",
                                "--current-baud", "1000000")
        assert code == 1
        assert "2 servos answered" in err and "id 1 XL430-W250" in err and "id 2 XM430-W350" in err
        assert "Connect only the servo" in err
        assert eb.ids == [1, 2] and host_writes(eb) == []


def test_dynamixel_gets_a_new_id_and_baud_with_torque_off_first() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=57_600) as eb:
        eb.servo(1).registers["torque_enable"] = 1
        code, out, err = setup("--port", eb.port, "--protocol", "dynamixel2", "--id", "7",
                               "--baud", "1000000", "--current-baud", "57600")
        assert code == 0, err
        assert "found servo id 1, XL430-W250" in out and "at 57600 bps" in out
        assert "answers as id 7 at 1000000 bps" in out
        servo = eb.servo(7)
        assert eb.ids == [7] and servo.baudrate == 1_000_000
        assert servo.registers["baud_rate"] == 3
        writes = host_writes(eb)
        assert writes[0] == (1, "torque_enable", 0)
        assert [w for w in writes if w[1] in ("id", "baud_rate")] == [(1, "id", 7), (7, "baud_rate", 3)]
        assert writes[-1] == (7, "torque_enable", 1)  # back on, at the new id and baud


def test_feetech_id_and_baud_go_through_the_lock_register() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215")]) as eb:
        code, out, err = setup("--port", eb.port, "--protocol", "feetech-sts", "--id", "12",
                               "--baud", "500000", "--current-baud", "1000000")
        assert code == 0, err
        assert "lock opened" in out and "lock closed" in out
        writes = host_writes(eb)
        assert [w for w in writes if w[1] != "lock"] == [(1, "id", 12), (12, "baud_rate", 1)]
        assert_lock_sequence(writes, 1, 12, "baud_rate")
        assert eb.ids == [12] and eb.servo(12).baudrate == 500_000
        assert eb.servo(12).registers["lock"] == 1


def test_servo_is_found_at_whatever_baud_it_uses() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215")], baudrate=115_200) as eb:
        code, out, err = setup("--port", eb.port, "--protocol", "feetech-sts", "--id", "3")
        assert code == 0, err
        assert "at 115200 bps" in out and eb.ids == [3] and eb.servo(3).baudrate == 115_200


def test_nothing_to_change_and_unsupported_baud() -> None:
    with EmulatedBus("dynamixel2", [(2, "XL330-M288")]) as eb:
        code, out, _err = setup("--port", eb.port, "--protocol", "dynamixel2", "--id", "2",
                                "--baud", "1000000", "--current-baud", "1000000")
        assert code == 0 and "nothing to change" in out
        code, _out, err = setup("--port", eb.port, "--protocol", "dynamixel2", "--id", "2",
                                "--baud", "4500000", "--current-baud", "1000000")
        assert code == 2 and "does not support 4500000 bps" in err  # XL330 stops at 4 Mbps
        assert host_writes(eb) == []


def test_return_delay_on_every_servo_after_saying_what_changes() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250"), (2, "XM430-W350"), (3, "XM430-W210")]) as eb:
        eb.servo(2).registers["torque_enable"] = 1
        eb.servo(3).registers["return_delay_time"] = 0
        code, out, err = setup("--port", eb.port, "--protocol", "dynamixel2", "--return-delay", "0",
                               "--current-baud", "1000000", "--yes")
        assert code == 0, err
        assert "id   1 XL430-W250   @ 1000000 bps: return delay 500 us -> 0 us" in out
        assert "id   3 XM430-W210   @ 1000000 bps: return delay 0 us -> 0 us (already)" in out
        assert "torque on: off for the write" in out
        assert [s.registers["return_delay_time"] for s in eb.servos] == [0, 0, 0]
        assert eb.servo(2).registers["torque_enable"] == 1  # restored
        assert "2 servo(s) now wait 0 us" in out


def test_return_delay_asks_on_a_terminal_and_refuses_without_one() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215"), (2, "STS3215")]) as eb:
        base = ("--port", eb.port, "--protocol", "feetech-sts", "--return-delay", "0", "--current-baud", "1000000")
        code, out, err = setup(*base)  # stdin is a pipe, no --yes
        assert code == 2 and "--yes" in err and "nothing was changed" in err
        assert "500 us -> 0 us" in out  # it still said what it would have done
        code, out, err = setup(*base, stdin=FakeTerminal("n\n"))
        assert code == 1 and "cancelled" in err
        assert [s.registers["return_delay_time"] for s in eb.servos] == [250, 250]
        code, out, err = setup(*base, stdin=FakeTerminal("y\n"))
        assert code == 0, err
        assert "[y/N]" in out
        assert [s.registers["return_delay_time"] for s in eb.servos] == [0, 0]
        assert [s.registers["lock"] for s in eb.servos] == [1, 1]


def test_missing_port(tmp_path: Path) -> None:
    code, _out, err = setup("--port", str(tmp_path / "nope"), "--protocol", "feetech-sts", "--id", "2")
    assert code == 2 and "no such device" in err and "Traceback" not in err
