"""Control-loop benchmark on the emulator: 12 servos on 2 buses at 250, 500 and 1000 Hz.

For each rate, in one run:

* a bare Python loop sleeping to the same absolute deadlines (the same ``RealClock`` the
  daemon uses, so the comparison isolates what the loop's work costs), and the same with a
  plain ``time.sleep(deadline - now)`` for reference;
* the whole daemon (inputs, control loop, bus workers, vendor SDK drivers) driving two
  emulated buses (6 Dynamixel XL430 on Protocol 2.0, 6 Feetech STS3215) on pseudo-terminals,
  fed 100 UDP datagrams per second carrying all 12 targets.

Measured: achieved rate, tick lateness p50/p99/max, CPU (process CPU time over wall time),
end-to-end latency from a UDP datagram leaving the sender to the sync write that first
carries it returning from the driver (all of its bytes handed to the port), and RSS of the
daemon (the bench process). The emulator and the UDP sender run in processes of their own, as
servos and a teleop rig are outside the daemon on a robot. Goals: lateness p99 at most 1.5x the bare loop's, end-to-end p99 at most
one period + 1 ms, RSS under 80 MB.

Where permitted (root or CAP_SYS_NICE) the loop threads -- the bare loop's and the daemon's --
run under SCHED_FIFO as the daemon's ``RealClock`` does on a robot, the bus workers one step
below, and the emulator above both, as servos answer from their own CPU and are never
preempted by the host; ``--no-realtime`` keeps every thread a normal one.

    .venv/bin/python bench/loop.py [--seconds 4] [--rates 250,500,1000] [--repeat 3] [--no-realtime]

With ``--subscribers N`` each rate runs the daemon in ``--repeat`` pairs of runs, without and
with state readers: N TCP clients subscribed to the joint state at 100 Hz and one UDP output
at the loop rate, all read by a process of their own. Reported: loop lateness p99 of each
run, and over all ticks of the runs of each kind pooled (goal: with readers within 1.1x of
without; a single run's p99 rests on a few dozen ticks and moves with the host) and the state's age when delivered, from the
feedback read it reports (its ``time``) to the reader's receipt, p50/p99 (goal: p99 at most
the feedback period + 2 ms), and the part of it from the tick that made the state to the
receipt (the state's youngest ``present_age`` is the rest: how old the read was at the tick).

    .venv/bin/python bench/loop.py --subscribers 8 --rates 500
"""
from __future__ import annotations

import argparse
import bisect
import json
import math
import multiprocessing
import os
import resource
import socket
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from servoflow.daemon.workers.forkserver import without_blas_threads

without_blas_threads()      # as the servoflow command does: the daemon's fork server is forked
import numpy as np  # noqa: E402

from servoflow.config.schema import BusConfig, DaemonConfig, InputConfig, JointConfig, OutputConfig, RobotConfig
from servoflow.daemon.base.clock import RealClock, set_thread_realtime
from servoflow.daemon.base.latency import LatencyStats
from servoflow.daemon.cli.demo_cmd import EmulatorProcess
from servoflow.daemon.service.runtime import Daemon

SEND_HZ = 100.0
SUBSCRIBER_HZ = 100.0
EMULATOR_PRIORITY = 20     # above the daemon's loop (10) and workers (9): servos are not preempted
WARMUP_S = 1.0


@dataclass
class Row:
    label: str
    rate: float
    achieved: float
    p50_us: float
    p99_us: float
    max_us: float
    overruns: int
    cpu_pct: float
    e2e_p50_ms: float | None = None
    e2e_p99_ms: float | None = None
    rss_mb: float | None = None
    pss_mb: float | None = None
    lateness: LatencyStats | None = None     # the run's samples (pooled over runs by --subscribers)


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _worker_pids(loop: Any) -> list[int]:
    """The bus worker processes and the fork server that forks them (part of the daemon)."""
    pids = [pid for w in loop.workers.values() if (pid := getattr(w, "pid", None)) is not None]
    server = getattr(getattr(loop, "forkserver", None), "pid", None)
    return pids + [server] if pids and server is not None else pids


def daemon_cpu_seconds(loop: Any) -> float:
    """CPU time of the daemon: this process and its bus worker processes (if any)."""
    total = time.process_time()
    tick = os.sysconf("SC_CLK_TCK")
    for pid in _worker_pids(loop):
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick    # utime + stime
    return total


