"""The second-order follower: every joint's output y chases its target x with three knobs.

    k2 y'' + k1 y' + y = x + k3 x'      H(s) = (r zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)

f (Hz) sets the speed, zeta the damping, r the initial response (see docs/design/follower.md).
One SecondOrderFollower serves a whole robot: all state is numpy arrays over joints.

Every integrator reduces to the same per-step linear map on u = (y - x_prev, yd, dx, v, q):

    y1 - x = K11 (y - x_prev) + K12 yd + K13 dx + K14 v + K15 q
    yd1    = K21 (y - x_prev) + K22 yd + K23 dx + K24 v + K25 q

with dx = x - x_prev, q = dx / T and v the feed-forward velocity (its gains are zero when xd
is not given: then the k3 x' term rides on q). Only K differs between integrators, and it
depends on T alone, so it is recomputed only when T changes. A control loop measures T, so
that is every tick, and it is built to be cheap: for exact, every gain is a fixed
combination of four numbers per joint (Re and Im of one complex exp(pole T), Re times one
expm1 for over-damped joints, and 1), precomputed from (f, zeta, r), so new gains are one
product and one sum over a stacked array. The step itself is another product and sum. All
arrays are joint-last and contiguous, so an update is a fixed, small number of numpy calls
(about fifteen) whether it drives 1 joint or 256.

Feed-forward convention of "exact": the target x is a first-order hold (linear from x_prev to
x over the step) and the k3 x' term is driven by a zero-order hold of v, where v = xd when
given and v = dx / T otherwise. The sampled output then equals the continuous response of
k2 y'' + k1 y' + y = x_FOH(t) + k3 v_ZOH(t), exactly, for any T; with xd omitted that is the
response of H(s) to the piecewise-linear target (what scipy.signal.lsim computes).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from servoflow.daemon.motion.response import (
    DampedModes,
    StepMetrics,
    check_params,
    step_metrics,
    step_response,
)
from .wrap import Periods


# QuaternionFollower lives in quaternion.py, which builds on this module; the library import
# `servoflow.daemon.follower` offers both.
__all__ = [
    "SecondOrderFollower",
    "StepMetrics",
    "critical_timestep",
    "step_metrics",
    "step_response",
]

Array = NDArray[np.float64]

# Below this, 1 + beta - alpha of pole matching is a double pole at z = 1 (zeta = 0 sampled at
# a multiple of its period): the scheme then holds still, which is bounded, instead of 0 / 0.
_POLE_DEN_MIN = 1e-300


def critical_timestep(f: ArrayLike, zeta: ArrayLike) -> float | Array:
    """Largest stable T of the unclamped semi-implicit scheme: sqrt(4 k2 + k1^2) - k1.

    Evaluated as 4 k2 / (sqrt(4 k2 + k1^2) + k1), which does not cancel for large zeta.
    """
    f_a, z_a = np.broadcast_arrays(np.asarray(f, dtype=np.float64), np.asarray(zeta, dtype=np.float64))
    check_params(np.atleast_1d(f_a), np.atleast_1d(z_a), np.zeros(np.atleast_1d(f_a).shape))
    w = 2.0 * np.pi * f_a
    k1, k2 = 2.0 * z_a / w, 1.0 / (w * w)
    t = 4.0 * k2 / (np.sqrt(4.0 * k2 + k1 * k1) + k1)
    return float(t) if t.ndim == 0 else t


def _per_joint(name: str, value: ArrayLike, n: int | None) -> Array:
    a = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if a.ndim != 1:
        raise ValueError(f"{name} must be a scalar or a 1-D sequence (got shape {a.shape})")
    if n is not None and a.size not in (1, n):
        raise ValueError(f"{name} has {a.size} values for {n} joints")
    return a


def _joint_count(values: dict[str, ArrayLike]) -> int:
    sizes = {k: _per_joint(k, v, None).size for k, v in values.items()}
    n = max(sizes.values())
    for name, size in sizes.items():
        if size not in (1, n):
            raise ValueError(f"{name} has {size} values for {n} joints")
    return n


def _periods(period: float | Sequence[float | None] | None, n: int) -> Periods:
    """Per-joint wrap periods (:mod:`.wrap`'s encoding: 0.0 for a joint that does not wrap)."""
    if period is None:
        return Periods.of(None, n)
    raw: list[float | None] = [period] if isinstance(period, (int, float)) else list(period)
    return Periods.of(_per_joint("period", [math.nan if v is None else float(v) for v in raw], n), n)


class SecondOrderFollower:
    """Second-order follower for n joints; see the module doc for the maths.

    `y`, `yd`, `x_prev` are fresh arrays (or read-only views) of the state; update() returns a
    new array, so results can be kept. Wrapping joints (`period`) report y in [0, period).

    Jitter: `exact` and `backward-euler` never increase the energy of a held target's error
    for ANY sequence of T (jittered, stalled). `semi-implicit` and `pole-matching` are stable
    only at a fixed T: each conserves or contracts a T-dependent quadratic form, so a T that
    changes every tick can pump energy in (at zeta = 0 without bound). Use them with a
    constant T (or to reproduce the original's animations), `exact` with a measured T.
    """

    INTEGRATORS: ClassVar[tuple[str, ...]] = ("exact", "pole-matching", "semi-implicit", "backward-euler")
    # integrators whose held-target error energy never grows, whatever the sequence of T
    JITTER_SAFE: ClassVar[tuple[str, ...]] = ("exact", "backward-euler")

    def __init__(
        self,
        f: ArrayLike,
        zeta: ArrayLike,
        r: ArrayLike,
        x0: ArrayLike = 0.0,
        *,
        integrator: str = "exact",
        period: float | Sequence[float | None] | None = None,
    ) -> None:
        if integrator not in self.INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(self.INTEGRATORS)} (got {integrator!r})")
        self.integrator = integrator
        self._exact = integrator == "exact"
        sized: dict[str, ArrayLike] = {"f": f, "zeta": zeta, "r": r, "x0": x0}
        if period is not None and not isinstance(period, (int, float)):
            sized["period"] = [0.0 if p is None else p for p in period]
        n = self.n = _joint_count(sized)
        self._wrap = _periods(period, n)
        self._wraps = self._wrap.any

        # State: u = [y - x_prev, yd, dx, v, dx / T] (rows over joints), the inputs of the step
        # map, with x_prev kept apart (in y's unwrapped frame). Keeping y relative to x_prev
        # makes a step one product and one sum: [y1 - x, yd1] = sum_j K[:, j] u[j], K (2, 5, n).
        # Every array is joint-last and contiguous: a numpy call costs the same for 1 or 256
        # joints, so the update is a fixed, small number of them.
        self._xp = np.zeros(n)
        self._u = np.zeros((5, n))
        self._u3 = self._u[None]
        self._ey, self._yd, self._dx, self._v, self._q = self._u
        self._dxv = self._u[2:4]
        self._prod = np.zeros((2, 5, n))
        # step maps: for v = dx / T (no xd) and for a given v, each with the T it holds
        self._kboth = np.zeros((2, 2, 5, n))
        self._kmat_d, self._kmat_v = self._kboth
        self._k_d, self._k_v = self._kmat_d.reshape(10, n), self._kmat_v.reshape(10, n)
        self._kd_T = self._kv_T = math.nan
        # exact: K = sum_b G[b] basis[b], basis = [Re e^pT, Im e^pT, Re e^pT expm1(-2 d T), 1]
        self._basis = np.zeros((4, 1, n))
        self._basis[3] = 1.0
        self._cexp = np.zeros(n, dtype=np.complex128)
        self._cexp_flat = self._cexp.view(np.float64)  # a real multiply by T is cheaper than a complex one
        self._cexp_pairs = self._cexp_flat.reshape(n, 2).T  # (Re, Im) rows
        self._reim, self._re, self._rem = self._basis[:2, 0], self._basis[0, 0], self._basis[2, 0]
        self._m = np.zeros(n)
        self._wrap_work = np.zeros(n)
        self._basis_T = math.nan
        self._work = np.zeros((4, n))
        self._ok = np.zeros(n, dtype=bool)
        self._cwork = np.zeros(n, dtype=np.complex128)
        self._modes_buf = np.zeros((3, n))  # C, S (for pole matching) and scratch
        self._f = self._zeta = self._r = np.zeros(n)
        self.set_params(f, zeta, r)
        self.reset(x0)

    # ----------------------------------------------------------------- parameters

    @property
    def f(self) -> Array:
        return _readonly(self._f)

    @property
    def zeta(self) -> Array:
        return _readonly(self._zeta)

    @property
    def r(self) -> Array:
        return _readonly(self._r)

    @property
    def period(self) -> Array:
        """Per-joint wrap period, nan for joints that do not wrap."""
        return np.where(self._wrap.wraps, self._wrap.period, np.nan)

    def set_params(self, f: ArrayLike | None = None, zeta: ArrayLike | None = None, r: ArrayLike | None = None) -> None:
        """Retune live; y and yd are untouched, so the motion stays continuous."""
        n = self.n
        new = [
            old if value is None else np.broadcast_to(_per_joint(name, value, n), (n,)).astype(np.float64)
            for name, value, old in (("f", f, self._f), ("zeta", zeta, self._zeta), ("r", r, self._r))
        ]
        check_params(*new)
        self._f, self._zeta, self._r = new
        z = self._zeta
        w = 2.0 * np.pi * self._f
        self._w, self._zw = w, z * w
        # k3 keeps zeta for every integrator (one public port dropped it when switching)
        self._k1, self._k2, self._k3 = 2.0 * z / w, 1.0 / (w * w), self._r * z / w
        self._modes_of = DampedModes(z, w)
        if self._exact:
            self._exact_gains()
        else:
            self._explicit_gains()
        self._kd_T = self._kv_T = self._basis_T = math.nan

    # ----------------------------------------------------------------- state

    @property
    def y(self) -> Array:
        return self._xp + self._ey

    @property
    def yd(self) -> Array:
        return _readonly(self._yd)

    @property
    def x_prev(self) -> Array:
        """The last target, in y's frame (unwrapped for wrapping joints)."""
        return _readonly(self._xp)

    def _load(self, name: str, value: ArrayLike, out: Array, minus: Array | None = None) -> Array:
        """out = value (- minus): a scalar or n values, all finite, else ValueError naming the joint.

        Writes only into `out` (scratch), so a bad value changes no state.
        """
        try:
            if minus is None:
                np.copyto(out, value)
            else:
                np.subtract(value, minus, out=out)
        except (ValueError, TypeError):
            raise ValueError(f"{name} must be a scalar or have {self.n} values (got shape {np.shape(value)})") from None
        np.isfinite(out, out=self._ok)
        i = int(self._ok.argmin())  # the first non-finite joint, if any
        if not self._ok[i]:
            bad = float(np.broadcast_to(np.asarray(value, dtype=np.float64), (self.n,))[i])
            raise ValueError(f"joint {i}: {name} must be finite (got {bad!r})")
        return out

    def _validate(self, x: ArrayLike, xd: ArrayLike | None) -> None:
        """The slow path: raise ValueError naming the first bad joint of x or xd, if any.

        On error, dx and v are left zero, so a rejected input cannot leak into a later step.
        """
        try:
            self._load("x", x, self._work[0], minus=self._xp)
            if xd is not None:
                self._load("xd", xd, self._work[1])
        except ValueError:
            self._dx.fill(0.0)
            self._v.fill(0.0)
            raise

    def _recentre(self, work: Array) -> None:
        """Shift wrapping joints' frame by whole periods so y stays in [0, period)."""
        np.add(self._xp, self._ey, out=work)
        self._xp -= self._wrap.whole_turns(work, work)

    def reset(self, x: ArrayLike, y: ArrayLike | None = None, yd: ArrayLike = 0.0) -> None:
        """Teleport: target x, output y (default x), velocity yd. The next update sees no kick."""
        w = self._work
        x_a = self._load("x", x, w[0])
        y_a = x_a if y is None else self._load("y", y, w[1])
        np.copyto(self._yd, self._load("yd", yd, w[2]))
        # x_prev: the representative of x nearest to y, so the next step chases the short way
        ey = w[3]
        np.subtract(y_a, x_a, out=ey)
        if self._wraps:
            self._wrap.shortest(ey)
        np.subtract(y_a, ey, out=self._xp)
        np.copyto(self._ey, ey)
        if self._wraps:
            self._recentre(w[3])

    # ----------------------------------------------------------------- stepping

    def update(self, T: float, x: ArrayLike, xd: ArrayLike | None = None) -> Array:
        """Advance by T seconds towards target x (optional target velocity xd); returns y (copy).

        T <= 0 or non-finite leaves the state unchanged (and returns y). A non-finite or
        mis-shaped target raises ValueError naming the joint, before anything changes.
        """
        T = float(T)
        if not 0.0 < T < math.inf:
            self._validate(x, xd)
            return self.y
        # The hot path: a control loop calls this every tick with a new T. Inputs go straight
        # into u, and one sum over dx and v (non-finite if any of them is) replaces per-input
        # checks; the slow path then finds the joint. v stays finite when xd is not given.
        try:
            np.subtract(x, self._xp, out=self._dx)
            if xd is not None:
                self._v[...] = xd
        except (ValueError, TypeError):
            self._validate(x, xd)  # names the input and its shape
            raise
        if not math.isfinite(self._dxv.sum()):
            self._validate(x, xd)  # raises for a bad input; finite inputs that overflow the sum pass
        if self._wraps:
            self._wrap.shortest(self._dx)
        np.multiply(self._dx, 1.0 / T, out=self._q)
        if xd is None:
            if T != self._kd_T:
                if self._exact:
                    self._exact_coefficients(T, self._gain_d, self._k_d)
                    self._kd_T = T
                else:
                    self._coefficients(T, feedforward=False)
            np.multiply(self._kmat_d, self._u3, out=self._prod)
        else:
            if T != self._kv_T:
                if self._exact:
                    self._exact_coefficients(T, self._gain_v, self._k_v)
                    self._kv_T = T
                else:
                    self._coefficients(T, feedforward=True)
            np.multiply(self._kmat_v, self._u3, out=self._prod)
        # [y1 - x, yd1] become the state (the inputs were checked above)
        np.add.reduce(self._prod, axis=1, out=self._u[:2])
        self._xp += self._dx
        if self._wraps:
            self._recentre(self._wrap_work)
        return np.add(self._xp, self._ey)

    def transition_matrix(self, T: float) -> Array:
        """(n, 2, 2) matrices mapping [y - x, yd] over one step of T with the target held.

        Their spectral radius decides stability; exposed for tests and tuning tools.
        """
        self._coefficients(float(T), feedforward=False)
        return self._kmat_d[:, :2].transpose(2, 0, 1).copy()

    def _coefficients(self, T: float, *, feedforward: bool) -> None:
        """Step map K for this T: _k_d (v = dx / T) or, with feedforward, _k_v."""
        if self._exact:
            # only the set this update needs: a loop sends xd every tick or never
            if feedforward:
                self._exact_coefficients(T, self._gain_v, self._k_v)
                self._kv_T = T
            else:
                self._exact_coefficients(T, self._gain_d, self._k_d)
                self._kd_T = T
            return
        if self.integrator == "backward-euler":
            self._backward_euler_coefficients(T)
        else:
            k1s, k2s = self._semi_implicit_gains(T)
            self._semi_implicit_coefficients(T, k1s, k2s)
        self._kd_T = self._kv_T = T

    def _modes(self, T: float, cs: Array) -> None:
        """cs[0], cs[1] = the damped modes C(T), S(T) of every joint (see response.py)."""
        self._modes_of.fill(T, cs, self._cwork, self._modes_buf[2])

    def _exact_coefficients(self, T: float, gain: Array, k: Array) -> None:
        """k = sum_b gain[b] basis[b](T), basis = [Re e^pT, Im e^pT, Re e^pT expm1(-2 d T), 1].

        One complex exp per joint (plus one expm1 when some joint is over-damped), then one
        product and one sum for all ten gains: seven numpy calls whatever the joint count.
        """
        if T != self._basis_T:
            modes = self._modes_of
            np.multiply(modes.pole_flat, T, out=self._cexp_flat)
            np.exp(self._cexp, out=self._cexp)
            self._reim[...] = self._cexp_pairs
            if modes.mixed:  # over-damped joints (under-damped ones get expm1(0) = 0)
                np.multiply(modes.neg_2d, T, out=self._m)
                np.expm1(self._m, out=self._m)
                np.multiply(self._re, self._m, out=self._rem)
            self._basis_T = T
        np.multiply(gain, self._basis, out=self._gain_prod)
        np.add.reduce(self._gain_prod, axis=0, out=k)

    def _exact_gains(self) -> None:
        """G with K(T) = G . basis(T); the rows of K are linear in C(T), S(T) and 1.

        With the transition matrix Phi = [[C + zw S, S], [-w^2 S, C - zw S]] of the error
        e = y - (x(t) + k3 v - k1 dx/T) (the particular solution of a ramp with held v), on
        u = [y - x_prev, yd, dx, v, q = dx / T]:
          y1 - x = Phi11 (y - x_prev) + Phi12 yd + (1 - Phi11) k3 v + (k1 Phi11 - Phi12 - k1) q
          yd1    = Phi21 (y - x_prev) + Phi22 yd - Phi21 k3 v + (1 - Phi22 + k1 Phi21) q
        and for v = dx / T the same with the v gain moved onto q. C and S in turn are linear
        in the basis (DampedModes), so each gain is a fixed combination of four numbers.
        """
        n, zw, w2, k1, k3 = self.n, self._zw, self._w * self._w, self._k1, self._k3
        one, zero = np.ones(n), np.zeros(n)
        # each gain as its (C, S, 1) factors
        phi11, phi12, phi21, phi22 = (one, zw, zero), (zero, one, zero), (zero, -w2, zero), (one, -zw, zero)
        dx_gain = (zero, zero, zero)

        def lin(a: float | Array, g: tuple[Array, Array, Array], b: float | Array = 0.0) -> tuple[Array, ...]:
            return (a * g[0], a * g[1], a * g[2] + b)  # a g + b

        def add(g: tuple[Array, ...], h: tuple[Array, ...]) -> tuple[Array, ...]:
            return tuple(p + q for p, q in zip(g, h))

        v1, v2 = lin(-k3, phi11, k3), lin(-k3, phi21)
        q1 = add(lin(k1, phi11, -k1), lin(-1.0, phi12))
        q2 = add(lin(-1.0, phi22, 1.0), lin(k1, phi21))
        rows_v = [phi11, phi12, dx_gain, v1, q1, phi21, phi22, dx_gain, v2, q2]
        rows_d = [phi11, phi12, dx_gain, dx_gain, add(q1, v1), phi21, phi22, dx_gain, dx_gain, add(q2, v2)]
        modes = self._modes_of

        def on_basis(rows: list[tuple[Array, ...]]) -> Array:
            # C = Re + c_rem Re m, S = im_scale Im + re_scale Re m  ->  (Re, Im, Re m, 1) factors
            g = np.array([[c, s * modes.im_scale, c * modes.c_rem + s * modes.re_scale, k] for c, s, k in rows])
            return np.ascontiguousarray(g.transpose(1, 0, 2))  # (4 basis, 10 gains, n)

        self._gain_v, self._gain_d = on_basis(rows_v), on_basis(rows_d)
        self._gain_prod = np.zeros_like(self._gain_v)

    def _semi_implicit_gains(self, T: float) -> tuple[Array, Array]:
        """(k1, k2) substituted into the semi-implicit step for this T."""
        k1, k2 = self._k1, self._k2
        if self.integrator == "semi-implicit":
            # the original's clamp, max(k2, T^2/2 + T k1/2, T k1); without it the scheme
            # diverges beyond critical_timestep()
            k2s, tk1 = self._g, self._g2
            np.multiply(k1, T, out=tk1)
            np.multiply(tk1, 0.5, out=k2s)
            k2s += T * T / 2
            np.maximum(k2s, tk1, out=k2s)
            np.maximum(k2s, k2, out=k2s)
            return k1, k2s
        # pole-matching: implicit damping while w T < zeta (stable there: T^2 < 4 k2 + 2 T k1
        # follows), above that k1, k2 chosen so the discrete poles are exp(s T).
        # Implicit damping yd = (k2 yd + T (u - y)) / (k2 + T k1) is the semi-implicit step
        # with k2 -> k2 + T k1.
        self._modes(T, self._modes_buf[:2])
        c = self._modes_buf[0]
        beta = np.exp(-2.0 * self._zw * T)
        t2 = T / np.maximum(1.0 + beta - 2.0 * c, _POLE_DEN_MIN)
        implicit = self._w * T < self._zeta
        return (np.where(implicit, k1, (1.0 - beta) * t2), np.where(implicit, k2 + T * k1, T * t2))

    def _explicit_gains(self) -> None:
        """The T-independent parts of the other schemes' step maps (both variants at once).

        All are `yd1 = yd + g (-(y - x_prev) - (T + k1s) yd + dx + k3 v)` with a scheme's own
        g = T / k2s (v = q = dx / T in the first variant): the yd rows are g c + [0, 1, 0, 0, 0]
        with c = [-1, -(T + k1s), 1, k3 on v or q].
        """
        c = self._yd_gain = np.zeros((2, 5, self.n))
        c[:, 0], c[:, 2] = -1.0, 1.0
        c[0, 4] = c[1, 3] = self._k3
        k = self._kboth
        k[:, 0] = 0.0
        k[:, 0, 0], k[:, 0, 2] = 1.0, -1.0  # semi-implicit: y1 - x = (y - x_prev) + T yd - dx
        self._g, self._g2 = np.zeros(self.n), np.zeros(self.n)

    def _explicit_yd_rows(self, T: float, k1s: Array, g: Array) -> None:
        np.subtract(-T, k1s, out=self._yd_gain[:, 1])
        np.multiply(self._yd_gain, g, out=self._kboth[:, 1])
        self._kboth[:, 1, 1] += 1.0

    def _semi_implicit_coefficients(self, T: float, k1s: Array, k2s: Array) -> None:
        """y += T yd; yd += T (x + k3 v - y - k1s yd) / k2s, as the step map."""
        np.divide(T, k2s, out=self._g)
        self._explicit_yd_rows(T, k1s, self._g)
        self._kboth[:, 0, 1] = T

    def _backward_euler_coefficients(self, T: float) -> None:
        """yd = (k2 yd + T (x + k3 v - y)) / (k2 + T k1 + T^2); y += T yd (the new yd).

        The yd row is the semi-implicit one with k2s = k2 + T k1 + T^2; y then moves with it:
        y1 - x = (y - x_prev) - dx + T yd1.
        """
        g = self._g
        np.multiply(self._k1, T, out=g)
        g += self._k2 + T * T
        np.divide(T, g, out=g)
        self._explicit_yd_rows(T, self._k1, g)
        k = self._kboth
        np.multiply(k[:, 1], T, out=k[:, 0])
        k[:, 0, 0] += 1.0
        k[:, 0, 2] -= 1.0


def _readonly(a: Array) -> Array:
    v = a.view()
    v.flags.writeable = False
    return v
