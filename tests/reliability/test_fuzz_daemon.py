"""Fuzzing a running daemon through every network input and its control socket.

One daemon (MockBus, real clock, real sockets, threads as in production) takes hypothesis-
generated garbage and near-valid messages on UDP, TCP, a Unix socket and OSC, plus random
requests on the control socket. The control socket also takes the inputs' bad-message
corpus (tests/test_bad_input_corpus.py), lines nested far past the depth limit, and a client
that sends requests and never reads the replies. Afterwards: the daemon is still running,
every message is accounted for (accepted + rejected == sent, per input), every control line
got exactly one reply, and the loop kept ticking.
"""
from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.config.schema import InputConfig
from servoflow.daemon.service.runtime import Daemon
from servoflow.drivers.sim.mock import MockBus

from service_rig import DaemonThread, config, joint
from test_bad_input_corpus import JSON_CORPUS
from tick_probe import TickProbe

JOINTS = ("shoulder", "elbow", "wrist")


class Live:
    def __init__(self, tmp: Path, input_service: str = "thread") -> None:
        base = config(tuple(joint(n, i + 1) for i, n in enumerate(JOINTS)), rate=250.0)
        base = replace(base, daemon=replace(base.daemon, input_service=input_service))
        inputs = (
            InputConfig(type="udp", bind="127.0.0.1:0", name="udp", max_rate_hz=100000.0),
            InputConfig(type="tcp", bind="127.0.0.1:0", name="tcp", max_rate_hz=100000.0),
            InputConfig(type="unix", bind=str(tmp / "in.sock"), name="unix", max_rate_hz=100000.0),
            InputConfig(type="osc", bind="127.0.0.1:0", name="osc", max_rate_hz=100000.0),
        )
        self.config = replace(base, inputs=inputs)
        bus = MockBus({i + 1: "XL430-W250" for i in range(len(JOINTS))}, "dynamixel2")
        self.ctl_path = str(tmp / "ctl.sock")
        self.daemon = Daemon(self.config, buses={"a": bus}, control_socket=self.ctl_path)
        self.runner = DaemonThread(self.daemon)
        self.errors = self.runner.errors
        self.thread = self.runner.thread
        assert self.daemon.inputs is not None
        self.addr = {i.name: i.address for i in self.daemon.inputs.inputs}
        self.sent = {"udp": 0, "tcp": 0, "unix": 0, "osc": 0}
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tcp = socket.create_connection(self.addr["tcp"], timeout=5.0)
        self.unix = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.unix.settimeout(5.0)
        self.unix.connect(str(self.addr["unix"]))
        self.ctl = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.ctl.settimeout(10.0)
        self.ctl.connect(self.ctl_path)
        self.ctl_lines = 0
        assert self.daemon.loop is not None
        self.probe = TickProbe().attach(self.daemon.loop)   # the loop's ticks throughout

    def close(self) -> None:
        for s in (self.udp, self.tcp, self.unix, self.ctl):
            s.close()
        self.runner.stop()

    def stats(self) -> dict:
        assert self.daemon.inputs is not None
        return self.daemon.inputs.stats()


def read_lines(sock: socket.socket, n: int) -> list[bytes]:
    buf = b""
    while buf.count(b"\n") < n:
        chunk = sock.recv(65536)
        assert chunk, "connection closed"
        buf += chunk
    lines = buf.split(b"\n")
    assert len(lines) == n + 1 and lines[-1] == b"", "more replies than requests"
    return lines[:-1]


# Both ways of serving the inputs: their own selector thread, and the loop thread's pass.
@pytest.fixture(scope="module", params=["thread", "loop"])
def live(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Iterator[Live]:
    lv = Live(tmp_path_factory.mktemp("fuzz"), input_service=request.param)
    assert lv.daemon.inputs is not None and lv.daemon.inputs.served_from_loop == (request.param == "loop")
    yield lv
    lv.close()


NAMES = st.sampled_from([*JOINTS, "head", "", "targets", "x" * 70])
VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                   st.text(max_size=5), st.none(), st.booleans(), st.lists(st.floats(), max_size=4))
DOCS = st.fixed_dictionaries({}, optional={
    "targets": st.dictionaries(NAMES, VALUES, max_size=4) | VALUES,
    "velocities": st.dictionaries(NAMES, VALUES, max_size=3) | VALUES,
})
PAYLOADS = st.one_of(
    DOCS.map(lambda d: json.dumps(d).encode()),
    st.binary(min_size=1, max_size=200),
    st.just(b'{"targets": {"shoulder": 1e400}}'),
    st.just(b'{"targets": {"elbow": ' + b"9" * 5000 + b"}}"),        # oversized
)


def _line(payload: bytes) -> bytes | None:
    body = payload.replace(b"\n", b" ").replace(b"\r", b" ")
    return body if body.strip() else None


@settings(max_examples=400)
@given(PAYLOADS)
def test_inputs_take_anything_and_count_it(live: Live, payload: bytes) -> None:
    live.udp.sendto(payload, live.addr["udp"])
    live.sent["udp"] += 1
    live.udp.sendto(b"/servoflow/" + payload[:60], live.addr["osc"])
    live.sent["osc"] += 1
    line = _line(payload)
    if line is not None:
        for name, sock in (("tcp", live.tcp), ("unix", live.unix)):
            sock.sendall(line + b"\n")
            live.sent[name] += 1
            reply = json.loads(read_lines(sock, 1)[0])
            assert set(reply) >= {"ok"} and (reply["ok"] or reply.get("error"))


