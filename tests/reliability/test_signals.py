"""`servoflow run` as a real process on the emulator: SIGTERM stops within 2 s following the
stop policy, SIGHUP reloads (a valid file applies live, an invalid one leaves the running config),
and systemd hears READY, WATCHDOG, RELOADING/READY and STOPPING over NOTIFY_SOCKET."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.service.control_socket import DaemonNotRunning, request
from servoflow.drivers.sim.emulator import EmulatedRobot

SERVOFLOW = str(Path(sys.executable).with_name("servoflow"))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot_text(tmp: Path, on_stop: str, f: float = 2.0, max_deg: float = 90.0, port: int = 0,
               worker: str = "thread") -> str:
    return f"""
[[input]]
type = "udp"
bind = "127.0.0.1:{port}"

[daemon]
rate_hz = 200
control_socket = "{tmp}/ctl.sock"

[safety]
on_stop = "{on_stop}"
park_timeout = 1.2

[[bus]]
name = "arm"
protocol = "dynamixel2"
port = "{tmp}/arm"
baudrate = 1000000
worker = "{worker}"

[[joint]]
name = "shoulder"
bus = "arm"
id = 1
model = "XL430-W250"
min = -90.0
max = {max_deg}
f = {f}
zeta = 1.0
r = 0.0
park = 0.0

