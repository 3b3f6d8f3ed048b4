"""Leader-arm teleoperation on the emulator with wire timing: servoflow against a plain loop.

A hand-like trajectory (two sines, reversals, pauses) moves six emulated STS3215 leader servos,
snapped to the gear train's detents (29 per turn: the horn moves in 12.4 deg steps, as a
leader arm's readings do); six STS3215 follower servos sit on a second bus. Both buses are
emulated by ``servoflow sim --wire-timing`` (1 Mbps) in a process of its own, raised above the
daemon's threads where permitted, as servos answer from their own CPUs; the hand is a third
process (raised likewise) that turns the leader servos through the emulator's hand socket
(``LINK.hand``, as ``servoflow sim move`` does). Every servo's return delay is set to 0 first
(``--return-delay``), as ``servoflow setup --return-delay 0`` leaves a real bus. In the same run, each against its own emulator:

* servoflow at 250 and 500 Hz: a leader bus (``role = "leader"``) and the follower bus,
  every joint f = 3 Hz, zeta = 1, r = 0, each leader with the default ``smoothing``
  (``--smoothing S`` sets another, 0 none);
* the loop users run today: read the leader, write the follower, 60 times a second, on
  scservo_sdk (GroupSyncRead of Present Position, GroupSyncWrite of Goal Position).

Measured per run:

* latency: from a detent step of the leader (the time the hand process sent the move: the
  servo reads it a little later, so this is conservative) to the end on the wire of the first
  follower goal write carrying the reading that saw it (p50, p99); for servoflow the write's
  return from the driver plus the sync write's wire time, from the follower worker's trace,
  the reading from the leader worker;
* peak jerk of the commanded follower trajectory (deg/s^3): servoflow's commanded angles
  at its ticks, the plain loop's goals at its ticks (third differences over tick times);
* tracking RMS (deg) of the commanded angle against the hand's own (detent-free) trajectory,
  and the designed lag: the RMS of the same chain (prefilter and follower) run offline on the
  detent-free trajectory at the loop rate.
* for servoflow, the share of leader readings that waited more than half a period for the
  tick that took them: reads timed for a tick that ended too late for it.

The leader bus's worker is a thread of the daemon or a process of its own as its ``worker``
setting says (``--leader-worker``; ``auto``, the default: a process, as the config's).

Goals: latency p99 <= 2 loop periods + the leader read's wire time; peak jerk at least 10x
lower than the plain loop's; tracking RMS <= the plain loop's + the designed lag.

    .venv/bin/python bench/teleop.py [--seconds 8] [--rates 250,500] [--smoothing S]
                                     [--leader-worker auto|thread|process] [--realtime]
                                     [--repeat N]

``--realtime`` runs the daemon with ``[daemon] realtime_priority = 10`` (its loop SCHED_FIFO,
workers one below, where permitted), as bench/loop.py and bench/fleet.py can, and as a robot
set up for teleoperation would; without it the daemon keeps the normal scheduler (the default).

``--offline`` runs no emulator: it prints the table the default ``smoothing`` was chosen by,
each prefilter form and time constant on this trajectory and its detents, simulated (reads
jittered by up to 0.3 ms, the follower exact), against the plain loop at exactly 60 Hz.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from servoflow.daemon.workers.forkserver import without_blas_threads

without_blas_threads()
import numpy as np  # noqa: E402

from servoflow.config.loader import parse_config  # noqa: E402
from servoflow.config.settings import LEADER_SMOOTHING_S  # noqa: E402
from servoflow.daemon.base.clock import set_thread_realtime  # noqa: E402
from servoflow.daemon.loop.leader_filter import LeaderFilter  # noqa: E402
from servoflow.daemon.motion.follower import SecondOrderFollower  # noqa: E402
from servoflow.daemon.service.runtime import Daemon  # noqa: E402
from servoflow.daemon.workers.leader_process import LeaderProcessWorker  # noqa: E402
from servoflow.drivers.bus import open_bus  # noqa: E402
from servoflow.drivers.control_table import get_model  # noqa: E402
from servoflow.drivers.sim.emulator.hand import default_socket  # noqa: E402
from servoflow.drivers.units import JointUnits  # noqa: E402
from servoflow.drivers.wire.codec import goal_write_bytes  # noqa: E402

N = 6
BAUD = 1_000_000
DETENT = 360.0 / 29
F, ZETA = 3.0, 1.0
PLAIN_HZ = 60.0
HAND_STEP_S = 0.001
MODEL = get_model("STS3215", "feetech-sts")
UNITS = JointUnits(MODEL, 0.0, False)
ADDR_GOAL, ADDR_PRESENT, ADDR_TORQUE = 42, 56, 40
# SCHED_FIFO priority of the emulator's threads, above the daemon's loop (10) and workers
# (9): servos answer from their own CPU and are never preempted by the host.
EMULATOR_PRIORITY = 20
WARMUP_S = 1.0             # dropped from jerk and tracking: the follower catching up from rest
# The daemon's loop ticks this long before the hand starts to move, as a person picks the
# leader up once the daemon runs: the loop's first ticks after its start (which, driven
# by this script, begin late on the schedule the start set) are not teleoperation.
SETTLE_S = 0.5


def hand(t: float, k: int) -> float:
    """Joint k's hand trajectory (deg): two sines, a pause each few seconds."""
    pause = 0.5 * (1 + math.tanh(8 * math.sin(2 * math.pi * 0.15 * t + k)))
    return pause * (40 * math.sin(2 * math.pi * 0.4 * t + k) + 15 * math.sin(2 * math.pi * 1.1 * t + 2 * k))


