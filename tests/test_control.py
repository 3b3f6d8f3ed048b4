"""The control socket: JSON lines over a Unix stream socket."""
from __future__ import annotations

import json
import os
import socket
import stat
import time
from pathlib import Path

import pytest

from servoflow.daemon.service.control_socket import (
    MAX_CLIENTS,
    MAX_REQUEST_BYTES,
    ControlError,
    ControlServer,
    DaemonNotRunning,
    SocketInUse,
    request,
)


@pytest.fixture()
def server(tmp_path: Path):
    srv = ControlServer(tmp_path / "run" / "control.sock")
    srv.register("status", lambda req: {"status": {"state": "running", "n": 3}})

    def fail(req):
        raise ControlError("joint: unknown joint 'nope'")

    def crash(req):
        raise RuntimeError("boom")

    srv.register("fail", fail)
    srv.register("crash", crash)
    srv.start()
    yield srv
    srv.stop()


def _lines(sock: socket.socket, n: int) -> list[dict]:
    buf = b""
    while buf.count(b"\n") < n:
        chunk = sock.recv(65536)
        assert chunk, "server closed early"
        buf += chunk
    return [json.loads(line) for line in buf.splitlines()[:n]]


def test_status_round_trip_and_mode(server: ControlServer) -> None:
    reply = request(server.path, {"cmd": "status"})
    assert reply == {"ok": True, "status": {"state": "running", "n": 3}}
    mode = stat.S_IMODE(os.stat(server.path).st_mode)
    assert mode == 0o660
    assert request(server.path, {"cmd": "commands"})["commands"] == ["commands", "crash", "fail", "status"]


def test_errors_are_replies_not_crashes(server: ControlServer) -> None:
    assert request(server.path, {"cmd": "fail"}) == {"ok": False, "error": "joint: unknown joint 'nope'"}
    crashed = request(server.path, {"cmd": "crash"})
    assert crashed["ok"] is False and "internal error: boom" in crashed["error"]
    unknown = request(server.path, {"cmd": "reboot-the-world"})
    assert unknown["ok"] is False and "unknown command" in unknown["error"] and "status" in unknown["error"]
    assert request(server.path, {"nocmd": 1})["ok"] is False
    # the server still serves after all that
    assert request(server.path, {"cmd": "status"})["ok"] is True
    assert server.errors == 4


def test_pipelined_partial_and_bad_lines(server: ControlServer) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(2.0)
        sock.connect(str(server.path))
        sock.sendall(b'{"cmd": "sta')            # a line split over two sends
        sock.sendall(b'tus"}\n[1, 2]\nnot json\n\n{"cmd": "status"}\n')
        replies = _lines(sock, 4)
    assert replies[0]["ok"] is True
    assert replies[1] == {"ok": False, "error": 'request must be a JSON object with a "cmd" key'}
    assert replies[2]["ok"] is False and "not valid JSON" in replies[2]["error"]
    assert replies[3]["ok"] is True


def test_oversized_request_rejected_and_connection_survives(server: ControlServer) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(2.0)
        sock.connect(str(server.path))
        sock.sendall(b"x" * (MAX_REQUEST_BYTES + 10))
        first = _lines(sock, 1)[0]
        assert first["ok"] is False and "longer than" in first["error"]
        sock.sendall(b'\n{"cmd": "status"}\n')
        assert _lines(sock, 1)[0]["ok"] is True


def _connect(server: ControlServer, timeout: float = 5.0) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    sock.connect(str(server.path))
    return sock


