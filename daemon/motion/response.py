"""The follower's continuous-time model H(s): parameters, damped modes, step response, metrics.

    k2 y'' + k1 y' + y = x + k3 x'        k1 = 2 zeta / w,  k2 = 1 / w^2,  k3 = r zeta / w
    H(s) = (r zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)          w = 2 pi f

Everything here is closed form. The homogeneous solution of the error e = y - (particular
solution) is built from two "damped modes" that every regime shares:

    C(t) = exp(-zeta w t) cos(d t)        S(t) = exp(-zeta w t) sin(d t) / d      (zeta < 1)

(cosh/sinh for zeta > 1, C = exp(-w t), S = t exp(-w t) at zeta = 1). The transition matrix of
[e, e'] over t is [[C + zeta w S, S], [-w^2 S, C - zeta w S]]. The forms below never subtract
nearly equal numbers, so they stay accurate as zeta -> 1 from either side, and the over-damped
form never overflows (no cosh(d t) times exp(-zeta w t) for large t).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

UNDER: Final = 0
CRITICAL: Final = 1
OVER: Final = 2

SETTLING_BAND: Final = 0.02
RISE_LOW: Final = 0.1
RISE_HIGH: Final = 0.9


def _first_bad(values: NDArray[np.float64], ok: NDArray[np.bool_]) -> tuple[int, float] | None:
    bad = np.flatnonzero(~ok)
    return (int(bad[0]), float(values[bad[0]])) if bad.size else None


def check_params(f: NDArray[np.float64], zeta: NDArray[np.float64], r: NDArray[np.float64]) -> None:
    """Raise ValueError naming the first joint whose f, zeta or r is out of range."""
    with np.errstate(invalid="ignore"):
        rules = (
            ("f", f, np.isfinite(f) & (f > 0), "must be finite and > 0"),
            ("zeta", zeta, np.isfinite(zeta) & (zeta >= 0), "must be finite and >= 0"),
            ("r", r, np.isfinite(r), "must be finite"),
        )
    for name, values, ok, rule in rules:
        bad = _first_bad(values, ok)
        if bad is not None:
            raise ValueError(f"joint {bad[0]}: {name} {rule} (got {bad[1]!r})")


def regime(zeta: float) -> int:
    return UNDER if zeta < 1.0 else CRITICAL if zeta == 1.0 else OVER


def mode_rates(zeta: NDArray[np.float64], w: NDArray[np.float64], kind: int) -> tuple[NDArray, NDArray]:
    """(decay rate of the slowest mode, d) for joints that all share regime `kind`."""
    if kind == UNDER:
        return zeta * w, w * np.sqrt((1.0 - zeta) * (1.0 + zeta))
    if kind == CRITICAL:
        return zeta * w, np.zeros_like(w)
    root = np.sqrt((zeta - 1.0) * (zeta + 1.0))
    # zeta w - d written without the cancellation that large zeta would cause.
    return w / (zeta + root), w * root


# zeta = 1 exactly is treated as over-damped with this d (1/s): S = -a expm1(-2 d t) / (2 d)
# is then a t to rounding, and the formulas need no third branch.
_CRITICAL_D = 1e-150


class DampedModes:
    """C(t) and S(t) (see module doc) for any mix of joints, constants precomputed.

    One complex exp of the slowest pole p = -rate + i d gives, under-damped,
    exp(-zeta w t) (cos + i sin)(d t) at once. Over-damped joints (d real, p real) add
    m = expm1(-2 d t): C = Re(e^pt) (1 + m/2), S = -Re(e^pt) m / (2 d), which never overflows
    (no cosh(d t) * exp(-zeta w t)) and never divides 0 by 0 as d -> 0. All joints share one
    pass, so a robot mixing regimes costs no more than two: about four vector operations when
    every joint is under-damped, eleven otherwise.
    """

    def __init__(self, zeta: NDArray[np.float64], w: NDArray[np.float64]) -> None:
        under = zeta < 1.0
        root = np.sqrt(np.abs((1.0 - zeta) * (1.0 + zeta)))
        d = np.where(zeta == 1.0, _CRITICAL_D, w * root)
        # slowest decay rate; over-damped zeta w - d written without cancellation
        rate = np.where(under, zeta * w, w / (zeta + root))
        self.pole = np.where(under, -rate + 1j * d, -rate + 0j)
        self.pole_flat = self.pole.view(np.float64)  # (Re, Im) pairs: scaling by t is a real product
        self.mixed = not bool(under.all())
        # C = Re(e^pt) + c_rem Re(e^pt) m, S = im_scale Im(e^pt) + re_scale Re(e^pt) m: every
        # coefficient that is linear in C and S is linear in (Re, Im, Re m) with these factors.
        self.im_scale = np.where(under, 1.0 / d, 0.0)
        self.re_scale = np.where(under, 0.0, -0.5 / d)
        self.c_rem = np.where(under, 0.0, 0.5)
        self.neg_2d = np.where(under, 0.0, -2.0 * d)

    def fill(self, t: NDArray[np.float64] | float, cs: NDArray[np.float64], cwork: NDArray[np.complex128],
             work: NDArray[np.float64]) -> None:
        """cs[0] = C(t), cs[1] = S(t); cs is (2, m), cwork/work (m,) for the broadcast size m."""
        np.multiply(self.pole, t, out=cwork)
        np.exp(cwork, out=cwork)
        if not self.mixed:
            np.copyto(cs[0], cwork.real)
            np.multiply(cwork.imag, self.im_scale, out=cs[1])
            return
        c, s, re = cs[0], cs[1], cwork.real
        np.multiply(self.neg_2d, t, out=work)
        np.expm1(work, out=work)  # 0 for under-damped joints
        np.multiply(re, work, out=s)
        s *= self.re_scale
        np.multiply(cwork.imag, self.im_scale, out=c)
        s += c
        np.multiply(work, 0.5, out=c)
        c += 1.0
        c *= re


def _scalar_params(f: float, zeta: float, r: float) -> tuple[float, float, float]:
    f_, z_, r_ = (float(v) for v in (f, zeta, r))
    try:
        check_params(np.array([f_]), np.array([z_]), np.array([r_]))
    except ValueError as exc:  # one scalar system: the "joint 0" prefix would only confuse
        raise ValueError(str(exc).removeprefix("joint 0: ")) from None
    return f_, z_, r_


def step_response(f: float, zeta: float, r: float, t: ArrayLike) -> NDArray[np.float64]:
    """Continuous unit-step response of H(s) at times t (0 for t < 0), in closed form.

    y(t) = 1 - C(t) + (r - 1) zeta w S(t); its initial slope is r zeta w.
    """
    f, zeta, r = _scalar_params(f, zeta, r)
    t_arr = np.asarray(t, dtype=np.float64)
    w = 2.0 * math.pi * f
    tc = np.maximum(t_arr, 0.0).reshape(-1)
    cs = np.empty((2, tc.size))
    modes = DampedModes(np.array([zeta]), np.array([w]))
    modes.fill(tc, cs, np.empty(tc.size, dtype=np.complex128), np.empty(tc.size))
    y = 1.0 - cs[0] + (r - 1.0) * zeta * w * cs[1]
    return np.where(t_arr < 0.0, 0.0, y.reshape(t_arr.shape))


@dataclass(frozen=True)
class StepMetrics:
    """Figures of the continuous unit-step response (times in seconds, sizes as fractions)."""

    overshoot: float  # peak above the final value; 0.0 if it never goes above
    peak_time: float  # time of that peak; nan without overshoot
    undershoot: float  # dip below the start (r < 0 winds up the wrong way first); 0.0 if none
    rise_time: float  # first reaching 10 % to first reaching 90 %
    settling_time: float  # last time outside the 2 % band; inf when zeta = 0 (rings forever)


def _bisect(g: Callable[[float], float], lo: float, hi: float) -> float:
    """Root of g on [lo, hi] where g(lo) and g(hi) differ in sign (g monotone there)."""
    g_lo = g(lo)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        g_mid = g(mid)
        if (g_mid > 0) == (g_lo > 0):
            lo, g_lo = mid, g_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _slope_zeros(f: float, zeta: float, r: float, t_end: float, count: int) -> list[float]:
    """Times t > 0 where y'(t) = 0 (the step response's extrema), ascending, at most `count`.

    y'(t) = r zeta w C(t) + w^2 (1 - r zeta^2) S(t); between these times y is monotone.
    """
    w = 2.0 * math.pi * f
    a, b = r * zeta * w, w * w * (1.0 - r * zeta * zeta)
    kind = regime(zeta)
    if kind == UNDER:
        # y' = exp(-zeta w t) [a cos(d t) + (b / d) sin(d t)]: zeros every pi / d.
        d = w * math.sqrt((1.0 - zeta) * (1.0 + zeta))
        theta = math.atan2(-a, b / d) % math.pi or math.pi
        return [(theta + k * math.pi) / d for k in range(count)]
    if kind == CRITICAL:
        zero = -a / b if b != 0.0 else -1.0
    else:
        # a (1 + m/2) - b m / (2 d) = 0 with m = expm1(-2 d t) in (-1, 0)
        d = w * math.sqrt((zeta - 1.0) * (zeta + 1.0))
        den = b / (2.0 * d) - a / 2.0
        m = a / den if den != 0.0 else 0.0
        zero = -math.log1p(m) / (2.0 * d) if -1.0 < m < 0.0 else -1.0
    return [zero] if 0.0 < zero < t_end else []


def _settle_horizon(f: float, zeta: float, r: float) -> float:
    """A time after which |y - 1| < band/2 for sure, from an envelope of the closed form."""
    w = 2.0 * math.pi * f
    kind = regime(zeta)
    rate, d = (float(v) for v in mode_rates(np.array(zeta), np.array(w), kind))
    gain = abs(r - 1.0) * zeta * w  # |e| <= exp(-rate t) (1 + gain * min(t, reach))
    reach = math.inf if kind == CRITICAL else (1.0 if kind == UNDER else 0.5) / d
    t = 1.0 / rate
    while math.exp(-rate * t) * (1.0 + gain * min(t, reach)) > 0.5 * SETTLING_BAND:
        t *= 2.0
    return t


def step_metrics(f: float, zeta: float, r: float) -> StepMetrics:
    """Overshoot, undershoot, 10-90 % rise time and 2 % settling time of the unit step.

    Computed from the closed form: the extrema are located analytically (zeros of y'), and
    each level crossing is bisected inside a stretch where y is monotone, so no sampling
    grid can miss a peak. zeta = 0 rings forever: settling_time is inf.
    """
    f, zeta, r = _scalar_params(f, zeta, r)

    def y(t: float) -> float:
        return float(step_response(f, zeta, r, t))

    # zeta = 0 rings forever: two periods show everything there is to see.
    t_end = 4.0 * math.pi / (2.0 * math.pi * f) if zeta == 0.0 else _settle_horizon(f, zeta, r)
    # Under-damped extrema shrink one after another, so the first four hold the peak and dip.
    knots = [0.0, *_slope_zeros(f, zeta, r, t_end, 4)]
    values = [y(t) for t in knots]

    peak_i = max(range(len(knots)), key=values.__getitem__)
    overshoot = max(values[peak_i] - 1.0, 0.0)
    peak_time = knots[peak_i] if overshoot > 0.0 else math.nan
    undershoot = max(-min(values), 0.0) + 0.0  # + 0.0: no -0.0

    ends = sorted({*knots, t_end})
    rise_time = _first_crossing(y, ends, RISE_HIGH) - _first_crossing(y, ends, RISE_LOW)

    settling_time = math.inf if zeta == 0.0 else _settling(f, zeta, r, y, t_end)
    return StepMetrics(overshoot, peak_time, undershoot, rise_time, settling_time)


def _first_crossing(y: Callable[[float], float], knots: list[float], level: float) -> float:
    """First time y reaches `level`, scanning monotone stretches between knots."""
    ends = list(knots)
    while True:
        for lo, hi in zip(ends, ends[1:]):
            if y(hi) >= level:
                return _bisect(lambda t: y(t) - level, lo, hi)
        # y(t) -> 1 > level, so it is reached beyond the last knot
        ends = [ends[-1], 2.0 * ends[-1]]


def _settling(f: float, zeta: float, r: float, y: Callable[[float], float], t_end: float) -> float:
    """Last time |y - 1| = band, bisected in the monotone stretch that contains it."""
    def err(t: float) -> float:
        return abs(y(t) - 1.0) - SETTLING_BAND

    kind = regime(zeta)
    if kind == UNDER:
        # |e| at successive extrema shrinks by q = exp(-zeta w pi / d): find the last one above
        # the band analytically (works even when there are millions of extrema).
        w = 2.0 * math.pi * f
        d = w * math.sqrt((1.0 - zeta) * (1.0 + zeta))
        first = _slope_zeros(f, zeta, r, math.inf, 1)[0]
        e0 = abs(y(first) - 1.0)
        if e0 <= SETTLING_BAND:
            return _bisect(err, 0.0, first)
        log_q = -zeta * w * math.pi / d
        k = int(math.log(SETTLING_BAND / e0) / log_q)
        # guard the rounding of k at the boundary
        while k > 0 and err(first + k * math.pi / d) <= 0.0:
            k -= 1
        while err(first + (k + 1) * math.pi / d) > 0.0:
            k += 1
        lo = first + k * math.pi / d
        return _bisect(err, lo, lo + math.pi / d)
    knots = [0.0, *_slope_zeros(f, zeta, r, t_end, 1), t_end]
    last = max(i for i in range(len(knots) - 1) if err(knots[i]) > 0.0)
    return _bisect(err, knots[last], knots[last + 1])