def detented(angle: float) -> float:
    """The angle a detented leader reads, on a whole tick (what the hand socket is sent)."""
    return UNITS.from_ticks(UNITS.to_ticks(round(angle / DETENT) * DETENT))


def read_wire_s(return_delay_us: int = 0) -> float:
    """One Feetech sync read of N servos at BAUD: request 8 + N bytes, N replies of 8, each
    after the servo's return delay (the line is the read's until the last reply is in)."""
    return ((8 + N) + 8 * N) * 10.0 / BAUD + N * return_delay_us * 1e-6


def write_wire_s() -> float:
    return goal_write_bytes("feetech-sts", N) * 10.0 / BAUD


# -- the emulator and the hand, each a process of its own ----------------------------------------

@contextlib.contextmanager
def emulator(config_path: Path, links: list[Path]) -> Iterator[subprocess.Popen[bytes]]:
    """``servoflow sim --config --wire-timing`` until the block ends, once its links and hand
    sockets are there; its threads raised to EMULATOR_PRIORITY where permitted."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from servoflow.daemon.cli.main import main; sys.exit(main())",
         "sim", "--config", str(config_path), "--wire-timing"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30.0
        while not all(p.exists() and Path(default_socket(p)).exists() for p in links):
            if proc.poll() is not None or time.monotonic() > deadline:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                raise RuntimeError(f"servoflow sim did not come up: {err.strip()}")
            time.sleep(0.05)
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def set_return_delay(link: Path, us: int) -> None:
    """Every emulated servo on ``link`` gets a Return Delay Time of ``us`` microseconds, as
    ``servoflow setup --return-delay`` leaves a real bus."""
    bus = open_bus("feetech-sts", str(link), BAUD, models={k: MODEL.name for k in range(1, N + 1)})
    try:
        for k in range(1, N + 1):
            with bus.eeprom_session(k) as session:
                session.write("return_delay_time", us // 2)
    finally:
        bus.close()


def raise_threads(pid: int, priority: int) -> bool:
    """Every thread of process ``pid`` under SCHED_FIFO at ``priority``; whether any took it."""
    done = False
    for task in Path(f"/proc/{pid}/task").glob("*"):
        done = set_thread_realtime(priority, int(task.name)) or done
    return done


def move_hand(path: str, ready: Any, go: Any, stop: Any, out: Any) -> None:
    """The hand (child process): turns leader servo k + 1 along ``detented(hand(t, k))``
    through the hand socket at ``path``, checking every HAND_STEP_S; hands back t0 and the
    (send time, joint, angle) of every detent step."""
    steps: list[tuple[float, int, float]] = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.connect(path)
        replies = sock.makefile("rb")
        ready.set()
        go.wait()
        t0 = time.monotonic()
        last = [math.nan] * N
        while not stop.is_set():
            now = time.monotonic()
            for k in range(N):
                a = detented(hand(now - t0, k))
                if a != last[k]:
                    sent = time.monotonic()
                    sock.sendall(b'{"op":"move","id":%d,"deg":%r}\n' % (k + 1, a))
                    if b'"ok":true' not in replies.readline():
                        raise RuntimeError(f"hand move of servo {k + 1} refused")
                    steps.append((sent, k, a))
                    last[k] = a
            time.sleep(HAND_STEP_S)
    out.put((t0, steps))


class Hand:
    """:func:`move_hand` in a child process, connected before the run starts."""

    def __init__(self, hand_link: Path) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.ready, self.go, self._stop, self._out = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue()
        self.proc = ctx.Process(target=move_hand, name="teleop-hand", daemon=True,
                                args=(default_socket(hand_link), self.ready, self.go, self._stop, self._out))
        self.t0 = math.nan
        self.steps: list[tuple[float, int, float]] = []

    def connect(self) -> None:
        self.proc.start()
        if not self.ready.wait(30.0):
            raise RuntimeError("the hand process did not connect to the hand socket")

    def start(self) -> None:
        self.go.set()

    def stop(self) -> None:
        """End the moves and take the steps made."""
        self._stop.set()
        self.t0, self.steps = self._out.get(timeout=30.0)
        self.proc.join(5.0)

    def close(self) -> None:
        """End the process, whatever state the run left it in."""
        self._stop.set()
        self.go.set()
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.terminate()


@contextlib.contextmanager
def rig(tmp: Path, config_text: str, return_delay_us: int) -> Iterator[Hand]:
    """The emulator for ``config_text`` with every servo's return delay set, and a connected
    hand, both in processes of their own."""
    path = tmp / "teleop.toml"
    path.write_text(config_text)
    links = [tmp / "arm", tmp / "hand"]
    with emulator(path, links) as proc:
        for link in links:
            set_return_delay(link, return_delay_us)
        h = Hand(tmp / "hand")
        h.connect()
        # after the hand connected: the thread serving it is the emulator's too. The hand
        # stands in for a person, never held up by the host: a move sent late would count
        # the host's delay as the daemon's latency
        raise_threads(proc.pid, EMULATOR_PRIORITY)
        if h.proc.pid is not None:
            raise_threads(h.proc.pid, EMULATOR_PRIORITY)
        try:
            yield h
        finally:
            h.close()


@dataclass
class Result:
    label: str
    period: float
    latencies: np.ndarray       # per detent step: (step -> write on the wire, step -> its reading)
    jerk: float
    rms: float
    lag_rms: float
    late: float = math.nan      # share of leader readings that waited over half a period for a tick
    reads: str = ""             # the leader worker's reads: per second, duration p50/p99/max


def pooled(runs: list[Result]) -> Result:
    """Repeated runs of one loop as one: every detent step's latency together (one run times
    under 200 steps, too few for a p99 of its own), the median of the runs' peak jerks and
    tracking RMS (the same trajectory each time)."""
    first = runs[0]
    return Result(first.label, first.period, np.concatenate([r.latencies for r in runs]),
                  float(np.median([r.jerk for r in runs])), float(np.median([r.rms for r in runs])),
                  first.lag_rms, float(np.mean([r.late for r in runs])), "; ".join(r.reads for r in runs))


def tracking(t: np.ndarray, commanded: np.ndarray, t0: float) -> float:
    """RMS (deg) of commanded (held between ticks) against the hand's trajectory, on a 1 kHz grid."""
    grid = np.arange(t[0], t[-1], 0.001)
    held = commanded[np.searchsorted(t, grid, side="right") - 1]
    truth = np.array([[hand(g - t0, k) for k in range(N)] for g in grid])
    return float(np.sqrt(np.mean((held - truth) ** 2)))


