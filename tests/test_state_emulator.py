"""Integration: the joint state out of the real daemon, on the emulated demo robot.

Subscriptions and gets on TCP and Unix inputs, the UDP and OSC outputs received by test
sockets, the values against what the emulated servos hold (registers pinned where the
motion model is noisy), seq without gaps, a subscriber that never reads dropped while the
loop keeps ticking, and bad requests answered with errors.
"""
from __future__ import annotations

import json
import math
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pythonosc.osc_bundle import OscBundle

from servoflow.config.loader import load_config
from servoflow.config.schema import InputConfig, OutputConfig
from servoflow.daemon.cli.demo_cmd import demo_config_path
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.service.runtime import Daemon
from servoflow.drivers.feedback import load_percent_per_unit, velocity_dps_per_unit
from servoflow.drivers.sim.emulator import EmulatedRobot
from servoflow.drivers.units import JointUnits

from service_rig import DaemonThread
from test_loop_emulator import wait_for
from tick_probe import TickProbe

# A subscriber that stops reading is dropped after this much skipping (the default is 2 s).
STUCK_AFTER = 0.3


class StateRobot:
    def __init__(self, tmp: Path, worker: str, input_service: str = "auto") -> None:
        base = load_config(demo_config_path())
        self.udp_rx = _receiver()
        self.osc_rx = _receiver()
        buses = tuple(replace(b, port=str(tmp / b.name), worker=worker) for b in base.buses)
        inputs = (InputConfig(type="tcp", bind="127.0.0.1:0", name="tcp"),
                  InputConfig(type="unix", bind=str(tmp / "in.sock"), name="unix"))
        outputs = (OutputConfig(type="udp", to=_addr(self.udp_rx), rate_hz=50.0, name="plot"),
                   OutputConfig(type="osc", to=_addr(self.osc_rx), rate_hz=25.0, name="osc"))
        self.config = replace(base, buses=buses, inputs=inputs, outputs=outputs,
                              daemon=replace(base.daemon, control_socket=str(tmp / "ctl.sock"),
                                             input_service=input_service))
        self.emulator = EmulatedRobot(self.config).start()
        # Small kernel buffers, so a subscriber that never reads fills them in a fraction of a second.
        stream_opts = {"send_buffer_bytes": 4096, "state_stuck_after": STUCK_AFTER}
        self.daemon = Daemon(self.config,
                             input_options={"tcp": stream_opts, "unix": stream_opts})
        self.runner = DaemonThread(self.daemon, seconds=120.0)
        assert self.daemon.inputs is not None
        self.addr = {i.name: i.address for i in self.daemon.inputs.inputs}

    def close(self) -> None:
        self.runner.stop()
        assert not self.runner.errors, self.runner.errors
        self.emulator.stop()
        self.udp_rx.close()
        self.osc_rx.close()

    def servo(self, joint: str) -> Any:
        j = self.config.joint(joint)
        return self.emulator.buses[j.bus].servo(j.id)

    def units(self, joint: str) -> JointUnits:
        j = self.config.joint(joint)
        return JointUnits(self.servo(joint).model, j.offset, j.invert)

    def status(self) -> dict[str, Any]:
        return request(self.config.daemon.control_socket, {"cmd": "status"})["status"]

    def connect(self, kind: str) -> Client:
        if kind == "tcp":
            sock = socket.create_connection(self.addr["tcp"], timeout=5.0)
        else:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(5.0)
            sock.connect(self.addr["unix"])
        return Client(sock)


class Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.file = sock.makefile("rb")

    def ask(self, msg: object) -> dict[str, Any]:
        self.send(msg)
        return self.line()

    def send(self, msg: object) -> None:
        self.sock.sendall((msg if isinstance(msg, bytes) else json.dumps(msg).encode()) + b"\n")

    def line(self) -> dict[str, Any]:
        return json.loads(self.file.readline())

    def states(self, count: int) -> list[dict[str, Any]]:
        out = []
        while len(out) < count:
            msg = self.line()
            assert "state" in msg and "ok" not in msg, msg
            out.append(msg["state"])
        return out

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def _receiver() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    return sock


def _addr(sock: socket.socket) -> str:
    host, port = sock.getsockname()
    return f"{host}:{port}"


# The last: the loop thread serves the inputs and encodes the state (as at 400 Hz and up).
@pytest.fixture(scope="module", params=[("thread", "auto"), ("process", "auto"), ("process", "loop")],
                ids=["threads", "processes", "loop-served"])