CMDS = st.sampled_from(["status", "get", "tune", "trace", "step", "reboot",
                        "reload", "commands", "nope", ""])
REQUESTS = st.one_of(
    st.fixed_dictionaries({"cmd": CMDS}, optional={
        "joint": NAMES | VALUES, "name": NAMES | VALUES, "f": VALUES, "zeta": VALUES, "r": VALUES,
        "since": VALUES, "max": VALUES, "delta": VALUES, "hold": st.floats(0.0, 0.05),
    }).map(lambda d: json.dumps(d).encode()),
    st.binary(min_size=1, max_size=100).map(lambda b: b.replace(b"\n", b" ")),
    st.lists(VALUES, max_size=3).map(lambda v: json.dumps(v).encode()),
)


@settings(max_examples=300)
@given(REQUESTS)
def test_control_socket_answers_every_line(live: Live, request: bytes) -> None:
    if not request.strip():
        return
    live.ctl.sendall(request + b"\n")
    live.ctl_lines += 1
    reply = json.loads(read_lines(live.ctl, 1)[0])
    assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool)
    if not reply["ok"]:
        assert isinstance(reply.get("error"), str) and reply["error"]


# Under the control socket's 64 KiB request cap, far past the nesting limit.
DEEP_REQUESTS = [
    b"[" * 60000,
    b'{"cmd": "status", "x": ' + b'{"a": ' * 10000,
    b'{"cmd": "status", "x": ' + b"[" * 30000 + b"]" * 30000 + b"}",
    b'{"cmd": "set", "joint": "shoulder", "f": ' + b"[{" * 20000,
]


def ask(live: Live, line: bytes) -> dict:
    live.ctl.sendall(line + b"\n")
    live.ctl_lines += 1
    reply = json.loads(read_lines(live.ctl, 1)[0])
    assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool)
    return reply


def test_control_socket_refuses_the_input_corpus_and_deep_nesting(live: Live) -> None:
    corpus = [data for _, data, _ in JSON_CORPUS if b"\n" not in data and data.strip(b" \t")]
    for line in corpus + DEEP_REQUESTS:
        reply = ask(live, line)
        assert reply["ok"] is False and isinstance(reply["error"], str) and reply["error"], line[:60]
    for line in DEEP_REQUESTS:
        assert "nested too deeply" in ask(live, line)["error"]
    assert ask(live, b'{"cmd": "status"}')["ok"] is True
    assert live.daemon.control._thread is not None and live.daemon.control._thread.is_alive()


def test_control_client_that_never_reads_is_dropped(live: Live) -> None:
    control = live.daemon.control
    dropped, served = getattr(control, "clients_dropped", 0), control.requests
    n = 3000                                          # about 12 MB of status replies
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as hog:
        hog.settimeout(10.0)
        hog.connect(live.ctl_path)
        hog.sendall(b'{"cmd": "status"}\n' * n)      # 54 kB: the kernel takes it all
        deadline = time.monotonic() + 30.0
        while getattr(control, "clients_dropped", 0) == dropped and control.requests - served < n:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert getattr(control, "clients_dropped", 0) == dropped + 1
    # dropped after a bounded share of its requests, and the others are still served
    assert control.requests - served < n / 4
    assert ask(live, b'{"cmd": "status"}')["status"]["state"] == "running"


def test_after_fuzzing_everything_is_accounted_for_and_running(live: Live) -> None:
    def unaccounted() -> dict[str, int]:
        stats = live.stats()
        return {name: sent - stats[name]["accepted"] - stats[name]["rejected"]
                for name, sent in live.sent.items()}

    # the datagram backlog drains (however long a busy machine takes); then all is counted
    deadline = time.monotonic() + 10.0
    while any(unaccounted().values()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not any(unaccounted().values()), (unaccounted(), live.stats())
    stats = live.stats()
    assert sum(stats[n]["rejected"] for n in live.sent) > 0
    assert not live.errors and live.thread.is_alive() and live.daemon.state == "running"
    loop = live.daemon.loop
    assert loop is not None
    # Still ticking, and it kept its rate as far as the daemon decides it: the loop thread's
    # own work took a period or more in hardly any tick of the whole fuzzing (CPU time, which
    # a busy host does not stretch; ticks or overruns per wall second, which it does, are
    # bench/ business). A few such ticks are the collections of the fuzzers' own garbage,
    # which the daemon's GC policy runs on the loop thread (8 ms once, a few 2-3 ms ones in
    # some 300 ticks: the thread-served run is short).
    probe = live.probe
    now = probe.mark()
    deadline = time.monotonic() + 10.0
    while probe.ticks < now + 25 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert probe.ticks >= now + 25, "the loop stopped ticking"
    cpu = probe.cpu_per_tick()
    slow = int(np.count_nonzero(cpu > 1.0 / 250.0))
    assert len(cpu) > 100 and slow <= 0.05 * len(cpu) + 5, \
        f"{slow} of {len(cpu)} ticks took a period of CPU or more (costliest: {np.sort(cpu)[-10:] * 1e3} ms)"
    assert live.daemon.control.requests >= live.ctl_lines
    # the limits held through all of it
    goals = [v for w in live.daemon.buses["a"].sync_writes() for v in w.values.values()]
    units = loop.units_of("shoulder")
    assert min(goals) >= units.to_ticks(-90.0) and max(goals) <= units.to_ticks(90.0)
