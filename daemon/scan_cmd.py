"""``servoflow scan``: find the servos on a port (ID, protocol, model, firmware, baud).

    servoflow scan --port /dev/ttyUSB0                      # every protocol at 1 Mbps
    servoflow scan --port /dev/ttyUSB0 --protocol dynamixel2 --baud all
    servoflow scan --port socket://bridge:4000 --ids 1-20

Fast: Protocol 2.0 and Feetech STS first send one broadcast ping. Protocol 2.0 listens
for the whole id range (about 0.8 s: servos answer in id order, 3 ms per slot); Feetech
servos answer after their Return Delay Time without an id stagger, so an STS scan stops
after 50 ms of silence (a baud where nothing answers costs 50 ms, an 8-baud sweep about
0.4 s instead of 7). Every per-id ping waits only as long as the baud and adapter latency
need (a few ms at 1 Mbps, not the SDKs' 34 ms), so all 254 ids at one baud take about
1.3 s on the 1.0 framing (SCS, Protocol 1.0: no broadcast ping).

Protocol 1.0 and Feetech share their framing, so a servo of one answers the other's ping;
when no protocol is given, an id found by both is reported once, under the family whose
table knows its model number.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TextIO

from servoflow.drivers.bus import PingInfo, bus_class
from servoflow.drivers.errors import BusError, PortError, PortPermissionDenied
from servoflow.drivers.control_table import FAMILIES, models

DEFAULT_BAUD = 1_000_000
#: Scan order when no protocol is given: Protocol 2.0 first (its broadcast ping is
#: cheap and unambiguous), then the Feetech and Protocol 1.0 framings.
SCAN_ORDER = ("dynamixel2", "feetech-sts", "feetech-scs", "dynamixel1")


@dataclass(frozen=True)
class Found:
    protocol: str
    info: PingInfo
    baudrate: int


def bauds_for(protocol: str) -> list[int]:
    """Every rate some model of the family supports, the common ones first."""
    rates = {r for m in models(protocol) for r in m.baud_codes.values()}
    common = [r for r in (1_000_000, 57_600, 115_200, 2_000_000, 3_000_000, 4_000_000, 500_000) if r in rates]
    return common + sorted(rates - set(common), reverse=True)


def parse_ids(text: str) -> list[int]:
    """``"1-20,30"`` -> [1..20, 30]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--ids: {part!r} is not an id or range like 1-20") from None
        if first > last or first < 0:
            raise argparse.ArgumentTypeError(f"--ids: bad range {part!r}")
        out.extend(range(first, last + 1))
    if not out:
        raise argparse.ArgumentTypeError("--ids: no ids given")
    return out


