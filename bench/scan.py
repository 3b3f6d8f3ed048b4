"""Scan benchmark: wall time of the scans whose speed the tests only count.

    .venv/bin/python bench/scan.py [--repeat 3]

* the full id range (0..253) on Feetech SCS (no broadcast ping: one ping per id, each
  waiting the baud-derived deadline; the SDK's fixed 34 ms would make it 8.6 s);
* a baud sweep (``--baud all``) of an STS bus at 115200 with wire timing: one broadcast
  per baud, listening until 50 ms of silence (the old fixed window took ~7 s).

Prints a markdown table (best and median of ``--repeat`` runs). Timing on a loaded machine
varies; the pass/fail behaviour (pings per id, retries, broadcasts per baud) is in
tests/test_scan.py.
"""
from __future__ import annotations

import argparse
import io
import statistics
import time
from collections.abc import Callable

from servoflow.daemon.cli.main import build_parser
from servoflow.daemon.cli import scan_cmd
from servoflow.drivers.bus import open_bus
from servoflow.drivers.sim.emulator import EmulatedBus


def full_range_scs() -> None:
    with EmulatedBus("feetech-scs", [(3, "SCS0009")]) as emu, open_bus("feetech-scs", emu.port) as bus:
        bus.scan()


def sts_baud_sweep() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215"), (200, "STS3215")], baudrate=115_200,
                     wire_timing=True) as emu:
        emu.servo(200).registers["return_delay_time"] = 254
        args = build_parser().parse_args(["scan", "--port", emu.port, "--protocol", "feetech-sts", "--baud", "all"])
        scan_cmd.run(args, io.StringIO(), io.StringIO())


CASES: list[tuple[str, Callable[[], None]]] = [
    ("SCS, ids 0..253, 1 Mbps (per-id pings)", full_range_scs),
    ("STS, --baud all, servos at 115200 (broadcast per baud)", sts_baud_sweep),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print("| scan | best s | median s |")
    print("|---|---|---|")
    for name, fn in CASES:
        times = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        print(f"| {name} | {min(times):.2f} | {statistics.median(times):.2f} |")


if __name__ == "__main__":
    main()
