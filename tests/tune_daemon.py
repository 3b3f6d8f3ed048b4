"""A daemon on the emulator for the tuning tests: the demo robot (a Dynamixel 2.0 arm and a
Feetech head with an orientation group, each bus on its own pseudo-terminal), started from a
copy of config/examples/demo.toml in a temporary folder, so --save has a real, commented file to edit.
No target stream runs: the tests send what they need."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.cli.demo_cmd import demo_config_path
from servoflow.daemon.service.runtime import Daemon
from servoflow.drivers.sim.emulator import EmulatedRobot

from service_rig import DaemonThread


class TuneRobot:
    def __init__(self, tmp: Path) -> None:
        text = demo_config_path().read_text()
        text = text.replace("/tmp/servoflow-demo", str(tmp)).replace(":9120", ":0").replace(":9121", ":0")
        self.path = tmp / "robot.toml"
        self.path.write_text(text)
        self.config = load_config(self.path)
        self.socket = self.config.daemon.control_socket
        self.emulator = EmulatedRobot(self.config).start()
        self.daemon = Daemon(self.config)
        self.runner = DaemonThread(self.daemon, seconds=300.0)

    def call(self, cmd: str, **fields: object) -> dict:
        return request(self.socket, {"cmd": cmd, **fields})

    def follower_params(self, joint: str) -> tuple[float, float, float]:
        loop = self.daemon.loop
        assert loop is not None
        k = loop.names.index(joint)
        f = loop.follower
        return float(f.f[k]), float(f.zeta[k]), float(f.r[k])

    def close(self) -> None:
        self.runner.stop()
        self.emulator.stop()


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TuneRobot]:
    """One daemon per test module (import this fixture into the module)."""
    r = TuneRobot(tmp_path_factory.mktemp("tune"))
    yield r
    r.close()
