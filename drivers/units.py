"""Joint angles <-> servo ticks.

A joint's angle 0 is the servo's centre tick (2048 of 4096, 512 of 1024) moved by ``offset``;
``invert`` flips the direction. The model's resolution and range decide the scale
(4096 ticks per 360 deg on X/MX/STS, 1024 per 300 deg on AX-12A and SCS0009). ``offset`` is in
the joint's units and measured on the servo side (the angle, seen from the servo, at which
the joint reads 0), so calibrating it does not depend on ``invert``:

    ticks = centre + (offset + s * angle) * ticks_per_unit,   s = -1 if invert else 1

Feetech sign-magnitude registers are a byte-level matter handled by the register codecs in
``servoflow.drivers.control_table``; positions reach this class as plain integers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from servoflow.drivers.control_table import Model

UNITS = ("deg", "rad")


@dataclass(frozen=True)
class JointUnits:
    """Conversion for one joint; ``to_ticks`` clamps into the servo's single-turn range."""

    model: Model
    offset: float = 0.0
    invert: bool = False
    units: str = "deg"
    ticks_per_unit: float = field(init=False)
    zero_tick: float = field(init=False)

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise ValueError(f"units must be 'deg' or 'rad', not {self.units!r}")
        if not math.isfinite(self.offset):
            raise ValueError(f"offset must be a finite number, not {self.offset!r}")
        per_deg = self.model.resolution / self.model.range_deg
        per_unit = per_deg if self.units == "deg" else per_deg * 180.0 / math.pi
        object.__setattr__(self, "ticks_per_unit", per_unit)
        object.__setattr__(self, "zero_tick", self.model.centre + self.offset * per_unit)

    @property
    def sign(self) -> int:
        return -1 if self.invert else 1

    @property
    def max_tick(self) -> int:
        return self.model.max_tick

    def to_ticks_exact(self, angle: float) -> float:
        """Unrounded, unclamped tick value of ``angle`` (for range checks)."""
        return self.zero_tick + self.sign * angle * self.ticks_per_unit

    def to_ticks(self, angle: float) -> int:
        """Nearest tick of ``angle``, clamped into 0..max_tick. Non-finite angles raise."""
        if not math.isfinite(angle):
            raise ValueError(f"angle must be a finite number, not {angle!r}")
        ticks = round(self.to_ticks_exact(angle))
        return min(max(ticks, 0), self.model.max_tick)

    def from_ticks(self, ticks: float) -> float:
        """Joint angle of a tick reading."""
        return self.sign * (ticks - self.zero_tick) / self.ticks_per_unit

    def reach(self) -> tuple[float, float]:
        """(lowest, highest) joint angle the servo can reach in single-turn mode."""
        a, b = self.from_ticks(0), self.from_ticks(self.model.max_tick)
        return (a, b) if a <= b else (b, a)

    @property
    def resolution(self) -> float:
        """Joint units per tick."""
        return 1.0 / self.ticks_per_unit
