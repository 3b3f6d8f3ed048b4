"""Reading robot files (regular files of bounded size only) and pyserial URLs that reach
another machine (refused without allow_remote, listed as warnings with it)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import tomlkit

from servoflow.config import ConfigError, parse_config
from servoflow.config import edit, loader
from servoflow.config.loader import (
    MAX_CONFIG_BYTES,
    load_config,
    read_config_file,
    remote_endpoints,
)
from servoflow.config.schema import port_host

ROBOT = """\
[daemon]
rate_hz = 100

[[bus]]
name = "arm"
protocol = "dynamixel2"
port = "/dev/ttyUSB0"
baudrate = 1000000

[[joint]]
name = "elbow"
bus = "arm"
id = 1
min = -90.0
max = 90.0
f = 2.0
zeta = 0.8
r = 0.0
"""


def robot(tmp_path: Path, text: str = ROBOT) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


# -- bounded reading ---------------------------------------------------------------------

@pytest.mark.parametrize(("path", "kind"), [("/dev/zero", "a character device"),
                                            ("/dev/null", "a character device")])
def test_devices_are_refused_without_reading(path: str, kind: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert (info.value.file, info.value.key) == (path, "")
    assert info.value.reason.startswith(f"is {kind}, not a regular file")


def test_directory_and_fifo_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory, not a regular file"):
        load_config(tmp_path)
    fifo = tmp_path / "robot.toml"
    os.mkfifo(fifo)
    # Refused from the stat alone: opening a FIFO for reading would wait for a writer.
    with pytest.raises(ConfigError, match="is a FIFO, not a regular file"):
        load_config(fifo)


def test_oversized_file_is_refused(tmp_path: Path) -> None:
    path = robot(tmp_path, ROBOT + "#" * MAX_CONFIG_BYTES + "\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.file == str(path)
    assert info.value.reason == (f"is {path.stat().st_size} bytes; a robot file may be at most "
                                 f"{MAX_CONFIG_BYTES} bytes (1 MiB)")
    at_limit = robot(tmp_path, ROBOT + "#" * (MAX_CONFIG_BYTES - len(ROBOT) - 1) + "\n")
    assert at_limit.stat().st_size == MAX_CONFIG_BYTES
    assert load_config(at_limit).joint_names == ("elbow",)


def test_file_growing_while_read_is_cut_at_the_limit(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The size check at open is not trusted: a file appended to while we read it (a log
    given by mistake) still yields at most the limit, then a clear error."""
    path = robot(tmp_path)
    real_read = os.read
    served = []

    def endless(fd: int, n: int) -> bytes:
        chunk = real_read(fd, n) or b"#" * n  # past the end the file "keeps growing"
        served.append(len(chunk))
        return chunk

    monkeypatch.setattr(loader.os, "read", endless)
    with pytest.raises(ConfigError, match=r"grew beyond 1048576 bytes \(1 MiB\) while being read"):
        load_config(path)
    assert sum(served) == MAX_CONFIG_BYTES + 1


