"""Per-update cost of the follower (every integrator) against Ruckig, and of the stream shaper.

    .venv/bin/python bench/follower.py            # the table in bench/README.md
    .venv/bin/python bench/follower.py --profile  # plus a cProfile of exact at 32 and 256 joints

Each configuration runs a control loop's worth of updates with the target changing every
tick. The loop period is jittered (uniform +-10 % around 2 ms, as a measured T is), which is
the realistic case for the follower: integrators that cache coefficients per T recompute them
every tick. Ruckig (online API, same joint count, cycle 2 ms, new target every tick, so it
computes a new trajectory every update) is timed on the update call plus handing it the new
target; the follower on update(T, x, xd). The garbage collector is off while timing.

Prints a markdown table (median and p99 microseconds per update) and the two goals:
`exact` at 32 joints <= 0.5x Ruckig's median, and 256 joints <= 3x the 32-joint cost.
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import io
import platform
import pstats
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from servoflow.daemon.motion.follower import SecondOrderFollower
from servoflow.daemon.motion.shaper import TargetShaper

JOINTS = (1, 6, 32, 256)
LOOP_T = 0.002
JITTER = 0.1


@dataclass(frozen=True)
class Result:
    name: str
    joints: int
    median_us: float
    p99_us: float


def targets(n: int, ticks: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Smooth, per-joint different targets (rad) and jittered loop periods, precomputed."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(LOOP_T * (1.0 + JITTER * rng.uniform(-1.0, 1.0, ticks)))
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    x = 0.8 * np.sin(2.0 * np.pi * 0.5 * t[:, None] + phase[None, :])
    T = np.diff(t, prepend=0.0)
    T[0] = LOOP_T
    return x, T


def timed(step: Callable[[int], object], ticks: int, warmup: int) -> np.ndarray:
    for i in range(warmup):
        step(i)
    durations = np.empty(ticks - warmup)
    clock = time.perf_counter_ns
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(warmup, ticks):
            start = clock()
            step(i)
            durations[i - warmup] = clock() - start
    finally:
        if gc_was:
            gc.enable()
    return durations / 1e3


def bench_follower(integrator: str, n: int, ticks: int, warmup: int, *, fixed_T: bool = False) -> np.ndarray:
    x, T = targets(n, ticks)
    if fixed_T:
        T = np.full(ticks, LOOP_T)
    rng = np.random.default_rng(2)
    follower = SecondOrderFollower(rng.uniform(1.0, 5.0, n), rng.uniform(0.3, 1.2, n), rng.uniform(-1.0, 2.0, n),
                                   x[0], integrator=integrator)
    rows = list(x)  # one (n,) array per tick, as the shaper hands them over
    xd = list(np.gradient(x, axis=0) / LOOP_T)
    Ts = T.tolist()
    return timed(lambda i: follower.update(Ts[i], rows[i], xd[i]), ticks, warmup)


def bench_ruckig(n: int, ticks: int, warmup: int) -> np.ndarray:
    from ruckig import InputParameter, OutputParameter, Result as RuckigResult, Ruckig

    x, _ = targets(n, ticks)
    otg = Ruckig(n, LOOP_T)
    inp, out = InputParameter(n), OutputParameter(n)
    inp.current_position = x[0].tolist()
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    inp.max_velocity = [3.0] * n  # rad/s, a hobby servo's no-load speed
    inp.max_acceleration = [30.0] * n
    inp.max_jerk = [600.0] * n
    rows = [row.tolist() for row in x]
    bad = {RuckigResult.Error, RuckigResult.ErrorInvalidInput, RuckigResult.ErrorExecutionTimeCalculation,
           RuckigResult.ErrorSynchronizationCalculation, RuckigResult.ErrorPositionalLimits}

    def step(i: int) -> None:
        inp.target_position = rows[i]
        if otg.update(inp, out) in bad:
            raise RuntimeError(f"ruckig failed at tick {i}")
        out.pass_to_input(inp)

    return timed(step, ticks, warmup)


def bench_shaper(n: int, ticks: int, warmup: int, stream_every: int = 16) -> np.ndarray:
    """TargetShaper.at per tick (a 30 Hz-ish stream feeds it every `stream_every` ticks, untimed)."""
    x, T = targets(n, ticks)
    t = np.cumsum(T)
    shaper = TargetShaper(n, "extrapolate", x0=x[0], t0=0.0)
    ts = t.tolist()

    def step(i: int) -> None:
        shaper.at(ts[i])

    def feed(i: int) -> None:
        if i % stream_every == 0:
            shaper.on_sample(None, x[i], ts[i])

    for i in range(warmup):
        feed(i)
        step(i)
    durations = np.empty(ticks - warmup)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for i in range(warmup, ticks):
            feed(i)
            start = clock()
            step(i)
            durations[i - warmup] = clock() - start
    finally:
        gc.enable()
    return durations / 1e3


def summarise(name: str, n: int, us: np.ndarray) -> Result:
    return Result(name, n, float(np.median(us)), float(np.percentile(us, 99)))


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import ruckig

    return (f"{cpu}; Python {platform.python_version()}, numpy {np.__version__}, "
            f"ruckig {getattr(ruckig, '__version__', '?')}; {platform.system()} {platform.release()}")


def table(results: list[Result]) -> str:
    by = {(r.name, r.joints): r for r in results}
    names = list(dict.fromkeys(r.name for r in results))
    head = "| update | " + " | ".join(f"{n} joints median / p99 (µs)" for n in JOINTS) + " |"
    rule = "|---|" + "---:|" * len(JOINTS)
    lines = [head, rule]
    for name in names:
        cells = []
        for n in JOINTS:
            r = by.get((name, n))
            cells.append("" if r is None else f"{r.median_us:.1f} / {r.p99_us:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def profile(n: int, ticks: int) -> str:
    x, T = targets(n, ticks)
    follower = SecondOrderFollower(2.0, 0.5, 2.0, x[0])
    rows = list(x)
    Ts = T.tolist()
    prof = cProfile.Profile()
    prof.enable()
    for i in range(ticks):
        follower.update(Ts[i], rows[i])
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(8)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=4000, help="updates per configuration (default 4000)")
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--profile", action="store_true", help="also print a cProfile of exact at 32 and 256 joints")
    args = ap.parse_args(argv)
    if args.ticks <= args.warmup:
        ap.error("--ticks must exceed --warmup")
    results: list[Result] = []
    for n in JOINTS:
        for integrator in SecondOrderFollower.INTEGRATORS:
            results.append(summarise(f"follower `{integrator}`", n, bench_follower(integrator, n, args.ticks, args.warmup)))
        for integrator in SecondOrderFollower.INTEGRATORS:
            results.append(summarise(f"follower `{integrator}`, fixed T", n,
                                     bench_follower(integrator, n, args.ticks, args.warmup, fixed_T=True)))
        results.append(summarise("TargetShaper.at (extrapolate)", n, bench_shaper(n, args.ticks, args.warmup)))
        # Ruckig at 256 joints costs milliseconds per update: fewer ticks keep the run short.
        ruckig_ticks = args.ticks if n <= 32 else max(args.warmup + 500, args.ticks // 4)
        results.append(summarise("Ruckig (online, new target every tick)", n, bench_ruckig(n, ruckig_ticks, args.warmup)))
        print(f"  {n} joints done", file=sys.stderr)
    by = {(r.name, r.joints): r for r in results}
    exact32, exact256 = by[("follower `exact`", 32)], by[("follower `exact`", 256)]
    fixed32 = by[("follower `exact`, fixed T", 32)]
    ruckig32 = by[("Ruckig (online, new target every tick)", 32)]
    ratio_ruckig = exact32.median_us / ruckig32.median_us
    ratio_scale = exact256.median_us / exact32.median_us
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"`{' '.join(['.venv/bin/python', 'bench/follower.py', *(argv or sys.argv[1:])])}` -- {when}; {machine()}")
    print(f"loop T = {LOOP_T * 1e3:g} ms +-{JITTER * 100:g} % (jittered every tick; the fixed-T rows: constant), {args.ticks - args.warmup} "
          f"timed updates per row (Ruckig at 256 joints: fewer), GC off while timing.\n")
    print(table(results))
    print()
    ok1, ok2 = ratio_ruckig <= 0.5, ratio_scale <= 3.0
    print(f"- goal `exact` @ 32 joints <= 0.5x Ruckig's median: {exact32.median_us:.1f} / {ruckig32.median_us:.1f} µs "
          f"= {ratio_ruckig:.3f}x -> {'met' if ok1 else 'MISSED'}")
    print(f"- goal 256 joints <= 3x the 32-joint cost: {exact256.median_us:.1f} / {exact32.median_us:.1f} µs "
          f"= {ratio_scale:.2f}x -> {'met' if ok2 else 'MISSED'}")
    print(f"- for reference, `exact` @ 32 joints with a constant T (coefficients cached): "
          f"{fixed32.median_us:.1f} µs = {fixed32.median_us / ruckig32.median_us:.3f}x Ruckig")
    if args.profile:
        for n in (32, 256):
            print(f"\ncProfile, `exact`, {n} joints, {args.ticks} updates:\n")
            print(profile(n, args.ticks))
    return 0 if ok1 and ok2 else 1


if __name__ == "__main__":
    raise SystemExit(main())
