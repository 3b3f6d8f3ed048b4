"""Fault injection on the byte-level emulator, through the real drivers and vendor SDKs.

One daemon (two buses on two pseudo-terminals: a Dynamixel 2.0 arm and a Feetech STS head,
real clock, bus worker threads, as in production) follows a sine stream while the phases
below break things: replies dropped at 1 % and 10 %, corrupted at 1 %, one servo silent, a
hardware error on one servo (then `reboot` over the control socket), the head adapter
unplugged and replugged every 1.5 s. Throughout: no exception, the loop keeps ticking and
its own work per tick stays inside the period, the healthy joints keep tracking, and every recovery starts from the
present position -- no goal step bigger than the follower itself makes.

No wall-clock rate claims (shared CI cores): the loop is judged by its ticks and its thread's
CPU time per tick; bench/soak.py measures rates.
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from servoflow.config.schema import BusConfig, DaemonConfig, JointConfig, RobotConfig
from servoflow.daemon.cli.main import main as cli_main
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.service.notify import LoopHealth
from servoflow.daemon.service.runtime import Daemon
from servoflow.daemon.loop.targets import TargetMessage
from servoflow.drivers.bus import open_bus
from servoflow.drivers.sim.emulator import EmulatedRobot

from service_rig import DaemonThread
from tick_probe import TickProbe

RATE = 250.0
ARM = ("arm1", "arm2", "arm3")
HEAD = ("head1", "head2")
AMPLITUDE = 30.0         # degrees
STREAM_HZ = 0.5          # sine frequency
MAX_SPEED = 250.0        # deg/s: well above what the follower makes of this stream


def robot_config(tmp: Path) -> RobotConfig:
    joints = [JointConfig(name=n, bus="arm", id=i + 1, model="XL430-W250", min=-90.0, max=90.0,
                          f=2.0, zeta=0.7, r=0.0) for i, n in enumerate(ARM)]
    joints += [JointConfig(name=n, bus="head", id=i + 1, model="STS3215", min=-90.0, max=90.0,
                           f=2.0, zeta=0.7, r=0.0) for i, n in enumerate(HEAD)]
    return RobotConfig(
        daemon=DaemonConfig(rate_hz=RATE, control_socket=str(tmp / "ctl.sock"), stale_after=0.5),
        buses=(BusConfig(name="arm", protocol="dynamixel2", port=str(tmp / "arm"), baudrate=1_000_000),
               BusConfig(name="head", protocol="feetech-sts", port=str(tmp / "head"), baudrate=1_000_000)),
        joints=tuple(joints),
    )


@dataclass
class Recorder:
    """Every successful sync write: when it was written and the time of the tick whose goals
    it carries (wraps the driver's write_positions and the worker's mailbox)."""

    writes: list[tuple[float, dict[int, int], float]] = field(default_factory=list)
    _taken: threading.local = field(default_factory=threading.local)

    def wrap(self, bus: object) -> None:
        original = bus.write_positions  # type: ignore[attr-defined]

        def write_positions(goals: dict[int, int]) -> None:
            original(goals)
            now = time.monotonic()
            # a write outside the worker (the start-up hold) carries what it has at once
            self.writes.append((now, dict(goals), getattr(self._taken, "tick", now)))

        bus.write_positions = write_positions  # type: ignore[attr-defined]

    def follow(self, mailbox: object) -> None:
        """Note the tick time of the goals the worker takes, for the write that follows."""
        original = mailbox.take  # type: ignore[attr-defined]

        def take(*args: object, **kwargs: object) -> tuple[float, float] | None:
            got = original(*args, **kwargs)
            if got is not None:
                self._taken.tick = got[1]
            return got

        mailbox.take = take  # type: ignore[attr-defined]


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.config = robot_config(tmp)
        self.emulator = EmulatedRobot(self.config).start()
        self.recorders = {b.name: Recorder() for b in self.config.buses}
        self.buses = {}
        for b in self.config.buses:
            models = {j.id: j.model for j in self.config.joints_on(b.name)}
            bus = open_bus(b.protocol, b.port, b.baudrate, models=models)
            self.recorders[b.name].wrap(bus)
            self.buses[b.name] = bus
        self.daemon = Daemon(self.config, buses=self.buses)
        self.runner = DaemonThread(self.daemon)
        self.errors = self.runner.errors
        self.thread = self.runner.thread
        self.loop = self.daemon.loop
        assert self.loop is not None
        for name, recorder in self.recorders.items():
            recorder.follow(self.loop.workers[name].mailbox)
        self.supervisor = self.daemon.service.supervisor
        # judge the daemon's watchdog predicate as if WatchdogSec were 1 s (nothing is sent:
        # no NOTIFY_SOCKET here): an unplugged bus must not starve the watchdog. Its share of
        # missed deadlines is left out: on shared cores those are the host's as much as the
        # daemon's, and each phase judges the loop by its own cost instead.
        self.watchdog = self.daemon.service.watchdog
        self.watchdog.interval = 1.0
        self.watchdog.health = LoopHealth(self.loop, max_overrun_fraction=1.0)
        # every restart from a present position: (clock time of the call, time of the tick it
        # came in, joint index)
        self.restarts: list[tuple[float, float, int]] = []
        restart_joints = self.loop.restart_joints

        def noted(joints: Sequence[int], angles: Sequence[float]) -> None:
            assert self.loop is not None and self.loop.scheduler is not None
            at, tick = self.loop.clock.monotonic(), self.loop.scheduler.now
            self.restarts += [(at, tick, int(k)) for k in joints]
            restart_joints(joints, angles)

        self.loop.restart_joints = noted  # type: ignore[method-assign]
        self._stop_stream = threading.Event()
        self.t0 = time.monotonic()
        self.stream = threading.Thread(target=self._stream, daemon=True)
        self.stream.start()

    def _stream(self) -> None:
        names = (*ARM, *HEAD)
        while not self._stop_stream.is_set():
            now = time.monotonic()
            t = now - self.t0
            targets = {n: AMPLITUDE * math.sin(2 * math.pi * STREAM_HZ * t + k) for k, n in enumerate(names)}
            self.daemon.inbox.put(TargetMessage(targets, {}, {}, now, "sine"))
            time.sleep(0.02)

    def close(self) -> None:
        self._stop_stream.set()
        self.stream.join(2.0)
        self.runner.stop()
        for bus in self.buses.values():
            bus.close()
        self.emulator.stop()

    # -- observations --------------------------------------------------------------------
    def ticks(self) -> tuple[int, int]:
        assert self.loop is not None and self.loop.scheduler is not None
        return self.loop.ticks, self.loop.scheduler.overruns

    def goals(self, name: str, since: float) -> list[tuple[float, float]]:
        """(write time, angle) of every goal written to ``name`` from ``since`` on."""
        return [(t, a) for t, a, _tick in self.ticked_goals(name, since)]

    def ticked_goals(self, name: str, since: float) -> list[tuple[float, float, float]]:
        """(write time, angle, time of the tick that computed it) of every goal written to
        ``name`` from ``since`` on."""
        j = self.config.joint(name)
        units = self.loop.units_of(name)
        return [(t, units.from_ticks(g[j.id]), tick) for t, g, tick in self.recorders[j.bus].writes
                if t >= since and j.id in g]

    def state(self, name: str) -> str:
        return self.supervisor.joints[self.loop.index(name)].state

    def wait(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert not self.errors, self.errors
            if time.monotonic() > deadline:
                pytest.fail(f"timed out: {what}")
            time.sleep(0.02)

    def phase(self, seconds: float, healthy: tuple[str, ...]) -> None:
        """Run for ``seconds`` (and at least as many ticks as that is at the loop's rate); the
        loop ticks, its own work per tick stays inside the period, ``healthy`` joints track.

        Counted in the loop's ticks and its thread's CPU time (tests/tick_probe.py), not in
        ticks or overruns per second of wall time: on a shared machine a loop waiting for a
        core misses deadlines that are not the faults' doing."""
        t_start = time.monotonic()
        expected = math.ceil(seconds * RATE)
        probe = TickProbe().attach(self.loop)
        try:
            time.sleep(seconds)                 # the stream sweeps its sine meanwhile
            self.wait(lambda: probe.ticks >= expected, 10.0 * seconds + 10.0,
                      f"{expected} ticks (the loop stopped?)")
        finally:
            probe.detach(self.loop)
        assert not self.errors and self.thread.is_alive() and self.daemon.state == "running"
        ticks = probe.ticks
        cpu = probe.cpu_per_tick()
        slow = int(np.count_nonzero(cpu > 1.0 / RATE))
        assert slow <= 0.01 * len(cpu), f"{slow} of {len(cpu)} ticks took a period of CPU or more"
        for name in healthy:
            got = self.goals(name, t_start)
            assert len(got) > 0.3 * ticks, f"{name}: only {len(got)} goals in {ticks} ticks"
            values = [a for _, a in got]
            # following the +-30 degree sine: the goals sweep a wide range
            assert max(values) - min(values) > 0.5 * AMPLITUDE * min(1.0, seconds * STREAM_HZ * 2), name
            assert self.state(name) == "ok", name


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = Rig(tmp_path_factory.mktemp("faults"))
    time.sleep(0.5)
    yield r
    r.close()


ALL = (*ARM, *HEAD)


def test_dropped_replies_1_percent(rig: Rig) -> None:
    for bus in rig.emulator.buses.values():
        bus.faults.drop_rate = 0.01
    rig.phase(2.0, ALL)


def test_dropped_replies_10_percent(rig: Rig) -> None:
    for bus in rig.emulator.buses.values():
        bus.faults.drop_rate = 0.10
    rig.phase(2.0, ALL)
    for bus in rig.emulator.buses.values():
        bus.faults.drop_rate = 0.0
    assert sum(w.counters.missing_replies + w.counters.read_errors for w in rig.loop.workers.values()) > 0


def test_corrupted_replies_1_percent(rig: Rig) -> None:
    for bus in rig.emulator.buses.values():
        bus.faults.corrupt_rate = 0.01
    rig.phase(2.0, ALL)
    for bus in rig.emulator.buses.values():
        bus.faults.corrupt_rate = 0.0


def test_one_servo_silent(rig: Rig) -> None:
    arm = rig.emulator.buses["arm"]
    arm.faults.silent_ids.add(3)
    rig.wait(lambda: rig.state("arm3") == "offline", 3.0, "arm3 offline")
    rig.phase(1.5, ("arm1", "arm2", *HEAD))
    arm.faults.silent_ids.clear()
    rig.wait(lambda: rig.state("arm3") == "ok", 3.0, "arm3 back")


def test_hardware_error_then_reboot(rig: Rig, capsys: pytest.CaptureFixture[str]) -> None:
    arm = rig.emulator.buses["arm"]
    arm.set_hardware_error(2, ["overload"])
    rig.wait(lambda: rig.state("arm2") == "faulted", 5.0, "arm2 faulted")
    rig.phase(1.5, ("arm1", "arm3", *HEAD))
    rc = cli_main(["reboot", "arm2", "--socket", rig.config.daemon.control_socket])
    out = capsys.readouterr().out
    assert rc == 0 and "rebooted" in out and "present position" in out, out
    assert rig.state("arm2") == "ok"
    assert arm.servo(2).registers["torque_enable"] == 1
    status = request(rig.config.daemon.control_socket, {"cmd": "status"})["status"]
    joint = next(j for j in status["joints"] if j["name"] == "arm2")
    assert joint["state"] == "ok"
    rig.phase(1.0, ALL)


def test_feetech_fault_has_no_reboot_but_rearms_once_clear(rig: Rig, capsys: pytest.CaptureFixture[str]) -> None:
    head = rig.emulator.buses["head"]
    head.set_hardware_error(2, ["overload"])
    rig.wait(lambda: rig.state("head2") == "faulted", 5.0, "head2 faulted")
    sock = rig.config.daemon.control_socket
    assert cli_main(["reboot", "head2", "--socket", sock]) == 2
    err = capsys.readouterr().err
    assert "no reboot instruction" in err and "overload" in err, err
    assert rig.state("head2") == "faulted"
    head.clear_hardware_error(2)
    assert cli_main(["reboot", "head2", "--socket", sock]) == 0
    assert "re-armed" in capsys.readouterr().out
    assert rig.state("head2") == "ok"
    rig.phase(1.0, ALL)


def unplug_and_replug_head(rig: Rig, away: float = 0.0) -> None:
    head = rig.emulator.buses["head"]
    head.unplug()
    rig.wait(lambda: rig.state("head1") == "offline", 3.0, "head offline")
    if away:
        rig.phase(away, ARM)                    # the arm bus is unaffected
    head.replug()
    rig.wait(lambda: rig.state("head1") == "ok" and rig.state("head2") == "ok", 8.0, "head back")


def test_unplug_and_replug_every_few_seconds(rig: Rig) -> None:
    before = rig.supervisor.counters.recoveries
    for _ in range(3):
        unplug_and_replug_head(rig, away=0.7)
        time.sleep(0.8)
    assert rig.supervisor.counters.recoveries >= before + 6
    rig.phase(1.0, ALL)


def test_every_recovery_starts_from_the_present_position(rig: Rig) -> None:
    """Across the whole run: consecutive goals never step further than the follower moves,
    and the first goal after each restart is where the servo was."""
    # Recoveries of its own, so the test does not depend on the ones before it having run
    # (alone, -k, --lf: the module's rig is then fresh and has none)
    unplug_and_replug_head(rig)
    assert rig.supervisor.recoveries, "no recoveries happened"
    # a restarted joint is written again once its re-arm is done
    rig.wait(lambda: all(rig.goals(r.joint, r.time) for r in rig.supervisor.recoveries), 5.0,
             "goals after every restart")
    period = 1.0 / RATE
    for name in ALL:
        restarts = [r.time for r in rig.supervisor.recoveries if r.joint == name]
        goals = rig.ticked_goals(name, 0.0)
        for (t0, a0, k0), (t1, a1, k1) in zip(goals, goals[1:]):
            if any(t0 < t <= t1 for t in restarts):
                continue              # the joint was stopped in between; checked below
            # against the time between the ticks that computed the two goals (the follower
            # integrates each tick's measured period), not between their writes: a write
            # delayed on a busy machine and the next on time would look like a jump
            assert abs(a1 - a0) <= MAX_SPEED * (k1 - k0) + 0.5, (name, t0, k0, a0, k1, a1)
    for rec in rig.supervisor.recoveries:
        # the loop restarts the joint at a tick (at once, or when its re-arm is done): the
        # first goal written from a later tick is within two periods' motion of the present
        # position, plus the motion of the ticks the write came after (a busy worker skips
        # to the newest goals; counted in tick time, not in the writes' arrival)
        k = rig.loop.index(rec.joint)
        restarted = next((tick for at, tick, j in rig.restarts if j == k and at >= rec.time), None)
        assert restarted is not None, rec
        after = [(a, tick) for _t, a, tick in rig.ticked_goals(rec.joint, rec.time) if tick >= restarted][:3]
        assert after, rec
        angle, tick = after[0]
        assert abs(angle - rec.present) <= MAX_SPEED * (tick - restarted + 2 * period) + 0.5, (rec, restarted, after)


def test_the_watchdog_would_never_have_fired(rig: Rig) -> None:
    """Over everything the rig went through (the faults of the tests before this one)."""
    stats = rig.watchdog.stats
    # Alone (or first), the rig has only just started: its history is as long as it takes.
    deadline = time.monotonic() + 60.0
    while stats.pets <= 20 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert stats.pets > 20
    assert stats.misses == 0 and stats.withheld == 0, stats
