"""A fleet over Zenoh: N daemons (1, 4, 8), each on an emulated bus of its own, driven by one
controller process at 100 Hz on loopback.

Every robot is a daemon in a process of its own (the Python API, as ``servoflow run``
starts it) with its emulator in another process: one Feetech bus at 1 Mbit/s with 6
STS3215, a 200 Hz loop, ``[zenoh]`` listening on its own loopback port, scouting off. The
controller (this process) is one Zenoh peer linked to every robot's endpoint: it puts a
target message for all 6 joints on every ``servoflow/<robot>/target`` 100 times a second
and subscribes to ``servoflow/*/state``. After the stream it puts one last, different
target on each robot and stops.

Measured per robot:

* target -> goal on the wire: from the controller's put to the robot's sync write that first
  carries the target returning from the driver (all its bytes handed to the port), p50/p99,
  matched as bench/loop.py does (a sequence number rides in one joint's target, the inbox
  records when each arrived, the bus worker traces each write with the newest target it
  carries); goal p99 <= loop period + 2 ms at 8 robots;
* lost: targets put in the measured window that never reached the inbox (latest wins, so a
  loss is only harmful if it is the last one); refused: of those that reached the daemon,
  how many its intake refused (over the whole run: the rate limit, validation);
* last target: the loop's target after the stream equals the last target put, and the write
  carrying it is on the wire within one stream period of the put (goal: every robot);
* CPU of the daemon (its process and bus worker processes, if any) over the window; the
  emulator's beside it (it stands in for the servos, not part of the robot's cost); the
  daemon's CPU by thread (the loop, the bus worker, the state encoder, the Zenoh state
  publisher, Zenoh's callback threads and its Rust runtime), mean over the robots;
* states received by the controller and their age (now - the state's ``time``).

The robots start one after the other (each waits for the one before to tick), as robots
that boot on their own do. The emulators' threads run under SCHED_FIFO where permitted (root
or CAP_SYS_NICE), as bench/loop.py's does: they stand in for servos, which answer from their
own CPU; on a loaded 2-core host an emulator preempted past the driver's reply timeout would
otherwise fail the daemon's start. The controller runs under SCHED_FIFO too (below the
emulators, above the daemons; its Zenoh session's threads included), as the other machine
it stands in for would put its targets from a CPU of its own; it keeps the states as they
come and decodes them after the run. The daemons keep normal scheduling unless
``--realtime`` (then they run as ``daemon.realtime_priority = 10`` makes them: the loop
thread at 10, the bus workers at 9, every other thread at 8); ``--no-realtime`` keeps the
emulators and the controller normal too. ``--shared-emulator``: one emulator process serves
every robot's bus (each still on a pty of its own) instead of one process per robot. The
load average before and after each run is printed with the figures.

    .venv/bin/python bench/fleet.py [--robots 1,4,8] [--seconds 5] [--rate 200] [--realtime]
                                    [--shared-emulator]
    .venv/bin/python bench/fleet.py --emulator-cost     # the emulator's CPU per packet alone
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import socket
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from loop import (EMULATOR_PRIORITY, RecordingInbox, daemon_cpu_seconds, end_to_end, raise_emulator,
                  seq_of, seq_value)

import numpy as np

from servoflow.config.schema import BusConfig, DaemonConfig, JointConfig, RobotConfig, ZenohConfig
from servoflow.daemon.base.clock import RealClock, realtime_inherited
from servoflow.daemon.cli.demo_cmd import EmulatorProcess
from servoflow.daemon.service.runtime import Daemon
from servoflow.daemon.service.zenoh_link import direct_callback

SEND_HZ = 100.0
CONTROLLER_PRIORITY = 15   # below the emulators (EMULATOR_PRIORITY), above the daemons' loops
WARMUP_S = 1.0
SETTLE_S = 0.5       # after the last target, before the robots stop
# Zenoh's Rust runtime names its worker threads after their pools (app-0, rx-0, tx-0, ...).
RUST_RUNTIME_THREADS = {"app", "acc", "tx", "rx", "net"}
JOINTS = tuple(f"s{k}" for k in range(6))   # "s5" carries the sequence number (bench/loop.py)
LAST = {name: 10.0 + 5.0 * k for k, name in enumerate(JOINTS)}   # the stream's last target
# The run's phases, as the controller moves them on (a shared integer every robot reads).
RUNNING, MEASURE, END, STOP = range(4)


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot_config(name: str, rate: float, state_hz: float, workdir: Path, zenoh_port: int) -> RobotConfig:
    bus = BusConfig(name="bus", protocol="feetech-sts", port=str(workdir / "bus"), baudrate=1_000_000)
    joints = tuple(JointConfig(name=j, bus="bus", id=k + 1, model="STS3215", min=-120.0, max=120.0,
                               f=2.0, zeta=0.7, r=0.0) for k, j in enumerate(JOINTS))
    return RobotConfig(daemon=DaemonConfig(rate_hz=rate, control_socket=str(workdir / "ctl.sock")),
                       buses=(bus,), joints=joints,
                       zenoh=ZenohConfig(robot=name, listen=(f"tcp/127.0.0.1:{zenoh_port}",),
                                         state_hz=state_hz))


def process_cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_seconds() -> dict[str, float]:
    """CPU time (user + system) of each thread of this process, by what it does: Python
    threads by name, Zenoh's callback threads and its Rust runtime's workers each summed."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/stat") as fh:
                stat = fh.read()
        except FileNotFoundError:       # the thread ended meanwhile
            continue
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat.rsplit(")", 1)[1].split()
        name = names.get(int(task), comm)
        if "pyo3" in name:
            name = "zenoh callbacks"
        elif name == comm and comm.split("-")[0] in RUST_RUNTIME_THREADS:
            name = "zenoh runtime"
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def emulator_pid() -> int | None:
    for child in multiprocessing.active_children():
        if child.name == "servoflow-emulator":
            return child.pid
    return None


