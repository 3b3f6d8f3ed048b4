"""Security defaults, checked on a running daemon (MockBus, real sockets): loopback unless
explicit, control socket 0660, caps on message size, connections and per-source rate, and
nothing a client sends is ever evaluated."""
from __future__ import annotations

import json
import logging
import os
import socket
import stat
import time
from dataclasses import replace
from pathlib import Path

import pytest

from servoflow.config.loader import ConfigError, parse_config
from servoflow.config.schema import InputConfig
from servoflow.daemon.service.runtime import Daemon
from servoflow.drivers.sim.mock import MockBus

from service_rig import ROBOT_TOML, DaemonThread, config, joint

ROBOT = ROBOT_TOML + """
[[input]]
type = "udp"
bind = "{bind}"
{extra}
"""


def test_network_inputs_need_allow_remote_for_non_loopback() -> None:
    with pytest.raises(ConfigError, match="allow_remote"):
        parse_config(ROBOT.format(bind="0.0.0.0:9120", extra=""), "robot.toml")
    cfg = parse_config(ROBOT.format(bind="0.0.0.0:9120", extra="allow_remote = true"), "robot.toml")
    assert cfg.inputs[0].allow_remote
    assert not parse_config(ROBOT.format(bind="127.0.0.1:9120", extra=""), "robot.toml").inputs[0].allow_remote


class Live:
    def __init__(self, tmp: Path, inputs: tuple[InputConfig, ...]) -> None:
        cfg = replace(config((joint("shoulder", 1),), rate=200.0), inputs=inputs)
        self.ctl = str(tmp / "run" / "control.sock")
        self.daemon = Daemon(cfg, buses={"a": MockBus({1: "XL430-W250"})}, control_socket=self.ctl)
        self.runner = DaemonThread(self.daemon, seconds=120.0)
        self.thread = self.runner.thread
        assert self.daemon.inputs is not None
        self.addr = {i.name: i.address for i in self.daemon.inputs.inputs}

    def stats(self, name: str) -> dict:
        assert self.daemon.inputs is not None
        return self.daemon.inputs.stats()[name]

    def close(self) -> None:
        self.runner.stop()


def test_remote_bind_is_logged_and_control_socket_is_0660(tmp_path: Path,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    live = Live(tmp_path, (InputConfig(type="udp", bind="0.0.0.0:0", name="lan", allow_remote=True),))
    try:
        assert "non-loopback" in caplog.text
        mode = stat.S_IMODE(os.stat(live.ctl).st_mode)
        assert mode == 0o660, oct(mode)
    finally:
        live.close()
    assert not os.path.exists(live.ctl)          # removed on stop


def test_caps_on_size_connections_and_rate(tmp_path: Path) -> None:
    inputs = (
        InputConfig(type="udp", bind="127.0.0.1:0", name="udp", max_rate_hz=50.0, max_message_bytes=256),
        InputConfig(type="tcp", bind="127.0.0.1:0", name="tcp", max_connections=2),
    )
    live = Live(tmp_path, inputs)
    marker = tmp_path / "pwned"
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0
        for k in range(300):   # 500 messages/s from one source: 10x the cap, paced so that
            # the kernel's socket buffer never overflows (its drops would not be ours to count)
            tx.sendto(json.dumps({"targets": {"shoulder": k % 40}}).encode(), live.addr["udp"])
            sent += 1
            time.sleep(0.002)
        tx.sendto(b'{"targets": {"shoulder": 1}}' + b" " * 300, live.addr["udp"])   # too large
        evil = {"targets": {"shoulder": f"__import__('os').system('touch {marker}')"}}
        tx.sendto(json.dumps(evil).encode(), live.addr["udp"])
        sent += 2
        deadline = time.monotonic() + 3.0
        while live.stats("udp")["accepted"] + live.stats("udp")["rejected"] < sent:
            assert time.monotonic() < deadline, live.stats("udp")
            time.sleep(0.02)
        s = live.stats("udp")
        assert s["rate_limited"] > 100 and s["accepted"] < 120
        assert s["rejected_by"].get("size", 0) + s["rejected_by"].get("rate", 0) >= s["rate_limited"]
        assert not marker.exists()
        conns = [socket.create_connection(live.addr["tcp"], timeout=2.0) for _ in range(3)]
        deadline = time.monotonic() + 5.0      # the input thread takes them (a busy host: later)
        while live.stats("tcp")["connections_refused"] < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert live.stats("tcp")["connections_refused"] >= 1
        assert live.stats("tcp")["connections"] <= 2
        for c in conns:
            c.close()
        assert live.daemon.state == "running" and live.thread.is_alive()
    finally:
        live.close()