def smaps_mb(pid: int | str, key: str) -> float:
    with open(f"/proc/{pid}/smaps_rollup") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def daemon_memory_mb(loop: Any) -> tuple[float, float]:
    """(RSS summed over the daemon's processes, PSS summed): RSS counts the pages the worker
    processes share with the daemon (the interpreter, numpy) once per process; PSS splits
    shared pages between their users, so its sum is what the service costs in memory."""
    pids: list[int | str] = ["self", *_worker_pids(loop)]
    return sum(smaps_mb(p, "Rss") for p in pids), sum(smaps_mb(p, "Pss") for p in pids)


def bare_loop(rate: float, seconds: float, *, plain: bool, realtime: bool = True) -> Row:
    """Sleep to absolute deadlines and do nothing else."""
    period = 1.0 / rate
    clock = RealClock() if realtime else RealClock(realtime_priority=None)
    if not plain:
        clock.prepare_thread()
    n = int(seconds * rate)
    late = np.empty(n)
    t0 = time.monotonic() + 0.01
    cpu0 = time.process_time()
    k = 0
    for i in range(n):
        deadline = t0 + k * period
        if plain:
            remaining = deadline - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
        else:
            clock.sleep_until(deadline)
        now = time.monotonic()
        late[i] = now - deadline
        k = max(k + 1, int((now - t0) / period) + 1)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    clock.release_threads()
    late_us = late * 1e6
    label = "bare loop, time.sleep" if plain else "bare loop, RealClock"
    return Row(label, rate, n / wall, *np.percentile(late_us, [50, 99]).tolist(), float(late_us.max()),
               0, 100.0 * cpu / wall)


def robot_config(rate: float, workdir: Path, udp_port: int, *, worker: str = "auto",
                 input_service: str = "auto", tcp_port: int | None = None,
                 output_port: int | None = None) -> RobotConfig:
    buses = (
        BusConfig(name="dxl", protocol="dynamixel2", port=str(workdir / "dxl"), baudrate=1_000_000,
                  feedback_hz=50.0, worker=worker),
        BusConfig(name="sts", protocol="feetech-sts", port=str(workdir / "sts"), baudrate=1_000_000,
                  feedback_hz=50.0, worker=worker),
    )
    joints = []
    for k in range(6):
        joints.append(JointConfig(name=f"d{k}", bus="dxl", id=k + 1, model="XL430-W250", min=-120.0,
                                  max=120.0, f=2.0, zeta=0.5, r=1.0))
    for k in range(6):
        joints.append(JointConfig(name=f"s{k}", bus="sts", id=k + 1, model="STS3215", min=-120.0,
                                  max=120.0, f=2.0, zeta=0.7, r=0.0))
    return RobotConfig(
        daemon=DaemonConfig(rate_hz=rate, control_socket=str(workdir / "control.sock"),
                            input_service=input_service),
        buses=buses,
        joints=tuple(joints),
        inputs=(InputConfig(type="udp", bind=f"127.0.0.1:{udp_port}", name="udp"),
                *([InputConfig(type="tcp", bind=f"127.0.0.1:{tcp_port}", name="tcp", max_connections=64)]
                  if tcp_port is not None else [])),
        outputs=(OutputConfig(type="udp", to=f"127.0.0.1:{output_port}", rate_hz=rate, name="plot"),)
        if output_port is not None else (),
    )


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SEQ_JOINT = "s5"    # carries the datagram's sequence number in its target, for matching


def seq_value(k: int) -> float:
    return (k % 9000) / 100.0 - 45.0


def seq_of(value: float) -> int:
    return round((value + 45.0) * 100.0)


class RecordingInbox:
    """Wraps the daemon's inbox: remembers the receive time of each datagram by sequence."""

    def __init__(self, inbox: object) -> None:
        self.received: dict[int, float] = {}
        original = inbox.put  # type: ignore[attr-defined]

        def put(msg: object) -> None:
            value = msg.targets.get(SEQ_JOINT)  # type: ignore[attr-defined]
            if value is not None:
                self.received[seq_of(value)] = msg.received  # type: ignore[attr-defined]
            original(msg)

        inbox.put = put  # type: ignore[attr-defined]


def raise_emulator(priority: int) -> bool:
    """Give the emulator's threads real-time priority where permitted: it stands in for
    servos, whose replies come from their own CPU on time; on a loaded 2-core host its
    replies would otherwise wait for a CPU and show up as bus latency of the daemon."""
    done = False
    for child in multiprocessing.active_children():
        if child.name == "servoflow-emulator" and child.pid is not None:
            for task in Path(f"/proc/{child.pid}/task").glob("*"):
                done = set_thread_realtime(priority, int(task.name)) or done
    return done