def peak_jerk(t: np.ndarray, y: np.ndarray) -> float:
    j = y
    for _ in range(3):
        j = np.gradient(j, t, axis=0)
    return float(np.max(np.abs(j[3:-3])))


def designed_lag(rate: float, seconds: float, smoothing: float) -> float:
    """RMS of the configured chain -- the leader prefilter, then the follower -- on the
    detent-free trajectory read at ``rate``."""
    prefilter = LeaderFilter([smoothing] * N, [None] * N)
    f = SecondOrderFollower([F] * N, [ZETA] * N, [0.0] * N, 0.0, integrator="exact")
    t = np.arange(0.0, seconds, 1.0 / rate)
    x = np.array([[hand(s, k) for k in range(N)] for s in t])
    f.reset(x[0], x[0], 0.0)
    y = np.array([f.update(1.0 / rate, [prefilter.update(k, xi[k], s) for k in range(N)])
                  for s, xi in zip(t, x)])
    return float(np.sqrt(np.mean((y - x) ** 2)))


def latencies(steps: list[tuple[float, int, float]], reads: list[tuple[float, dict[int, int]]],
              writes: list[tuple[float, float]], extra: float) -> np.ndarray:
    """Per detent step: the first read that saw it, then the first write carrying that read."""
    out = []
    read_t = np.array([r[0] for r in reads])
    # A write that carries no new target has no stamp (NaN); as the newest target it carries
    # is the one before, the running maximum stands in for it, which also keeps the stamps
    # sorted for the search below (NaNs in the middle would send it astray).
    stamps = np.nan_to_num(np.fmax.accumulate(np.array([w[0] for w in writes], dtype=float)), nan=-np.inf)
    for t_step, k, angle in steps:
        want = int(UNITS.to_ticks(angle))
        i = int(np.searchsorted(read_t, t_step))
        while i < len(reads) and abs(reads[i][1].get(k + 1, -10) - want) > 1:
            i += 1
        if i >= len(reads):
            continue
        j = int(np.searchsorted(stamps, reads[i][0]))
        if j < len(writes):
            out.append((writes[j][1] + extra - t_step, reads[i][0] - t_step))
    return np.array(out).reshape(-1, 2)