class ProgressBar:
    """A one-line progress bar on ``stream``; silent unless ``enabled`` (a TTY by default)."""

    def __init__(self, stream: TextIO, enabled: bool | None = None, width: int = 30) -> None:
        self.stream = stream
        self.enabled = stream.isatty() if enabled is None else enabled
        self.width = width
        self.label = ""
        self.found = 0
        self._shown = False
        self._last = (0, 0)

    def update(self, done: int, total: int) -> None:
        self._last = (done, total)
        if not self.enabled or total <= 0:
            return
        filled = self.width * done // total
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {100 * done // total:3d}% {self.label}  found {self.found} ")
        self.stream.flush()
        self._shown = True

    def refresh(self) -> None:
        self.update(*self._last)

    def finish(self) -> None:
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False


def scan_port(
    port: str,
    protocols: Sequence[str],
    bauds: Callable[[str], Iterable[int]],
    ids: Sequence[int] | None,
    progress: ProgressBar,
    **bus_options: object,
) -> list[Found]:
    """Scan every (protocol, baud); PortError (missing/permission) propagates."""
    found: list[Found] = []
    for protocol in protocols:
        rates = list(bauds(protocol))
        if not rates:
            continue
        bus = bus_class(protocol)(port, rates[0], retries=0, **bus_options)  # type: ignore[call-arg]
        try:
            for rate in rates:
                bus.set_baudrate(rate)  # type: ignore[attr-defined]
                progress.label = f"{protocol} @ {rate} bps"
                for info in bus.scan(ids, progress=progress.update):
                    found.append(Found(protocol, info, rate))
                    progress.found += 1
                progress.refresh()
        finally:
            bus.close()
    progress.finish()
    return _dedupe(found)


def _dedupe(found: list[Found]) -> list[Found]:
    """One entry per (id, baud) on the shared 1.0 framing: prefer a known model."""
    best: dict[tuple[int, int, bool], Found] = {}
    order: list[tuple[int, int, bool]] = []
    for f in found:
        key = (f.info.id, f.baudrate, f.protocol == "dynamixel2")
        old = best.get(key)
        if old is None:
            best[key] = f
            order.append(key)
        elif old.info.model is None and f.info.model is not None:
            best[key] = f
    return sorted((best[k] for k in order), key=lambda f: (f.baudrate, f.protocol, f.info.id))


def format_table(found: Sequence[Found]) -> str:
    rows = [("ID", "PROTOCOL", "MODEL", "FIRMWARE", "BAUD")]
    for f in found:
        fw = "?" if f.info.firmware is None else str(f.info.firmware)
        rows.append((str(f.info.id), f.protocol, f.info.model_name, fw, str(f.baudrate)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def run(args: argparse.Namespace, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    protocols = [args.protocol] if args.protocol else list(SCAN_ORDER)
    if args.baud == "all":
        def bauds(p: str) -> list[int]:
            return bauds_for(p)
    else:
        rate = int(args.baud)

        def bauds(p: str) -> list[int]:
            return [rate]
    progress = ProgressBar(err, True if args.progress else None)
    options: dict[str, object] = {}
    if args.margin_ms is not None:
        options["margin_s"] = args.margin_ms / 1000.0
    try:
        found = scan_port(args.port, protocols, bauds, args.ids, progress, **options)
    except PortPermissionDenied as exc:
        progress.finish()
        err.write(f"servoflow scan: cannot open {exc.port}: permission denied. {exc.hint}\n")
        return 2
    except PortError as exc:
        progress.finish()
        err.write(f"servoflow scan: cannot open {exc.port}: {exc.reason}" + (f". {exc.hint}" if exc.hint else "") + "\n")
        return 2
    except BusError as exc:
        progress.finish()
        err.write(f"servoflow scan: {exc}\n")
        return 2
    if not found:
        what = ", ".join(protocols)
        rates = "every supported baud" if args.baud == "all" else f"{args.baud} bps"
        err.write(
            f"servoflow scan: no servos found on {args.port} ({what} at {rates}). Check the servo "
            "power supply and wiring, try --baud all, and make sure no other program uses the port.\n"
        )
        return 1
    out.write(format_table(found) + "\n")
    out.write(f"{len(found)} servo(s) found\n")
    return 0


def baud_arg(text: str) -> str:
    """argparse type of a --baud option: a positive rate in bit/s, or "all" (every rate the
    family supports). Shared by scan, init and setup."""
    if text == "all":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--baud: {text!r} is not a number or 'all'") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"--baud: {value} must be positive")
    return str(value)


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser("scan", help="find the servos on a port (id, model, firmware, baud)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, help="serial device or pyserial URL (spy://, socket://...)")
    p.add_argument("--protocol", choices=FAMILIES, help="protocol family (default: try all)")
    p.add_argument("--baud", type=baud_arg, default=str(DEFAULT_BAUD), help="bits per second, or 'all' (default 1000000)")
    p.add_argument("--ids", type=parse_ids, help="ids to try, e.g. 1-20,30 (default: all)")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is not a terminal")
    p.add_argument("--margin-ms", type=float, help="extra reply wait per ping in ms (default 2; raise for slow links)")
    p.set_defaults(func=run)