def _wait_for(pred, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


@pytest.mark.parametrize("line", [
    b"[" * 50000,                                        # arrays, under the request cap
    b'{"cmd": "status", "x": ' + b'{"a": ' * 10000,     # objects inside a real request
    b'{"cmd": "status", "x": "' + b"[" * 60 + b'", "y": ' + b"[" * 33 + b"]" * 33 + b"}",
], ids=["arrays", "objects", "after-a-string"])
def test_deeply_nested_request_is_an_error_reply_and_the_server_lives(
        server: ControlServer, line: bytes) -> None:
    with _connect(server) as sock:
        sock.sendall(line + b'\n{"cmd": "status"}\n')
        deep, status = _lines(sock, 2)
    assert deep["ok"] is False and "nested too deeply" in deep["error"]
    assert status["ok"] is True
    assert server._thread is not None and server._thread.is_alive()
    assert request(server.path, {"cmd": "status"})["ok"] is True


def test_a_reply_that_is_not_json_becomes_an_error_reply(server: ControlServer) -> None:
    server.register("nan", lambda req: {"value": float("nan")})
    server.register("odd", lambda req: {"value": object()})
    with _connect(server) as sock:
        sock.sendall(b'{"cmd": "nan"}\n{"cmd": "odd"}\n{"cmd": "status"}\n')
        nan, odd, status = _lines(sock, 3)
    assert nan["ok"] is False and nan["error"].startswith("nan: internal error")
    assert odd["ok"] is False and odd["error"].startswith("odd: internal error")
    assert status["ok"] is True


def test_a_failure_outside_any_handler_drops_only_that_client(
        server: ControlServer, monkeypatch: pytest.MonkeyPatch) -> None:
    """The last guard: whatever goes wrong serving one client, the thread keeps serving."""
    original = server.handle_line

    def broken(line: bytes) -> bytes:
        if b"poison" in line:
            raise RecursionError("stand-in for any failure in the serving code")
        return original(line)

    monkeypatch.setattr(server, "handle_line", broken)
    with _connect(server) as sock:
        sock.sendall(b'{"cmd": "poison"}\n')
        assert sock.recv(100) == b""                        # dropped, no reply possible
    assert server.clients_dropped == 1
    assert request(server.path, {"cmd": "status"})["ok"] is True


def test_a_client_not_reading_its_replies_is_dropped(tmp_path: Path) -> None:
    srv = ControlServer(tmp_path / "c.sock", max_unread_bytes=32 * 1024)
    srv.register("big", lambda req: {"data": "x" * 1000})
    srv.register("huge", lambda req: {"data": "y" * 200_000})
    with srv:
        with _connect(srv) as alone:  # one reply larger than the cap still goes out whole
            alone.sendall(b'{"cmd": "huge"}\n')
            assert len(_lines(alone, 1)[0]["data"]) == 200_000
        n = 3000
        with _connect(srv) as hog:
            hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            hog.sendall(b'{"cmd": "big"}\n' * n)             # 45 kB: fits the kernel buffers
            _wait_for(lambda: srv.clients_dropped or srv.requests >= n + 1)
            assert srv.clients_dropped == 1
        # it cost at most the cap plus what the kernel buffers took, not all n replies
        assert srv.requests < n / 2
        assert request(srv.path, {"cmd": "big"})["ok"] is True


def test_silent_clients_cannot_hold_every_slot(tmp_path: Path) -> None:
    """MAX_CLIENTS connections that never send: past idle_timeout (on the server's clock)
    they are dropped and `status` is served again; a client still talking is kept."""
    now = [1000.0]
    srv = ControlServer(tmp_path / "c.sock", idle_timeout=30.0, clock=lambda: now[0])
    srv.register("status", lambda req: {"status": {}})
    with srv:
        silent = [_connect(srv) for _ in range(MAX_CLIENTS - 1)]
        talker = _connect(srv)
        _wait_for(lambda: len(srv._sel.get_map()) - 2 == MAX_CLIENTS)
        with _connect(srv) as late:
            assert _lines(late, 1)[0] == {"ok": False, "error": "too many control clients"}
        now[0] += 20.0
        talker.sendall(b'{"cmd": "status"}\n')
        assert _lines(talker, 1)[0]["ok"] is True
        now[0] += 20.0                      # the silent ones: 40 s; the talker: 20 s
        _wait_for(lambda: srv.clients_dropped == MAX_CLIENTS - 1)
        for sock in silent:
            assert sock.recv(64) == b""     # closed by the server
            sock.close()
        assert request(srv.path, {"cmd": "status"})["ok"] is True
        talker.sendall(b'{"cmd": "status"}\n')
        assert _lines(talker, 1)[0]["ok"] is True
        talker.close()


def test_one_client_pipelining_cannot_hold_up_another(tmp_path: Path) -> None:
    srv = ControlServer(tmp_path / "c.sock")
    srv.register("slow", lambda req: time.sleep(0.002) or {})
    with srv, _connect(srv) as busy:
        n = 500                                   # a second of requests in one write
        busy.sendall(b'{"cmd": "slow"}\n' * n)
        _wait_for(lambda: srv.requests > 0)
        assert request(srv.path, {"cmd": "commands"})["ok"] is True
        # answered in its turn, long before the pipelined client's queue was worked off
        assert srv.requests < n / 2
        assert len(_lines(busy, n)) == n          # and that client still got every reply


def test_stop_leaves_a_successors_socket(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"
    first = ControlServer(path)
    first.start()
    try:
        path.unlink()                      # first's file removed (an admin, a cleanup job)
        second = ControlServer(path)
        second.start()
        try:
            first.stop()                   # must not take second's file with it
            assert path.exists()
            assert request(path, {"cmd": "commands"})["ok"] is True
        finally:
            second.stop()
        assert not path.exists()           # second removes the file it created
    finally:
        first.stop()


def test_stale_socket_replaced_live_one_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()                      # a crashed daemon's leftover file
    first = ControlServer(path)
    first.start()
    try:
        second = ControlServer(path)
        with pytest.raises(SocketInUse, match="another servoflow daemon"):
            second.start()
        assert request(path, {"cmd": "commands"})["ok"] is True
    finally:
        first.stop()
    assert not path.exists()


def test_refuses_to_replace_a_regular_file(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"
    path.write_text("important")
    with pytest.raises(FileExistsError, match="not a socket"):
        ControlServer(path).start()
    assert path.read_text() == "important"


def test_client_says_daemon_not_running(tmp_path: Path) -> None:
    with pytest.raises(DaemonNotRunning, match="no servoflow daemon is listening"):
        request(tmp_path / "nothing.sock", {"cmd": "status"})


# -- the daemon's commands over the socket ------------------------------------------------------

def test_daemon_status_and_set_over_the_socket(tmp_path: Path) -> None:
    import threading
    import time

    from servoflow.config.schema import BusConfig, DaemonConfig, InputConfig, JointConfig, RobotConfig
    from servoflow.daemon.service.runtime import Daemon
    from servoflow.daemon.cli.status_cmd import render_status
    from servoflow.drivers.sim.mock import MockBus

    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=200.0, control_socket=str(tmp_path / "ctl.sock")),
        buses=(BusConfig(name="arm", protocol="dynamixel2", port="mock", baudrate=1_000_000),),
        joints=(JointConfig(name="elbow", bus="arm", id=1, model="XL430-W250", min=-90.0, max=90.0,
                            f=2.0, zeta=0.7, r=0.0),),
        inputs=(InputConfig(type="unix", bind=str(tmp_path / "in.sock"), name="unix"),),
    )
    bus = MockBus({1: "XL430-W250"}, "dynamixel2")
    daemon = Daemon(cfg, buses={"arm": bus})
    thread = threading.Thread(target=daemon.run, kwargs={"seconds": 20.0}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while daemon.state != "running" and time.monotonic() < deadline:
            time.sleep(0.01)
        sock_path = cfg.daemon.control_socket
        # a target over the unix input, answered by the input with {"ok": true}
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as client:
            client.settimeout(2.0)
            client.connect(str(tmp_path / "in.sock"))
            client.sendall(b'{"targets": {"elbow": 30.0}}\n{"targets": {"knee": 1}}\n')
            replies = _lines(client, 2)
        assert replies[0] == {"ok": True}
        assert replies[1]["ok"] is False and "knee" in replies[1]["error"]
        # the loop takes the target at its next tick (waited for, not slept for: a busy
        # machine may take longer)
        deadline = time.monotonic() + 5.0
        while True:
            status = request(sock_path, {"cmd": "status"})["status"]
            if (status["joints"][0]["target"] == 30.0 and status["loop"]["ticks"] > 10) \
                    or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert status["state"] == "running"
        assert status["joints"][0]["target"] == 30.0
        assert status["loop"]["ticks"] > 10
        assert status["inputs"][0]["accepted"] == 1 and status["inputs"][0]["rejected"] == 1
        assert "elbow" in render_status(status)
        reply = request(sock_path, {"cmd": "tune", "joint": "elbow", "f": 4.0, "zeta": 0.3})
        assert reply["ok"] is True and reply["new"] == {"f": 4.0, "zeta": 0.3, "r": 0.0}
        assert request(sock_path, {"cmd": "get", "joint": "elbow"})["params"]["f"] == 4.0
        bad = request(sock_path, {"cmd": "tune", "joint": "elbow", "f": -2.0})
        assert bad["ok"] is False and "elbow" in bad["error"] and "f" in bad["error"]
        assert "unknown joint" in request(sock_path, {"cmd": "tune", "joint": "knee", "f": 1.0})["error"]
        assert "not a tuning value" in request(sock_path, {"cmd": "tune", "joint": "elbow", "min": 0})["error"]
        assert request(sock_path, {"cmd": "tune", "joint": "elbow", "r": True})["ok"] is False
        # one command for each job: the duplicates `params` and `set` are gone
        known = request(sock_path, {"cmd": "commands"})["commands"]
        assert "tune" in known and "get" in known and not {"params", "set"} & set(known)
    finally:
        daemon.request_stop("test over")
        thread.join(5.0)
    assert not thread.is_alive()
    assert daemon.state == "stopped"
    assert not Path(cfg.daemon.control_socket).exists()


def test_daemon_start_failure_cleans_up(tmp_path: Path) -> None:
    from servoflow.config.schema import BusConfig, DaemonConfig, InputConfig, JointConfig, RobotConfig
    from servoflow.daemon.service.runtime import Daemon
    from servoflow.drivers.errors import PortError

    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=100.0, control_socket=str(tmp_path / "ctl.sock")),
        buses=(BusConfig(name="arm", protocol="dynamixel2", port=str(tmp_path / "no-such-tty"),
                         baudrate=1_000_000),),
        joints=(JointConfig(name="elbow", bus="arm", id=1, model="XL430-W250", min=-90.0, max=90.0,
                            f=2.0, zeta=0.7, r=0.0),),
        inputs=(InputConfig(type="unix", bind=str(tmp_path / "in.sock"), name="unix"),),
    )
    daemon = Daemon(cfg)
    with pytest.raises(PortError, match="no-such-tty"):
        daemon.run(seconds=1.0)
    assert daemon.state == "stopped"
    # nothing left behind: the socket files are gone, so a fixed config starts cleanly
    assert not (tmp_path / "ctl.sock").exists() and not (tmp_path / "in.sock").exists()


