"""Local clients that hold what they should not, against a running daemon (MockBus, real
sockets, inputs on their thread and served by the loop).

* Connections that hold a stream input's slots (an over-long line never finished, or no
  bytes at all) are dropped by their timeouts, and the teleop client gets in.
* A stopping daemon leaves the control socket of a daemon started after it on the same path.

(Nested JSON and unread replies on the control socket are in test_fuzz_daemon.py.)
"""
from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from servoflow.config.schema import InputConfig
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.inputs import StreamInput
from servoflow.daemon.service.runtime import Daemon
from servoflow.drivers.sim.mock import MockBus

from service_rig import DaemonThread, config, joint

SLOTS = 8
GOOD = b'{"targets": {"shoulder": 5.0}}\n'


def make_daemon(tmp: Path, *, input_service: str = "thread",
                inputs: tuple[InputConfig, ...] = ()) -> DaemonThread:
    base = config((joint("shoulder", 1),), rate=250.0)
    cfg = replace(base, daemon=replace(base.daemon, input_service=input_service), inputs=inputs)
    daemon = Daemon(cfg, buses={"a": MockBus({1: "XL430-W250"}, "dynamixel2")},
                    control_socket=str(tmp / "ctl.sock"))
    return DaemonThread(daemon)


@pytest.fixture(scope="module", params=["thread", "loop"])
def live(tmp_path_factory: pytest.TempPathFactory,
         request: pytest.FixtureRequest) -> Iterator[DaemonThread]:
    inputs = tuple(InputConfig(type="tcp", bind="127.0.0.1:0", name=name, max_connections=SLOTS,
                               idle_timeout=3600.0) for name in ("partial", "idle"))
    runner = make_daemon(tmp_path_factory.mktemp("hostile"), input_service=request.param,
                         inputs=inputs)
    assert runner.daemon.inputs.served_from_loop == (request.param == "loop")
    assert stream_input(runner, "idle").idle_timeout == 3600.0  # the config key reached it
    yield runner
    runner.stop()
    assert not runner.errors


def stream_input(runner: DaemonThread, name: str) -> StreamInput:
    inp = runner.daemon.inputs.input(name)
    assert isinstance(inp, StreamInput)
    return inp


def wait_for(pred: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def reply(sock: socket.socket) -> dict:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = sock.recv(4096)
        assert chunk, "closed by the server"
        buf += chunk
    return json.loads(buf)


def hold_every_slot(inp: StreamInput, hold: Callable[[socket.socket], None]) -> list[socket.socket]:
    """SLOTS connections doing `hold`; then check the next client is turned away."""
    hogs = []
    for _ in range(SLOTS):
        hog = socket.create_connection(inp.address, timeout=5.0)
        hold(hog)
        hogs.append(hog)
    wait_for(lambda: inp.clients == SLOTS)
    with socket.create_connection(inp.address, timeout=5.0) as late:
        assert reply(late) == {"ok": False, "error": f"too many connections (at most {SLOTS})"}
    return hogs


def teleop_gets_in(inp: StreamInput) -> None:
    with socket.create_connection(inp.address, timeout=5.0) as teleop:
        teleop.sendall(GOOD)
        assert reply(teleop) == {"ok": True}


def overrun(hog: socket.socket, inp: StreamInput) -> None:
    hog.sendall(b"x" * (inp.max_bytes + 1000))          # no newline, ever
    assert "line longer than" in reply(hog)["error"]    # discarding up to a newline now


def say_nothing(hog: socket.socket, inp: StreamInput) -> None:
    pass


@pytest.mark.parametrize(("name", "hold", "timeout"), [
    ("partial", overrun, "partial_line_timeout"),
    ("idle", say_nothing, "idle_timeout"),
])
def test_held_slots_are_freed_by_their_timeout(live: DaemonThread, name: str,
                                               hold: Callable[[socket.socket, StreamInput], None],
                                               timeout: str) -> None:
    inp = stream_input(live, name)
    normal = getattr(inp, timeout)
    hogs = hold_every_slot(inp, lambda hog: hold(hog, inp))
    try:
        setattr(inp, timeout, 0.2)  # shortened only now: the slots were full until here
        wait_for(lambda: inp.clients == 0)
    finally:
        setattr(inp, timeout, normal)
        for hog in hogs:
            hog.close()
    teleop_gets_in(inp)
    assert inp.counters.clients_dropped >= SLOTS


def test_stopping_daemon_leaves_a_successors_control_socket(tmp_path: Path) -> None:
    first = make_daemon(tmp_path)
    path = Path(first.daemon.control_path)
    try:
        path.unlink()                        # first's socket file removed while it runs
        second = make_daemon(tmp_path)       # a new daemon binds the same path
        try:
            first.stop()
            assert not first.alive and first.daemon.state == "stopped"
            assert path.exists()
            assert request(path, {"cmd": "status"})["status"]["state"] == "running"
        finally:
            second.stop()
        assert not path.exists()
    finally:
        first.stop()
    assert not first.errors and not second.errors
