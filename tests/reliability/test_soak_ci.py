"""The CI version of bench/soak.py: the whole daemon on the emulator at 500 Hz for
``SERVOFLOW_SOAK_SECONDS`` (default 40 s): no watchdog miss, no memory growth, nothing lost.

The hour-long run is `bench/soak.py`; its figures are in bench/README.md. Assertions here are about
behaviour, never about wall-clock speed: CI cores are shared, and a loop that waits for a CPU
misses deadlines through no fault of the daemon. So the rate is judged by what the daemon
itself spends on the loop thread (tests/tick_probe.py): its CPU time per tick, and the time
it spent blocked between its sleeps; waiting for a CPU counts in neither. The watchdog is
judged on the rest of its health predicate (bus workers alive and making progress, the loop
ticking): its share of missed deadlines is the host's as much as the daemon's. (A rare long
stall of the loop's own making is left to the watchdog: it looks like one the host caused.)
"""
from __future__ import annotations

import functools
import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from servoflow.daemon.service.notify import LoopHealth

from tick_probe import BlockedMeter, TickProbe

SOAK = Path(__file__).resolve().parents[2] / "bench" / "soak.py"
SECONDS = float(os.environ.get("SERVOFLOW_SOAK_SECONDS", "40"))
RATE = 500.0


def load_bench():
    spec = importlib.util.spec_from_file_location("servoflow_bench_soak", SOAK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def probed(daemon_class: type, probe: TickProbe, meters: list[BlockedMeter]) -> type:
    """``daemon_class`` whose loop carries ``probe`` (and, where the kernel keeps the
    statistics, a :class:`BlockedMeter`) from its first tick; the bench's own sampling, run on
    the loop thread after each tick, is left out of the ticks' CPU time."""

    installed: list[bool] = []

    class Probed(daemon_class):  # type: ignore[misc, valid-type]
        def run(self, *, seconds: float | None = None, on_tick: Callable[[], None] | None = None) -> str:
            def tick() -> None:
                if not installed:
                    installed.append(True)
                    loop = self.loop
                    loop.tick_observers.append(probe.on_tick)     # on the loop thread: no race
                    if BlockedMeter.available():
                        meter = BlockedMeter(loop.scheduler.clock)
                        loop.scheduler.clock = meter
                        meters.append(meter)
                if on_tick is not None:
                    with probe.outside():
                        on_tick()
            return super().run(seconds=seconds, on_tick=tick)

    return Probed


def test_ci_soak(monkeypatch: pytest.MonkeyPatch) -> None:
    soak = load_bench()
    probe, meters = TickProbe(), []
    monkeypatch.setattr(soak, "Daemon", probed(soak.Daemon, probe, meters))
    # the watchdog's verdict without its share of missed deadlines (judged below, by cost)
    monkeypatch.setattr(soak, "LoopHealth", functools.partial(LoopHealth, max_overrun_fraction=1.0))
    try:
        r = soak.run_soak(SECONDS, rate=RATE, watchdog=5.0, sample=2.0, warmup=min(10.0, SECONDS / 4))
    finally:
        for meter in meters:
            meter.close()
    print("\n" + r.table())
    period = 1.0 / RATE
    assert r.watchdog_misses == 0, (r.problems, r.table())
    assert r.watchdog_pets >= int(SECONDS / 2.5) - 1
    # the schedule ran to the end: every deadline of the run was a tick or a counted overrun
    assert abs(r.ticks + r.overruns - SECONDS * RATE) <= 0.01 * SECONDS * RATE, r.table()
    # The loop could keep its rate: the daemon's own work per tick stays well inside the
    # period, and it was seldom blocked (by a lock, a system call, the interpreter lock).
    cpu = probe.cpu_per_tick()
    assert len(cpu) >= 0.5 * r.ticks
    over = int(np.count_nonzero(cpu > period))
    report = _cost_report(cpu, meters, period)
    print(report)
    assert over <= 0.01 * len(cpu), report
    assert cpu.mean() < 0.5 * period, report
    if meters:
        # Blocked as a rule, not now and then: a thread of this process holding the
        # interpreter lock while it waits for a CPU (other real-time threads on the host
        # starve it) blocks the loop too, through no fault of the daemon (up to 0.4 s seen).
        blocked = meters[0].blocked_times()
        assert np.percentile(blocked, 50) < 0.05 * period, report
    assert r.rss_growth_mb < 3.0, r.table()
    assert r.bus_write_errors == 0 and r.bus_read_errors < 10, r.table()
    assert r.inputs_rejected == 0
    assert r.inputs_accepted >= 0.95 * r.datagrams_sent


def _cost_report(cpu: np.ndarray, meters: list[BlockedMeter], period: float) -> str:
    def ms(a: Any) -> str:
        p50, p90, p99 = np.percentile(a, [50, 90, 99]) * 1e3
        return f"mean {np.mean(a) * 1e3:.3f}, p50 {p50:.3f}, p90 {p90:.3f}, p99 {p99:.3f}, max {np.max(a) * 1e3:.3f} ms"
    text = f"loop thread CPU per tick ({len(cpu)} ticks, period {period * 1e3:g} ms): {ms(cpu)}"
    if meters:
        b = np.maximum(meters[0].blocked_times(), 0.0)
        text += f"; blocked between sleeps ({len(b)}): {ms(b)}, total {b.sum():.3f} s"
    return text
