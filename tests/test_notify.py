"""sd_notify over NOTIFY_SOCKET (path and abstract), and the loop's watchdog logic."""
from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from servoflow.daemon.service.notify import LoopHealth, Notifier, Watchdog, monotonic_usec


def receiver(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(1.0)
    return sock


def fields(sock: socket.socket) -> dict[str, str]:
    data = sock.recv(4096).decode()
    return dict(line.split("=", 1) for line in data.split("\n"))


def test_unset_notify_socket_is_a_no_op() -> None:
    n = Notifier.from_environ({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.stopping() is False
    assert n.watchdog_interval is None


def test_path_socket_ready_status_stopping(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    rx = receiver(path)
    n = Notifier.from_environ({"NOTIFY_SOCKET": path})
    assert n.ready("up: 6 joints")
    assert fields(rx) == {"READY": "1", "STATUS": "up: 6 joints"}
    assert n.status("line one\nline two")       # a value never spans lines
    assert fields(rx) == {"STATUS": "line one line two"}
    assert n.stopping()
    assert fields(rx) == {"STOPPING": "1"}
    assert n.sent == 3
    n.close()
    rx.close()


def test_abstract_socket_and_reloading_timestamp() -> None:
    name = f"servoflow-test-{os.getpid()}-{time.monotonic_ns()}"
    rx = receiver(b"\0" + name.encode())
    n = Notifier.from_environ({"NOTIFY_SOCKET": "@" + name})
    before = monotonic_usec()
    assert n.reloading()
    got = fields(rx)
    assert got["RELOADING"] == "1"
    stamp = int(got["MONOTONIC_USEC"])
    assert before <= stamp <= monotonic_usec()
    assert abs(stamp / 1e6 - time.monotonic()) < 1.0   # the clock systemd compares with
    n.close()
    rx.close()


def test_watchdog_usec_and_pid() -> None:
    env = {"NOTIFY_SOCKET": "/nonexistent/notify", "WATCHDOG_USEC": "4000000"}
    assert Notifier.from_environ(env).watchdog_interval == 4.0
    assert Notifier.from_environ({**env, "WATCHDOG_PID": "1"}, pid=1234).watchdog_interval is None
    assert Notifier.from_environ({**env, "WATCHDOG_PID": "1234"}, pid=1234).watchdog_interval == 4.0
    assert Notifier.from_environ({**env, "WATCHDOG_USEC": "junk"}).watchdog_interval is None
    assert Notifier.from_environ({**env, "WATCHDOG_USEC": "0"}).watchdog_interval is None


def test_send_never_blocks_and_counts_drops(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    rx = receiver(path)        # never read: its buffer fills up
    n = Notifier(path)
    t0 = time.monotonic()
    for _ in range(5000):
        n.watchdog()
    assert time.monotonic() - t0 < 2.0
    assert n.dropped > 0 and n.sent + n.dropped == 5000
    rx.close()
    # a receiver that went away: still no exception
    os.unlink(path)
    assert n.watchdog() is False
    n.close()


def test_relative_socket_name_is_refused() -> None:
    assert not Notifier("relative/path").enabled


class FakeNotifier(Notifier):
    def __init__(self, interval: float | None = None) -> None:
        super().__init__(None)
        self.watchdog_interval = interval
        self.messages: list[str] = []

    @property
    def enabled(self) -> bool:
        return True

    def send(self, **fields: object) -> bool:
        self.messages.extend(fields)
        return True


def test_watchdog_pets_at_half_interval_only_while_healthy() -> None:
    n = FakeNotifier(interval=1.0)
    problem: list[str | None] = [None]
    wd = Watchdog(n, lambda now: problem[0], status_line=lambda: "ok", status_every=100.0)
    t = 0.0
    while t < 3.0:           # 500 Hz of ticks for 3 s
        wd.on_tick(t)
        t += 0.002
    assert n.messages.count("WATCHDOG") == 6      # every 0.5 s
    assert wd.stats.misses == 0 and wd.stats.withheld == 0
    problem[0] = "bus arm: worker stuck"
    while t < 5.0:
        wd.on_tick(t)
        t += 0.002
    assert n.messages.count("WATCHDOG") == 6
    assert wd.stats.withheld == 4
    problem[0] = None
    wd.on_tick(t + 0.5)
    assert n.messages.count("WATCHDOG") == 7
    assert wd.stats.misses == 1 and wd.stats.longest_gap > 2.0   # systemd would have killed us
    assert n.messages.count("STATUS") == 1


def test_watchdog_counts_a_stalled_loop_as_a_miss() -> None:
    wd = Watchdog(FakeNotifier(), lambda now: None, interval=2.0)
    for t in (0.0, 1.0, 2.0, 5.5, 6.5):     # the loop did not tick between 2.0 and 5.5
        wd.on_tick(t)
    assert wd.stats.misses == 1 and wd.stats.pets == 5


class _Sched:
    def __init__(self) -> None:
        self.overruns = 0


class _Counters:
    writes = write_errors = reads = read_errors = error_checks = port_gone = 0


class _Worker:
    def __init__(self) -> None:
        self.alive = True
        self.counters = _Counters()


class _Loop:
    def __init__(self) -> None:
        self.scheduler = _Sched()
        self.ticks = 0
        self.threaded = True
        self.workers = {"arm": _Worker()}


def test_loop_health_predicate() -> None:
    loop = _Loop()
    health = LoopHealth(loop, max_overrun_fraction=0.05, stall=1.0)
    loop.scheduler.overruns = 100                   # before the first call: start-up, ignored
    assert health(0.0) is None
    counters = loop.workers["arm"].counters
    loop.ticks = 250
    loop.scheduler.overruns = 102
    counters.writes = 10
    assert health(0.5) is None                      # 2 of 252 deadlines: fine
    loop.ticks += 100
    loop.scheduler.overruns += 150
    assert "deadlines missed" in (health(1.0) or "")
    loop.ticks += 250
    counters.writes += 1
    assert health(1.5) is None
    assert health(2.0) is None                      # no transaction for 0.5 s: fine
    counters.port_gone += 1                         # a failed retry is progress too
    assert health(2.4) is None
    assert "stuck" in (health(3.5) or "")           # nothing finished for 1.1 s
    counters.reads += 1
    assert health(3.6) is None
    loop.workers["arm"].alive = False
    assert "not running" in (health(3.7) or "")


def test_watchdog_disabled_without_interval() -> None:
    n = FakeNotifier(interval=None)
    calls = []
    wd = Watchdog(n, lambda now: calls.append(now))
    for t in range(10):
        wd.on_tick(float(t))
    assert calls == [] and "WATCHDOG" not in n.messages


@pytest.mark.parametrize("value", ["@", "/"])
def test_degenerate_addresses_do_not_raise(value: str) -> None:
    n = Notifier(value)
    n.ready()  # may fail to send; must not raise
    n.close()


def test_daemon_reports_to_systemd_and_status(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In-process daemon on MockBus: READY with a STATUS line, joint states in `status`."""
    from servoflow.daemon.service.runtime import Daemon
    from servoflow.drivers.sim.mock import MockBus

    from service_rig import DaemonThread, config, joint

    path = str(tmp_path / "notify")
    rx = receiver(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    bus = MockBus({1: "XL430-W250", 2: "XL430-W250"})
    daemon = Daemon(config((joint("shoulder", 1), joint("elbow", 2)), rate=200.0), buses={"a": bus},
                    control_socket=tmp_path / "ctl.sock")
    runner = DaemonThread(daemon, seconds=30.0)
    try:
        got = fields(rx)
        assert got["READY"] == "1" and "Hz" in got["STATUS"] and "overruns" in got["STATUS"]
        assert fields(rx) == {"WATCHDOG": "1"}
        bus.set_hardware_error(2, ["overload"])
        deadline = time.monotonic() + 5.0
        while "elbow faulted" not in daemon.service.status_line():
            assert time.monotonic() < deadline, daemon.service.status_line()
            time.sleep(0.05)
        st = daemon.status()
        elbow = next(j for j in st["joints"] if j["name"] == "elbow")
        assert elbow["state"] == "faulted" and "overload" in elbow["state_reason"]
        assert st["safety"]["faulted"] == ["elbow"] and st["systemd"]["notify"] is True
        assert st["systemd"]["watchdog_s"] == 0.2 and st["systemd"]["watchdog_pets"] >= 1
        assert st["reload"]["restart_needed"] == []
    finally:
        runner.stop()
        rx.close()
    assert not runner.errors
