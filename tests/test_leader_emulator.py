"""Integration: a leader arm driving the follower through the real daemon, on the emulator.

Two buses of another family each: the follower's Dynamixel XL430s and a Feetech STS3215
leader bus whose servos the test turns by hand (``move_by_hand``, torque off). Every
instruction the emulated leader bus receives is kept and decoded: nothing but reads and
torque off ever reaches it. Every test runs with the leader bus read by a thread of the
daemon and by a worker process of its own (``worker = "process"``); the last ones are about
the process alone: its death, and its port after a stop.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from servoflow.config.loader import load_config
from servoflow.daemon.service.control_socket import request
from servoflow.daemon.service.runtime import Daemon
from servoflow.daemon.workers.leader_process import LeaderProcessWorker
from servoflow.daemon.workers.process import BusSpec
from servoflow.drivers.bus import open_bus
from servoflow.drivers.protocols.portlock import PortInUse
from servoflow.drivers.sim.emulator import EmulatedBus, EmulatedRobot
from servoflow.drivers.units import JointUnits
from servoflow.drivers.wire import wire_dxl1, wire_dxl2
from servoflow.drivers.wire.codec import PacketParser
from servoflow.drivers.wire.wire_packets import Instruction

from service_rig import DaemonThread
from test_loop_emulator import wait_for

RATE = 250.0
CAP = 120.0          # deg/s: the elbow's max_velocity, so a step per tick is at most CAP / RATE
STALE = 0.2

ROBOT = """
[daemon]
rate_hz = {rate}
stale_after = {stale}
control_socket = "{tmp}/ctl.sock"

[safety]
on_stale = "hold"

[[bus]]
name = "arm"
protocol = "dynamixel2"
port = "{tmp}/arm"
baudrate = 1000000
worker = "thread"

[[bus]]
name = "hand"
protocol = "feetech-sts"
port = "{tmp}/hand"
baudrate = 1000000
role = "leader"
worker = "{leader_worker}"

[[joint]]
name = "elbow"
bus = "arm"
id = 1
model = "XL430-W250"
min = -90.0
max = 90.0
f = 3.0
zeta = 1.0
r = 0.0
max_velocity = {cap}

[[joint]]
name = "gripper"
bus = "arm"
id = 2
model = "XL430-W250"
min = 0.0
max = 100.0
f = 5.0
zeta = 1.0
r = 0.0

[[joint]]
name = "wrist"
bus = "arm"
id = 3
model = "XL430-W250"
min = -90.0
max = 90.0
f = 3.0
zeta = 1.0
r = 0.0

[[leader]]
joint = "elbow"
bus = "hand"
id = 1
model = "STS3215"
offset = 10.0

[[leader]]
joint = "gripper"
bus = "hand"
id = 2
model = "STS3215"
range = [-20.0, 30.0]

