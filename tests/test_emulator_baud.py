"""Each emulated servo hears only its own baud, with or without wire timing, as on a real bus."""
from __future__ import annotations

import io
import signal
from pathlib import Path

from test_emulator_cli import read_banner, start_sim

from servoflow.daemon.cli.main import build_parser
from servoflow.drivers.sim.emulator import EmulatedBus

# A few ids and a generous reply margin: robust on a loaded machine, still quick.
SCAN = ["--protocol", "dynamixel2", "--ids", "1-5", "--margin-ms", "50"]


def cli(command: str, *argv: str) -> tuple[int, str, str]:
    args = build_parser().parse_args([command, *argv])
    out, err = io.StringIO(), io.StringIO()
    if command == "setup":
        code = args.func(args, stdin=io.StringIO(""), stdout=out, stderr=err)
    else:
        code = args.func(args, out, err)
    return code, out.getvalue(), err.getvalue()


def found(port: str, baud: str) -> list[list[str]]:
    """Rows of ``scan`` (id, protocol, model, firmware, baud); empty when nothing answered."""
    code, out, err = cli("scan", "--port", port, "--baud", baud, *SCAN)
    assert code in (0, 1), err
    return [line.split() for line in out.splitlines()[1:-1]] if code == 0 else []


def test_a_servo_answers_only_at_its_baud_and_follows_a_baud_change() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=57_600) as eb:
        assert not eb.wire_timing
        assert found(eb.port, "57600") == [["1", "dynamixel2", "XL430-W250", "46", "57600"]]
        assert found(eb.port, "1000000") == [] and found(eb.port, "9600") == []

        # --current-baud spares the test setup's own search over every rate (slow when only
        # one rate answers); the search itself is scan's job, tested above.
        code, out, err = cli("setup", "--port", eb.port, "--protocol", "dynamixel2", "--id", "4",
                             "--baud", "1000000", "--current-baud", "57600")
        assert code == 0, err
        assert "answers as id 4 at 1000000 bps" in out

        assert found(eb.port, "1000000") == [["4", "dynamixel2", "XL430-W250", "46", "1000000"]]
        assert found(eb.port, "57600") == []
        assert found(eb.port, "all") == [["4", "dynamixel2", "XL430-W250", "46", "1000000"]]


def test_servos_at_different_bauds_on_one_bus_answer_only_their_own_rate() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250"), (2, "XM430-W350"), (3, "XL430-W250")],
                     baudrate=57_600) as eb:
        eb.servo(2).registers["baud_rate"] = eb.servo(2).model.baud_code(1_000_000)
        assert [r[0] for r in found(eb.port, "57600")] == ["1", "3"]
        assert [r[0] for r in found(eb.port, "1000000")] == ["2"]


def test_any_baud_is_an_explicit_escape_hatch() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=57_600, any_baud=True) as eb:
        assert [r[0] for r in found(eb.port, "1000000")] == ["1"]


def test_the_readme_sim_recipe_answers_only_at_its_baud(tmp_path: Path) -> None:
    link = tmp_path / "ttyUSB0"
    proc = start_sim("--link", str(link), "--protocol", "dynamixel2", "--baud", "57600",
                     "--servo", "1:XL430-W250")
    try:
        read_banner(proc, 2)
        assert [r[0] for r in found(str(link), "57600")] == ["1"]
        assert found(str(link), "1000000") == []
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