[[joint]]
name = "elbow"
bus = "arm"
id = 2
model = "XL430-W250"
min = -90.0
max = 90.0
f = 3.0
zeta = 1.0
r = 0.0
park = 10.0
"""


class Proc:
    def __init__(self, tmp: Path, on_stop: str, env: dict[str, str] | None = None, f: float = 2.0,
                 worker: str = "thread") -> None:
        self.tmp = tmp
        self.path = tmp / "robot.toml"
        self.port = free_port()
        self.path.write_text(robot_text(tmp, on_stop, f=f, port=self.port, worker=worker))
        self.config = load_config(self.path)
        self.emulator = EmulatedRobot(self.config).start()
        # start away from the park pose: the servos were left at 40 and -30 degrees
        for sid, ticks in ((1, 2048 + 455), (2, 2048 - 341)):
            self.emulator.buses["arm"].servo(sid).move_by_hand(ticks)
        self.log = open(tmp / "daemon.log", "w")
        self.proc = subprocess.Popen([SERVOFLOW, "-v", "run", "--config", str(self.path)],
                                     stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **(env or {})})
        self.sock = str(tmp / "ctl.sock")
        deadline = time.monotonic() + 20.0
        while True:
            assert self.proc.poll() is None, self.output()
            try:
                if request(self.sock, {"cmd": "status"})["status"]["state"] == "running":
                    break
            except (DaemonNotRunning, OSError, KeyError):
                pass
            assert time.monotonic() < deadline, self.output()
            time.sleep(0.05)

    def output(self) -> str:
        self.log.flush()
        return (self.tmp / "daemon.log").read_text()

    def servo(self, sid: int):
        return self.emulator.buses["arm"].servo(sid)

    def status(self) -> dict:
        return request(self.sock, {"cmd": "status"})["status"]

    def stop(self, stream: dict[str, float] | None = None) -> float:
        """SIGTERM; with ``stream``, keep sending those targets at 50 Hz throughout."""
        stop = threading.Event()
        sender = None
        if stream is not None:
            def send() -> None:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                    while not stop.is_set():
                        tx.sendto(json.dumps({"targets": stream}).encode(), ("127.0.0.1", self.port))
                        stop.wait(0.02)

            sender = threading.Thread(target=send, daemon=True)
            sender.start()
            time.sleep(0.5)
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10.0)
        took = time.monotonic() - t0
        stop.set()
        if sender is not None:
            sender.join(1.0)
        return took

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)
        self.log.close()
        self.emulator.stop()


@pytest.fixture
def proc_factory(tmp_path: Path) -> Iterator:
    made: list[Proc] = []

    def make(on_stop: str, env: dict[str, str] | None = None, f: float = 2.0, worker: str = "thread") -> Proc:
        p = Proc(tmp_path, on_stop, env, f, worker)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def angle(ticks: float) -> float:
    return (ticks - 2048) * 360.0 / 4096


@pytest.mark.parametrize("worker", ["thread", "process"])
@pytest.mark.parametrize("policy", ["hold", "release", "park"])
def test_sigterm_stops_within_2s_following_the_policy(proc_factory, policy: str, worker: str) -> None:
    p = proc_factory(policy, worker=worker)
    time.sleep(0.3)
    assert p.servo(1).registers["torque_enable"] == 1
    # a stream keeps asking for 40 / -30 degrees while the daemon stops
    took = p.stop(stream={"shoulder": 40.0, "elbow": -30.0})
    print(f"\n{policy}, {worker} workers: stopped in {took:.2f} s")
    assert p.proc.returncode == 0, p.output()
    assert took < 2.0, f"took {took:.2f} s\n{p.output()}"
    torque = [p.servo(s).registers["torque_enable"] for s in (1, 2)]
    if policy == "hold":
        assert torque == [1, 1]
        assert abs(angle(p.servo(1).registers["goal_position"]) - 40.0) < 1.0   # where it was
    else:
        assert torque == [0, 0]
    if policy == "park":
        goals = [angle(p.servo(s).registers["goal_position"]) for s in (1, 2)]
        assert abs(goals[0] - 0.0) < 1.0 and abs(goals[1] - 10.0) < 1.0, (goals, p.output())
        assert "parked" in p.output()


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_a_second_sigterm_cuts_the_park_short_and_releases(proc_factory, worker: str) -> None:
    # f = 0.2 Hz: the shoulder needs far longer than park_timeout (1.2 s) to reach 0 degrees,
    # so only the second signal can end the stop early
    p = proc_factory("park", f=0.2, worker=worker)
    time.sleep(0.3)
    t0 = time.monotonic()
    p.proc.send_signal(signal.SIGTERM)
    # the kernel merges a second SIGTERM sent before the first is delivered: wait for the
    # first to be handled (the merged case is test_stop_signals_are_counted_not_merged)
    deadline = time.monotonic() + 5.0
    while "SIGTERM: stopping" not in p.output():
        assert time.monotonic() < deadline, p.output()
        time.sleep(0.01)
    time.sleep(0.1)
    p.proc.send_signal(signal.SIGTERM)
    p.proc.wait(10.0)
    took = time.monotonic() - t0
    out = p.output()
    assert p.proc.returncode == 0, out
    assert "park: interrupted" in out and "not there after" not in out, out
    assert took < 1.0, f"took {took:.2f} s (the park alone would take 1.2 s)\n{out}"
    assert [p.servo(s).registers["torque_enable"] for s in (1, 2)] == [0, 0]
    assert out.count("SIGTERM: stopping") == 1


def test_stop_signals_are_counted_not_merged(tmp_path: Path) -> None:
    """Two stop signals handled in one pass (they came between two ticks) still count as two;
    a SIGHUP during the park does not cut it short; a stop for another reason (a timed run)
    is cut short by the first signal."""
    from servoflow.daemon.service.runtime import Daemon
    from servoflow.drivers.sim.mock import MockBus

    from service_rig import config, joint

    def daemon() -> Daemon:
        return Daemon(config((joint("shoulder", 1),)), buses={"a": MockBus({1: "XL430-W250"})},
                      control_socket=tmp_path / "ctl.sock")

    d = daemon()
    d._on_signal(signal.SIGTERM, None)
    d._handle_signals()
    assert d._stop_reason == "SIGTERM" and not d.stop_signalled_again()
    d._on_signal(signal.SIGHUP, None)                 # pending, not handled: the park runs ticks
    assert not d.stop_signalled_again()
    d._on_signal(signal.SIGINT, None)
    assert d.stop_signalled_again()
    d = daemon()
    d._on_signal(signal.SIGINT, None)
    d._on_signal(signal.SIGTERM, None)
    d._handle_signals()
    assert d._stop_reason == "SIGINT" and d.stop_signalled_again()
    d = daemon()
    d.request_stop("ran for 60 s")
    assert not d.stop_signalled_again()
    d._on_signal(signal.SIGTERM, None)
    assert d.stop_signalled_again()


def test_sighup_valid_then_invalid_file_and_sd_notify(proc_factory, tmp_path: Path) -> None:
    notify_path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(notify_path)
    rx.settimeout(0.2)
    p = proc_factory("hold", {"NOTIFY_SOCKET": notify_path, "WATCHDOG_USEC": "400000"})
    messages: list[dict[str, str]] = []

    def collect(until: float) -> None:
        while time.monotonic() < until:
            try:
                data = rx.recv(4096).decode()
            except TimeoutError:
                continue
            messages.append(dict(line.split("=", 1) for line in data.split("\n") if "=" in line))

    collect(time.monotonic() + 0.8)
    assert any(m.get("READY") == "1" for m in messages), messages
    assert sum(1 for m in messages if m.get("WATCHDOG") == "1") >= 2   # every 0.2 s
    # a valid edit: retune the shoulder and narrow its limit
    p.path.write_text(robot_text(tmp_path, "hold", f=4.0, max_deg=80.0, port=p.port))
    p.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 5.0
    while (p.status().get("reload") or {}).get("reloads", 0) < 1:
        assert time.monotonic() < deadline, p.output()
        time.sleep(0.05)
    st = p.status()
    assert st["reload"]["last"]["ok"] is True, st["reload"]
    shoulder = next(j for j in st["joints"] if j["name"] == "shoulder")
    assert shoulder["f"] == 4.0 and shoulder["max"] == 80.0
    collect(time.monotonic() + 0.5)
    reloading = [m for m in messages if m.get("RELOADING") == "1"]
    assert reloading and int(reloading[0]["MONOTONIC_USEC"]) > 0
    i = messages.index(reloading[0])
    assert any(m.get("READY") == "1" for m in messages[i + 1:])
    # an invalid edit: refused, the running config stays, the log says why
    p.path.write_text(robot_text(tmp_path, "hold", f=-1.0, port=p.port))
    p.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 5.0
    while p.status()["reload"]["reloads"] < 2:
        assert time.monotonic() < deadline, p.output()
        time.sleep(0.05)
    st = p.status()
    assert st["reload"]["last"]["ok"] is False and "f" in st["reload"]["last"]["error"]
    assert st["state"] == "running"
    shoulder = next(j for j in st["joints"] if j["name"] == "shoulder")
    assert shoulder["f"] == 4.0
    assert "reload refused" in p.output()
    took = p.stop()
    assert took < 2.0
    collect(time.monotonic() + 0.3)
    assert any(m.get("STOPPING") == "1" for m in messages)
    rx.close()
