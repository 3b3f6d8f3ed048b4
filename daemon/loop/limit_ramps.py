"""Limits that close in on a joint found outside them, instead of clamping it inside at once.

A joint can be outside its limits: the servo was left there before start, it was moved by
hand while its bus was gone, or a reload narrowed the limits around it. Clamping would move
it to the nearest limit in one write. Instead the violated limit is first moved out to where
the joint is and then brought back to its configured value at the joint's approach speed
(``approach_velocity``), accelerating and braking within ``max_acceleration`` when the joint
has one. While its target is outside the limits the joint rides on the moving limit
(*pinned*: each command is the limit's position, so the approach is monotonic and never
faster than the approach speed); once a target inside arrives, the follower takes it from
there, with the moving limit only as a bound.

:func:`stopping_speed` is also the braking law the loop applies against a joint's limits.
"""
from __future__ import annotations

import numpy as np

# Below this distance (in the robot's units, far below one servo tick) a closing limit has
# arrived: the last step lands on the configured value exactly.
ARRIVED = 1e-9


def stopping_speed(d: np.ndarray, a: np.ndarray, T: float, out: np.ndarray, tmp: np.ndarray,
                   tmp2: np.ndarray) -> np.ndarray:
    """The fastest speed toward a point ``d`` ahead (d >= 0) from which a joint commanded
    once per tick of ``T`` can still stop on that point, its speed falling by at most
    ``a * T`` per tick; into ``out``, which is returned (``tmp``, ``tmp2``: scratch).

    ``sqrt(2 a d) - a T / 2``: braking by ``a T`` every tick from there covers at most
    ``(v + a T / 2)^2 / (2 a) = d``, and a speed within the bound is still within it after
    one tick's braking, so the brake never has to exceed ``a``. The term ``min(d / T, a T)``
    lets the last step land on the point instead of stopping a fraction of a tick short.
    The result never exceeds ``d / T``: no step passes the point.
    """
    np.multiply(d, a, out=out)
    out *= 2.0
    np.sqrt(out, out=out)
    np.multiply(a, T, out=tmp)
    np.multiply(tmp, 0.5, out=tmp2)
    out -= tmp2
    np.divide(d, T, out=tmp2)
    np.minimum(tmp, tmp2, out=tmp)
    np.maximum(out, tmp, out=out)
    return out


