"""Cost of one control-loop tick, without the buses: the loop's own work per tick.

12 joints on 2 mock buses, a simulated clock (no sleeping: ``tick`` returns at once) with a
jittered period, so the follower recomputes its coefficients every tick as on a robot. The
bus workers' ``service`` (the sync write, serviced inside the tick when the loop is not
threaded) is replaced by a no-op, so the figures are what the loop thread spends on
targets, shaper, follower, limits, caps and the posting of goals, as CPU time of the
thread (on shared cores, time spent preempted by a neighbour is not the loop's). Scenarios:

* ``hold``: no target ever arrives (a stale stream, holding the start pose);
* ``stream``: a 100 Hz stream of sines on every joint, well inside the limits, no caps;
* ``caps+limits``: the same stream reaching past the limits, with velocity and
  acceleration caps (clamping, capping and braking into the limits on most ticks);
* ``wrap``: the stream with four continuous-rotation joints going round and round;
* ``stream+state``: the stream, with a state subscriber at the loop rate (the joint state
  copied, encoded and handed to a sink every tick, on the loop thread, as at 400 Hz and up).

    .venv/bin/python bench/tick.py [--ticks 20000] [--repeat 3] [--rate 1000]
"""
from __future__ import annotations

import argparse
import gc
import math
import statistics
import time
from typing import Any

import numpy as np

from servoflow.config.schema import BusConfig, DaemonConfig, JointConfig, RobotConfig
from servoflow.daemon.base.clock import Jitter, SimClock
from servoflow.daemon.loop.gcpolicy import GcPolicy
from servoflow.daemon.loop.loop import ControlLoop
from servoflow.daemon.loop.state import StateFeed
from servoflow.daemon.loop.targets import TargetInbox, TargetMessage, TargetSchema
from servoflow.drivers.sim.mock import MockBus

MODEL = "XL430-W250"
JOINTS = 12
SEND_HZ = 100.0
SCENARIOS = ("hold", "stream", "caps+limits", "wrap", "stream+state")


def build(scenario: str, rate: float) -> tuple[ControlLoop, SimClock, TargetInbox, list[str]]:
    joints = []
    for k in range(JOINTS):
        extra: dict[str, Any] = {}
        if scenario == "caps+limits":
            extra = {"max_velocity": 120.0, "max_acceleration": 900.0}
        if scenario == "wrap" and k % 3 == 0:
            extra = {"min": 0.0, "max": 360.0, "period": 360.0}
        base: dict[str, Any] = dict(name=f"j{k}", bus="a" if k < JOINTS // 2 else "b", id=k % 6 + 1,
                                    model=MODEL, min=-90.0, max=90.0, f=3.0, zeta=0.7, r=0.0)
        base.update(extra)
        joints.append(JointConfig(**base))
    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=rate),
        buses=tuple(BusConfig(name=b, protocol="dynamixel2", port=f"mock-{b}", baudrate=1_000_000)
                    for b in ("a", "b")),
        joints=tuple(joints),
    )
    clock = SimClock(start=100.0, jitter=Jitter(mean_extra=0.05 / rate, seed=1))
    buses = {b: MockBus({j.id: j.model for j in joints if j.bus == b}, "dynamixel2", clock=clock.monotonic)
             for b in ("a", "b")}
    inbox = TargetInbox(TargetSchema.from_config(cfg))
    loop = ControlLoop(cfg, buses, inbox, clock=clock, threaded=False, gc_policy=GcPolicy(enabled=False))
    loop.start()
    for worker in loop.workers.values():
        worker.service = lambda: None  # type: ignore[method-assign]  # time the loop, not the mock bus
    if scenario == "stream+state":
        feed = StateFeed(clock=clock.monotonic, threaded=False)
        feed.attach(loop)
        feed.subscribe(lambda state: None, rate, "bench")
    return loop, clock, inbox, [j.name for j in joints]


def targets_at(scenario: str, names: list[str], t: float) -> dict[str, float]:
    if scenario == "hold":
        return {}
    amp = 120.0 if scenario == "caps+limits" else 60.0
    out = {}
    for k, name in enumerate(names):
        if scenario == "wrap" and k % 3 == 0:
            out[name] = (90.0 * t + 30.0 * k) % 360.0
        else:
            out[name] = amp * math.sin(2.0 * math.pi * 0.5 * t + k)
    return out


def run(scenario: str, rate: float, ticks: int) -> np.ndarray:
    loop, clock, inbox, names = build(scenario, rate)
    times = np.empty(ticks)
    next_send = clock.monotonic()
    gc.disable()
    try:
        for i in range(ticks):
            now = clock.monotonic()
            if scenario != "hold" and now >= next_send:
                inbox.put(TargetMessage(targets_at(scenario, names, now), {}, {}, now, "bench"))
                next_send += 1.0 / SEND_HZ
            t0 = time.thread_time_ns()
            loop.tick()
            times[i] = (time.thread_time_ns() - t0) * 1e-9
    finally:
        gc.enable()
    loop.stop()
    return times[ticks // 10:]    # warm-up out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=3, help="interleaved runs; the median of each figure")
    parser.add_argument("--rate", type=float, default=1000.0)
    args = parser.parse_args(argv)
    figures: dict[str, list[tuple[float, float]]] = {s: [] for s in SCENARIOS}
    for _ in range(args.repeat):
        for scenario in SCENARIOS:
            t = run(scenario, args.rate, args.ticks) * 1e6
            figures[scenario].append((float(np.median(t)), float(np.percentile(t, 99))))
    print("| scenario | tick median (µs) | tick p99 (µs) |\n|---|---:|---:|")
    for scenario, rows in figures.items():
        med = statistics.median(r[0] for r in rows)
        p99 = statistics.median(r[1] for r in rows)
        print(f"| {scenario} | {med:.1f} | {p99:.1f} |")
    print(f"\n({JOINTS} joints on 2 mock buses, {args.rate:g} Hz simulated, {args.ticks} ticks per run, "
          f"median of {args.repeat} interleaved runs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
