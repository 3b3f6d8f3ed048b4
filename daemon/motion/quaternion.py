"""Orientation following: unit-quaternion maths ([w, x, y, z], Hamilton product) and the
QuaternionFollower built on SecondOrderFollower.

Rotation vectors (axis * angle, radians) are the tangent space: exp/log map between them and
unit quaternions, and q and -q are the same rotation (log picks the shortest rotation).
"""
from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from servoflow.daemon.motion.follower import SecondOrderFollower

Array = NDArray[np.float64]

# Below these the closed forms divide 0 by 0; the Taylor series are exact to rounding there.
_SMALL_ANGLE = 1e-6


def unit(q: ArrayLike, name: str = "q") -> Array:
    """q as a normalised float array; ValueError naming the component that is bad."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,):
        raise ValueError(f"{name} must be a quaternion [w, x, y, z] (got shape {a.shape})")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"{name}[{int(bad[0])}] must be finite (got {float(a[bad[0]])!r})")
    n = math.sqrt(float(a @ a))
    if n < 1e-12:
        raise ValueError(f"{name} has zero length and is no orientation")
    return a / n


def mul(a: Array, b: Array) -> Array:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def conj(q: Array) -> Array:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def align(q: Array, ref: Array) -> Array:
    """q or -q, whichever lies in ref's hemisphere."""
    return -q if float(q @ ref) < 0.0 else q


def log(q: Array) -> Array:
    """Rotation vector of unit q, angle in [0, pi] (q and -q give the same)."""
    w, v = float(q[0]), q[1:]
    if w < 0.0:
        w, v = -w, -v
    s = math.sqrt(float(v @ v))
    if s < _SMALL_ANGLE:
        return v * (2.0 / w) * (1.0 - s * s / (3.0 * w * w))
    return v * (2.0 * math.atan2(s, w) / s)


def log_near(q: Array, guess: Array) -> Array:
    """The rotation vector of q nearest to `guess` (angle + 2 pi k along the same axis).

    Keeps an error that grows past half a turn continuous instead of flipping sign.
    """
    phi = log(q)
    theta = math.sqrt(float(phi @ phi))
    if theta < _SMALL_ANGLE:
        return phi
    axis = phi / theta
    k = round((float(axis @ guess) - theta) / (2.0 * math.pi))
    return axis * (theta + 2.0 * math.pi * k)


def exp(phi: Array) -> Array:
    """Unit quaternion of rotation vector phi."""
    theta = math.sqrt(float(phi @ phi))
    if theta < _SMALL_ANGLE:
        k = 0.5 - theta * theta / 48.0
        c = 1.0 - theta * theta / 8.0
    else:
        k = math.sin(0.5 * theta) / theta
        c = math.cos(0.5 * theta)
    return np.array([c, *(k * phi)])


def _skew(v: Array) -> Array:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def left_jacobian(phi: Array) -> Array:
    """J_l(phi): world angular velocity of Exp(phi(t)) q0 is J_l(phi) phi'."""
    theta2 = float(phi @ phi)
    theta = math.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        a, b = 0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0
    else:
        a = (1.0 - math.cos(theta)) / theta2
        b = (theta - math.sin(theta)) / (theta2 * theta)
    k = _skew(phi)
    return np.eye(3) + a * k + b * (k @ k)


def rate_from_omega(q: Array, omega: Array) -> Array:
    """dq/dt of q turning at world angular velocity omega: 0.5 [0, omega] q."""
    return 0.5 * mul(np.array([0.0, *omega]), q)


def omega_from_rate(q: Array, qd: Array) -> Array:
    """World angular velocity from dq/dt (inverse of rate_from_omega for unit q)."""
    return 2.0 * mul(qd, conj(q))[1:]