def shared_emulator(stack: contextlib.ExitStack, names: list[str], ports: list[int], rate: float,
                    state_hz: float, realtime: bool) -> tuple[list[str | None], int | None]:
    """One emulator process serving every robot's bus (each on a pty of its own), until
    ``stack`` closes: the robots' work folders (where their buses are) and its pid."""
    root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="servoflow-fleet-")))
    configs = []
    for name, port in zip(names, ports):
        (root / name).mkdir()
        configs.append(robot_config(name, rate, state_hz, root / name, port))
    # every robot's bus and servos in one config, their names prefixed by the robot's
    buses = tuple(replace(b, name=f"{name}-{b.name}") for name, c in zip(names, configs) for b in c.buses)
    joints = tuple(replace(j, name=f"{name}-{j.name}", bus=f"{name}-{j.bus}")
                   for name, c in zip(names, configs) for j in c.joints)
    stack.enter_context(EmulatorProcess(replace(configs[0], buses=buses, joints=joints, zenoh=None)))
    if realtime:
        raise_emulator(EMULATOR_PRIORITY)
    return [str(root / name) for name in names], emulator_pid()


def run_robot(name: str, rate: float, state_hz: float, zenoh_port: int, realtime: tuple[bool, bool],
              events: dict[str, Any], out: Any, workdir: str | None = None) -> None:
    """One robot (child process): its emulator, its daemon, until ``events["phase"]`` is
    STOP. MEASURE/END bound the CPU and lateness window; hands back what it measured.
    ``realtime``: (the emulator, the daemon's loop) under SCHED_FIFO. ``workdir``: where
    the shared emulator serves this robot's bus (then the robot starts none of its own)."""
    with tempfile.TemporaryDirectory(prefix=f"servoflow-fleet-{name}-") as tmp:
        config = robot_config(name, rate, state_hz, Path(workdir or tmp), zenoh_port)
        with EmulatorProcess(config) if workdir is None else contextlib.nullcontext():
            emu = emulator_pid()
            if realtime[0] and emu is not None:
                raise_emulator(EMULATOR_PRIORITY)
            # A reply may be 20 ms late rather than the driver's 2 ms allowance: eight emulators
            # on a loaded 2-core host are not servos with a CPU each, and a missed reply at the
            # start fails the daemon's start.
            daemon = Daemon(config, clock=RealClock() if realtime[1] else RealClock(realtime_priority=None),
                            bus_options={"margin_s": 0.02})
            recorder = RecordingInbox(daemon.inbox)
            marks: dict[str, float] = {}
            traces: list[list[tuple[float, float]]] = []
            threads: list[dict[str, float]] = [{}, {}]     # at "measure" and at "end"

            def cpu() -> tuple[float, float]:
                assert daemon.loop is not None
                return daemon_cpu_seconds(daemon.loop), process_cpu_seconds(emu) if emu else math.nan

            phase = events["phase"]

            def on_tick() -> None:
                # The phase is a shared integer: an Event's is_set takes a lock (semaphore
                # calls) and two of them a tick were charged to the daemon's loop.
                loop = daemon.loop
                assert loop is not None and loop.scheduler is not None
                stage = phase.value
                if stage >= STOP:     # after "end", or a failed run
                    traces.extend(w.take_trace() for w in loop.workers.values())
                    daemon.request_stop("bench done")
                elif "start" not in marks:
                    marks["start"] = time.monotonic()
                    for w in loop.workers.values():
                        w.enable_trace(100_000)
                    events["ready"].set()
                elif "measure" not in marks and stage >= MEASURE:
                    marks["measure"] = time.monotonic()
                    marks["cpu"], marks["emu"] = cpu()
                    threads[0] = thread_cpu_seconds()
                    loop.scheduler.lateness_stats.reset()
                elif "measure" in marks and "end" not in marks and stage >= END:
                    marks["end"] = time.monotonic()
                    marks["cpu_end"], marks["emu_end"] = cpu()
                    threads[1] = thread_cpu_seconds()
                    marks["late_p99"] = loop.scheduler.lateness_stats.summary().p99

            daemon.run(on_tick=on_tick)
            loop = daemon.loop
            assert loop is not None
            final = dict(zip(loop.names, loop.target.tolist()))
            zenoh = daemon.zenoh.target_stats() if daemon.zenoh is not None else []
            wall = marks.get("end", math.nan) - marks.get("measure", math.nan)
            by_thread = {k: 100.0 * (v - threads[0].get(k, 0.0)) / wall for k, v in threads[1].items()}
            out.send({"received": recorder.received, "traces": traces, "marks": marks,
                      "final": final, "inputs": zenoh, "threads": by_thread})