def robot(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Iterator[StateRobot]:
    r = StateRobot(tmp_path_factory.mktemp("state"), *request.param)
    yield r
    r.close()


@pytest.mark.parametrize("kind", ["tcp", "unix"])
def test_subscribe_streams_states_without_gaps_then_unsubscribe_stops_them(robot: StateRobot, kind: str) -> None:
    c = robot.connect(kind)
    try:
        assert c.ask({"subscribe": "state", "rate_hz": 50}) == {"ok": True, "subscribed": "state", "rate_hz": 50.0}
        states = c.states(15)
        seqs = [s["seq"] for s in states]
        assert seqs == list(range(seqs[0], seqs[0] + 15))
        assert all(s["units"] == "deg" and set(s["joints"]) == set(robot.config.joint_names) for s in states)
        assert set(states[-1]["groups"]) == {"head"} and len(states[-1]["groups"]["head"]["quat"]) == 4
        times = [s["time"] for s in states]
        assert times == sorted(times) and abs(times[-1] - time.time()) < 2.0
        # the reply to unsubscribe comes after any state already on its way; then nothing
        c.send({"unsubscribe": "state"})
        while "state" in (msg := c.line()):
            pass
        assert msg == {"ok": True}
        c.sock.settimeout(0.3)
        with pytest.raises(TimeoutError):
            c.file.readline()
    finally:
        c.close()


@pytest.mark.parametrize("kind", ["tcp", "unix"])
def test_get_answers_once_in_request_order(robot: StateRobot, kind: str) -> None:
    c = robot.connect(kind)
    try:
        c.send({"get": "state"})
        c.send({"targets": {"wrist": 5.0}})
        first = c.line()
        assert first["ok"] is True and set(first["state"]["joints"]) == set(robot.config.joint_names)
        assert c.line() == {"ok": True}
    finally:
        c.close()


def test_state_values_are_what_the_servos_hold(robot: StateRobot) -> None:
    pins = {"shoulder": ("present_current", 300, "present_velocity", -40),
            "wrist": ("present_load", -250, "present_velocity", 12),
            "neck_yaw": ("present_load", 420, "present_velocity", -200)}
    for joint, (load_reg, load, vel_reg, vel) in pins.items():
        robot.servo(joint).pin(load_reg, load)
        robot.servo(joint).pin(vel_reg, vel)
    c = robot.connect("tcp")
    try:
        c.ask({"subscribe": "state", "rate_hz": 50})

        def matches() -> bool:
            s = c.states(1)[0]["joints"]
            return all(s[j]["load"] is not None and abs(s[j]["load"] - _load(robot, j, p[1])) < 1e-6
                       for j, p in pins.items())

        wait_for(matches, 5.0, lambda: "pinned load never arrived")
        # present is compared with the servo at rest (a moving one is a feedback period ahead)
        wait_for(lambda: not any(robot.servo(j).motion.moving for j in pins), 10.0, lambda: "still moving")
        c.states(int(robot.config.daemon.rate_hz / 50) + 3)   # a read after it stopped
        state = c.states(1)[0]
        for joint, (_lr, load, _vr, vel) in pins.items():
            js = state["joints"][joint]
            units = robot.units(joint)
            servo = robot.servo(joint)
            assert js["velocity"] == pytest.approx(units.sign * vel * velocity_dps_per_unit(servo.model), abs=1e-5)
            assert js["load"] == pytest.approx(_load(robot, joint, load), abs=1e-5)
            # present within one tick of the servo
            assert abs(js["present"] - units.from_ticks(servo.registers["present_position"])) <= units.resolution + 1e-6
            assert js["online"] is True and js["fault"] is None
            assert 0.0 <= js["present_age"] < 1.0
            assert js["temperature"] == pytest.approx(servo.registers["present_temperature"], abs=3.0)
            assert js["voltage"] == pytest.approx(servo.registers["present_input_voltage"] / 10, abs=1.0)
    finally:
        c.close()
        for joint, (load_reg, _l, vel_reg, _v) in pins.items():
            robot.servo(joint).unpin(load_reg)
            robot.servo(joint).unpin(vel_reg)


def _load(robot: StateRobot, joint: str, raw: int) -> float:
    servo = robot.servo(joint)
    pct = load_percent_per_unit(servo.model)
    assert pct is not None
    return round(robot.units(joint).sign * raw * pct, 6)


def test_udp_output_sends_json_states(robot: StateRobot) -> None:
    states = [json.loads(robot.udp_rx.recv(65536))["state"] for _ in range(5)]
    assert all(set(s["joints"]) == set(robot.config.joint_names) for s in states)
    assert [s["seq"] for s in states] == sorted(s["seq"] for s in states)


def test_osc_output_sends_bundles_of_floats(robot: StateRobot) -> None:
    bundle = OscBundle(robot.osc_rx.recv(65536))
    got = {m.address: m.params for m in bundle}
    for joint in robot.config.joint_names:
        assert len(got[f"/servoflow/{joint}/present"]) == 1
        assert isinstance(got[f"/servoflow/{joint}/commanded"][0], float)


@pytest.mark.parametrize("msg, field", [
    ({"subscribe": "state", "rate_hz": 0}, "rate_hz"),
    ({"subscribe": "state", "rate_hz": 100000}, "rate_hz"),
    ({"subscribe": "state", "rate_hz": "fast"}, "rate_hz"),
    ({"subscribe": "state", "rate_hz": True}, "rate_hz"),
    (b'{"subscribe": "state", "rate_hz": NaN}', "rate_hz"),
    ({"subscribe": "joints"}, "subscribe"),
    ({"get": "status"}, "get"),
    ({"subscribe": "state", "rate": 10}, "rate"),
    ({"unsubscribe": "state", "get": "state"}, "get"),
])
def test_bad_requests_are_errors_naming_the_field(robot: StateRobot, msg: object, field: str) -> None:
    c = robot.connect("unix")
    try:
        reply = c.ask(msg)
        assert reply["ok"] is False and reply["error"].startswith(f"{field}: "), reply
        assert c.ask({"targets": {}}) == {"ok": True}   # the connection goes on
    finally:
        c.close()


def test_a_subscriber_that_never_reads_is_dropped_and_the_loop_keeps_ticking(robot: StateRobot) -> None:
    loop = robot.daemon.loop
    assert loop is not None
    rate = robot.config.daemon.rate_hz
    before = robot.status()
    probe = TickProbe().attach(loop)
    try:
        start = probe.mark()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(robot.addr["unix"])
        try:
            sock.sendall(json.dumps({"subscribe": "state", "rate_hz": rate}).encode() + b"\n")
            wait_for(lambda: robot.status()["joint_state"]["dropped"] > before["joint_state"]["dropped"], 10.0,
                     lambda: f"not dropped: {robot.status()['joint_state']}")
            dropped_at = probe.mark()
        finally:
            sock.close()
    finally:
        probe.detach(loop)
    after = robot.status()
    assert after["joint_state"]["subscribers"] == before["joint_state"]["subscribers"]
    unix = next(i for i in after["inputs"] if i["name"] == "unix")
    assert unix["clients_dropped"] >= 1
    # The loop ticked on while the client was stuck, counted in its own ticks (not against
    # the wall clock, which a busy host stretches): a client is dropped after skipping more
    # than STUCK_AFTER seconds of states at its rate, and each of those states came from a
    # tick of its own. A publisher or selector blocked by the client would have stopped them.
    skips = math.ceil(STUCK_AFTER * rate) + 1
    assert dropped_at - start >= skips
    # ... and the stuck client never made a tick's own work (the loop thread delivers the
    # states where it serves the inputs) take as long as a period: CPU time, not wall time.
    cpu = probe.cpu_per_tick(start, dropped_at)
    assert cpu.max() < 1.0 / rate, \
        f"the costliest of {len(cpu)} ticks took {cpu.max() * 1e3:.2f} ms of CPU (period {1e3 / rate:.1f} ms)"


def test_status_counts_subscribers_and_messages(robot: StateRobot) -> None:
    c = robot.connect("tcp")
    try:
        c.ask({"subscribe": "state", "rate_hz": 20})
        c.states(3)
        state = robot.status()["joint_state"]
        assert state["subscribers"] >= 3        # this client and the two outputs
        assert state["sent"] > 0 and state["states"] >= state["sent"] / 10
        outputs = {o["name"]: o for o in state["outputs"]}
        assert outputs["plot"]["sent"] > 0 and outputs["osc"]["type"] == "osc"
        tcp = next(i for i in robot.status()["inputs"] if i["name"] == "tcp")
        assert tcp["subscribers"] == 1
    finally:
        c.close()
    assert not math.isnan(robot.status()["uptime_s"])
    assert os.path.exists(robot.addr["unix"])
