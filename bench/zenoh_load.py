"""What serving the robot on Zenoh costs the control loop: tick lateness at 500 Hz with a
100 Hz target stream over UDP (no ``[zenoh]``), against the same stream over Zenoh with the
state published at 100 Hz.

The robot is 12 emulated servos on two buses (6 XL430 on Protocol 2.0, 6 STS3215), the
emulator in a process of its own; the sender (and, over Zenoh, the state's subscriber) is
another process linked to the daemon on loopback. The state published is the daemon's own
(its state feed's, made at 100 Hz for the Zenoh publisher). Arrangements alternate,
``--repeat`` times each; the goal is Zenoh's lateness p99 within 1.1x of UDP's.

    .venv/bin/python bench/zenoh_load.py [--rate 500] [--seconds 4] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import socket
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from servoflow.daemon.workers.forkserver import without_blas_threads

without_blas_threads()

from servoflow.config.schema import (  # noqa: E402
    BusConfig, DaemonConfig, InputConfig, JointConfig, RobotConfig, ZenohConfig,
)
from servoflow.daemon.base.clock import RealClock  # noqa: E402
from servoflow.daemon.cli.demo_cmd import EmulatorProcess  # noqa: E402
from servoflow.daemon.service.runtime import Daemon  # noqa: E402

SEND_HZ = 100.0
WARMUP_S = 1.0


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot(rate: float, workdir: Path, *, zenoh_port: int | None, udp_port: int) -> RobotConfig:
    buses = (BusConfig(name="dxl", protocol="dynamixel2", port=str(workdir / "dxl"), baudrate=1_000_000),
             BusConfig(name="sts", protocol="feetech-sts", port=str(workdir / "sts"), baudrate=1_000_000))
    joints = tuple(
        JointConfig(name=f"{b[0]}{k}", bus=b, id=k + 1, model=m, min=-120.0, max=120.0, f=2.0,
                    zeta=0.7, r=0.0)
        for b, m in (("dxl", "XL430-W250"), ("sts", "STS3215")) for k in range(6))
    zc = (ZenohConfig(robot="bench", listen=(f"tcp/127.0.0.1:{zenoh_port}",), state_hz=SEND_HZ)
          if zenoh_port is not None else None)
    inputs = () if zc is not None else (InputConfig(type="udp", bind=f"127.0.0.1:{udp_port}"),)
    return RobotConfig(daemon=DaemonConfig(rate_hz=rate, control_socket=str(workdir / "ctl.sock")),
                       buses=buses, joints=joints, inputs=inputs, zenoh=zc)


def send(kind: str, port: int, names: list[str], go: Any, stop: Any, out: Any) -> None:
    """The sender process: targets for every joint at SEND_HZ; over Zenoh also counts states."""
    states = [0]
    if kind == "zenoh":
        import zenoh
        conf = zenoh.Config()
        for path, value in {"mode": "peer", "connect/endpoints": [f"tcp/127.0.0.1:{port}"],
                            "listen/endpoints": [], "scouting/multicast/enabled": False,
                            "scouting/gossip/enabled": False}.items():
            conf.insert_json5(path, json.dumps(value))
        session = zenoh.open(conf)
        pub = session.declare_publisher("servoflow/bench/target", express=True)
        session.declare_subscriber("servoflow/bench/state", lambda s: states.__setitem__(0, states[0] + 1))
        while not pub.matching_status.matching and not stop.is_set():
            time.sleep(0.01)
        put = pub.put
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        put = lambda data: sock.sendto(data, ("127.0.0.1", port))  # noqa: E731
    go.wait()
    period, next_at, k = 1.0 / SEND_HZ, time.monotonic(), 0
    while not stop.is_set():
        value = 30.0 * ((k % 200) / 100.0 - 1.0)
        put(json.dumps({"targets": dict.fromkeys(names, value)}).encode())
        k += 1
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
    out.send((k, states[0]))
    if kind == "zenoh":
        session.close()


def run(kind: str, rate: float, seconds: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="servoflow-bench-") as tmp:
        zport = free_port(socket.SOCK_STREAM) if kind == "zenoh" else None
        uport = free_port(socket.SOCK_DGRAM)
        config = robot(rate, Path(tmp), zenoh_port=zport, udp_port=uport)
        with EmulatorProcess(config):
            daemon = Daemon(config, clock=RealClock(realtime_priority=None))
            ctx = multiprocessing.get_context("spawn")
            go, stop = ctx.Event(), ctx.Event()
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=send, args=(kind, zport or uport,
                                                  [j.name for j in config.joints], go, stop, theirs))
            marks: dict[str, float] = {}

            def on_tick() -> None:
                loop = daemon.loop
                assert loop is not None and loop.scheduler is not None
                now = time.monotonic()
                if "start" not in marks:
                    marks["start"] = now
                    proc.start()
                    go.set()
                elif "measure" not in marks and now - marks["start"] >= WARMUP_S:
                    marks["measure"], marks["ticks"] = now, loop.ticks
                    marks["cpu"] = time.process_time()
                    loop.scheduler.lateness_stats.reset()
                elif "measure" in marks and now - marks["measure"] >= seconds:
                    marks["end"], marks["cpu_end"] = now, time.process_time()
                    daemon.request_stop("bench done")

            try:
                daemon.run(on_tick=on_tick)
            finally:
                stop.set()
                sent, states = mine.recv() if mine.poll(10.0) else (0, 0)
                proc.join(5.0)
            loop = daemon.loop
            assert loop is not None and loop.scheduler is not None
            late = loop.scheduler.lateness_stats.summary()
            wall = marks["end"] - marks["measure"]
            return {"p50_us": late.p50 * 1e6, "p99_us": late.p99 * 1e6, "max_us": late.max * 1e6,
                    "achieved_hz": (loop.ticks - marks["ticks"]) / wall,
                    "cpu_pct": 100.0 * (marks["cpu_end"] - marks["cpu"]) / wall,
                    "sent": sent, "states": states}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    rows: dict[str, list[dict[str, float]]] = {"udp": [], "zenoh": []}
    for _ in range(args.repeat):
        for kind in rows:
            rows[kind].append(run(kind, args.rate, args.seconds))
    print(f"{args.rate:g} Hz loop, targets at {SEND_HZ:g} Hz, {args.seconds:g} s x {args.repeat}")
    print(f"{'targets over':<14}{'p50 us':>9}{'p99 us':>9}{'max us':>9}{'Hz':>8}{'CPU %':>8}{'states':>8}")
    medians = {}
    for kind, runs in rows.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        medians[kind] = med
        print(f"{kind:<14}{med['p50_us']:9.0f}{med['p99_us']:9.0f}{med['max_us']:9.0f}"
              f"{med['achieved_hz']:8.1f}{med['cpu_pct']:8.1f}{med['states']:8.0f}")
    ratio = medians["zenoh"]["p99_us"] / medians["udp"]["p99_us"]
    print(f"lateness p99, Zenoh / UDP: {ratio:.2f} (goal: at most 1.1)")


if __name__ == "__main__":
    main()