@dataclass
class Controller:
    """The controller's Zenoh peer: a publisher per robot, one subscriber for every state."""

    names: list[str]
    ports: list[int]
    session: Any = None
    publishers: dict[str, Any] = field(default_factory=dict)
    states: dict[str, list[float]] = field(default_factory=dict)   # ages, s
    _received: list[tuple[float, str, bytes]] = field(default_factory=list)

    def open(self) -> None:
        import zenoh

        conf = zenoh.Config()
        for path, value in {"mode": "peer", "listen/endpoints": [],
                            "connect/endpoints": [f"tcp/127.0.0.1:{p}" for p in self.ports],
                            "scouting/multicast/enabled": False,
                            "scouting/gossip/enabled": False}.items():
            conf.insert_json5(path, json.dumps(value))
        self.session = zenoh.open(conf)
        self.states = {n: [] for n in self.names}
        for n in self.names:
            self.publishers[n] = self.session.declare_publisher(f"servoflow/{n}/target", express=True)
        # On the thread that received it (as the daemon's target key: daemon/service/zenoh_link.py)
        self.session.declare_subscriber("servoflow/*/state", direct_callback(zenoh, self._on_state))
        deadline = time.monotonic() + 30.0
        while not all(p.matching_status.matching for p in self.publishers.values()):
            if time.monotonic() > deadline:
                raise RuntimeError("the robots' target subscribers never matched")
            time.sleep(0.01)

    def _on_state(self, sample: Any) -> None:
        # Kept as it came and decoded after the run (take_states): the controller stands in
        # for another machine, and what it spends here is taken from the robots' CPUs.
        self._received.append((time.time(), str(sample.key_expr), sample.payload.to_bytes()))

    def take_states(self) -> None:
        """The states received, decoded into each robot's state ages (now - its ``time``)."""
        for now, key, payload in self._received:
            stamp = json.loads(payload)["time"]
            ages = self.states.get(key.split("/")[1])
            if ages is not None and stamp is not None:
                ages.append(now - stamp)
        self._received.clear()

    def stream(self, seconds: float, on_measure: Callable[[], None],
               on_end: Callable[[], None]) -> dict[str, list[float]]:
        """Targets at SEND_HZ for WARMUP_S + ``seconds``, then the last one; the send time
        of each by robot (index = sequence number, the last one at the end). ``on_measure``
        runs a period before the first measured put, ``on_end`` right after the last one, a
        period before the last target: the robots take their readings at both ends of the
        window (a /proc read per thread, on the loop thread) while no target that counts
        is on its way."""
        sent: dict[str, list[float]] = {n: [] for n in self.names}
        period, t0, k = 1.0 / SEND_HZ, time.monotonic(), 0
        total = int((WARMUP_S + seconds) * SEND_HZ)
        while k < total:
            t = k * period
            targets = {j: round(30.0 * math.sin(2 * math.pi * 0.5 * t + i), 3) for i, j in enumerate(JOINTS)}
            targets[JOINTS[-1]] = seq_value(k)
            payload = json.dumps({"targets": targets}).encode()
            for n, pub in self.publishers.items():
                sent[n].append(time.monotonic())
                pub.put(payload)
            k += 1
            if k == int(WARMUP_S * SEND_HZ):
                on_measure()
            if k == total:
                on_end()
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        last = dict(LAST, **{JOINTS[-1]: seq_value(k)})
        payload = json.dumps({"targets": last}).encode()
        for n, pub in self.publishers.items():
            sent[n].append(time.monotonic())
            pub.put(payload)
        return sent

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