class QuaternionFollower:
    """Follower for one orientation (unit quaternion [w, x, y, z]), e.g. a pan/tilt/roll head.

    method="geodesic" (default) works on the rotation group. Each step runs the chosen linear
    integrator in the tangent space at the current output: the target path is carried into
    that chart (start Log(x_prev y^-1), moving by the target's own motion Log(x x_prev^-1)),
    the 3-axis step gives a rotation vector phi and its rate, then y <- Exp(phi) y and the
    angular velocity (world frame, rad/s) is J_l(phi) phi'. For rotation about a fixed axis
    this is exactly the scalar follower on the angle (the exactness of "exact" carries over);
    otherwise it is exact in the chart to first order in the step's rotation.

    method="linear" runs the follower on the four components (the target kept in one
    hemisphere along its path, the state flipped to the target's hemisphere) and normalises
    the output: cheap, fine for small rotations, but not constant-speed on large ones.

    q and -q are the same target. Errors up to and beyond half a turn are followed without a
    flip: the branch of Log is chosen continuous with the previous step.
    """

    METHODS: ClassVar[tuple[str, ...]] = ("geodesic", "linear")

    def __init__(
        self,
        f: float,
        zeta: float,
        r: float,
        q0: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        *,
        method: str = "geodesic",
        integrator: str = "exact",
    ) -> None:
        if method not in self.METHODS:
            raise ValueError(f"method must be one of {', '.join(self.METHODS)} (got {method!r})")
        if any(np.ndim(v) for v in (f, zeta, r)):
            raise ValueError("QuaternionFollower takes scalar f, zeta and r (one orientation)")
        self.method = method
        # the per-axis (geodesic: tangent space) or per-component (linear) follower
        self._inner = SecondOrderFollower(
            f, zeta, r, np.zeros(3 if method == "geodesic" else 4), integrator=integrator
        )
        self.reset(q0)

    @property
    def integrator(self) -> str:
        return self._inner.integrator

    def set_params(self, f: float | None = None, zeta: float | None = None, r: float | None = None) -> None:
        """Retune live; the orientation and angular velocity stay continuous."""
        if any(np.ndim(v) for v in (f, zeta, r) if v is not None):
            raise ValueError("QuaternionFollower takes scalar f, zeta and r (one orientation)")
        self._inner.set_params(f, zeta, r)

    def reset(self, q: ArrayLike, y: ArrayLike | None = None, omega: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        """Teleport: target q, output y (default q), angular velocity omega (rad/s, world)."""
        x = unit(q, "q")
        self._y = x.copy() if y is None else unit(y, "y")
        om = np.asarray(omega, dtype=np.float64)
        if om.shape != (3,) or not np.isfinite(om).all():
            raise ValueError(f"omega must be 3 finite numbers (got {omega!r})")
        self._xp = x
        if self.method == "geodesic":
            self._omega = om.copy()
            self._err = log(mul(x, conj(self._y)))
        else:
            self._xp = align(x, self._y)
            self._inner.reset(self._xp, self._y, rate_from_omega(self._y, om))

    @property
    def y(self) -> Array:
        return self._y.copy()

    @property
    def omega(self) -> Array:
        """Angular velocity of the output, world frame, rad/s (approximate for "linear")."""
        if self.method == "geodesic":
            return self._omega.copy()
        return omega_from_rate(self._inner_unit(), np.asarray(self._inner.yd))

    def _inner_unit(self) -> Array:
        return unit(np.asarray(self._inner.y), "y")

    def update(self, T: float, q: ArrayLike) -> Array:
        """Advance by T seconds towards orientation q; returns the output as a unit quaternion."""
        x = unit(q, "q")
        T = float(T)
        if not (T > 0.0 and math.isfinite(T)):
            return self._y.copy()
        if self.method == "linear":
            return self._update_linear(T, x)
        step = log(mul(x, conj(self._xp)))  # the target's own motion
        start = log_near(mul(self._xp, conj(self._y)), self._err)
        lin = self._inner
        lin.reset(start, np.zeros(3), self._omega)
        lin.update(T, start + step)
        phi, phid = np.asarray(lin.y), np.asarray(lin.yd)
        self._y = unit(mul(exp(phi), self._y), "y")
        self._omega = left_jacobian(phi) @ phid
        self._err = start + step - phi  # the error as the next step's chart will see it
        self._xp = x
        return self._y.copy()

    def _update_linear(self, T: float, x: Array) -> Array:
        x = align(x, self._xp)  # keep the target path continuous in R^4
        lin = self._inner
        if float(np.dot(np.asarray(lin.y), x)) < 0.0:  # -y is the same orientation
            lin.reset(lin.x_prev, -np.asarray(lin.y), -np.asarray(lin.yd))
        lin.update(T, x)
        self._xp = x
        n = float(np.linalg.norm(np.asarray(lin.y)))
        if n > 1e-9:  # a state through the origin has no orientation: keep the last one
            self._y = np.asarray(lin.y) / n
        return self._y.copy()