def test_every_reader_goes_through_the_bounded_reader(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """load (run, check, reload, status...) and the saves of tune/calibrate."""
    path = robot(tmp_path)
    seen: list[str] = []

    def counting(p: str | Path) -> tuple[bytes, os.stat_result]:
        seen.append(str(p))
        return read_config_file(p)

    monkeypatch.setattr(loader, "read_config_file", counting)
    monkeypatch.setattr(edit, "read_config_file", counting)
    config = load_config(path)
    edit.update_joint_keys(path, "elbow", {"f": 2.5}, expected_digest=config.digest)
    # load; the save's read; the save's last look before the rename
    assert seen == [str(path)] * 3


def test_save_refuses_a_device(tmp_path: Path) -> None:
    link = tmp_path / "robot.toml"
    link.symlink_to("/dev/zero")
    with pytest.raises(ConfigError) as info:
        edit.update_joint_keys(link, "elbow", {"f": 2.5})
    assert info.value.file == str(link)
    assert info.value.reason.startswith("is a character device, not a regular file")


def test_reload_refuses_an_oversized_file_and_keeps_running(tmp_path: Path) -> None:
    from servoflow.daemon.service.reload import Reloader
    from service_rig import ROBOT_TOML, rig_for

    path = robot(tmp_path, ROBOT_TOML)
    rig = rig_for(load_config(path))
    reloader = Reloader(path, lambda: rig.loop)
    robot(tmp_path, ROBOT_TOML + ("# padding\n" * (MAX_CONFIG_BYTES // 10)))
    outcome = reloader.reload_now()
    assert not outcome.ok
    assert outcome.error.startswith(f"{path}: is {path.stat().st_size} bytes; a robot file may be "
                                    "at most 1048576 bytes")
    assert rig.loop.config.source == path  # the running config stays


# -- pyserial URLs and allow_remote ------------------------------------------------------

@pytest.mark.parametrize(("port", "host"), [
    ("/dev/ttyUSB0", None),
    ("/dev/serial/by-id/usb-FTDI_FT232R-if00-port0", None),
    ("loop://", None),
    ("hwgrep://0403:6001", None),
    ("spy:///dev/ttyUSB0?file=trace.txt", None),
    ("alt:///dev/ttyS0?class=PosixPollSerial", None),
    ("socket://10.9.8.7:7000", "10.9.8.7"),
    ("SOCKET://bridge.local:7000", "bridge.local"),
    ("rfc2217://[fe80::1]:2217?ign_set_control", "fe80::1"),
    ("socket://localhost:7000", "localhost"),
    ("spy://socket://10.9.8.7:7000", "10.9.8.7"),
])
def test_port_host(port: str, host: str | None) -> None:
    assert port_host(port) == host


@pytest.mark.parametrize(("port", "reason"), [
    ("socket://:7000", "expected 'socket://host:port', got 'socket://:7000'"),
    ("rfc2217://bridge", "expected 'rfc2217://host:port'"),
    ("socket://bridge:99999", "expected 'socket://host:port'"),
    ("sokcet://bridge:7000", "unknown pyserial URL scheme 'sokcet://'"),
])
def test_port_host_refuses_malformed_urls(port: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        port_host(port)


def doc_with(bus: dict[str, Any] | None = None, inputs: list[dict[str, Any]] | None = None) -> str:
    doc = tomlkit.parse(ROBOT).unwrap()
    doc["bus"][0].update(bus or {})
    if inputs:
        doc["input"] = inputs
    return tomlkit.dumps(doc)


def problems(text: str) -> list[tuple[str, str]]:
    with pytest.raises(ConfigError) as info:
        parse_config(text, "robot.toml")
    return [(p.key, p.reason) for p in info.value.errors]


def test_remote_serial_input_needs_allow_remote() -> None:
    text = doc_with(inputs=[{"type": "serial", "bind": "socket://10.9.8.7:7000"}])
    assert problems(text) == [(
        "input[0].bind", "'socket://10.9.8.7:7000' connects to '10.9.8.7', another machine, and "
        "whoever controls that end can move the robot; set allow_remote = true on this input if "
        "that is intended")]
    allowed = parse_config(doc_with(inputs=[{"type": "serial", "bind": "socket://10.9.8.7:7000",
                                             "allow_remote": True, "name": "bridge"}]))
    assert allowed.inputs[0].allow_remote is True
    assert remote_endpoints(allowed) == (
        "input 'bridge': 'socket://10.9.8.7:7000' connects to 10.9.8.7: whoever controls that "
        "end can move the robot",)


def test_remote_bus_port_needs_allow_remote() -> None:
    text = doc_with(bus={"port": "rfc2217://robot-bridge:2217"})
    assert problems(text) == [(
        "bus[0] 'arm'.port", "'rfc2217://robot-bridge:2217' connects to 'robot-bridge', another "
        "machine, and whoever controls that end drives the servos; set allow_remote = true on "
        "this bus if that is intended")]
    allowed = parse_config(doc_with(bus={"port": "rfc2217://robot-bridge:2217", "allow_remote": True}))
    assert allowed.bus("arm").allow_remote is True
    assert remote_endpoints(allowed) == (
        "bus 'arm': port 'rfc2217://robot-bridge:2217' connects to robot-bridge: whoever "
        "controls that end drives the servos",)


def test_local_urls_need_nothing_and_warn_nothing() -> None:
    config = parse_config(doc_with(
        bus={"port": "spy:///dev/ttyUSB3"},
        inputs=[{"type": "serial", "bind": "loop://", "name": "a"},
                {"type": "serial", "bind": "socket://127.0.0.1:7000", "name": "b"},
                {"type": "serial", "bind": "rfc2217://[::1]:2217", "name": "c"},
                {"type": "serial", "bind": "socket://localhost:7001", "name": "d"},
                {"type": "serial", "bind": "hwgrep://0403:6001", "name": "e"},
                {"type": "udp", "bind": "127.0.0.1:9120"}]))
    assert config.bus("arm").allow_remote is False and len(config.inputs) == 6
    assert remote_endpoints(config) == ()


def test_bad_urls_and_allow_remote_values_are_named() -> None:
    text = doc_with(bus={"port": "sokcet://x:1", "allow_remote": "yes"},
                    inputs=[{"type": "serial", "bind": "socket://:7000"}])
    found = problems(text)
    assert ("bus[0] 'arm'.allow_remote", "must be true or false, got 'yes' (a string)") in found
    assert ("input[0].bind", "expected 'socket://host:port', got 'socket://:7000'") in found
    assert any(k == "bus[0] 'arm'.port" and "unknown pyserial URL scheme" in r for k, r in found)
    # the joint on the refused bus is not reported again
    assert not any(k.startswith("joint") for k, _ in found)


def test_network_binds_are_listed_unless_the_inputs_warn_themselves() -> None:
    config = parse_config(doc_with(inputs=[
        {"type": "udp", "bind": "0.0.0.0:9120", "allow_remote": True, "name": "lan"},
        {"type": "serial", "bind": "socket://10.0.0.2:7000", "allow_remote": True, "name": "br"}]))
    everything = remote_endpoints(config)
    assert everything[0] == ("input 'lan': listening on non-loopback address 0.0.0.0:9120: "
                             "anyone who can reach it can move the robot")
    assert remote_endpoints(config, listening=False) == everything[1:]


def test_run_logs_the_remote_url_warning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         caplog: pytest.LogCaptureFixture) -> None:
    """`run` warns at start for URLs it will connect to (inputs warn for their own binds)."""
    import argparse

    from servoflow.daemon.cli import run_cmd
    from servoflow.daemon.service import runtime

    path = robot(tmp_path, doc_with(bus={"port": "socket://10.9.8.7:7000", "allow_remote": True}))

    class NotStarted(Exception):
        pass

    def no_daemon(*args: object, **kwargs: object) -> None:
        raise NotStarted  # nothing is opened in this test

    monkeypatch.setattr(runtime, "Daemon", no_daemon)
    with caplog.at_level("WARNING", "servoflow.run"), pytest.raises(NotStarted):
        run_cmd.main(argparse.Namespace(config=str(path), verbose=1, socket=None, seconds=None))
    assert [r.getMessage() for r in caplog.records if r.name == "servoflow.run"] == [
        "bus 'arm': port 'socket://10.9.8.7:7000' connects to 10.9.8.7: whoever controls that "
        "end drives the servos"]