@dataclass
class RobotRow:
    name: str
    p50_ms: float | None
    p99_ms: float | None
    sent: int
    lost: int
    refused: int        # by the daemon's intake (rate limit, validation), whole run
    last_applied: bool
    last_ms: float | None
    cpu_pct: float
    emu_pct: float
    late_p99_ms: float
    states: int
    state_age_p99_ms: float | None
    threads: dict[str, float] = field(default_factory=dict)   # CPU % of the daemon's threads


def last_latency(t_sent: float, t_recv: float | None, traces: list[list[tuple[float, float]]]) -> float | None:
    """Put -> the first write on the bus carrying the last target, or None if none did."""
    if t_recv is None:
        return None
    outs = [min((t for stamp, t in trace if stamp >= t_recv), default=math.nan) for trace in traces]
    worst = max(outs) if outs else math.nan
    return None if worst != worst else worst - t_sent


def robot_row(name: str, sent: list[float], result: dict[str, Any], ages: list[float],
              t_from: float, t_to: float) -> RobotRow:
    received, traces, marks = result["received"], result["traces"], result["marks"]
    p50, p99 = end_to_end(sent[:-1], received, traces, t_from, t_to)
    window = [k for k, t in enumerate(sent[:-1]) if t_from <= t <= t_to]
    lost = sum(1 for k in window if k % 9000 not in received)
    last_k = len(sent) - 1
    expected = dict(LAST, **{JOINTS[-1]: seq_value(last_k)})
    applied = all(abs(result["final"][j] - v) < 1e-9 for j, v in expected.items())
    last_ms = last_latency(sent[-1], received.get(seq_of(expected[JOINTS[-1]])), traces)
    wall = marks["end"] - marks["measure"]
    measured = ages[len(ages) // max(1, int(WARMUP_S + (t_to - t_from))):]    # drop the warm-up
    return RobotRow(
        name, p50, p99, len(window), lost, sum(i["rejected"] for i in result["inputs"]),
        applied,
        None if last_ms is None else last_ms * 1e3,
        100.0 * (marks["cpu_end"] - marks["cpu"]) / wall,
        100.0 * (marks["emu_end"] - marks["emu"]) / wall,
        marks["late_p99"] * 1e3, len(ages),
        float(np.percentile(measured, 99)) * 1e3 if measured else None, result["threads"])


def run_fleet(n: int, rate: float, state_hz: float, seconds: float, realtime: tuple[bool, bool],
              shared: bool = False) -> tuple[list[RobotRow], dict[str, float]]:
    """``shared``: one emulator process serves every robot's bus (each still its own pty)."""
    ctx = multiprocessing.get_context("spawn")
    names = [f"robot{i + 1}" for i in range(n)]
    ports = [free_tcp_port() for _ in names]
    phase = ctx.RawValue("i", RUNNING)
    events: dict[str, Any] = {"phase": phase}
    procs, pipes = [], []
    load_before = os.getloadavg()[0]
    controller = Controller(names, ports)
    with contextlib.ExitStack() as stack:
        workdirs: list[str | None] = [None] * n     # None: the robot starts its own emulator
        emu: int | None = None
        if shared:
            workdirs, emu = shared_emulator(stack, names, ports, rate, state_hz, realtime[0])
        try:
            for name, port, workdir in zip(names, ports, workdirs):
                mine, theirs = ctx.Pipe(duplex=False)
                ready = ctx.Event()
                proc = ctx.Process(target=run_robot, name=f"servoflow-fleet-{name}",
                                   args=(name, rate, state_hz, port, realtime, dict(events, ready=ready), theirs,
                                         workdir))
                proc.start()
                procs.append(proc)
                pipes.append(mine)
                deadline = time.monotonic() + 60.0
                while not ready.wait(0.1):
                    if not proc.is_alive() or time.monotonic() > deadline:
                        raise RuntimeError(f"{proc.name} did not start (its error is above)")
            marks: dict[str, float] = {}

            def on_measure() -> None:
                marks["from"], marks["cpu"] = time.monotonic(), time.process_time()
                marks["emu"] = process_cpu_seconds(emu) if emu else math.nan
                phase.value = MEASURE

            def on_end() -> None:
                marks["to"] = time.monotonic()
                phase.value = END
                marks["cpu_end"] = time.process_time()
                marks["emu_end"] = process_cpu_seconds(emu) if emu else math.nan

            # The controller stands in for another machine, as the emulators stand in for servos:
            # real-time where permitted (its session's threads too), so no put is late for want
            # of a CPU the robots hold.
            with realtime_inherited(CONTROLLER_PRIORITY if realtime[0] else None):
                controller.open()
                sent = controller.stream(seconds, on_measure, on_end)
            time.sleep(SETTLE_S)
            phase.value = STOP
            results = [p.recv() if p.poll(60.0) else None for p in pipes]
        finally:
            phase.value = STOP
            controller.close()
            for proc in procs:
                proc.join(30.0)
                if proc.is_alive():
                    proc.terminate()
    controller.take_states()
    rows = []
    wall = marks["to"] - marks["from"]
    for name, result in zip(names, results):
        if result is None:
            raise RuntimeError(f"{name} sent no results")
        row = robot_row(name, sent[name], result, controller.states[name], marks["from"], marks["to"])
        if emu:     # the shared emulator's CPU, an equal share per robot
            row.emu_pct = 100.0 * (marks["emu_end"] - marks["emu"]) / wall / len(names)
        rows.append(row)
    return rows, {"controller_cpu_pct": 100.0 * (marks["cpu_end"] - marks["cpu"]) / wall,
                  "load_before": load_before, "load_after": os.getloadavg()[0]}


def emulator_cost(ticks: int = 4000, repeat: int = 5) -> tuple[float, int]:
    """CPU time of the emulator's serving thread per packet of one robot's bus traffic, as
    the daemon sends it at a 200 Hz loop: a goal Sync Write every tick (a sine per servo), a
    feedback Sync Read (position, velocity, load) every 4th and a status read every 33rd,
    through the pty, on a simulated clock that moves 5 ms a tick, so each packet steps the
    physics as far as on the robot. Best of ``repeat`` runs (microseconds), and the packets
    per run."""
    import tty

    from servoflow.drivers.sim.emulator import EmulatedBus
    from servoflow.drivers.wire import wire_dxl1

    ids = [k + 1 for k in range(len(JOINTS))]
    goals = wire_dxl1.SyncWriteEncoder(42, 2, ids)
    feedback = wire_dxl1.sync_read(56, 8, ids)
    best, packets = math.inf, 0
    for _ in range(repeat):
        now = [100.0]
        with EmulatedBus("feetech-sts", [(i, "STS3215") for i in ids], any_baud=True,
                         clock=lambda: now[0]) as bus:
            fd = os.open(bus.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            try:
                tty.setraw(fd)
                serving = next(t for t in threading.enumerate() if t.name == f"emulated-bus-{bus.name}")
                assert serving.ident is not None
                clock_id = time.pthread_getcpuclockid(serving.ident)
                packets, cpu = 0, 0.0
                for k in range(ticks):
                    now[0] += 0.005
                    wave = [round(2048 + 300 * math.sin(math.pi * 0.005 * k + i)) for i in ids]
                    sent = [goals.encode(wave)]
                    if k % 4 == 0:
                        sent.append(feedback)
                    if k % 33 == 0:
                        sent.append(wire_dxl1.encode_instruction(ids[k % len(ids)], wire_dxl1.P1Inst.READ,
                                                                 bytes([65, 1])))
                    for packet in sent:
                        c0 = time.clock_gettime(clock_id)
                        os.write(fd, packet)
                        bus.settle()
                        cpu += time.clock_gettime(clock_id) - c0
                        packets += 1
                        try:
                            while os.read(fd, 4096):
                                pass
                        except BlockingIOError:
                            pass
            finally:
                os.close(fd)
        best = min(best, 1e6 * cpu / packets)
    return best, packets


def fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def report(n: int, rate: float, rows: list[RobotRow], extra: dict[str, float]) -> list[str]:
    lines = [f"### {n} robot{'s' if n > 1 else ''}: load average {extra['load_before']:.2f} before, "
             f"{extra['load_after']:.2f} after; controller CPU {extra['controller_cpu_pct']:.0f} %", "",
             "| robot | target->wire p50 ms | p99 ms | targets | lost | refused | last applied | last ms "
             "| daemon CPU % | emulator CPU % | loop lateness p99 ms | states | state age p99 ms |",
             "|" + "|".join(["---"] * 13) + "|"]
    for r in rows:
        lines.append(f"| {r.name} | {fmt(r.p50_ms)} | {fmt(r.p99_ms)} | {r.sent} | {r.lost} | {r.refused} "
                     f"| {'yes' if r.last_applied else 'NO'} | {fmt(r.last_ms)} | {r.cpu_pct:.1f} "
                     f"| {r.emu_pct:.1f} | {r.late_p99_ms:.2f} | {r.states} | {fmt(r.state_age_p99_ms)} |")
    budget = 1e3 / rate + 2.0
    worst = max((r.p99_ms if r.p99_ms is not None else math.inf) for r in rows)
    p99s = np.array([r.p99_ms for r in rows if r.p99_ms is not None])
    lines += ["", f"- target->wire p99, worst robot {worst:.2f} ms, median robot "
              f"{float(np.median(p99s)) if p99s.size else math.nan:.2f} ms "
              f"({'met' if worst <= budget else 'MISSED'}: goal <= {budget:.2f} ms, a {rate:g} Hz period + 2 ms)",
              f"- the loop's target after the stream is the last target put on "
              f"{sum(r.last_applied for r in rows)}/{len(rows)} robots, on the wire within one stream "
              f"period ({1e3 / SEND_HZ:g} ms) on "
              f"{sum(r.last_ms is not None and r.last_ms <= 1e3 / SEND_HZ for r in rows)}/{len(rows)}; "
              f"lost in the window: {sum(r.lost for r in rows)} of {sum(r.sent for r in rows)}",
              f"- daemon CPU per robot: mean {np.mean([r.cpu_pct for r in rows]):.1f} %, "
              f"emulator {np.mean([r.emu_pct for r in rows]):.1f} %",
              f"- the daemon's CPU by thread, mean over the robots: {thread_breakdown(rows)}"]
    return lines


def thread_breakdown(rows: list[RobotRow]) -> str:
    """'loop (MainThread) 10.2 %, servoflow-bus-bus 4.1 %, ...', largest first."""
    names = {k for r in rows for k in r.threads}
    mean = {k: float(np.mean([r.threads.get(k, 0.0) for r in rows])) for k in names}
    shown = [(k, v) for k, v in sorted(mean.items(), key=lambda kv: -kv[1]) if v >= 0.05]
    return ", ".join(f"{'loop (MainThread)' if k == 'MainThread' else k} {v:.1f} %" for k, v in shown) or "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", default="1,4,8", help="fleet sizes, comma-separated")
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds per fleet")
    p.add_argument("--rate", type=float, default=200.0, help="each daemon's loop rate")
    p.add_argument("--state-hz", type=float, default=50.0, help="each daemon's state publication rate")
    p.add_argument("--realtime", action="store_true", help="the daemons' loops under SCHED_FIFO too")
    p.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO at all, not even the emulators")
    p.add_argument("--shared-emulator", action="store_true",
                   help="one emulator process for every robot's bus (each still on a pty of its own)")
    p.add_argument("--emulator-cost", action="store_true",
                   help="only the emulator's CPU per packet of one robot's traffic (see emulator_cost)")
    args = p.parse_args()
    if args.emulator_cost:
        us, packets = emulator_cost()
        print(f"emulator: {us:.1f} us of CPU per packet (best of 5 runs of {packets} packets: "
              f"{len(JOINTS)} STS3215, 200 goal sync writes/s, 50 feedback reads/s, 6 status reads/s)")
        return
    realtime = (not args.no_realtime, args.realtime and not args.no_realtime)
    print(f"fleet over Zenoh on loopback: {SEND_HZ:g} Hz targets to every robot, {args.rate:g} Hz loops, "
          f"states at {args.state_hz:g} Hz, {args.seconds:g} s measured; {os.cpu_count()} CPUs; "
          f"SCHED_FIFO: emulators {'yes' if realtime[0] else 'no'}, daemons {'yes' if realtime[1] else 'no'}",
          flush=True)
    for n in (int(x) for x in args.robots.split(",")):
        rows, extra = run_fleet(n, args.rate, args.state_hz, args.seconds, realtime, args.shared_emulator)
        print("\n".join(["", *report(n, args.rate, rows, extra)]), flush=True)


if __name__ == "__main__":
    main()
