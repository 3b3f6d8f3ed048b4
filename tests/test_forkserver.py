"""The fork server (daemon/workers/forkserver.py): what it does beyond forking, on the emulator.

Bus workers are its children, not the daemon's: it must report their ends, kill them when
asked, and take them with it when the daemon closes it or dies, while surviving the stop
signals meant for the whole service. ``servoflow run`` forks it from its single thread; a
daemon embedded in this (threaded) test process gets an exec'd one. (Who forks the workers,
and why, is checked in tests/test_bus_process.py.)
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.workers.process import BusSpec, ProcessBusWorker
from servoflow.daemon.service.control_socket import DaemonNotRunning, request
from servoflow.daemon.cli.demo_cmd import EmulatorProcess, demo_config_path
from servoflow.daemon.workers.forkserver import ForkServer, ForkServerError
from servoflow.drivers.sim.emulator import EmulatedRobot

SERVOFLOW = str(Path(sys.executable).with_name("servoflow"))


def wait_for(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out: {what}")
        time.sleep(0.02)


def exists(pid: int) -> bool:
    """Whether ``pid`` is a process that has not ended (a zombie has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def demo_text(tmp: Path) -> str:
    """The demo robot with its paths in ``tmp``, any free input port and worker processes."""
    text = demo_config_path().read_text().replace("/tmp/servoflow-demo", str(tmp))
    for port in ("9120", "9121"):
        text = text.replace(f"127.0.0.1:{port}", "127.0.0.1:0")
    for bus in ("arm", "head"):
        text = text.replace(f'name = "{bus}"', f'name = "{bus}"\nworker = "process"', 1)
    return text


def test_an_emulator_process_ended_by_a_signal_does_not_hang_its_exit(tmp_path: Path) -> None:
    """A SIGTERM to the whole process group (``timeout``, a service stop) ends the emulator
    child first; setting the stop event it was waiting on would then block for ever."""
    base = load_config(demo_config_path())
    cfg = replace(base, buses=tuple(replace(b, port=str(tmp_path / b.name)) for b in base.buses))
    emulator = EmulatorProcess(cfg).__enter__()
    pid = emulator._proc.pid
    assert pid is not None
    # killed while it waits on the stop event (the case that hung), not before it got there
    sleepers = emulator._stop._cond._sleeping_count     # type: ignore[attr-defined]
    wait_for(lambda: sleepers.get_value() == 1, 10.0, "the emulator waiting to be stopped")
    os.kill(pid, signal.SIGTERM)
    # all of it, not only its main thread (a zombie while its other threads still exit)
    wait_for(lambda: not emulator._proc.is_alive(), 10.0, "the emulator ended")
    leaving = threading.Thread(target=emulator.__exit__, daemon=True)
    leaving.start()
    leaving.join(10.0)      # a bound, not a timing: it blocked for ever
    assert not leaving.is_alive()


def test_closing_the_server_kills_a_worker_that_does_not_end(tmp_path: Path) -> None:
    base = load_config(demo_config_path())
    cfg = replace(base, buses=tuple(replace(b, port=str(tmp_path / b.name)) for b in base.buses))
    server = ForkServer()
    with EmulatedRobot(cfg).start():
        b = cfg.buses[0]
        joints = cfg.joints_on(b.name)
        w = ProcessBusWorker(b.name, BusSpec(b.protocol, b.port, b.baudrate, models={j.id: j.model for j in joints}),
                             [j.id for j in joints], feedback_hz=50.0, period=0.005, forkserver=server)
        w.present[:] = 2048
        w.last_goals[:] = 2048
        try:
            w.start()
            pid = w.pid
            assert pid is not None and server.pid is not None
            os.kill(pid, signal.SIGSTOP)     # cannot see its channels close
            server.close()
            assert not exists(pid) and not exists(server.pid)
            assert w.proc is not None and w.proc.poll() is not None
            with pytest.raises(ForkServerError, match="gone"):
                w.forkserver.fork_worker({}, ())  # type: ignore[union-attr]
        finally:
            w.stop()
            server.close()


def test_the_daemon_dying_ends_the_server_and_the_workers(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(demo_text(tmp_path))
    cfg = load_config(path)
    with EmulatorProcess(cfg):     # its own process: its replies are not held up by this one
        log = open(tmp_path / "daemon.log", "w")     # noqa: SIM115
        daemon = subprocess.Popen([SERVOFLOW, "run", "--config", str(path)], stdout=log, stderr=subprocess.STDOUT)
        try:
            def running() -> bool:
                assert daemon.poll() is None, (tmp_path / "daemon.log").read_text()
                try:
                    return request(cfg.daemon.control_socket, {"cmd": "status"})["status"]["state"] == "running"
                except (DaemonNotRunning, OSError, KeyError):
                    return False

            wait_for(running, 30.0, "daemon running")
            (server,) = children_of(daemon.pid)
            workers = children_of(server)
            assert len(workers) == 2
            # `servoflow run` starts the server while it has one thread: forked, not exec'd,
            # so the server and the workers share the daemon's pages
            cmdline = Path(f"/proc/{daemon.pid}/cmdline").read_bytes()
            assert Path(f"/proc/{server}/cmdline").read_bytes() == cmdline
            # the stop signals a service manager sends to every process: the park still needs the workers
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                os.kill(server, sig)
            status = request(cfg.daemon.control_socket, {"cmd": "status"})["status"]
            writes = sum(bus["writes"] for bus in status["buses"])
            wait_for(lambda: sum(bus["writes"] for bus in request(cfg.daemon.control_socket, {"cmd": "status"})
                                 ["status"]["buses"]) > writes + 20, 5.0, "buses still written")
            assert exists(server) and all(exists(pid) for pid in workers)
            daemon.kill()
            daemon.wait(5.0)
            wait_for(lambda: not exists(server) and not any(exists(pid) for pid in workers), 10.0,
                     "server and workers ended with the daemon")
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait(5.0)
            log.close()
