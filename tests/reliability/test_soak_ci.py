"""The CI version of bench/soak.py: the whole daemon on the emulator at 500 Hz for
``SERVOFLOW_SOAK_SECONDS`` (default 40 s): no watchdog miss, no memory growth, nothing lost.

The hour-long run is `bench/soak.py`; its figures are in bench/README.md. Assertions here are about
behaviour (the watchdog would never have fired, RSS stays flat, every datagram is counted),
not tight wall-clock speed: CI cores are shared.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

SOAK = Path(__file__).resolve().parents[2] / "bench" / "soak.py"
SECONDS = float(os.environ.get("SERVOFLOW_SOAK_SECONDS", "40"))


def load_bench():
    spec = importlib.util.spec_from_file_location("servoflow_bench_soak", SOAK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_ci_soak() -> None:
    soak = load_bench()
    r = soak.run_soak(SECONDS, rate=500.0, watchdog=5.0, sample=2.0, warmup=min(10.0, SECONDS / 4))
    print("\n" + r.table())
    assert r.watchdog_misses == 0, (r.problems, r.table())
    assert r.watchdog_pets >= int(SECONDS / 2.5) - 1
    assert r.ticks > 0.8 * SECONDS * 500.0
    assert r.overruns < 0.10 * r.ticks, r.table()
    assert r.rss_growth_mb < 3.0, r.table()
    assert r.bus_write_errors == 0 and r.bus_read_errors < 10, r.table()
    assert r.inputs_rejected == 0
    assert r.inputs_accepted >= 0.95 * r.datagrams_sent