[[input]]
type = "udp"
bind = "127.0.0.1:0"
name = "udp"
"""

# Instructions that only read: ping, read, sync read (Protocol 1.0 / Feetech codes).
READS = {0x01, 0x02, 0x82}


class Pair:
    def __init__(self, tmp: Path, leader_worker: str) -> None:
        path = tmp / "pair.toml"
        path.write_text(ROBOT.format(rate=RATE, stale=STALE, tmp=tmp, cap=CAP, leader_worker=leader_worker))
        self.config = load_config(path)
        self.emulator = EmulatedRobot(self.config)
        for bus in self.emulator.buses.values():
            bus.traffic.log = deque()          # every record, not only the last 1000
        self.emulator.start()
        self.daemon = Daemon(self.config)
        self.runner = DaemonThread(self.daemon, seconds=120.0)
        self.goal_log = GoalLog(self.daemon.loop, "elbow")

    def close(self) -> None:
        self.runner.stop()
        assert not self.runner.errors, self.runner.errors
        self.emulator.stop()

    @property
    def hand(self) -> EmulatedBus:
        return self.emulator.buses["hand"]

    def leader_servo(self, joint: str) -> Any:
        return self.hand.servo(self.config.leaders[[e.joint for e in self.config.leaders].index(joint)].id)

    def move_leader(self, joint: str, deg: float) -> None:
        """Turn the leader of ``joint`` by hand to ``deg`` of its own calibrated angle."""
        e = next(e for e in self.config.leaders if e.joint == joint)
        servo = self.hand.servo(e.id)
        units = JointUnits(servo.model, e.offset, e.invert)
        with self.hand.lock:
            assert servo.move_by_hand(units.to_ticks(deg)), "the leader's torque is on"

    def goal(self, joint: str) -> float:
        j = self.config.joint(joint)
        servo = self.emulator.buses[j.bus].servo(j.id)
        return JointUnits(servo.model, j.offset, j.invert).from_ticks(servo.registers["goal_position"])

    def goals_written(self, joint: str, since: float = 0.0) -> list[tuple[float, float]]:
        """Every goal the follower bus was sent for ``joint`` after ``since``, in order, with
        the time it arrived."""
        units = self.units(joint)
        return [(t, units.from_ticks(raw)) for t, raw in self.raw_goals_written(joint, since)]

    def raw_goals_written(self, joint: str, since: float = 0.0) -> list[tuple[float, int]]:
        """:meth:`goals_written` in servo ticks."""
        j = self.config.joint(joint)
        bus = self.emulator.buses[j.bus]
        parser = PacketParser(bus.protocol, "instruction")
        out = []
        for record in list(bus.traffic.log):
            if record.direction != "host":
                continue
            for packet in parser.feed(record.data):
                if (record.time >= since and isinstance(packet, Instruction)
                        and packet.instruction == 0x83):
                    _address, _size, items = wire_dxl2.parse_sync_write(packet.params)
                    out += [(record.time, int.from_bytes(d, "little")) for i, d in items if i == j.id]
        return out

    def units(self, joint: str) -> JointUnits:
        j = self.config.joint(joint)
        return JointUnits(self.emulator.buses[j.bus].servo(j.id).model, j.offset, j.invert)

    def assert_no_jump(self, joint: str, since: float) -> None:
        """No goal written for ``joint`` from ``since`` on moves it faster than the velocity
        cap allows, judged where the goals are made: the loop's goal of every tick (noted on
        the loop thread) moves by at most CAP x the time since the tick before, and the goals
        on the wire are those, in order (a busy worker skips to the newest: the cap then holds
        over the ticks it skipped). Not against the writes' arrival: on a busy machine a
        write that came late and the next on time look like a full tick's move in no time."""
        wire = [raw for _t, raw in self.raw_goals_written(joint, since)]
        assert len(wire) > 10
        made = self.goal_log.since(since - 1.0)   # the first write may carry an earlier tick
        units = self.units(joint)
        for (t1, a), (t2, b) in zip(made, made[1:]):
            step = abs(units.from_ticks(b) - units.from_ticks(a))
            assert step <= CAP * (t2 - t1) + 0.1, (t2 - t1, a, b)
        values = iter(raw for _t, raw in made)
        missing = [raw for raw in wire if not any(raw == v for v in values)]   # in order
        assert not missing, f"goals on the wire that no tick made (in this order): {missing[:5]}"

    def wait_goal(self, joint: str, angle: float, tol: float = 0.5, timeout: float = 8.0) -> None:
        wait_for(lambda: abs(self.goal(joint) - angle) <= tol, timeout,
                 lambda: f"{joint}: goal {self.goal(joint):.2f}, want {angle}")

    def status(self) -> dict[str, Any]:
        return request(self.config.daemon.control_socket, {"cmd": "status"})["status"]

    def leader_status(self, joint: str) -> dict[str, Any]:
        return next(e for e in self.status()["leaders"] if e["joint"] == joint)

    def state(self, joint: str) -> dict[str, Any]:
        return self.daemon.state_feed.get().doc["joints"][joint]


class GoalLog:
    """The goal (servo ticks) the loop made for one joint at every tick, with the tick's
    time: a tick observer, so it runs on the loop thread right after the goals are posted."""

    def __init__(self, loop: Any, joint: str) -> None:
        self._loop = loop
        self._k = loop.index(joint)
        self.entries: deque[tuple[float, int]] = deque()
        loop.submit(lambda: loop.tick_observers.append(self.on_tick)).result(5.0)

    def on_tick(self, now: float) -> None:
        self.entries.append((now, int(self._loop.ticks_out[self._k])))

    def since(self, t: float) -> list[tuple[float, int]]:
        return [e for e in list(self.entries) if e[0] >= t]


@pytest.fixture(scope="module", params=["thread", "process"])
def pair(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pair]:
    p = Pair(tmp_path_factory.mktemp("leader"), request.param)
    worker = p.daemon.loop.leaders.buses[0].worker if p.daemon.loop is not None else None
    assert isinstance(worker, LeaderProcessWorker) == (request.param == "process")
    yield p
    p.close()


def test_follower_goals_track_the_leader_through_the_follower(pair: Pair) -> None:
    t0 = time.monotonic()
    pair.move_leader("elbow", 30.0)
    pair.wait_goal("elbow", 30.0)
    goals = pair.goals_written("elbow", since=t0)
    # a 30 deg hand move reaches the follower along its dynamics, within its velocity cap
    pair.assert_no_jump("elbow", since=t0)
    assert len([g for _t, g in goals if 1.0 < g < 29.0]) >= 10
    assert pair.leader_status("elbow")["angle"] == pytest.approx(30.0, abs=0.2)
    assert pair.state("elbow")["leader"] == pytest.approx(30.0, abs=0.2)
    assert "leader" not in pair.state("wrist")           # no leader drives it


