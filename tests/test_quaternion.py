"""QuaternionFollower and the quaternion maths under it."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.daemon.motion import quaternion as quat
from servoflow.daemon.motion.follower import SecondOrderFollower
from servoflow.daemon.motion.quaternion import QuaternionFollower

METHODS = QuaternionFollower.METHODS


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(quat.log(quat.mul(a, quat.conj(b)))))


def random_unit(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def about(axis: list[float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    return quat.exp(a / np.linalg.norm(a) * angle)


# ---------------------------------------------------------------- maths


def test_exp_log_round_trip_and_small_angles() -> None:
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-6, 1e-3, 1.0, 3.0):
        phi = rng.normal(size=3)
        phi *= scale / np.linalg.norm(phi)
        q = quat.exp(phi)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(quat.log(q), phi, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(quat.log(-q), phi, rtol=1e-12, atol=1e-300)  # -q: same rotation


def test_log_near_continues_past_half_a_turn() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    q = quat.exp(axis * 3.5)  # principal log gives -2.78 about z
    np.testing.assert_allclose(quat.log(q), axis * (3.5 - 2 * math.pi), atol=1e-12)
    np.testing.assert_allclose(quat.log_near(q, axis * 3.3), axis * 3.5, atol=1e-12)
    np.testing.assert_allclose(quat.log_near(q, axis * -2.0), axis * (3.5 - 2 * math.pi), atol=1e-12)


def test_left_jacobian_maps_tangent_rate_to_angular_velocity() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        phi, phid = rng.normal(size=3) * 1.2, rng.normal(size=3)
        q0 = random_unit(rng)
        h = 1e-6
        qa, qb = quat.mul(quat.exp(phi - h * phid), q0), quat.mul(quat.exp(phi + h * phid), q0)
        qd = (qb - qa) / (2 * h)
        q = quat.mul(quat.exp(phi), q0)
        omega = quat.omega_from_rate(q, qd)
        np.testing.assert_allclose(quat.left_jacobian(phi) @ phid, omega, atol=1e-7)
        np.testing.assert_allclose(quat.omega_from_rate(q, quat.rate_from_omega(q, omega)), omega, atol=1e-12)


def test_bad_quaternions_name_the_component() -> None:
    with pytest.raises(ValueError, match=r"q\[2\] must be finite \(got nan\)"):
        quat.unit([1.0, 0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="zero length"):
        quat.unit([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"quaternion \[w, x, y, z\]"):
        quat.unit([1.0, 0.0, 0.0])
    fol = QuaternionFollower(2.0, 0.7, 1.0)
    with pytest.raises(ValueError, match="q\\[0\\] must be finite"):
        fol.update(0.01, [math.inf, 0, 0, 0])
    with pytest.raises(ValueError, match="method must be one of geodesic, linear"):
        QuaternionFollower(2.0, 0.7, 1.0, method="slerp")
    with pytest.raises(ValueError, match="zeta must be finite and >= 0"):
        QuaternionFollower(2.0, -0.7, 1.0)
    with pytest.raises(ValueError, match="scalar f, zeta and r"):
        QuaternionFollower([1.0, 2.0], 0.7, 1.0)


# ---------------------------------------------------------------- follower


def test_geodesic_about_a_fixed_axis_is_the_scalar_exact_follower() -> None:
    """Rotations about one axis commute, so the geodesic follower reduces to the scalar
    follower on the angle, at every step (and past half a turn)."""
    rng = np.random.default_rng(3)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    geo = QuaternionFollower(1.5, 0.4, 2.0, about(axis, 0.2))
    scalar = SecondOrderFollower(1.5, 0.4, 2.0, x0=0.2)
    angle = 0.2
    for T in rng.uniform(1e-3, 0.05, 400) * np.where(rng.random(400) < 0.02, 50, 1):
        angle += rng.normal() * 0.3  # steps stay below half a turn
        q = geo.update(T, about(axis, angle))
        a = scalar.update(T, angle)[0]
        assert angle_between(q, about(axis, a)) < 1e-9
    np.testing.assert_allclose(geo.omega, axis * scalar.yd[0], atol=1e-9)


@settings(max_examples=25)
@given(
    st.sampled_from(METHODS),
    st.sampled_from(SecondOrderFollower.INTEGRATORS),
    st.floats(0.1, 20.0),
    st.floats(0.0, 3.0),
    st.floats(-3.0, 3.0),
    st.integers(0, 2**32 - 1),
)
def test_outputs_are_unit_and_q_minus_q_is_the_same_target(
    method: str, integrator: str, f: float, zeta: float, r: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    a = QuaternionFollower(f, zeta, r, method=method, integrator=integrator)
    b = QuaternionFollower(f, zeta, r, method=method, integrator=integrator)
    target = quat.exp(np.zeros(3))
    for k in range(150):
        if k % 10 == 0:
            target = random_unit(rng)
        qa = a.update(0.004, target)
        qb = b.update(0.004, target * (-1) ** rng.integers(2))
        assert np.linalg.norm(qa) == pytest.approx(1.0, abs=1e-12)
        assert angle_between(qa, qb) < 1e-9


def test_geodesic_and_linear_agree_for_small_rotations() -> None:
    geo = QuaternionFollower(2.0, 0.6, 1.0)
    lin = QuaternionFollower(2.0, 0.6, 1.0, method="linear")
    worst = 0.0
    amplitude = math.radians(2.0)
    for k in range(600):
        target = quat.exp(amplitude * np.array([math.sin(0.01 * k), math.cos(0.013 * k), math.sin(0.007 * k)]))
        worst = max(worst, angle_between(geo.update(0.005, target), lin.update(0.005, target)))
    assert worst < 1e-3 * amplitude
    # ...and part company for big ones (the linear scheme is not constant-speed)
    geo.reset(quat.exp(np.zeros(3)))
    lin.reset(quat.exp(np.zeros(3)))
    far = about([0, 0, 1], 2.8)
    diff = max(angle_between(geo.update(0.01, far), lin.update(0.01, far)) for _ in range(30))
    assert diff > 1e-2


@pytest.mark.parametrize("method", METHODS)
def test_half_turn_targets_do_not_glitch(method: str) -> None:
    """A target exactly half a turn away, sent with alternating sign, is approached
    smoothly one way round: no NaN, no jump, no dithering."""
    fol = QuaternionFollower(2.0, 0.7, 1.0, method=method)
    half = about([0, 1, 0], math.pi)
    prev, steps = fol.y, []
    for k in range(1500):
        q = fol.update(0.002, half * (-1) ** k)
        steps.append(angle_between(q, prev))
        prev = q
    assert max(steps) < 0.06  # bounded by the follower's peak speed, about 25 rad/s * 2 ms
    assert angle_between(prev, half) < 1e-6
    assert np.all(np.isfinite(prev))


def test_spinning_target_is_followed_through_half_turn_lag() -> None:
    """A target spinning at 3 rev/s with a slow follower: the lag grows beyond half a turn,
    and the geodesic follower keeps chasing the same way instead of flipping back."""
    fol = QuaternionFollower(0.5, 1.0, 0.0)
    axis = np.array([0.0, 0.0, 1.0])
    rate = 2 * math.pi * 3
    prev = fol.y
    for k in range(1, 400):
        q = fol.update(0.002, quat.exp(axis * rate * 0.002 * k))
        turn = quat.log(quat.mul(q, quat.conj(prev)))
        assert float(turn @ axis) >= -1e-12  # never turns backwards
        prev = q
    assert float(fol.omega @ axis) > 0


def test_omega_tracks_a_constant_spin() -> None:
    fol = QuaternionFollower(3.0, 1.0, 1.0)
    spin = np.array([0.3, -0.2, 0.9])
    for k in range(1, 2000):
        fol.update(0.002, quat.exp(spin * 0.002 * k))
    np.testing.assert_allclose(fol.omega, spin, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_reset_no_kick_and_set_params(method: str) -> None:
    q0 = about([1, 1, 0], 0.7)
    fol = QuaternionFollower(2.0, 0.5, 3.0, q0, method=method)
    assert angle_between(fol.update(0.01, q0), q0) < 1e-12
    np.testing.assert_allclose(fol.omega, 0.0, atol=1e-12)
    fol.update(0.01, about([0, 0, 1], 1.0))
    y = fol.y
    fol.set_params(f=5.0, zeta=1.0)
    np.testing.assert_array_equal(fol.y, y)
    fol.reset(q0, omega=[0.0, 0.0, 1.0])
    np.testing.assert_allclose(fol.omega, [0.0, 0.0, 1.0], atol=1e-12)
    assert fol.integrator == "exact"
    # bad T: nothing changes
    assert angle_between(fol.update(0.0, about([0, 1, 0], 2.0)), q0) < 1e-12
