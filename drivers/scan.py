"""Finding the servos on a port: every (protocol family, baud) swept with the bus's scan.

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

Used by ``servoflow scan`` and the bring-up commands (init, setup); progress goes to an
object the caller passes (a terminal bar there), never to a stream of its own.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

from servoflow.drivers.bus import PingInfo, bus_class
from servoflow.drivers.control_table import models
from servoflow.drivers.families import SCAN_ORDER, family

__all__ = ["DEFAULT_BAUD", "SCAN_ORDER", "Found", "NoProgress", "ScanProgress", "bauds_for", "scan_port"]

DEFAULT_BAUD = 1_000_000


@dataclass(frozen=True)
class Found:
    protocol: str
    info: PingInfo
    baudrate: int


class ScanProgress(Protocol):
    """Where a scan reports how far it is: ``label`` names the (family, baud) being swept,
    ``found`` counts the servos so far; ``update(done, total)`` per id, ``refresh()`` after
    a baud, ``finish()`` at the end."""

    label: str
    found: int

    def update(self, done: int, total: int) -> None: ...

    def refresh(self) -> None: ...

    def finish(self) -> None: ...


class NoProgress:
    """A :class:`ScanProgress` that keeps the counts and shows nothing."""

    def __init__(self) -> None:
        self.label = ""
        self.found = 0

    def update(self, done: int, total: int) -> None:
        pass

    def refresh(self) -> None:
        pass

    def finish(self) -> None:
        pass


def bauds_for(protocol: str) -> list[int]:
    """Every rate some model of the family supports, the common ones first."""
    rates = {r for m in models(protocol) for r in m.baud_codes.values()}
    common = [r for r in (1_000_000, 57_600, 115_200, 2_000_000, 3_000_000, 4_000_000, 500_000) if r in rates]
    return common + sorted(rates - set(common), reverse=True)


def scan_port(
    port: str,
    protocols: Sequence[str],
    bauds: Callable[[str], Iterable[int]],
    ids: Sequence[int] | None,
    progress: ScanProgress | None = None,
    **bus_options: object,
) -> list[Found]:
    """Scan every (protocol, baud); PortError (missing/permission) propagates."""
    progress = progress if progress is not None else NoProgress()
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
    """One entry per (id, baud, framing): families that share a framing (the 1.0 one) hear
    each other's pings, so prefer the one whose table knows the model."""
    best: dict[tuple[int, int, str], Found] = {}
    order: list[tuple[int, int, str]] = []
    for f in found:
        key = (f.info.id, f.baudrate, family(f.protocol).framing)
        old = best.get(key)
        if old is None:
            best[key] = f
            order.append(key)
        elif old.info.model is None and f.info.model is not None:
            best[key] = f
    return sorted((best[k] for k in order), key=lambda f: (f.baudrate, f.protocol, f.info.id))
