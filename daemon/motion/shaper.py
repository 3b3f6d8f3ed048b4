"""Feed the follower from a target stream that is slower than, or jittered against, the loop.

A 500 Hz loop fed by a 30 Hz stream sees each joint's target jump every ~16 ticks. Handing
those held targets straight to the follower lets it estimate the target velocity per tick
(``dx / T``), so with ``r != 0`` every arriving sample becomes a one-tick velocity kick: a 30 Hz
sawtooth in the output velocity, about 25x the acceleration of the same follower fed the
smooth signal. :class:`TargetShaper` sits between the stream and the follower. It turns the
samples of each joint into a continuous-time trajectory and, once per tick, evaluates it into
a target *and* a feed-forward velocity for ``SecondOrderFollower.update(T, x, xd)``, so the
velocity comes from the stream (successive samples and their arrival times, or a velocity
sent with the sample) and never from the tick length.

Modes (all vectorised over ``n`` joints; every joint keeps its own timing, so partial
updates are fine):

``"extrapolate"`` (default, no added latency)
    The quadratic through the last three samples of the joint, evaluated from the newest one
    onwards: feed-forward velocity is its derivative. It carries on linearly after one stream
    period and holds ``horizon`` periods after the newest sample, so a stream that stops
    cannot run the target away.
``"interpolate"`` (one stream period of latency, smoother)
    From wherever the target is when a sample arrives, a cubic segment reaches the sample one
    period after its (dejittered) sample time, arriving with the sample's velocity (sent, or
    estimated from the stream) and leaving with the current one, so position and velocity
    stay continuous.
``"naive"``
    What the follower does when fed raw samples: hold the newest sample and differentiate
    per tick. Offered as the reference the other two are measured against.

Steps. A sample that follows a pause (gap above ``pause`` periods or ``max_period``
seconds), the first sample ever, and -- with ``step_from_rest`` -- the first change after the
target stood still are *steps*: the target jumps at once and, on the next tick, the
feed-forward velocity is the jump over that tick, exactly as the follower would compute it,
so the follower starts with the ``r * zeta * w`` per unit step that r asks for.

Timing. Arrival times jitter; the samples were (usually) produced at a regular rate. Per
joint, an alpha-beta filter on arrival times estimates the stream period and a dejittered
sample time; velocities use the estimated period, so arrival jitter does not become velocity
noise. An arrival far from its prediction (a burst after a stall) re-phases the filter; when
the median of the last five intervals moves away from the estimate (the sender changed its
rate, slower or faster), the estimate restarts there.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final, Literal, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .wrap import PeriodError, Periods

Mode: TypeAlias = Literal["extrapolate", "interpolate", "naive"]
JointSelector: TypeAlias = "None | int | slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]"
FloatArray: TypeAlias = NDArray[np.float64]

# Alpha-beta gains once the start-up least-squares fit has faded: about 20 samples of memory,
# beta from the Benedict-Bordner relation (well damped, no ringing of the period estimate).
_ALPHA_MIN: Final = 0.1
_BETA_MIN: Final = _ALPHA_MIN**2 / (2.0 - _ALPHA_MIN)
# Samples after which the least-squares gains are below both minima.
_FADED: Final = 40
# An arrival more than this many periods from its prediction is not jitter: re-phase.
_RESYNC: Final = 0.5
# Rate changes: the median of the last _GAPS intervals (bursts and pauses excluded) moving
# more than _RATE_CHANGE from the estimate restarts it there, within about three samples.
_GAPS: Final = 5
_RATE_CHANGE: Final = 0.2
# Segment times of a joint that holds: any finite t minus these clips to "held".
_NEVER: Final = -1e300
# A late sample still gets at least this fraction of a period to reach (interpolate mode).
_MIN_SEGMENT: Final = 0.25


class TargetShaper:
    """Per-joint target trajectories between stream samples; see the module docstring.

    Use: call :meth:`on_sample` whenever targets arrive (any subset of joints, with their
    arrival time on the loop's clock), and :meth:`at` once per tick with the tick's time;
    pass its ``(x, xd)`` to ``SecondOrderFollower.update(T, x, xd)``.

    Args:
        n: number of joints.
        mode: ``"extrapolate"``, ``"interpolate"`` or ``"naive"`` (see module docstring).
        x0: initial target per joint (scalar broadcasts), normally the present positions.
        t0: the loop time the shaper starts at (the tick before the first :meth:`at`); lets a
            step arriving before the first tick still get its kick.
        pause: a gap longer than this many stream periods makes the next sample a step.
        horizon: hold the target this many periods after the newest sample (>= 1).
        max_period: seconds; a longer gap is a pause even before the period is known.
        step_from_rest: treat the first change after the target stood still (two unchanged
            increments, or one right after a step) as a step.
        rest_tolerance: changes up to this size (joint units) count as standing still.
        wrap: per-joint wrap period (e.g. 360.0 for a continuous-rotation joint in degrees),
            ``None``/NaN for none; differences are taken the shortest way round.
    """

    MODES: Final[tuple[str, ...]] = ("extrapolate", "interpolate", "naive")

    def __init__(
        self,
        n: int,
        mode: Mode = "extrapolate",
        *,
        x0: ArrayLike = 0.0,
        t0: float | None = None,
        pause: float = 3.0,
        horizon: float = 1.5,
        max_period: float = 0.5,
        step_from_rest: bool = True,
        rest_tolerance: float = 0.0,
        wrap: ArrayLike | None = None,
    ) -> None:
        self._check_settings(n, mode, pause, horizon, max_period, rest_tolerance)
        self.n: Final = int(n)
        self.mode: Final[str] = mode
        self.pause: Final = float(pause)
        self.horizon: Final = float(horizon)
        self.max_period: Final = float(max_period)
        self.step_from_rest: Final = bool(step_from_rest)
        self.rest_tolerance: Final = float(rest_tolerance)
        self._all = np.arange(self.n)
        try:
            self._wrap = Periods.of(self._per_joint("wrap", np.nan if wrap is None else wrap, allow_nan=True), self.n)
        except PeriodError as exc:
            raise ValueError(f"wrap[{exc.joint}]: expected a period > 0, got {exc.value!r}") from None
        self._wraps = self._wrap.any
        self._allocate(self.n)
        self._cubic = mode == "interpolate"  # segments are cubics (else at most quadratics)
        # Every joint in a regular run with a known period and faded filter gains: the
        # common case, which on_sample checks and updates in far fewer numpy calls.
        self._steady = False
        self._fast = True   # tests switch the fast path off to compare it with the general one
        # The steady path's bound on |interval / period - 1| and |arrival error| / period (as
        # a multiple of _RESYNC, scaled onto the same bound): inside the general path's
        # rate-change, pause and re-phase bounds by a relative 1e-9. 0 = no steady path (a
        # pause bound below 1 + _RATE_CHANGE would need a bound of its own).
        self._steady_interval = _RATE_CHANGE * (1.0 - 1e-9) if self.pause >= 1.0 + _RATE_CHANGE else 0.0
        self._resync_scale = _RATE_CHANGE / _RESYNC
        self.reset(x0, t0)

    @classmethod
    def _check_settings(cls, n: int, mode: str, pause: float, horizon: float, max_period: float,
                        rest_tolerance: float) -> None:
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n: expected a positive joint count, got {n!r}")
        if mode not in cls.MODES:
            raise ValueError(f"mode: expected one of {', '.join(cls.MODES)}, got {mode!r}")
        for name, value, low in (("pause", pause, 1.0), ("horizon", horizon, 1.0)):
            if not (math.isfinite(value) and value >= low):
                raise ValueError(f"{name}: expected a number >= {low}, got {value!r}")
        if not (math.isfinite(max_period) and max_period > 0.0):
            raise ValueError(f"max_period: expected seconds > 0, got {max_period!r}")
        if not (math.isfinite(rest_tolerance) and rest_tolerance >= 0.0):
            raise ValueError(f"rest_tolerance: expected a number >= 0, got {rest_tolerance!r}")

    def _allocate(self, n_: int) -> None:
        """The per-joint state (its values come from :meth:`reset`)."""
        # Newest-first history of the current run (since the last step): values, sender
        # velocities (NaN = not sent), and how many samples the run holds (0 = none ever).
        self._hist = np.zeros((3, n_))
        self._vhist = np.full((2, n_), np.nan)
        self._run = np.zeros(n_, dtype=np.int64)
        # Timing per joint: raw arrival, dejittered sample time, period estimate (NaN until
        # two samples), samples in the current fit, the last intervals (rate changes).
        self._arrival = np.full(n_, np.nan)
        self._that = np.full(n_, np.nan)
        self._period = np.full(n_, np.nan)
        self._nfit = np.zeros(n_, dtype=np.int64)
        self._gaps = np.full((_GAPS, n_), np.nan)  # newest first; NaN = none
        # The trajectory: cubic c0..c3 in (t - s0) up to s_end, then linear at v_end up to
        # s_hold, then held.
        self._s0 = np.zeros(n_)
        self._c = np.zeros((4, n_))
        self._s_end = np.zeros(n_)
        self._s_hold = np.zeros(n_)
        self._v_end = np.zeros(n_)
        # Derived once per sample so that at() is a handful of vector operations: the lengths
        # of the cubic and of the tail, the derivative's coefficients (c1, 2 c2, 3 c3).
        self._dur = np.zeros(n_)
        self._tail = np.zeros(n_)
        self._dc = np.zeros((3, n_))
        self._kick = np.zeros(n_, dtype=bool)
        self._kick_pending = False
        self._x_tick = np.zeros(n_)
        self._t_tick: float | None = None
        # Per-tick scratch, so at() allocates nothing but the two arrays it returns.
        self._d = np.empty(n_)
        self._e = np.empty(n_)
        self._x = np.empty(n_)
        self._xd = np.empty(n_)
        self._mask = np.empty(n_, dtype=bool)
        self._next_arrival: tuple[float, float] | None = None   # (early, when): next_arrival's

    # ----------------------------------------------------------------------------- public
    def reset(self, x: ArrayLike | None = None, t: float | None = None) -> None:
        """Forget the stream; hold ``x`` (default: the current targets) with no kick pending.

        ``t`` is the loop time of the reset (see ``t0``)."""
        held = self._x_tick.copy() if x is None else self._per_joint("x", x)
        self._next_arrival = None
        self._hist[:] = held
        self._vhist[:] = np.nan
        self._run[:] = 0
        for a in (self._arrival, self._that, self._period):
            a[:] = np.nan
        self._nfit[:] = 0
        self._gaps[:] = np.nan
        self._hold(self._all, held)
        self._kick[:] = False
        self._kick_pending = False
        self._steady = False
        self._x_tick[:] = held
        self._t_tick = None if t is None else self._time("t", t)

    def on_sample(
        self,
        joints: JointSelector,
        values: ArrayLike,
        t: float,
        velocities: ArrayLike | None = None,
    ) -> None:
        """New targets for some joints, arrived at loop time ``t``.

        ``joints`` selects them (``None`` = all, an index, a slice, indices or a boolean mask
        of length n); ``values`` and ``velocities`` (target velocity per unit time sent with
        the targets; NaN where not sent) align with the selection. Raises ValueError naming
        the joint for a non-finite value, before changing any state.
        """
        t = self._time("t", t)
        idx = self._select(joints)
        vals = self._aligned("values", values, idx, allow_nan=False)
        self._next_arrival = None       # the timing filter moves: ask again
        vels = None if velocities is None else self._aligned("velocities", velocities, idx, allow_nan=True)
        if idx.size == 0:
            return
        if idx is not self._all and idx.size > 1 and np.unique(idx).size != idx.size:
            raise ValueError("joints: each joint may appear once per sample")
        # All joints at once (the common case): slices index without copying.
        sel: slice | NDArray[np.intp] = slice(None) if idx is self._all else idx
        if self._steady and self._fast and idx is self._all and self._on_steady_sample(vals, vels, t):
            return
        gap = t - self._arrival[sel]
        np.maximum(gap, 0.0, out=gap)  # an out-of-order arrival counts as a burst
        run = self._run[sel].copy()
        restart = self._track_rate(sel, gap)
        period = self._period[sel]
        # Comparisons with NaN are False: an unknown period never declares a pause.
        step = (run == 0) | (gap > self.max_period) | (gap > self.pause * period)
        that, period = self._retime(sel, step, restart, gap, t)
        if self.step_from_rest:
            step |= self._starts_from_rest(sel, run, vals)
        any_step = bool(step.any())
        self._push(sel, step if any_step else None, vals, vels)
        if self.mode == "naive":
            self._hold(sel, vals)
        else:
            v, a = self._estimate(sel, period)
            self._plan(sel, step if any_step else None, t, that, period, v, a)
            if any_step:
                self._kick[sel] |= step
                self._kick_pending = True
        self._arrival[sel] = t
        self._steady = (int(self._run.min()) == 3 and int(self._nfit.min()) >= _FADED
                        and bool(np.isfinite(self._period).all()))

    def at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Targets and feed-forward velocities for the tick at loop time ``t``.

        Returns two new arrays of shape (n,). A pending step kick is delivered here: its
        velocity is the jump over the time since the previous call.
        """
        t = self._time("t", t)
        x, xd, d, e, mask = self._x, self._xd, self._d, self._e, self._mask
        c0, c1, c2, c3 = self._c
        # d: time into the cubic (negative before a dejittered sample time that lies just
        # ahead of the arrival: the polynomial holds there too); e: time into the linear tail.
        np.subtract(t, self._s0, out=d)
        np.minimum(d, self._dur, out=d)
        np.subtract(t, self._s_end, out=e)
        np.maximum(e, 0.0, out=e)
        np.minimum(e, self._tail, out=e)
        # x = c0 + d (c1 + d (c2 + d c3)) + v_end e;  xd = c1 + d (2 c2 + 3 d c3), which is
        # v_end on the tail (d stops at the cubic's end), zeroed once held.
        if self._cubic:
            np.multiply(c3, d, out=x)
            x += c2
            x *= d
            np.multiply(self._dc[2], d, out=xd)
            xd += self._dc[1]
            xd *= d
        else:
            np.multiply(c2, d, out=x)
            np.multiply(self._dc[1], d, out=xd)
        x += c1
        x *= d
        x += c0
        np.multiply(self._v_end, e, out=e)
        x += e
        xd += c1
        np.less(t, self._s_hold, out=mask)
        xd *= mask
        dt = None if self._t_tick is None else t - self._t_tick
        if dt is not None and dt > 0.0:
            if self.mode == "naive":
                np.copyto(xd, self._diff(x, self._x_tick, slice(None)))
                xd /= dt
            elif self._kick_pending:
                k = np.flatnonzero(self._kick)
                xd[k] = self._diff(x[k], self._x_tick[k], k) / dt
                self._kick[k] = False
                self._kick_pending = False
        elif self.mode == "naive":
            xd[:] = 0.0
        self._x_tick[:] = x
        self._t_tick = t
        return x.copy(), xd.copy()

    @property
    def period(self) -> FloatArray:
        """Estimated stream period per joint in seconds (NaN until two samples arrived)."""
        return self._period.copy()

    def next_arrival(self, early: float = 0.25) -> float:
        """When the next sample of any joint is expected: its predicted arrival, ``early``
        stream periods ahead to allow for jitter; NaN while no joint has a period estimate.
        (The bus workers keep their reads out of the way of the write that will carry it.)

        The loop asks every tick; the answer only changes with a sample (or a reset), so it
        is worked out once per sample and ``early``."""
        cached = self._next_arrival
        if cached is not None and cached[0] == early:
            return cached[1]
        nxt = self._d
        np.multiply(self._period, 1.0 - early, out=nxt)
        nxt += self._that
        value = float(np.fmin.reduce(nxt))
        self._next_arrival = (early, value)
        return value

    def age(self, t: float) -> FloatArray:
        """Seconds since each joint's newest sample (inf if none yet): for staleness checks."""
        ages = t - self._arrival
        ages[np.isnan(ages)] = np.inf
        return ages

    # --------------------------------------------------------------------------- internals
    def _on_steady_sample(self, vals: FloatArray, vels: FloatArray | None, t: float) -> bool:
        """:meth:`on_sample` for every joint of a steady stream, or False (nothing changed)
        when this sample is not steady for some joint and needs the general path.

        Steady (``_steady``): every run holds three samples, every period is known and the
        filter gains have faded. The sample keeps it steady when, for every joint, its
        interval is usable and near the period (no rate change to check), it is no pause
        and arrives near its prediction (no re-phase), it does not start from rest, and no
        velocity was sent. The general path then takes the branches written out here, with
        the same arithmetic in the same order: the results are the same to the bit
        (tests/test_stream.py compares both paths). The interval check is on the ratio to the
        period, a hair inside the general path's bounds so that rounding can only send a
        borderline sample to the general path, never keep one here that it would treat
        differently.
        """
        if not self._steady_interval or (vels is not None and not np.isnan(vels).all()):
            return False
        period = self._period
        gap = t - self._arrival
        if not (gap.min() > 1e-6 and gap.max() <= self.max_period):
            return False    # also catches an out-of-order arrival (negative gap)
        ratio = gap / period
        ratio -= 1.0
        np.abs(ratio, out=ratio)
        predicted = self._that + period
        err = t - predicted
        off = np.abs(err)
        off /= period
        np.maximum(ratio, off * self._resync_scale, out=ratio)
        if not ratio.max() <= self._steady_interval:
            return False
        if self.step_from_rest and self._starts_from_rest(slice(None), self._run, vals).any():
            return False
        hist = self._hist
        gaps = self._gaps
        gaps[1:] = gaps[:-1]
        gaps[0] = gap
        that = predicted + _ALPHA_MIN * err
        period = np.minimum(np.maximum(period + _BETA_MIN * err, 0.5 * period), 2.0 * period)
        self._that[:] = that
        self._period[:] = period
        self._nfit += 1
        hist[1:] = hist[:-1]
        hist[0] = vals
        vh = self._vhist
        vh[1] = vh[0]
        vh[0] = np.nan
        whole = slice(None)
        if self.mode == "naive":
            self._hold(whole, vals)
        elif self.mode == "extrapolate":
            self._extrapolate_steady(that, period)
        else:
            v, a = self._estimate(whole, period)
            self._plan(whole, None, t, that, period, v, a)
        self._arrival[:] = t
        return True

    def _extrapolate_steady(self, that: FloatArray, period: FloatArray) -> None:
        """``_estimate`` + ``_plan`` + ``_store`` of the extrapolate mode for every joint of a
        steady run (three samples, known period, no sent velocity), written into the
        trajectory arrays with the same arithmetic."""
        hist = self._hist
        d1 = self._diff(hist[0], hist[1], self._all)
        d2 = self._diff(hist[1], hist[2], self._all)
        v = (3.0 * d1 - d2) / (2.0 * period)
        a = (d1 - d2) / (period * period)
        self._s0[:] = that
        c = self._c
        c[0] = hist[0]
        c[1] = v
        np.multiply(0.5, a, out=c[2])
        c[3] = 0.0
        np.add(that, period, out=self._s_end)
        np.add(that, self.horizon * period, out=self._s_hold)
        np.multiply(a, period, out=a)
        np.add(v, a, out=self._v_end)
        np.subtract(self._s_end, self._s0, out=self._dur)
        np.subtract(self._s_hold, self._s_end, out=self._tail)
        dc = self._dc
        dc[0] = v
        np.multiply(2.0, c[2], out=dc[1])
        dc[2] = 0.0

    def _track_rate(self, sel: slice | NDArray[np.intp], gap: FloatArray) -> NDArray[np.bool_]:
        """Record the intervals; restart the period estimate of joints whose rate changed.

        Returns which of the selected joints restarted."""
        period = self._period[sel].copy()
        # Bursts (a fraction of a period) and pauses say nothing about the sender's rate.
        usable = (gap <= self.max_period) & ~(gap < 0.25 * period) & (gap > 1e-6)
        gaps = self._gaps[:, sel]
        if usable.all():
            gaps[1:] = gaps[:-1]
            gaps[0] = gap
        else:
            gaps[1:] = np.where(usable, gaps[:-1], gaps[1:])
            gaps[0] = np.where(usable, gap, gaps[0])
        if not isinstance(sel, slice):
            self._gaps[:, sel] = gaps
        # The median can only have moved away if this interval is away too: check just those.
        suspect = np.flatnonzero(usable & (np.abs(gap - period) > _RATE_CHANGE * period))
        changed = np.zeros(gap.size, dtype=bool)
        if suspect.size:
            recent = gaps[:, suspect]
            count = np.sum(~np.isnan(recent), axis=0)
            ordered = np.sort(recent, axis=0)  # NaN sorts last
            cols = np.arange(suspect.size)
            median = 0.5 * (ordered[(count - 1) // 2, cols] + ordered[count // 2, cols])
            moved = (count >= 3) & (np.abs(median - period[suspect]) > _RATE_CHANGE * period[suspect])
            changed[suspect] = moved
            self._period[self._all[sel][suspect[moved]]] = median[moved]
        return changed

    def _retime(
        self,
        sel: slice | NDArray[np.intp],
        step: NDArray[np.bool_],
        restart: NDArray[np.bool_],
        gap: FloatArray,
        t: float,
    ) -> tuple[FloatArray, FloatArray]:
        """Update the timing filter of the selected joints; return their sample time and period.

        An alpha-beta filter on arrival times: the sample time is predicted from the previous
        one and the period, and both are corrected by a fraction of the prediction error.
        Its gains start as a least-squares line fit over the samples so far and fade into
        fixed ones.
        """
        that = self._that[sel]
        period = self._period[sel]
        nfit = self._nfit[sel] + 1
        known = np.isfinite(period)
        uniform = not step.any() and not restart.any() and bool(known.all())
        if uniform:  # steady stream: every joint is a regular sample of a known period
            predicted = that + period
            err = t - predicted
            fit = ~(np.abs(err) > _RESYNC * period)
        else:
            second = ~step & ~known  # second sample of a fit: the first interval is the period
            regular = ~step & known & ~restart
            predicted = that + np.where(known, period, 0.0)
            err = np.where(regular, t - predicted, 0.0)
            fit = regular & ~(np.abs(err) > _RESYNC * period)
        if int(nfit.min()) >= _FADED:
            alpha, beta = _ALPHA_MIN, _BETA_MIN
        else:
            k = nfit.astype(np.float64)
            alpha = np.maximum(_ALPHA_MIN, 2.0 * (2.0 * k - 1.0) / (k * (k + 1.0)))
            beta = np.maximum(_BETA_MIN, 6.0 / (k * (k + 1.0)))
        new_that = predicted + alpha * err
        new_period = np.minimum(np.maximum(period + beta * err, 0.5 * period), 2.0 * period)
        if uniform and fit.all():
            that, period = new_that, new_period
        else:
            that = np.where(fit, new_that, t)
            period = np.where(fit, new_period, period)
            if not uniform:
                period = np.where(second & (gap > 1e-6), gap, period)
                nfit = np.where(step, 1, np.where(second | restart, 2, nfit))
        self._that[sel] = that
        self._period[sel] = period
        self._nfit[sel] = nfit
        return that, period

    def _starts_from_rest(self, sel: slice | NDArray[np.intp], run: NDArray[np.int64], vals: FloatArray) -> NDArray[np.bool_]:
        """Joints whose target stood still (the last two increments of the run near zero) and
        now moves. One still increment is not enough: a sine sampled symmetrically about its
        peak repeats a value once."""
        tol = self.rest_tolerance
        hist = self._hist[:, sel]
        moves = np.abs(self._diff(vals, hist[0], sel)) > tol
        moves &= run >= 2
        if not moves.any():
            return moves
        moves &= np.abs(self._diff(hist[0], hist[1], sel)) <= tol
        moves &= np.abs(self._diff(hist[1], hist[2], sel)) <= tol
        return moves

    def _push(
        self, sel: slice | NDArray[np.intp], step: NDArray[np.bool_] | None, vals: FloatArray, vels: FloatArray | None
    ) -> None:
        """Append the samples to each joint's run; a step (``step`` None: none) starts a new run."""
        hist = self._hist[:, sel]
        vh = self._vhist[:, sel]
        run = self._run[sel]
        if step is None:
            hist[1:] = hist[:-1]
            vh[1] = vh[0]
            run = np.minimum(run + 1, 3)
        else:
            hist[2] = np.where(step, vals, hist[1])
            hist[1] = np.where(step, vals, hist[0])
            vh[1] = np.where(step, np.nan, vh[0])
            run = np.where(step, 1, np.minimum(run + 1, 3))
        hist[0] = vals
        vh[0] = np.nan if vels is None else vels
        if not isinstance(sel, slice):
            self._hist[:, sel] = hist
            self._vhist[:, sel] = vh
        self._run[sel] = run

    def _estimate(self, sel: slice | NDArray[np.intp], period: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Velocity and acceleration at the newest sample of each selected joint's run.

        Backward differences of the quadratic through the run's last three samples (only the
        first-order one for a run of two), at uniform spacing h = the dejittered period, so
        arrival jitter does not enter. A velocity sent with the sample replaces the estimate;
        successive sent velocities give the acceleration.
        """
        run = self._run[sel]
        h = period if bool(np.isfinite(period).all()) else np.where(np.isfinite(period), period, np.inf)
        hist = self._hist[:, sel]
        d1 = self._diff(hist[0], hist[1], sel)
        d2 = self._diff(hist[1], hist[2], sel)
        v = (3.0 * d1 - d2) / (2.0 * h)
        a = (d1 - d2) / (h * h)
        if int(run.min()) < 3:
            v = np.where(run >= 3, v, np.where(run == 2, d1 / h, 0.0))
            a = np.where(run >= 3, a, 0.0)
        sent = self._vhist[0, sel]
        given = np.isfinite(sent)
        if given.any():
            prev = self._vhist[1, sel]
            a = np.where(given, np.where(np.isfinite(prev), (sent - prev) / h, 0.0), a)
            v = np.where(given, sent, v)
        return v, a

    def _plan(
        self,
        sel: slice | NDArray[np.intp],
        step: NDArray[np.bool_] | None,
        t: float,
        that: FloatArray,
        period: FloatArray,
        v: FloatArray,
        a: FloatArray,
    ) -> None:
        """Replace the selected joints' trajectories after their new samples (``step`` None:
        no step among them)."""
        x_new = self._hist[0, sel]
        known = np.isfinite(period)
        all_known = bool(known.all())
        p = period if all_known else np.where(known, period, 0.0)
        size = x_new.size
        if self.mode == "interpolate":
            # Start where the target is now, with its velocity; land on the sample one period
            # after its sample time, with the sample's velocity (cubic Hermite segment).
            x_now, v_now = self._evaluate(sel, t)
            dur = np.maximum(that + p - t, _MIN_SEGMENT * p)
            moving = known if step is None else known & ~step
            dur = np.where(moving, dur, 0.0)
            dx = self._diff(x_new, x_now, sel)
            safe = np.where(dur > 0.0, dur, 1.0)
            c2 = np.where(dur > 0.0, (3.0 * dx - (2.0 * v_now + v) * safe) / safe**2, 0.0)
            c3 = np.where(dur > 0.0, (-2.0 * dx + (v_now + v) * safe) / safe**3, 0.0)
            s0 = np.full(size, t)
            s_end = t + dur
            s_hold = s_end + (self.horizon - 1.0) * p
            if step is None:
                c0, c1 = x_now, v_now
            else:
                c0, c1 = np.where(step, x_new, x_now), np.where(step, v, v_now)
                s_hold = np.where(step, t + self.horizon * p, s_hold)
            v_end = v
        else:
            # Extrapolate the quadratic for one period, then straight on, then hold.
            c0, c1, c2, c3 = x_new, v, 0.5 * a, np.zeros(size)
            s0 = that
            s_end = that + p
            s_hold = that + self.horizon * p
            v_end = v + a * p
        if not all_known:
            # Without a period there is no bound on extrapolation: hold the sample.
            hold = ~known
            v_end = np.where(hold, 0.0, v_end)
            if self.mode == "extrapolate":
                c1 = np.where(hold, 0.0, c1)
            s_hold = np.where(hold, s_end, s_hold)
        self._store(sel, s0, (c0, c1, c2, c3), s_end, s_hold, v_end)

    def _hold(self, sel: slice | NDArray[np.intp], vals: FloatArray) -> None:
        zero = np.zeros(np.shape(vals))
        never = np.full(np.shape(vals), _NEVER)
        self._store(sel, never, (vals, zero, zero, zero), never, never, zero)

    def _store(
        self,
        idx: slice | NDArray[np.intp],
        s0: FloatArray,
        c: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
        s_end: FloatArray,
        s_hold: FloatArray,
        v_end: FloatArray,
    ) -> None:
        self._s0[idx] = s0
        for row, coef in enumerate(c):
            self._c[row, idx] = coef
        self._s_end[idx] = s_end
        self._s_hold[idx] = s_hold
        self._v_end[idx] = v_end
        self._dur[idx] = s_end - s0
        self._tail[idx] = s_hold - s_end
        self._dc[0, idx] = c[1]
        self._dc[1, idx] = 2.0 * c[2]
        self._dc[2, idx] = 3.0 * c[3]

    def _evaluate(self, idx: slice | NDArray[np.intp], t: float) -> tuple[FloatArray, FloatArray]:
        """Position and velocity of the selected joints' current trajectories at ``t``."""
        s0 = self._s0[idx]
        c0, c1, c2, c3 = self._c[:, idx]
        d = np.minimum(t - s0, self._dur[idx])
        e = np.minimum(np.maximum(t - self._s_end[idx], 0.0), self._tail[idx])
        x = c0 + d * (c1 + d * (c2 + d * c3)) + self._v_end[idx] * e
        v = np.where(t < self._s_hold[idx], c1 + d * (2.0 * c2 + 3.0 * d * c3), 0.0)
        return x, v

    def _diff(self, a: FloatArray, b: FloatArray, idx: slice | NDArray[np.intp]) -> FloatArray:
        """a - b, the shortest way round for wrapping joints."""
        d = a - b
        return self._wrap.shortest_of(d, idx) if self._wraps else d

    def _select(self, joints: JointSelector) -> NDArray[np.intp]:
        if joints is None:
            return self._all
        try:
            sel = np.asarray(joints)
            if sel.size == 0:
                return np.zeros(0, dtype=np.intp)
            if sel.dtype == bool:
                if sel.shape != (self.n,):
                    raise IndexError(f"a boolean mask needs {self.n} entries, got shape {sel.shape}")
                if sel.all():
                    return self._all
            return np.atleast_1d(self._all[joints if isinstance(joints, slice) else sel])
        except (IndexError, TypeError, ValueError) as exc:
            raise ValueError(f"joints: {joints!r} does not select joints of 0..{self.n - 1} ({exc})") from None

    def _aligned(self, name: str, data: ArrayLike, idx: NDArray[np.intp], *, allow_nan: bool) -> FloatArray:
        try:
            arr = np.asarray(data, dtype=np.float64)
            if arr.shape != idx.shape:  # broadcast_to costs more than the rest of the checks
                arr = np.broadcast_to(arr, idx.shape)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected {idx.size} numbers, got {data!r}") from None
        if np.isfinite(arr).all():
            return arr
        bad = np.flatnonzero(np.isinf(arr) | (np.isnan(arr) if not allow_nan else False))
        if bad.size:
            raise ValueError(f"{name}: joint {idx[bad[0]]}: not a finite number ({arr[bad[0]]!r})")
        return arr

    def _per_joint(self, name: str, data: ArrayLike, *, allow_nan: bool = False) -> FloatArray:
        return self._aligned(name, data, self._all, allow_nan=allow_nan).copy()

    @staticmethod
    def _time(name: str, t: float) -> float:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"{name}: expected a finite time in seconds, got {t!r}")
        return t