def send_stream(port: int, names: list[str], ready: Any, go: Any, stop: Any, out: Any) -> None:
    """The UDP sender (child process): SEND_HZ datagrams with all targets, the sequence
    number riding in SEQ_JOINT's; hands back the send time of each at the end."""
    sent: list[float] = []
    ready.set()
    go.wait()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            t = time.monotonic() - t0
            targets = {n: round(40.0 * math.sin(2 * math.pi * 0.5 * t + i), 3) for i, n in enumerate(names)}
            targets[SEQ_JOINT] = seq_value(k)
            payload = json.dumps({"targets": targets}).encode()
            sent.append(time.monotonic())   # CLOCK_MONOTONIC: the same clock in every process
            try:
                sock.sendto(payload, ("127.0.0.1", port))
            except OSError:                 # the daemon not listening (yet): lost, as UDP goes
                pass
            k += 1
            stop.wait(max(0.0, t0 + k / SEND_HZ - time.monotonic()))
    out.send(sent)


class ChildProcess:
    """``target(*args, ready, go, stop, out)`` in a spawned process, started and waited for
    until it is ready; :meth:`finish` lets it go (if it did not yet), stops it and returns
    what it sent back."""

    def __init__(self, target: Any, name: str, *args: Any) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.ready, self.go, self.stop = ctx.Event(), ctx.Event(), ctx.Event()
        self._out, child_end = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=target, name=name, daemon=True,
                                 args=(*args, self.ready, self.go, self.stop, child_end))
        self._proc.start()
        if not self.ready.wait(30.0):
            self._proc.kill()
            raise RuntimeError(f"the {name} process did not come up")

    def finish(self) -> Any:
        self.go.set()
        self.stop.set()
        result = self._out.recv() if self._out.poll(10.0) else []
        self._proc.join(5.0)
        return result


class SenderProcess:
    """The target stream from a process of its own, as a teleop rig or animation tool is:
    in the daemon's process it would compete for the daemon's interpreter lock and CPU,
    which no real sender does. Started (and its imports done) before the daemon; sends from
    ``go`` until the context exits, then ``sent`` holds the send times by sequence number."""

    def __init__(self, port: int, names: list[str]) -> None:
        self.child = ChildProcess(send_stream, "servoflow-bench-sender", port, names)
        self.go = self.child.go
        self.sent: list[float] = []

    def __enter__(self) -> SenderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.sent = self.child.finish()


def state_ages(state: dict[str, Any], now: float) -> tuple[float, float] | None:
    """(age, delivery) of a state received at Unix time ``now``: age from its ``time``
    (the newest feedback read it reports), delivery from the tick that made it (its
    youngest ``present_age`` is how old that read was at the tick)."""
    if state["time"] is None:
        return None
    age = now - state["time"]
    youngest = min((j["present_age"] for j in state["joints"].values() if j["present_age"] is not None),
                   default=0.0)
    return age, age - youngest


def read_states(tcp_port: int, n: int, udp_port: int, ready: Any, go: Any, stop: Any, out: Any) -> None:
    """The state readers (child process): ``n`` TCP subscribers at SUBSCRIBER_HZ and the UDP
    output's receiver; hands back each state's (age, delivery) at receipt (state_ages)."""
    import selectors

    ages: list[tuple[float, float]] = []
    sel = selectors.DefaultSelector()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", udp_port))
    udp.setblocking(False)
    sel.register(udp, selectors.EVENT_READ, -1)
    ready.set()
    go.wait()
    clients = []
    for _ in range(n):
        for _attempt in range(200):
            try:
                c = socket.create_connection(("127.0.0.1", tcp_port), timeout=5.0)
                break
            except OSError:
                time.sleep(0.05)
        c.sendall(json.dumps({"subscribe": "state", "rate_hz": SUBSCRIBER_HZ}).encode() + b"\n")
        c.setblocking(False)
        clients.append(c)
        sel.register(c, selectors.EVENT_READ, len(clients) - 1)
    # What came, stamped on receipt; decoded at the end, so decoding one client's states
    # does not delay the receipt of the next one's.
    received: list[tuple[float, int, bytes]] = []     # (time, client or -1 for UDP, bytes)
    while not stop.is_set():
        for key, _mask in sel.select(0.1):
            sock = key.fileobj
            try:
                while data := sock.recv(262144):  # type: ignore[union-attr]
                    received.append((time.time(), key.data, data))
            except BlockingIOError:
                pass
    pending = [b""] * n
    for now, who, data in received:
        if who < 0:
            states = [json.loads(data)["state"]]
        else:
            *lines, pending[who] = (pending[who] + data).split(b"\n")
            states = [msg["state"] for msg in map(json.loads, lines) if "state" in msg]
        ages.extend(a for a in (state_ages(s, now) for s in states) if a is not None)
    out.send(ages)


