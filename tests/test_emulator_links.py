"""The emulator's links: made only where nothing is, removed only when still its own.

`servoflow init` writes /dev/serial/by-id names into configs, which are symlinks to real
adapters; `sim --config` and `demo --config` must leave such a link (or a running emulator's)
alone rather than replace it and delete it when they stop."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.cli import main as cli
from servoflow.daemon.cli.demo_cmd import demo_config_path
from servoflow.drivers.bus import open_bus
from servoflow.drivers.sim.emulator import EmulatedBus, EmulatedRobot, LinkInUse


def demo_copy(tmp: Path, head_port: Path | None = None) -> Path:
    """config/examples/demo.toml with its links in ``tmp`` (the head bus at ``head_port`` if given)."""
    text = demo_config_path().read_text().replace(":9120", ":0").replace(":9121", ":0")
    if head_port is not None:
        text = text.replace("/tmp/servoflow-demo/head", str(head_port))
    path = tmp / "robot.toml"
    path.write_text(text.replace("/tmp/servoflow-demo", str(tmp)))
    return path


def foreign_link(tmp: Path) -> tuple[Path, Path]:
    """A by-id style link to a device that is not the emulator's."""
    device = tmp / "ttyUSB0"
    device.write_text("")
    link = tmp / "by-id" / "usb-FTDI_FT232R_USB_UART_A10K1234-if00-port0"
    link.parent.mkdir()
    link.symlink_to(device)
    return link, device


def test_sim_config_leaves_a_foreign_link_alone_and_removes_only_its_own(tmp_path: Path) -> None:
    link, device = foreign_link(tmp_path)
    path = demo_copy(tmp_path, head_port=link)
    # A process of its own: a sim that started would serve until stopped (the timeout).
    sim = subprocess.run([sys.executable, "-m", "servoflow.daemon.cli", "sim", "--config", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert sim.returncode == 1, sim.stderr
    assert str(link) in sim.stderr and "leaves this one alone" in sim.stderr
    assert link.is_symlink() and os.readlink(link) == str(device)
    assert not (tmp_path / "arm").exists() and not (tmp_path / "arm").is_symlink()   # its own: gone


def test_demo_config_does_not_take_over_a_running_emulators_links(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = demo_copy(tmp_path)
    config = load_config(path)
    with EmulatedRobot(config) as running:
        before = {name: os.readlink(bus.port) for name, bus in running.buses.items()}
        args = cli.build_parser().parse_args(["demo", "--config", str(path), "--seconds", "0.5", "--plain"])
        assert args.func(args) == 1
        assert "cannot start the emulator" in capsys.readouterr().err
        assert {name: os.readlink(bus.port) for name, bus in running.buses.items()} == before
        with open_bus("dynamixel2", running.buses["arm"].port, 1_000_000) as bus:
            assert bus.ping(1).model_number == 1020        # the running emulator still serves it
    assert not (tmp_path / "arm").exists() and not (tmp_path / "arm").is_symlink()


def test_a_link_that_is_no_longer_ours_is_left_at_stop(tmp_path: Path) -> None:
    link = tmp_path / "ttyA"
    bus = EmulatedBus("dynamixel2", [(1, "XL430-W250")], link=link).start()
    link.unlink()
    link.symlink_to(os.devnull)     # someone else's, made after ours went
    bus.stop()
    assert link.is_symlink() and os.readlink(link) == os.devnull


def test_a_dead_emulators_link_is_replaced_and_a_live_one_is_not(tmp_path: Path) -> None:
    link = tmp_path / "ttyA"
    link.symlink_to("/dev/pts/999999")      # a killed emulator's: its pty is gone
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], link=link) as first:
        assert os.path.realpath(link).startswith("/dev/pts/") and os.path.exists(link)
        second = EmulatedBus("dynamixel2", [(1, "XL430-W250")], link=link)
        with pytest.raises(LinkInUse):
            second.start()
        second.stop()
        assert first.plugged and os.path.exists(link)
    assert not link.is_symlink()