def test_gripper_range_maps_the_trigger_onto_the_joint_limits(pair: Pair) -> None:
    pair.move_leader("gripper", 5.0)                      # halfway along [-20, 30]
    pair.wait_goal("gripper", 50.0)
    pair.move_leader("gripper", 60.0)                     # beyond the span: held at max
    pair.wait_goal("gripper", 100.0)
    assert pair.leader_status("gripper")["target"] == pytest.approx(100.0)
    assert pair.leader_status("gripper")["angle"] == pytest.approx(60.0, abs=0.2)


def test_other_inputs_drive_joints_the_leader_does_not_map(pair: Pair) -> None:
    assert pair.daemon.inputs is not None
    address = next(i.address for i in pair.daemon.inputs.inputs if i.name == "udp")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(json.dumps({"targets": {"wrist": 20.0}}).encode(), address)
        pair.wait_goal("wrist", 20.0)


def test_leader_unplugged_holds_and_replugged_does_not_jump(pair: Pair) -> None:
    pair.move_leader("elbow", 30.0)
    pair.wait_goal("elbow", 30.0)
    pair.hand.unplug()
    pair.move_leader("elbow", -30.0)                      # moved while nobody reads it
    time.sleep(STALE * 3)
    wait_for(lambda: not pair.leader_status("elbow")["online"], 5.0, lambda: "leader still online")
    assert pair.goal("elbow") == pytest.approx(30.0, abs=0.5)    # held
    assert pair.state("elbow")["leader"] is None
    servo = pair.leader_servo("elbow")
    torque = servo.model.registers["torque_enable"].address
    with pair.hand.lock:
        servo.host_write(torque, bytes([1]))              # as if it powered up with torque on
    offs = next(b for b in pair.status()["buses"] if b["name"] == "hand")["torque_offs"]
    t0 = time.monotonic()
    pair.hand.replug()
    wait_for(lambda: next(b for b in pair.status()["buses"] if b["name"] == "hand")["torque_offs"] > offs,
             8.0, lambda: "no torque off after the leader came back")
    assert servo.registers["torque_enable"] == 0
    pair.move_leader("elbow", -30.0)
    pair.wait_goal("elbow", -30.0)
    pair.assert_no_jump("elbow", since=t0)                # 60 deg away: no jump


def test_the_leader_bus_is_only_ever_read_and_torqued_off(pair: Pair) -> None:
    """Everything sent to the leader bus since the daemon started, the tests before this
    one's included (an unplug, a replug, a killed worker), is a read or a torque off."""
    hand = pair.hand
    torque = hand.servos[0].model.registers["torque_enable"]
    # Alone (or first), the module's history is only the start: enough reads to judge.
    wait_for(lambda: hand.traffic.by_instruction[0x82] + hand.traffic.by_instruction[0x02] > 100,
             10.0, lambda: "the leader bus is not being read")
    parser = PacketParser(hand.protocol, "instruction")
    kinds: dict[str, int] = {}
    for record in list(hand.traffic.log):
        if record.direction != "host":
            continue
        for packet in parser.feed(record.data):
            assert isinstance(packet, Instruction), packet
            if packet.instruction in READS:
                kinds["read"] = kinds.get("read", 0) + 1
                continue
            assert packet.instruction == 0x03, f"instruction 0x{packet.instruction:02X} on the leader bus"
            address, data = wire_dxl1.parse_write(packet.params)
            assert (address, data) == (torque.address, b"\x00"), (address, data)
            kinds["torque off"] = kinds.get("torque off", 0) + 1
    # at start (and again after a replug, which the unplug test checks on its own)
    assert kinds["read"] > 100 and kinds["torque off"] >= 1
    assert all(s.registers["torque_enable"] == 0 for s in hand.servos)