def late_share(reads: list[tuple[float, float, bool]], ticks: np.ndarray, period: float) -> float:
    """The share of readings the loop took more than half a period after they were read:
    they missed the tick they were timed for. Per reading: its read time, when it was handed
    on, and whether that was by the loop thread (a worker process's reading, taken in the
    tick) or by a worker thread (into the inbox: the next tick takes it)."""
    at = np.array([r[0] for r in reads])
    took = np.array([r[1] for r in reads])
    by_thread = np.array([not r[2] for r in reads], dtype=bool)
    # a worker thread's reading is taken by the first tick after it (none after it: NaN)
    after = np.append(ticks, math.nan)[np.searchsorted(ticks, took[by_thread])]
    took[by_thread] = after
    waits = (took - at)[~np.isnan(took)]
    return float(np.mean(waits > period / 2)) if len(waits) else math.nan


def config_text(tmp: Path, rate: float, smoothing: float, leader_worker: str = "auto",
                realtime_priority: int = 0) -> str:
    joints = "".join(f"""
[[joint]]
name = "j{k}"
bus = "arm"
id = {k}
model = "STS3215"
min = -150.0
max = 150.0
f = {F}
zeta = {ZETA}
r = 0.0

[[leader]]
joint = "j{k}"
bus = "hand"
id = {k}
model = "STS3215"
smoothing = {smoothing}
""" for k in range(1, N + 1))
    return f"""
[daemon]
rate_hz = {rate}
stale_after = 0.3
realtime_priority = {realtime_priority}
control_socket = "{tmp}/ctl.sock"

[[bus]]
name = "arm"
protocol = "feetech-sts"
port = "{tmp}/arm"
baudrate = {BAUD}
feedback_hz = 20

[[bus]]
name = "hand"
protocol = "feetech-sts"
port = "{tmp}/hand"
baudrate = {BAUD}
role = "leader"
worker = "{leader_worker}"
{joints}"""


