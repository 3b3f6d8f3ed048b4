"""Integration: every input transport -> the daemon -> bytes on emulated buses.

One daemon (the demo robot: a Dynamixel 2.0 arm and a Feetech STS head, each bus on its own
pseudo-terminal, opened through the vendor SDKs) serves the whole module; each test drives
different joints and waits for the emulated servos' goal registers to arrive where the
target says.
"""
from __future__ import annotations

import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import pytest
from pythonosc.udp_client import SimpleUDPClient

from servoflow.config.loader import load_config
from servoflow.config.schema import InputConfig
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.cli.demo_cmd import demo_config_path
from servoflow.daemon.motion.orientation import euler_to_quat
from servoflow.daemon.service.runtime import Daemon
from servoflow.daemon.loop.targets import InputError, parse_json_message
from servoflow.drivers.sim.emulator import EmulatedRobot
from servoflow.drivers.units import JointUnits

from service_rig import DaemonThread
from test_bad_input_corpus import JSON_CORPUS  # the shared corpus of bad messages
from tick_probe import TickProbe




class Robot:
    served_by = "input thread"

    def __init__(self, tmp: Path, worker: str = "thread", input_service: str = "thread") -> None:
        base = load_config(demo_config_path())
        self.master, slave = os.openpty()
        self.serial_path = os.ttyname(slave)
        self._slave = slave
        buses = tuple(replace(b, port=str(tmp / b.name), worker=worker) for b in base.buses)
        inputs = (
            InputConfig(type="udp", bind="127.0.0.1:0", name="udp"),
            InputConfig(type="tcp", bind="127.0.0.1:0", name="tcp"),
            InputConfig(type="unix", bind=str(tmp / "in.sock"), name="unix"),
            InputConfig(type="osc", bind="127.0.0.1:0", name="osc"),
            InputConfig(type="serial", bind=self.serial_path, name="serial", baudrate=115200),
        )
        self.config = replace(base, buses=buses, inputs=inputs,
                              daemon=replace(base.daemon, control_socket=str(tmp / "ctl.sock"),
                                             input_service=input_service))
        self.emulator = EmulatedRobot(self.config).start()
        self.daemon = Daemon(self.config)
        self.runner = DaemonThread(self.daemon, seconds=120.0)
        assert self.daemon.inputs is not None
        self.addr = {i.name: i.address for i in self.daemon.inputs.inputs}

    def close(self) -> None:
        self.runner.stop()
        assert not self.runner.errors, self.runner.errors
        self.emulator.stop()
        os.close(self.master)
        os.close(self._slave)

    def goal_angle(self, joint: str) -> float:
        j = self.config.joint(joint)
        servo = self.emulator.buses[j.bus].servo(j.id)
        units = JointUnits(servo.model, j.offset, j.invert)
        return units.from_ticks(servo.registers["goal_position"])

    def wait_goal(self, joint: str, angle: float, tol: float = 0.5, timeout: float = 8.0) -> None:
        wait_for(lambda: abs(self.goal_angle(joint) - angle) <= tol, timeout,
                 lambda: f"{joint}: goal {self.goal_angle(joint):.2f}, want {angle}")

    def status(self) -> dict:
        return request(self.config.daemon.control_socket, {"cmd": "status"})["status"]

    def input_counts(self, name: str) -> dict:
        return next(i for i in self.status()["inputs"] if i["name"] == name)


def wait_for(pred: Callable[[], bool], timeout: float, what: Callable[[], str] = lambda: "") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out: {what()}")
        time.sleep(0.02)


# Every test runs against both arrangements: bus workers and socket inputs on threads of
# the daemon, and a process per bus with the socket inputs served by the loop thread.
@pytest.fixture(scope="module", params=[("thread", "thread"), ("process", "loop")], ids=["threads", "processes"])
def robot(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Iterator[Robot]:
    worker, input_service = request.param
    r = Robot(tmp_path_factory.mktemp("emu"), worker=worker, input_service=input_service)
    r.served_by = "loop thread" if input_service == "loop" else "input thread"
    yield r
    r.close()


def test_udp_json(robot: Robot) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b'{"targets": {"shoulder": 25.0, "elbow": -40.0}}', robot.addr["udp"])
    robot.wait_goal("shoulder", 25.0)
    robot.wait_goal("elbow", -40.0)


def test_tcp_json_with_replies(robot: Robot) -> None:
    with socket.create_connection(robot.addr["tcp"], timeout=2.0) as s:
        s.sendall(b'{"targets": {"wrist": 30.0}}\n')
        assert json.loads(s.makefile().readline()) == {"ok": True}
    robot.wait_goal("wrist", 30.0)


def test_unix_json(robot: Robot) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(2.0)
        s.connect(robot.addr["unix"])
        s.sendall(b'{"targets": {"shoulder": -15.0}}\n')
        assert json.loads(s.makefile().readline()) == {"ok": True}
    robot.wait_goal("shoulder", -15.0)


def test_osc(robot: Robot) -> None:
    host, port = robot.addr["osc"]
    SimpleUDPClient(host, port).send_message("/servoflow/elbow", 12.5)
    robot.wait_goal("elbow", 12.5)


def test_serial_json_lines(robot: Robot) -> None:
    os.write(robot.master, b'{"targets": {"wrist": -22.0}}\n')
    robot.wait_goal("wrist", -22.0)


