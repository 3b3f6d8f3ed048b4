"""Joints that wrap: continuous-rotation joints whose angle is only known modulo a period.

One encoding for every module that handles them (the follower, the target shaper, the
control loop): a per-joint array of periods in which **0.0 means "does not wrap"**. Users
and the config say ``None`` (the target shaper also takes NaN); :func:`periods` turns those
into this encoding once, at construction.

The encoding is chosen for the hot paths: with ``inverse`` (1 / period, 0.0 where a joint
does not wrap), every operation below is the same few ufuncs on all joints at once, with
no mask, and leaves a joint that does not wrap exactly as it was (it subtracts ``0.0``).

Both operations subtract whole periods, computed as ``period * floor(...)``, so a value that
is already where it belongs is returned bit for bit (a difference already inside
``[-period/2, period/2)``, an angle already inside its turn), which a formula through
``mod`` would not guarantee. At the very edge of a range, rounding of ``x * inverse``
may land a result one rounding error outside it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from servoflow.drivers.errors import ServoflowError

FloatArray = NDArray[np.float64]

NO_WRAP = 0.0


class PeriodError(ServoflowError, ValueError):
    """A wrap period that is neither absent nor a finite number > 0."""

    def __init__(self, joint: int, value: float) -> None:
        super().__init__(f"joint {joint}: period must be finite and > 0, or None (got {value!r})")
        self.joint = joint
        self.value = value


PeriodValues = float | Sequence[float | None] | FloatArray | None


def periods(values: PeriodValues, n: int) -> FloatArray:
    """Per-joint periods in this module's encoding from ``None`` (no joint wraps), one value
    for all ``n`` joints or ``n`` values, each a period > 0 or None/NaN (does not wrap).
    Raises :class:`PeriodError` for the first joint whose value is neither."""
    if values is None:
        return np.zeros(n)
    if isinstance(values, (int, float, np.number, np.ndarray)):
        raw: FloatArray = np.asarray(values, dtype=np.float64)
    else:
        raw = np.array([math.nan if v is None else v for v in values], dtype=np.float64)
    p = np.broadcast_to(raw, (n,)).copy()
    given = ~np.isnan(p)
    bad = np.flatnonzero(given & ~(np.isfinite(p) & (p > 0.0)))
    if bad.size:
        raise PeriodError(int(bad[0]), float(p[bad[0]]))
    p[~given] = NO_WRAP
    return p


class Periods:
    """The wrap periods of ``n`` joints (see the module docstring) and the two operations on
    them. The in-place methods work on arrays of all ``n`` joints with scratch of their own
    (one thread); :meth:`shortest_of` serves any selection of joints and allocates."""

    def __init__(self, period: FloatArray) -> None:
        self.period: FloatArray = np.array(period, dtype=np.float64)
        if ((self.period < 0.0) | ~np.isfinite(self.period)).any():
            raise ValueError("periods must be finite and >= 0 (0: does not wrap)")
        self.wraps: NDArray[np.bool_] = self.period > 0.0
        self.any = bool(self.wraps.any())
        self.inverse: FloatArray = np.divide(1.0, self.period, out=np.zeros_like(self.period),
                                             where=self.wraps)
        self._turns = np.zeros_like(self.period)

    @classmethod
    def of(cls, values: PeriodValues, n: int) -> Periods:
        return cls(periods(values, n))

    def shortest(self, delta: FloatArray) -> FloatArray:
        """``delta`` (all joints, in place and returned) the shortest way round: into
        ``[-period/2, period/2)`` for joints that wrap."""
        turns = self._turns
        np.multiply(delta, self.inverse, out=turns)
        turns += 0.5
        np.floor(turns, out=turns)
        turns *= self.period
        delta -= turns
        return delta

    def shortest_of(self, delta: FloatArray | float,
                    joints: slice | int | NDArray[np.intp]) -> FloatArray:
        """The shortest way round for a selection of joints (``delta`` holds theirs), in a
        new array."""
        p = self.period[joints]
        return delta - p * np.floor(delta * self.inverse[joints] + 0.5)  # type: ignore[no-any-return]

    def whole_turns(self, x: FloatArray, out: FloatArray) -> FloatArray:
        """The whole periods in ``x`` (all joints), ``period * floor(x / period)``, into
        ``out``: ``x - out`` lies in ``[0, period)``; 0.0 for joints that do not wrap."""
        np.multiply(x, self.inverse, out=out)
        np.floor(out, out=out)
        out *= self.period
        return out

    def into_turn(self, x: FloatArray, start: FloatArray) -> FloatArray:
        """``x`` (all joints, in place and returned) into ``[start, start + period)`` for
        joints that wrap."""
        turns = self._turns
        np.subtract(x, start, out=turns)
        self.whole_turns(turns, turns)
        x -= turns
        return x