def run_servoflow(rate: float, seconds: float, smoothing: float, return_delay_us: int,
                  leader_worker: str = "auto", realtime_priority: int = 0) -> Result:
    with tempfile.TemporaryDirectory(prefix="sf-teleop-") as d:
        tmp = Path(d)
        text = config_text(tmp, rate, smoothing, leader_worker, realtime_priority)
        with rig(tmp, text, return_delay_us) as h:
            config = parse_config(text, "teleop.toml")
            daemon = Daemon(config, bus_options={"margin_s": 0.05})
            ticks: list[tuple[float, np.ndarray]] = []
            reads: list[tuple[float, dict[int, int]]] = []
            handed: list[tuple[float, float, bool]] = []  # (read time, handed on, by the loop thread)
            daemon.start()
            try:
                loop = daemon.loop
                assert loop is not None
                leaders = loop.leaders
                original = leaders.on_read

                def on_read(lb: Any, positions: Any, at: float) -> None:
                    reads.append((at, dict(positions)))
                    handed.append((at, time.monotonic(), threading.current_thread() is threading.main_thread()))
                    original(lb, positions, at)

                leaders.on_read = on_read  # type: ignore[method-assign]
                worker = loop.workers["arm"]
                worker.enable_trace(200_000)
                loop.tick_observers.append(lambda now: ticks.append((now, loop.commanded.copy())))
                settled = time.monotonic() + SETTLE_S
                while time.monotonic() < settled:
                    loop.tick()
                h.start()
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    loop.tick()
                h.stop()
                writes = worker.take_trace()
                reader = leaders.buses[0].worker
                kind = "process" if isinstance(reader, LeaderProcessWorker) else "thread"
                took = reader.read_time.summary()
                read_stats = (f"{reader.rate:.0f}/s, {took.p50 * 1e3:.2f}/{took.p99 * 1e3:.2f}/"
                              f"{took.max * 1e3:.2f} ms")
                if kind == "process":
                    read_stats += (f", ticks that waited for their reading: got it {reader.late_taken}, "
                                   f"in vain {reader.late_missed}")
            finally:
                daemon.shutdown()
    t = np.array([x[0] for x in ticks])
    y = np.array([x[1] for x in ticks])
    keep = t > h.t0 + WARMUP_S
    lat = latencies(h.steps, reads, writes, write_wire_s())
    return Result(f"servoflow {rate:g} Hz (leader {kind})", 1.0 / rate, lat, peak_jerk(t[keep], y[keep]),
                  tracking(t[keep], y[keep], h.t0), designed_lag(rate, seconds, smoothing),
                  late_share([r for r in handed if r[0] > h.t0 + WARMUP_S], t, 1.0 / rate), read_stats)


def run_plain(seconds: float, return_delay_us: int) -> Result:
    import scservo_sdk as scs

    with tempfile.TemporaryDirectory(prefix="sf-teleop-") as d:
        tmp = Path(d)
        with rig(tmp, config_text(tmp, PLAIN_HZ, 0.0), return_delay_us) as h:
            ports = {}
            try:
                for name in ("arm", "hand"):
                    port = scs.PortHandler(str(tmp / name))
                    port.openPort()
                    port.setBaudRate(BAUD)
                    ports[name] = port
                packet = scs.protocol_packet_handler()
                for k in range(1, N + 1):
                    packet.write1ByteTxRx(ports["hand"], k, ADDR_TORQUE, 0)
                    packet.write1ByteTxRx(ports["arm"], k, ADDR_TORQUE, 1)
                read = scs.GroupSyncRead(ports["hand"], packet, ADDR_PRESENT, 2)
                write = scs.GroupSyncWrite(ports["arm"], packet, ADDR_GOAL, 2)
                for k in range(1, N + 1):
                    read.addParam(k)
                h.start()
                ticks: list[tuple[float, np.ndarray]] = []
                reads: list[tuple[float, dict[int, int]]] = []
                writes: list[tuple[float, float]] = []
                goal = np.zeros(N)
                deadline = time.monotonic()
                end = deadline + seconds
                while deadline < end:
                    deadline += 1.0 / PLAIN_HZ
                    time.sleep(max(0.0, deadline - time.monotonic()))
                    read.txRxPacket()
                    got = {k: read.getData(k, ADDR_PRESENT, 2) for k in range(1, N + 1)
                           if read.isAvailable(k, ADDR_PRESENT, 2)}
                    t_read = time.monotonic()
                    reads.append((t_read, got))
                    write.clearParam()
                    for k, ticks_k in got.items():
                        goal[k - 1] = UNITS.from_ticks(ticks_k)
                        write.addParam(k, [ticks_k & 0xFF, ticks_k >> 8])
                    write.txPacket()
                    t_write = time.monotonic()
                    writes.append((t_read, t_write))
                    ticks.append((t_write, goal.copy()))
                h.stop()
            finally:
                for port in ports.values():
                    port.closePort()
    t = np.array([x[0] for x in ticks])
    y = np.array([x[1] for x in ticks])
    keep = t > h.t0 + WARMUP_S
    lat = latencies(h.steps, reads, writes, write_wire_s())
    return Result(f"plain scservo_sdk loop {PLAIN_HZ:g} Hz", 1.0 / PLAIN_HZ, lat,
                  peak_jerk(t[keep], y[keep]), tracking(t[keep], y[keep], h.t0), 0.0)