def test_orientation_group_over_udp_reaches_the_feetech_bus(robot: Robot) -> None:
    q = euler_to_quat("zyx", [math.radians(30.0), math.radians(-10.0), math.radians(5.0)])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(json.dumps({"targets": {"head": {"quat": list(q)}}}).encode(), robot.addr["udp"])
    robot.wait_goal("neck_yaw", 30.0, tol=0.6)
    robot.wait_goal("neck_pitch", -10.0, tol=0.6)
    robot.wait_goal("neck_roll", 5.0, tol=0.6)


def bad_for(robot: Robot) -> list[bytes]:
    """The corpus entries this robot's schema refuses (the corpus was written for a robot
    without a wrist, so its "unknown joint" entries are valid here)."""
    schema = robot.daemon.schema
    bad = []
    for _name, data, _code in JSON_CORPUS:
        try:
            parse_json_message(data, schema, 0.0, "probe")
        except InputError:
            bad.append(data)
    return bad


# A line the client starts and never finishes: served from the loop thread, a read that waited
# for its end would hold the loop until the client went away.
HALF_LINE = b'{"targets": {"elbow": '


def test_bad_message_corpus_leaves_the_loop_running(robot: Robot) -> None:
    corpus = bad_for(robot)
    assert len(corpus) >= len(JSON_CORPUS) - 2
    loop = robot.daemon.loop
    assert loop is not None
    before_udp = robot.input_counts("udp")["rejected"]
    tcp_before = robot.input_counts("tcp")
    probe = TickProbe().attach(loop)
    try:
        start = probe.mark()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for data in corpus:
                s.sendto(data, robot.addr["udp"])
        with socket.create_connection(robot.addr["tcp"], timeout=2.0) as s:
            lines = [data for data in corpus if b"\n" not in data and data.strip()]
            s.sendall(b"".join(line + b"\n" for line in lines))
            reader = s.makefile("rb")
            replies = [json.loads(reader.readline()) for _ in lines]
            assert all(r["ok"] is False and r["error"] for r in replies)
            # Then the client starts a line and holds it back, the connection open: the loop
            # ticks on meanwhile, counted in its own ticks however busy the host is (and its
            # input pass, where it has one, reads the half line within a tick or two: the
            # socket stays readable until it does).
            held = probe.mark()
            s.sendall(HALF_LINE)
            wanted = math.ceil(0.25 * robot.config.daemon.rate_hz)
            wait_for(lambda: probe.ticks - held >= wanted, 10.0,
                     lambda: f"{probe.ticks - held} of {wanted} ticks while a client held a half line")
            assert robot.input_counts("tcp")["connections"] == tcp_before["connections"] + 1  # still held
        wait_for(lambda: robot.input_counts("udp")["rejected"] - before_udp == len(corpus), 5.0,
                 lambda: f"udp rejected {robot.input_counts('udp')['rejected'] - before_udp} of {len(corpus)}")
        assert robot.input_counts("tcp")["rejected"] - tcp_before["rejected"] == len(lines)
        end = probe.mark()
    finally:
        probe.detach(loop)
    # The loop kept its rate as far as the daemon decides it: no tick's own work (its input
    # pass, where the loop thread serves the inputs, among it) took as long as a period. CPU
    # time of the loop thread, so a loaded host (waiting for a core) cannot fail it.
    cpu = probe.cpu_per_tick(start, end)
    period = 1.0 / robot.config.daemon.rate_hz
    assert len(cpu) >= wanted and cpu.max() < period, \
        f"{len(cpu)} ticks, the costliest {cpu.max() * 1e3:.2f} ms of CPU (period {period * 1e3:.1f} ms)"
    # nothing of it reached a servo
    for j in robot.status()["joints"]:
        assert j["min"] <= j["commanded"] <= j["max"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b'{"targets": {"elbow": 33.0}}', robot.addr["udp"])
    robot.wait_goal("elbow", 33.0)


def test_status_reports_buses_and_latency(robot: Robot) -> None:
    status = robot.status()
    assert {b["name"] for b in status["buses"]} == {"arm", "head"}
    for bus in status["buses"]:
        assert bus["up"] and bus["writes"] > 100 and bus["reads"] > 5
        assert bus["write_errors"] == 0
    assert all(j["temperature"] is not None for j in status["joints"])
    served = {i["name"]: i["served_by"] for i in status["inputs"]}
    assert served == {"udp": robot.served_by, "tcp": robot.served_by, "unix": robot.served_by,
                      "osc": robot.served_by, "serial": "reader thread"}


def test_demo_command_runs_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from servoflow.daemon.cli import demo_cmd

    text = demo_config_path().read_text()
    text = text.replace("/tmp/servoflow-demo", str(tmp_path))
    text = text.replace("127.0.0.1:9120", "127.0.0.1:0").replace("127.0.0.1:9121", "127.0.0.1:0")
    cfg = tmp_path / "demo.toml"
    cfg.write_text(text)
    args = argparse.Namespace(config=str(cfg), seconds=2.5, no_animation=False, plain=True, verbose=0)
    assert demo_cmd.main(args) == 0
    out = capsys.readouterr().out
    assert "stopped (ran for 2.5 s)" in out
    assert "neck_yaw" in out and "arm" in out
    sent = int(out.rsplit(" target messages sent", 1)[0].rsplit(" ", 1)[1])
    assert sent >= 40                           # 30 Hz for about two seconds
    udp_row = next(line for line in out.splitlines() if line.startswith("udp "))
    assert int(udp_row.split()[3]) > 0          # the daemon accepted the animation
    assert not (tmp_path / "control.sock").exists()
