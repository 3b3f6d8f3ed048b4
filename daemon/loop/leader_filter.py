"""The low-pass prefilter on leader readings (``[[leader]] smoothing``).

A hand-moved leader reports its angle in steps: the gear train's detents (12.4 deg on an
STS3215) and, finer, the read rate. Fed straight to a second-order follower, each step makes
the follower's acceleration jump by about (2 pi f)^2 times the step, which is a spike of
jerk as sharp as one tick. This filter sits between the reading and the inbox: a critically
damped second-order low-pass (both poles at -1/tau), whose output has a continuous value and
velocity for a stepwise input, so the follower behind it gets a continuous acceleration. Why
this form and time constant: docs/guides/leader-arm.md, "Detent steps and `smoothing`".

The input is taken as constant over each read interval, from the previous read to this one
(the step the reading shows happened somewhere in it), and the filter is solved exactly over
the interval's actual length, so irregular reads neither speed it up nor slow it down. It
starts, and starts again, at the reading itself: at the first reading and when a leader
comes back after being silent for longer than ``stale_after`` (the follower downstream
still moves from where it is along its own dynamics).
"""
from __future__ import annotations

import math
from collections.abc import Sequence


class LeaderFilter:
    """Per joint: a critically damped second-order low-pass with time constant ``tau``
    (seconds; 0: off, the reading passes as it is). ``periods`` are the joints' wrap
    periods (None: not wrapping); a wrapping joint is filtered along the short way round.

    Plain floats, not arrays: the leader worker updates one joint at a time."""

    def __init__(self, tau: Sequence[float], periods: Sequence[float | None]) -> None:
        if len(tau) != len(periods):
            raise ValueError("one time constant and one period per joint")
        for t in tau:
            if not (math.isfinite(t) and t >= 0.0):
                raise ValueError(f"a smoothing time constant must be finite and >= 0, not {t!r}")
        self.tau = [float(t) for t in tau]
        self.periods = [None if p is None else float(p) for p in periods]
        n = len(self.tau)
        self.x = [math.nan] * n     # filtered angle
        self.v = [0.0] * n          # its rate of change (units/s)
        self.at = [math.nan] * n    # the reading it last took

    def reset(self, k: int, value: float, at: float) -> float:
        """Joint ``k``'s filter at rest at ``value`` (read at ``at``); returns ``value``."""
        self.x[k], self.v[k], self.at[k] = value, 0.0, at
        return value

    def update(self, k: int, value: float, at: float) -> float:
        """Joint ``k``'s filtered angle after a reading of ``value`` at time ``at``."""
        tau = self.tau[k]
        last = self.at[k]
        if tau <= 0.0 or last != last:
            return self.reset(k, value, at)
        dt = at - last
        if not dt > 0.0:
            return self.x[k]              # no time has passed (or the clock went back)
        e = self.x[k] - value
        period = self.periods[k]
        if period is not None:
            e -= period * math.floor(e / period + 0.5)    # the short way round
        v = self.v[k]
        c = v + e / tau
        decay = math.exp(-dt / tau)
        x = value + (e + c * dt) * decay
        v = (v - c * dt / tau) * decay
        if not (math.isfinite(x) and math.isfinite(v)):
            return self.reset(k, value, at)   # cannot happen for finite inputs; never NaN out
        self.x[k], self.v[k], self.at[k] = x, v, at
        return x