def test_a_killed_leader_worker_process_is_reported_held_and_replaced_without_a_jump(pair: Pair) -> None:
    worker = pair.daemon.loop.leaders.buses[0].worker if pair.daemon.loop is not None else None
    if not isinstance(worker, LeaderProcessWorker):
        pytest.skip("a leader bus read by a thread of the daemon")
    pair.move_leader("elbow", 20.0)
    pair.wait_goal("elbow", 20.0)
    assert worker.pid is not None
    reads = worker.counters.reads
    os.kill(worker.pid, signal.SIGKILL)
    t0 = time.monotonic()
    wait_for(lambda: not pair.leader_status("elbow")["online"] or worker.restarts > 0, 5.0,
             lambda: "leader still online")
    if worker.restarts == 0:           # (a slow host may see the new one first)
        hand = next(b for b in pair.status()["buses"] if b["name"] == "hand")
        assert not hand["up"] and "worker process ended" in hand["last_error"]
    pair.move_leader("elbow", -20.0)                      # moved while nobody reads it
    servo = pair.leader_servo("elbow")
    torque = servo.model.registers["torque_enable"].address
    with pair.hand.lock:
        servo.host_write(torque, bytes([1]))              # whatever killed it reset the servo
    wait_for(lambda: worker.restarts == 1, 10.0, lambda: "no new worker process")
    # until the new child read, the follower held where it was
    assert all(abs(g - 20.0) <= 0.5 for t, g in pair.goals_written("elbow", since=t0) if t < worker.restarted_at)
    wait_for(lambda: servo.registers["torque_enable"] == 0, 5.0, lambda: "no torque off from the new worker")
    pair.move_leader("elbow", -20.0)
    pair.wait_goal("elbow", -20.0)
    pair.assert_no_jump("elbow", since=t0)                # 40 deg away: no jump
    hand = next(b for b in pair.status()["buses"] if b["name"] == "hand")
    assert hand["up"] and hand["restarts"] == 1 and hand["reads"] > reads     # counts carried over
    assert worker.alive


def test_a_stopped_leader_worker_process_ends_and_releases_its_port(tmp_path: Path) -> None:
    path = tmp_path / "pair.toml"
    path.write_text(ROBOT.format(rate=RATE, stale=STALE, tmp=tmp_path, cap=CAP, leader_worker="process"))
    config = load_config(path)
    emulator = EmulatedRobot(config).start()
    try:
        hand = config.bus("hand")
        ids = tuple(e.id for e in config.leaders_on("hand"))
        reads: list[tuple[float, dict[int, int]]] = []
        worker = LeaderProcessWorker("hand", BusSpec(hand.protocol, hand.port, hand.baudrate,
                                                     models={i: "STS3215" for i in ids}),
                                     ids, period=1.0 / RATE, on_read=lambda pos, at: reads.append((at, dict(pos))))
        worker.launch()
        try:
            worker.wait_ready()
            worker.begin(time.monotonic(), 1.0 / RATE)
            wait_for(lambda: worker.poll() or len(reads) > 20, 5.0, lambda: f"{len(reads)} readings")
            with pytest.raises(PortInUse):      # the child holds it while it runs
                open_bus(hand.protocol, hand.port, hand.baudrate)
        finally:
            worker.stop()
        assert worker.proc is not None and worker.proc.poll() == 0      # ended of its own accord
        servos = emulator.buses["hand"]
        assert reads[-1][1] == {s.id: s.registers["present_position"] for s in servos.servos if s.id in ids}
        assert worker.counters.reads >= 20 and worker.up and worker.read_time.count >= 20
        # nobody holds the port now: an exclusive open (lock and TIOCEXCL) succeeds
        bus = open_bus(hand.protocol, hand.port, hand.baudrate)
        bus.close()
    finally:
        emulator.stop()


def test_a_new_leader_worker_process_that_cannot_start_is_tried_again_later(tmp_path: Path) -> None:
    import threading

    path = tmp_path / "pair.toml"
    path.write_text(ROBOT.format(rate=RATE, stale=STALE, tmp=tmp_path, cap=CAP, leader_worker="process"))
    config = load_config(path)
    emulator = EmulatedRobot(config).start()
    hand = config.bus("hand")
    ids = tuple(e.id for e in config.leaders_on("hand"))
    reads: list[float] = []
    worker = LeaderProcessWorker("hand", BusSpec(hand.protocol, hand.port, hand.baudrate,
                                                 models={i: "STS3215" for i in ids}),
                                 ids, period=1.0 / RATE, on_read=lambda pos, at: reads.append(at))
    try:
        worker.launch()
        worker.wait_ready()
        worker.begin(time.monotonic(), 1.0 / RATE)
        wait_for(lambda: worker.poll() or len(reads) > 5, 5.0, lambda: f"{len(reads)} readings")
        first = worker.proc
        assert first is not None
        os.kill(first.pid, signal.SIGKILL)
        first.wait(5.0)
        squatter = open_bus(hand.protocol, hand.port, hand.baudrate)    # the port taken meanwhile
        try:
            wait_for(lambda: "restart" in worker.counters.last_error, 8.0,
                     lambda: f"no failed restart: {worker.counters.last_error!r}")
            restarters = [t for t in threading.enumerate() if t.name.endswith("-restart")]
            assert len(restarters) == 1 and worker.restarts == 0
        finally:
            squatter.close()
        n = len(reads)
        wait_for(lambda: worker.poll() or (worker.restarts == 1 and len(reads) > n + 5), 10.0,
                 lambda: f"restarts {worker.restarts}, last error {worker.counters.last_error!r}")
        assert worker.up and worker.proc is not first
    finally:
        worker.stop()
        emulator.stop()
    assert not [t for t in threading.enumerate() if t.name.endswith("-restart")]
