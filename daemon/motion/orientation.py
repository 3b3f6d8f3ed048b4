"""Quaternions <-> Euler angles for orientation groups (a pan/tilt/roll head).

A group's ``euler`` string names intrinsic rotation axes in order: "zyx" means yaw about z,
then pitch about the new y, then roll about the newest x, and ``joints[i]`` takes the i-th
angle. Both Tait-Bryan orders (three different axes, "zyx") and proper Euler orders (first
and last axis equal, "zxz") are accepted, as the config loader does.

The decomposition is the direct quaternion method of Bernardes and Viollet (2022), which is
exact for all twelve orders and degrades gracefully at gimbal lock (there the middle angle
is kept and the first takes the whole remaining rotation). Quaternions are [w, x, y, z].
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import quaternion

_AXES = {"x": 0, "y": 1, "z": 2}


def _order(euler: str) -> tuple[int, int, int]:
    if len(euler) != 3 or any(c not in _AXES for c in euler.lower()):
        raise ValueError(f"euler: expected three axes from x, y, z, got {euler!r}")
    i, j, k = (_AXES[c] for c in euler.lower())
    if i == j or j == k:
        raise ValueError(f"euler: an axis may not follow itself, got {euler!r}")
    return i, j, k


def axis_quat(axis: int, angle: float) -> tuple[float, float, float, float]:
    h = 0.5 * angle
    q = [math.cos(h), 0.0, 0.0, 0.0]
    q[axis + 1] = math.sin(h)
    return (q[0], q[1], q[2], q[3])


def euler_to_quat(euler: str, angles: Sequence[float]) -> tuple[float, float, float, float]:
    """Intrinsic angles (radians) in ``euler`` order -> unit quaternion [w, x, y, z]."""
    axes = _order(euler)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, angle in zip(axes, angles):
        q = quaternion.mul(q, np.array(axis_quat(axis, angle)))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def quat_to_euler(euler: str, q: Sequence[float]) -> tuple[float, float, float]:
    """Unit quaternion [w, x, y, z] -> intrinsic angles (radians) in ``euler`` order.

    The first and third angles are in (-pi, pi]; the middle one in [-pi/2, pi/2] for
    Tait-Bryan orders and [0, pi] for proper Euler orders.
    """
    # An intrinsic sequence i-j-k is the extrinsic sequence k-j-i with the angles reversed.
    a1, a2, a3 = _order(euler)
    i, j, k = a3, a2, a1
    w, v = q[0], (q[1], q[2], q[3])
    proper = i == k
    if proper:
        k = 3 - i - j
    sign = (i - j) * (j - k) * (k - i) // 2     # +1 for a cyclic (i, j, k), -1 otherwise
    if proper:
        a, b, c, d = w, v[i], v[j], v[k] * sign
    else:
        a, b, c, d = w - v[j], v[i] + v[k] * sign, v[j] + w, v[k] * sign - v[i]
    middle = 2.0 * math.atan2(math.hypot(c, d), math.hypot(a, b))
    half_sum = math.atan2(b, a)
    half_diff = math.atan2(d, c)
    eps = 1e-9
    if abs(middle) < eps:                       # gimbal lock, middle angle 0
        first, third = 2.0 * half_sum, 0.0
    elif abs(middle - math.pi) < eps:           # gimbal lock, middle angle pi
        first, third = 2.0 * half_diff, 0.0
    else:
        first, third = half_sum - half_diff, half_sum + half_diff
    if not proper:
        third *= sign
        middle -= 0.5 * math.pi
    # back to the intrinsic order: reverse
    return (_wrap(third), middle, _wrap(first))


def _wrap(angle: float) -> float:
    a = math.remainder(angle, 2.0 * math.pi)
    return math.pi if a == -math.pi else a