# -- the offline run that chose the prefilter (--offline) -----------------------------------------

OFFLINE_JITTER_S = 0.0003     # reads later than their period by up to this, uniformly (seeded)


def first_order(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """A first-order low-pass over the same intervals, for comparison (reading held from the
    previous read on, as the daemon's filter takes it)."""
    x, out = u[0].copy(), [u[0].copy()]
    for i in range(1, len(t)):
        x = u[i] + (x - u[i]) * math.exp(-(t[i] - t[i - 1]) / tau)
        out.append(x.copy())
    return np.array(out)


def second_order(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """The daemon's own prefilter (LeaderFilter) over the reads at ``t``."""
    f = LeaderFilter([tau] * N, [None] * N)
    return np.array([[f.update(k, float(ui[k]), float(s)) for k in range(N)] for s, ui in zip(t, u)])


def offline_chain(rate: float, seconds: float, form: str, tau: float, detents: bool) -> tuple[np.ndarray, np.ndarray]:
    """Tick times and commanded angles: reads at ``rate`` (jittered), prefilter, follower."""
    rng = np.random.default_rng(1)
    t = np.arange(0.0, seconds, 1.0 / rate)
    if detents:
        t = t + rng.uniform(0.0, OFFLINE_JITTER_S, len(t))
    u = np.array([[detented(hand(s, k)) if detents else hand(s, k) for k in range(N)] for s in t])
    x = u if tau == 0 else (first_order if form == "first" else second_order)(t, u, tau)
    f = SecondOrderFollower([F] * N, [ZETA] * N, [0.0] * N, 0.0, integrator="exact")
    f.reset(x[0], x[0], 0.0)
    y = np.array([x[0], *(f.update(t[i] - t[i - 1], x[i]) for i in range(1, len(t)))])
    return t, y


def offline(rates: list[float], seconds: float) -> None:
    """Peak jerk, tracking RMS and designed lag of each prefilter form and time constant on
    the bench's trajectory, against the plain loop at exactly PLAIN_HZ."""
    tp = np.arange(0.0, seconds, 1.0 / PLAIN_HZ)
    yp = np.array([[detented(hand(s, k)) for k in range(N)] for s in tp])
    keep = tp > WARMUP_S
    plain_jerk = peak_jerk(tp[keep], yp[keep])
    print(f"plain loop at {PLAIN_HZ:g} Hz, simulated: peak jerk {plain_jerk:.3g} deg/s³, "
          f"tracking RMS {tracking(tp[keep], yp[keep], 0.0):.2f} deg\n")
    print("| rate | prefilter | tau | peak jerk | vs plain | tracking RMS | designed lag |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    choices = [("none", 0.0), *(("first", s) for s in (0.02, 0.03, 0.05, 0.07)),
               *(("second", s) for s in (0.01, 0.015, 0.02, 0.025, 0.03))]
    for rate in rates:
        for form, tau in choices:
            t, y = offline_chain(rate, seconds, form, tau, detents=True)
            keep = t > WARMUP_S
            jerk = peak_jerk(t[keep], y[keep])
            t2, y2 = offline_chain(rate, seconds, form, tau, detents=False)
            truth = np.array([[hand(s, k) for k in range(N)] for s in t2])
            lag = float(np.sqrt(np.mean((y2 - truth) ** 2)))
            print(f"| {rate:g} Hz | {form} | {tau:g} s | {jerk:.3g} deg/s³ | {plain_jerk / jerk:.1f}x | "
                  f"{tracking(t[keep], y[keep], 0.0):.2f} deg | {lag:.2f} deg |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--rates", default="250,500")
    p.add_argument("--smoothing", type=float, default=LEADER_SMOOTHING_S,
                   help=f"every leader's smoothing (s; default {LEADER_SMOOTHING_S:g}, the config's; 0: none)")
    p.add_argument("--return-delay", type=int, default=0, metavar="US",
                   help="every servo's Return Delay Time (us; default 0, as `servoflow setup "
                   "--return-delay 0` leaves a bus; the STS3215's factory value is 500)")
    p.add_argument("--leader-worker", choices=("auto", "thread", "process"), default="auto",
                   help="the leader bus's `worker` setting (default auto: a process, as the config's)")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs of each loop, in turn; the latency percentiles pool every run's steps")
    p.add_argument("--realtime", action="store_true",
                   help="the daemon with `realtime_priority = 10` (SCHED_FIFO where permitted, as a "
                   "robot tuned for teleop runs it; the plain loop stays a normal process)")
    p.add_argument("--offline", action="store_true",
                   help="no emulator: the prefilter forms and time constants on this trajectory, simulated")
    args = p.parse_args(argv)
    if args.offline:
        offline([float(r) for r in args.rates.split(",")], args.seconds)
        return 0
    load = os.getloadavg()
    priority = 10 if args.realtime else 0
    rates = [float(r) for r in args.rates.split(",")]
    runs: list[list[Result]] = [[] for _ in range(1 + len(rates))]
    for _ in range(args.repeat):
        runs[0].append(run_plain(args.seconds, args.return_delay))
        for i, rate in enumerate(rates):
            runs[1 + i].append(run_servoflow(rate, args.seconds, args.smoothing, args.return_delay,
                                             args.leader_worker, priority))
    plain, *rows = [pooled(r) for r in runs]
    if args.repeat > 1:
        print(f"{args.repeat} runs each, in turn; latency over all their detent steps; jerk and RMS the "
              "runs' medians; latency p99 of each run: "
              + "; ".join(f"{r[0].label}: " + ", ".join(f"{np.percentile(x.latencies[:, 0], 99) * 1e3:.2f}"
                                                         for x in r) for r in runs) + " ms\n")
    print("| loop | latency p50 | latency p99 | goal p99 <= | peak jerk | jerk vs plain | tracking RMS | goal RMS <= |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in [plain, *rows]:
        goal = f"{(2 * r.period + read_wire_s(args.return_delay)) * 1e3:.2f} ms" if r is not plain else ""
        rms_goal = f"{plain.rms + r.lag_rms:.2f} deg" if r is not plain else ""
        ratio = f"{plain.jerk / r.jerk:.0f}x lower" if r is not plain else ""
        print(f"| {r.label} | {np.percentile(r.latencies[:, 0], 50) * 1e3:.2f} ms | "
              f"{np.percentile(r.latencies[:, 0], 99) * 1e3:.2f} ms | {goal} | {r.jerk:.3g} deg/s³ | {ratio} | "
              f"{r.rms:.2f} deg | {rms_goal} |")
    print("\nwhere the latency goes (p50 / p99, ms): detent step -> the leader read that saw it returned; "
          "that read -> the goal write carrying it on the wire")
    for r in [plain, *rows]:
        seen, rest = r.latencies[:, 1], r.latencies[:, 0] - r.latencies[:, 1]
        print(f"  {r.label}: {np.percentile(seen, 50) * 1e3:.2f} / {np.percentile(seen, 99) * 1e3:.2f}; "
              f"{np.percentile(rest, 50) * 1e3:.2f} / {np.percentile(rest, 99) * 1e3:.2f}"
              + (f"; readings that waited over half a period for their tick: {r.late * 100:.1f} %; "
                 f"leader reads (per second, duration p50/p99/max) {r.reads}"
                 if r is not plain else ""))
    smoothing = (f"leader smoothing {args.smoothing:g} s (critically damped prefilter)" if args.smoothing > 0
                 else "no leader smoothing")
    print(f"\n{args.seconds:g} s per run, {N} leader + {N} follower STS3215 at {BAUD} bit/s, wire timing, "
          f"emulator and hand in processes of their own; detents {DETENT:.1f} deg; {smoothing}; "
          f"follower f = {F:g} Hz, zeta = {ZETA:g}, r = 0; "
          f"return delay {args.return_delay} us; "
          f"daemon {'SCHED_FIFO 10 where permitted' if args.realtime else 'normal scheduling'}; "
          f"leader read wire time {read_wire_s(args.return_delay) * 1e3:.2f} ms, goal write {write_wire_s() * 1e3:.2f} ms; "
          f"{len(plain.latencies)} / {', '.join(str(len(r.latencies)) for r in rows)} detent steps timed; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start, "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} at the end.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