class ReaderProcess:
    """The state readers in a process of their own (as clients are outside the daemon)."""

    def __init__(self, tcp_port: int, n: int, udp_port: int) -> None:
        self.child = ChildProcess(read_states, "servoflow-bench-readers", tcp_port, n, udp_port)
        self.go = self.child.go
        self.ages: list[tuple[float, float]] = []

    def close(self) -> None:
        self.ages = self.child.finish()


def daemon_run(rate: float, seconds: float, *, realtime: bool = True, worker: str = "auto",
               input_service: str = "auto", subscribers: int = 0) -> Row:
    with tempfile.TemporaryDirectory(prefix="servoflow-bench-") as tmp:
        workdir = Path(tmp)
        port = free_udp_port()
        tcp_port = free_udp_port() if subscribers else None
        output_port = free_udp_port() if subscribers else None
        config = robot_config(rate, workdir, port, worker=worker, input_service=input_service,
                              tcp_port=tcp_port, output_port=output_port)
        readers = ReaderProcess(tcp_port, subscribers, output_port) if tcp_port and output_port else None
        # the emulator runs in its own process, as real servos are outside the daemon
        with EmulatorProcess(config):
            if realtime:
                raise_emulator(EMULATOR_PRIORITY)
            daemon = Daemon(config, clock=RealClock() if realtime else RealClock(realtime_priority=None))
            recorder = RecordingInbox(daemon.inbox)
            sender = SenderProcess(port, [j.name for j in config.joints])
            marks: dict[str, float] = {}
            traces: list[list[tuple[float, float]]] = []

            def on_tick() -> None:
                loop = daemon.loop
                assert loop is not None
                if "start" not in marks:
                    marks["start"] = time.monotonic()
                    for w in loop.workers.values():
                        w.enable_trace(100_000)
                    sender.go.set()
                    if readers is not None:
                        readers.go.set()
                elif "measure" not in marks and time.monotonic() - marks["start"] >= WARMUP_S:
                    marks["measure"] = time.monotonic()
                    marks["cpu"] = daemon_cpu_seconds(loop)
                    marks["ticks"] = loop.ticks
                    marks["overruns"] = loop.scheduler.overruns  # type: ignore[union-attr]
                    loop.scheduler.lateness_stats.reset()  # type: ignore[union-attr]
                elif "measure" in marks and time.monotonic() - marks["measure"] >= seconds:
                    marks["end"] = time.monotonic()
                    marks["cpu_end"] = daemon_cpu_seconds(loop)
                    marks["rss"], marks["pss"] = daemon_memory_mb(loop)
                    traces.extend(w.take_trace() for w in loop.workers.values())
                    daemon.request_stop("bench done")

            with sender:
                try:
                    daemon.run(on_tick=on_tick)
                finally:
                    if readers is not None:
                        readers.close()
            sent = sender.sent
            loop = daemon.loop
            assert loop is not None and loop.scheduler is not None
            wall = marks["end"] - marks["measure"]
            ticks = loop.ticks - marks["ticks"] - 1
            late = loop.scheduler.lateness_stats.summary()
            e2e = end_to_end(sent, recorder.received, traces,
                             marks["measure"], marks["end"])
            label = "servoflow daemon"
            if readers is not None:
                # the first second is warm-up (connections, first states), as for the loop
                ages = np.array(readers.ages[len(readers.ages) // max(1, int(seconds + WARMUP_S)):]).reshape(-1, 2)
                age, delivery = np.percentile(ages, [50, 99], axis=0).T * 1e3
                label = (f"daemon + {subscribers} subscribers: state age p50 {age[0]:.2f} ms, p99 {age[1]:.2f} ms, "
                         f"of which tick -> receipt p50 {delivery[0]:.2f} ms, p99 {delivery[1]:.2f} ms "
                         f"({len(ages)} states)")
            return Row(label, rate, ticks / wall, late.p50 * 1e6, late.p99 * 1e6, late.max * 1e6,
                       loop.scheduler.overruns - int(marks["overruns"]),
                       100.0 * (marks["cpu_end"] - marks["cpu"]) / wall,
                       e2e[0], e2e[1], marks["rss"], marks["pss"], loop.scheduler.lateness_stats.copy())



def end_to_end(sent: list[float], received: dict[int, float], traces: list[list[tuple[float, float]]],
               t_from: float, t_to: float) -> tuple[float | None, float | None]:
    """Datagram sent -> the first write on every bus that carries it, in ms (p50, p99).

    The sequence number rides in one joint's target; a datagram whose targets were
    superseded by the next one within the same tick is carried by the write stamped with
    the newer one (the write reflects both), so it is matched to that write."""
    firsts = []
    for trace in traces:
        written: dict[float, float] = {}
        for stamp, t_written in trace:
            written.setdefault(stamp, t_written)
        firsts.append(sorted(written.items()))
    lat = []
    for k, t_sent in enumerate(sent):
        if not t_from <= t_sent <= t_to - 0.05:
            continue
        t_recv = received.get(k % 9000)
        if t_recv is None:
            continue
        outs = []
        for written in firsts:
            # the first write stamped with this datagram or a later one
            i = bisect.bisect_left(written, (t_recv, -math.inf))
            if i == len(written):
                break
            outs.append(written[i][1])
        else:
            lat.append(max(outs) - t_sent)
    if not lat:
        return None, None
    arr = np.array(lat) * 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def table(rows: list[Row]) -> str:
    head = ("| loop | rate Hz | achieved Hz | lateness p50 us | p99 us | max us | overruns | CPU % "
            "| end-to-end p50 ms | p99 ms | RSS MB | PSS MB |")
    lines = [head, "|" + "|".join(["---"] * 12) + "|"]

    def f(v: float | None, fmt: str) -> str:
        return "-" if v is None else fmt.format(v)

    for r in rows:
        lines.append(
            f"| {r.label} | {r.rate:g} | {r.achieved:.1f} | {r.p50_us:.0f} | {r.p99_us:.0f} | {r.max_us:.0f} "
            f"| {r.overruns} | {r.cpu_pct:.0f} | {f(r.e2e_p50_ms, '{:.2f}')} | {f(r.e2e_p99_ms, '{:.2f}')} "
            f"| {f(r.rss_mb, '{:.0f}')} | {f(r.pss_mb, '{:.0f}')} |")
    return "\n".join(lines)


def verdicts(rows: list[Row]) -> list[str]:
    out = []
    for rate in sorted({r.rate for r in rows}):
        bare = next(r for r in rows if r.rate == rate and r.label == "bare loop, RealClock")
        d = next(r for r in rows if r.rate == rate and r.label == "servoflow daemon")
        ratio = d.p99_us / bare.p99_us if bare.p99_us > 0 else float("inf")
        budget = 1e3 / rate + 1.0
        e2e_ok = d.e2e_p99_ms is not None and d.e2e_p99_ms <= budget
        out.append(
            f"{rate:g} Hz: lateness p99 {ratio:.2f}x bare ({'ok' if ratio <= 1.5 else 'MISSED'} <= 1.5x); "
            f"end-to-end p99 {d.e2e_p99_ms if d.e2e_p99_ms is not None else float('nan'):.2f} ms "
            f"({'ok' if e2e_ok else 'MISSED'} <= {budget:.2f} ms); "
            f"memory PSS {d.pss_mb or 0:.0f} MB ({'ok' if (d.pss_mb or 0) < 80 else 'MISSED'} < 80 MB; "
            f"RSS summed over the processes {d.rss_mb or 0:.0f} MB)")
    return out


def median_rows(runs: list[Row]) -> Row:
    """Field-wise median of repeated runs of one (label, rate)."""
    first = runs[0]

    def med(name: str) -> float | None:
        values = [getattr(r, name) for r in runs if getattr(r, name) is not None]
        return float(np.median(values)) if values else None

    return Row(first.label, first.rate, med("achieved") or 0.0, med("p50_us") or 0.0,
               med("p99_us") or 0.0, med("max_us") or 0.0, int(med("overruns") or 0),
               med("cpu_pct") or 0.0, med("e2e_p50_ms"), med("e2e_p99_ms"), med("rss_mb"), med("pss_mb"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="measured seconds per run")
    parser.add_argument("--rates", default="250,500,1000")
    parser.add_argument("--no-realtime", action="store_true",
                        help="keep every thread (loops, bus workers, emulator) a normal one")
    parser.add_argument("--repeat", type=int, default=3,
                        help="interleaved repetitions; the table shows the median of each figure")
    parser.add_argument("--worker", choices=("auto", "thread", "process"), default="auto",
                        help="the buses' worker setting (default: the daemon's auto)")
    parser.add_argument("--input-service", choices=("auto", "thread", "loop"), default="auto",
                        help="the daemon's input_service setting (default: auto)")
    parser.add_argument("--subscribers", type=int, default=0,
                        help="also run with this many TCP state subscribers and a UDP output (see above)")
    args = parser.parse_args(argv)
    if args.subscribers:
        return subscribers_main(args)
    rates = [float(r) for r in args.rates.split(",")]
    runs: dict[tuple[str, float], list[Row]] = {}
    for rep in range(args.repeat):
        for rate in rates:
            realtime = not args.no_realtime
            for row in (bare_loop(rate, args.seconds, plain=True),
                        bare_loop(rate, args.seconds, plain=False, realtime=realtime),
                        daemon_run(rate, args.seconds, realtime=realtime, worker=args.worker,
                                   input_service=args.input_service)):
                runs.setdefault((row.label, rate), []).append(row)
            print(f"run {rep + 1}/{args.repeat}: {rate:g} Hz done", file=sys.stderr)
    rows = [median_rows(r) for r in runs.values()]
    rows.sort(key=lambda r: (r.rate, r.label != "bare loop, time.sleep", r.label == "servoflow daemon"))
    print(table(rows))
    print()
    for line in verdicts(rows):
        print("- " + line)
    print(f"\n(median of {args.repeat} interleaved runs of {args.seconds:g} s; machine: {os.cpu_count()} CPUs, "
          f"Python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f} at the end; daemon CPU "
          "and memory are the daemon's (the bench process and its bus worker processes); the emulator and the sender run in processes of their own; "
          f"real-time threads {'off' if args.no_realtime else 'where permitted'}; "
          f"worker = {args.worker}, input_service = {args.input_service})")
    return 0


def pooled_p99_us(runs: list[Row]) -> float:
    """Lateness p99 over every tick of ``runs`` together (us)."""
    pooled = LatencyStats()
    for r in runs:
        if r.lateness is not None:
            pooled.merge(r.lateness)
    return pooled.percentile(99.0) * 1e6


def subscribers_main(args: argparse.Namespace) -> int:
    realtime = not args.no_realtime
    for rate in [float(r) for r in args.rates.split(",")]:
        plain: list[Row] = []
        readers: list[Row] = []
        for rep in range(args.repeat):
            # pairs, alternating which goes first: the host drifts over minutes
            pair = [dict(), dict(subscribers=args.subscribers)]
            for kwargs in (pair if rep % 2 == 0 else pair[::-1]):
                row = daemon_run(rate, args.seconds, realtime=realtime, worker=args.worker,
                                 input_service=args.input_service, **kwargs)
                (readers if kwargs else plain).append(row)
            print(f"run {rep + 1}/{args.repeat}: {rate:g} Hz done", file=sys.stderr)
        rows = [median_rows(plain), *readers]
        print(table(rows))
        ratios = [r.p99_us / p.p99_us for p, r in zip(plain, readers)]
        pooled_plain, pooled_readers = pooled_p99_us(plain), pooled_p99_us(readers)
        pooled = pooled_readers / pooled_plain
        print(f"\n- {rate:g} Hz: lateness p99 per pair (without / with readers, us): "
              + ", ".join(f"{p.p99_us:.0f} / {r.p99_us:.0f}" for p, r in zip(plain, readers))
              + f"; median ratio {float(np.median(ratios)):.2f}x; over all ticks pooled {pooled_plain:.0f} / "
              f"{pooled_readers:.0f} us = {pooled:.2f}x ({'ok' if pooled <= 1.1 else 'MISSED'} <= 1.1x); "
              "the state age goal is p99 <= feedback period (20 ms at 50 Hz) + 2 ms")
    print(f"\n({args.repeat} pairs of runs, without and with readers, alternating which goes first; "
          f"{args.seconds:g} s each; the first row is the median of the runs without readers; "
          f"{args.subscribers} TCP subscribers at {SUBSCRIBER_HZ:g} Hz and a UDP output at the loop rate; "
          f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the end)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
