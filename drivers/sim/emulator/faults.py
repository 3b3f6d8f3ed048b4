"""Fault knobs of an emulated bus, changeable live while clients talk to it."""
from __future__ import annotations

import random
from dataclasses import dataclass, field


@dataclass
class FaultConfig:
    """What goes wrong on the wire. Rates are per status packet (0..1).

    - ``drop_rate``: the reply never arrives (the host times out).
    - ``corrupt_rate``: one byte after the header is flipped, so the checksum/CRC fails.
    - ``delay_s``: extra latency before every reply (a slow adapter, a long cable...).
    - ``silent_ids``: servos whose reply line is dead: they still execute what they
      receive, but never answer (a servo missing from sync reads, a failed ping).

    Hardware error bits and unplug/replug live on the servo and the bus themselves
    (``EmulatedServo.set_hardware_error``, ``EmulatedBus.unplug``).
    """

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    delay_s: float = 0.0
    silent_ids: set[int] = field(default_factory=set)

    def validate(self) -> None:
        for name in ("drop_rate", "corrupt_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"faults.{name}: {value} is not a rate between 0 and 1")
        if self.delay_s < 0.0:
            raise ValueError(f"faults.delay_s: {self.delay_s} must not be negative")


@dataclass
class FaultCounters:
    dropped: int = 0
    corrupted: int = 0
    silenced: int = 0


def apply_faults(
    reply: bytes, servo_id: int, faults: FaultConfig, rng: random.Random, counters: FaultCounters,
    header_len: int,
) -> bytes | None:
    """The reply as it reaches the host, or None if it is lost.

    ``header_len`` bytes (sync bytes, id, length) are never flipped: a damaged header makes
    the host discard the bytes as noise and report a timeout, whereas the fault promised
    here is a reply that arrives and fails its check.
    """
    if servo_id in faults.silent_ids:
        counters.silenced += 1
        return None
    # Draw both numbers every time so one knob's setting does not shift the other's sequence.
    drop, corrupt = rng.random(), rng.random()
    if drop < faults.drop_rate:
        counters.dropped += 1
        return None
    if corrupt < faults.corrupt_rate and len(reply) > header_len:
        damaged = bytearray(reply)
        index = rng.randrange(header_len, len(reply))
        damaged[index] ^= rng.randrange(1, 256)
        counters.corrupted += 1
        return bytes(damaged)
    return reply