def test_cli_run_and_status_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from servoflow.daemon.cli.main import main

    bad = tmp_path / "robot.toml"
    bad.write_text("[daemon]\nrate_hz = -5\n")
    assert main(["run", "--config", str(bad)]) == 2
    assert "robot.toml" in capsys.readouterr().err
    assert main(["status", "--socket", str(tmp_path / "none.sock")]) == 3
    assert "no daemon answering on" in capsys.readouterr().err


def test_render_status_shows_states_faults_and_a_daemon_starting() -> None:
    from servoflow.daemon.cli.status_cmd import render_status

    status = {
        "state": "running", "pid": 1, "uptime_s": 3.0, "units": "deg",
        "loop": {"rate_hz": 500, "achieved_hz": 499.8, "ticks": 1500, "overruns": 2, "stale": False,
                 "lateness_recent_ms": {"p50": 0.02, "p99": 0.2, "max": 0.9}},
        "joints": [
            {"name": "elbow", "bus": "arm", "id": 2, "target": 10.0, "commanded": 9.5, "present": 9.0,
             "error": 0.5, "temperature": 41.0, "voltage": 11.9, "faults": ["overload"],
             "state": "faulted", "active": False, "min": -90.0, "max": 90.0},
            {"name": "wrist", "bus": "arm", "id": 3, "target": None, "commanded": 0.0, "present": None,
             "error": None, "temperature": None, "voltage": None, "faults": [], "state": "ok",
             "active": True, "min": -90.0, "max": 90.0},
        ],
        "buses": [{"name": "arm", "up": False, "writes": 10, "write_errors": 1, "reads": 2, "read_errors": 3,
                   "write_ms": {"p99": 0.3}, "latency_ms": {"p99": 2.5}, "last_error": "port gone"}],
        "inputs": [{"name": "udp", "address": "127.0.0.1:9120", "accepted": 5, "rejected": 2,
                    "rate_limited": 0, "clamped": 1}],
    }
    text = render_status(status)
    elbow = next(line for line in text.splitlines() if line.startswith("elbow"))
    assert "faulted, overload" in elbow and "9.5" in elbow and "11.9" in elbow
    wrist = next(line for line in text.splitlines() if line.startswith("wrist"))
    assert wrist.split()[2] == "-" and wrist.endswith("ok")
    assert "DOWN" in text and "port gone" in text and "499.8 / 500 Hz" in text
    bars = render_status(status, bars=True, width=60)
    assert all(len(line) <= 60 for line in bars.splitlines())
    assert render_status({"state": "starting", "pid": 7}).startswith("servoflow starting  pid 7")
    reloaded = render_status({**status, "reload": {
        "restart_needed": ["bus 'arm'.port: '/dev/ttyUSB0' -> '/dev/ttyUSB1'"],
        "last": {"ok": False, "error": "robot.toml: joint[0] 'elbow'.f: must be > 0"}}})
    assert "restart needed for: bus 'arm'.port" in reloaded
    assert "last reload refused, old config still running: robot.toml: joint[0]" in reloaded