class LimitRamps:
    """The closing limits of a loop's joints (loop thread only; see the module docstring).

    ``approach``, ``amax`` (+inf: no cap), ``brake`` (the deceleration to plan with; 0: no
    cap) and ``amax_mask`` are the loop's own per-joint arrays, read here as they are
    updated live. ``final_lo`` and
    ``final_hi`` hold every joint's configured limits, reached or not.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, approach: np.ndarray, amax: np.ndarray,
                 brake: np.ndarray, amax_mask: np.ndarray) -> None:
        n = len(lo)
        self.final_lo = np.array(lo, dtype=float)
        self.final_hi = np.array(hi, dtype=float)
        self.approach = approach
        self.amax = amax
        self.brake = brake
        self.amax_mask = amax_mask
        self.up = np.zeros(n, dtype=bool)       # the lower limit rises to final_lo
        self.down = np.zeros(n, dtype=bool)     # the upper limit falls to final_hi
        self.ramping = np.zeros(n, dtype=bool)  # up | down
        self.pinned = np.zeros(n, dtype=bool)
        self.speed = np.zeros(n)                # of each moving limit, >= 0
        self.active = False
        self._done = np.zeros(n, dtype=bool)
        self._any_done = False
        self._d = np.zeros(n)
        self._s = np.zeros(n)
        self._t1 = np.zeros(n)
        self._t2 = np.zeros(n)
        self._m = np.zeros(n, dtype=bool)
        self._m2 = np.zeros(n, dtype=bool)

    def begin(self, k: int, lo: float, hi: float, at: float) -> tuple[float, float]:
        """Configured limits ``lo..hi`` for joint ``k``, commanded at ``at``: returns the
        limits to apply now, the configured ones or, when ``at`` is outside them, widened to
        reach it (they close in from there at every :meth:`step`)."""
        self.final_lo[k], self.final_hi[k] = lo, hi
        self.up[k] = at < lo
        self.down[k] = at > hi
        outside = bool(self.up[k] or self.down[k])
        self.ramping[k] = self.pinned[k] = outside
        self.speed[k] = 0.0
        self._done[k] = False
        self.active = bool(self.ramping.any())
        return (min(lo, at), max(hi, at)) if outside else (lo, hi)

    def cancel(self, k: int, lo: float, hi: float) -> None:
        """Limits ``lo..hi`` for joint ``k`` apply at once: no closing in."""
        self.final_lo[k], self.final_hi[k] = lo, hi
        self.up[k] = self.down[k] = self.ramping[k] = self.pinned[k] = self._done[k] = False
        self.speed[k] = 0.0
        self.active = bool(self.ramping.any())

    def step(self, T: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Move every closing limit on by one tick of ``T`` > 0 (``lo``/``hi``: the loop's
        current limits, updated in place)."""
        d, s, t1, t2 = self._d, self._s, self._t1, self._t2
        # distance still to go
        np.subtract(self.final_lo, lo, out=d)
        np.subtract(hi, self.final_hi, out=t1)
        np.copyto(d, t1, where=self.down)
        np.maximum(d, 0.0, out=d)
        # speed: up to the approach speed, gaining at most a T, braking in time to stop there
        stopping_speed(d, self.brake, T, s, t1, t2)
        np.logical_not(self.amax_mask, out=self._m)
        np.divide(d, T, out=t1)
        np.copyto(s, t1, where=self._m)
        np.multiply(self.amax, T, out=t1)
        t1 += self.speed
        np.minimum(s, t1, out=s)
        np.minimum(s, self.approach, out=s)
        np.copyto(self.speed, s, where=self.ramping)
        # move, landing exactly on the configured value
        np.multiply(self.speed, T, out=t1)
        done = self._done
        np.subtract(d, t1, out=t2)
        np.less_equal(t2, ARRIVED, out=done)
        done &= self.ramping
        np.add(lo, t1, out=t2)
        np.copyto(lo, t2, where=self.up)
        np.subtract(hi, t1, out=t2)
        np.copyto(hi, t2, where=self.down)
        self._any_done = bool(done.any())
        if self._any_done:
            m = self._m
            np.logical_and(done, self.up, out=m)
            np.copyto(lo, self.final_lo, where=m)
            np.logical_and(done, self.down, out=m)
            np.copyto(hi, self.final_hi, where=m)
            np.copyto(self.speed, 0.0, where=done)

    def pin(self, out: np.ndarray, v: np.ndarray, fy: np.ndarray, fyd: np.ndarray, touched: np.ndarray,
            x: np.ndarray, lo: np.ndarray, hi: np.ndarray, commanded: np.ndarray, T: float) -> None:
        """Command pinned joints on their moving limit (``out``, velocity ``v`` over ``T`` from
        ``commanded``, follower state ``fy``/``fyd``, marked in ``touched``); a joint whose
        follower input ``x`` lies inside its configured limits is let go for good. Then
        retires the limits that arrived this tick."""
        inside, m = self._m, self._m2
        np.greater(x, self.final_lo, out=inside)
        inside &= self.up
        np.less(x, self.final_hi, out=m)
        m &= self.down
        inside |= m
        np.logical_not(inside, out=inside)
        self.pinned &= inside
        p = self.pinned
        if p.any():
            np.logical_and(p, self.up, out=m)
            np.copyto(out, lo, where=m)
            np.logical_and(p, self.down, out=m)
            np.copyto(out, hi, where=m)
            np.subtract(out, commanded, out=self._t1)
            self._t1 /= T
            np.copyto(v, self._t1, where=p)
            np.copyto(fy, out, where=p)
            np.copyto(fyd, self._t1, where=p)
            # arrived: at rest on the limit (a follower handed the ramp's speed would carry
            # the joint on past a target that sits on the limit, and back)
            np.logical_and(p, self._done, out=m)
            np.copyto(fyd, 0.0, where=m)
            touched |= p
        if self._any_done:
            keep = self._m
            np.logical_not(self._done, out=keep)
            self.up &= keep
            self.down &= keep
            self.ramping &= keep
            self.pinned &= keep
            self._done.fill(False)
            self._any_done = False
            self.active = bool(self.ramping.any())
