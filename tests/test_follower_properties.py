"""Property tests of every integrator over f in [0.05, 200] Hz, zeta in [0, 5], r in [-5, 5].

Each example drives a few joints with a random moving target (steps that kick through r),
then holds the target and checks:

- finite everywhere;
- zeta > 0: converged to the held target, after a hold long enough for the joint's own
  per-step decay (the spectral radius of its step map) to shrink the error by e^-40, so
  the check is never vacuous; joints that would need more steps than the cap are bounded
  instead (below);
- bounded: exact and backward-euler never increase the continuous energy
  w^2 (y - x)^2 + yd^2 of a held target, for ANY sequence of T (exact keeps it constant at
  zeta = 0); semi-implicit and pole-matching stay within cond(V) rho^k of the start (V the
  eigenvectors of their step map).

T: exact and backward-euler get jittered T (0.5x..1.5x with rare 100x spikes, seeded).
semi-implicit and pole-matching are stable for every fixed T but pump energy when T
jumps (test_follower.py demonstrates it at zeta = 0), so they get a fixed but arbitrary T.
"""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.daemon.motion.follower import SecondOrderFollower

# the claim of docs/design/follower.md, "Stability facts" (and preview's warning) is what these tests hold it to
JITTER_SAFE = SecondOrderFollower.JITTER_SAFE
FIXED_T_ONLY = tuple(name for name in SecondOrderFollower.INTEGRATORS if name not in JITTER_SAFE)
HOLD_CAP = 1000
MOVE_STEPS = 40


@st.composite
def cases(draw: st.DrawFn) -> dict:
    n = draw(st.integers(1, 4))
    floats = lambda lo, hi: st.lists(st.floats(lo, hi), min_size=n, max_size=n)  # noqa: E731
    return {
        "f": np.array(draw(floats(0.05, 200.0))),
        "zeta": np.array(draw(floats(0.0, 5.0))),
        "r": np.array(draw(floats(-5.0, 5.0))),
        "T0": 10.0 ** draw(st.floats(-4.0, 0.5)),
        "seed": draw(st.integers(0, 2**32 - 1)),
    }


def step_lengths(rng: np.random.Generator, T0: float, n: int, jitter: bool) -> np.ndarray:
    if not jitter:
        return np.full(n, T0)
    T = T0 * rng.uniform(0.5, 1.5, n)
    T[rng.random(n) < 0.02] *= 100.0
    return T


def decay_rate(f: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """Decay rate (1/s) of the slowest continuous mode."""
    w = 2 * math.pi * f
    over = zeta > 1
    root = np.sqrt(np.abs(zeta * zeta - 1))
    return np.where(over, w / (zeta + root), zeta * w)


def check(integrator: str, case: dict) -> None:
    jitter = integrator in JITTER_SAFE
    f, zeta, r = case["f"], case["zeta"], case["r"]
    n = f.size
    w = 2 * math.pi * f
    rng = np.random.default_rng(case["seed"])
    T0 = case["T0"]
    if jitter:
        # exact and backward-euler decay at least like the continuous system per unit time
        # (backward-euler faster); a T long enough for the slowest damped joint to settle
        # within the cap keeps the convergence check meaningful.
        slowest = decay_rate(f, zeta)[zeta > 0].min(initial=np.inf)
        T0 = min(max(T0, 2 * 40.0 / (slowest * HOLD_CAP)), 1e4)
    fol = SecondOrderFollower(f, zeta, r, integrator=integrator)
    if not jitter:
        # these decay fastest per step at moderate w T: try a few decades around the drawn T
        # for one where every damped joint settles within the cap
        for scale in (1.0, 10.0, 0.1, 100.0, 0.01, 1e3, 1e-3):
            rho = np.abs(np.linalg.eigvals(fol.transition_matrix(T0 * scale))).max(axis=1)
            if np.all(rho[zeta > 0] < math.exp(-40.0 / HOLD_CAP)):
                T0 *= scale
                break

    # moving phase: random steps every few ticks, velocity estimated from dx / T
    x = np.zeros(n)
    for k, T in enumerate(step_lengths(rng, T0, MOVE_STEPS, jitter)):
        if k % 5 == 0:
            x = rng.uniform(-1.0, 1.0, n)
        y = fol.update(T, x)
        assert np.all(np.isfinite(y)) and np.all(np.isfinite(fol.yd))

    # hold phase: steps each joint needs, from the slowest per-step decay in the sequence
    mats = fol.transition_matrix(T0 * (0.5 if jitter else 1.0))
    eig = np.linalg.eigvals(mats)
    rho = np.abs(eig).max(axis=1)
    with np.errstate(divide="ignore"):
        need = np.where(rho < 1.0, 40.0 / -np.log(np.maximum(rho, 1e-300)), np.inf)
    hold = int(min(max(need[np.isfinite(need)], default=0.0) + 1, HOLD_CAP))
    steps = step_lengths(rng, T0, max(hold, 50), jitter)

    def scaled() -> np.ndarray:  # dimensionless state: sqrt(energy) = its 2-norm
        return np.stack([w * (fol.y - x), fol.yd], -1)

    z0 = scaled()
    rounding = w * 1e-15 * (1 + np.abs(x))  # y - x cannot resolve less than that
    start = np.linalg.norm(z0, axis=1)
    norm = start.copy()
    # fixed T: the state is M^k z0; ||M^k|| (energy norm) bounds it, and at zeta = 0 (|eig| = 1)
    # ||M^k|| must stay below cond(eigenvectors), i.e. not grow
    d = np.zeros((n, 2, 2))
    d[:, 0, 0], d[:, 1, 1] = w, 1.0
    m_scaled = d @ mats @ np.linalg.inv(d)
    power = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    ring_bound = np.linalg.cond(np.linalg.eig(m_scaled)[1])
    for T in steps:
        fol.update(T, x)
        assert np.all(np.isfinite(fol.y))
        new = np.linalg.norm(scaled(), axis=1)
        if jitter:
            assert np.all(new <= norm * (1 + 1e-9) + rounding), (new, norm)
        else:
            power = m_scaled @ power
            gain = np.linalg.norm(power, 2, axis=(1, 2))
            assert np.all(new <= gain * start * (1 + 1e-6) + rounding), (new, gain * start)
            ring = zeta == 0
            assert np.all(gain[ring] <= ring_bound[ring] * (1 + 1e-6))
        norm = new

    converge = (zeta > 0) & (need <= len(steps))
    err = np.abs(fol.y - x)
    assert np.all(err[converge] <= 1e-6), (err, need, len(steps))
    if integrator == "exact":
        # zeta = 0: the exact step is a rotation in the energy norm, for any T
        ring = zeta == 0
        np.testing.assert_allclose(norm[ring], start[ring], rtol=1e-8, atol=rounding.max())


PROFILE = settings(max_examples=20)


@PROFILE
@given(cases())
def test_exact(case: dict) -> None:
    check("exact", case)


@PROFILE
@given(cases())
def test_backward_euler(case: dict) -> None:
    check("backward-euler", case)


@PROFILE
@given(cases())
def test_semi_implicit(case: dict) -> None:
    check("semi-implicit", case)


@PROFILE
@given(cases())
def test_pole_matching(case: dict) -> None:
    check("pole-matching", case)


@settings(max_examples=60)
@given(
    st.floats(0.05, 200.0), st.floats(0.0, 5.0), st.floats(-5.0, 5.0), st.floats(-6.0, 2.0), st.sampled_from(
        SecondOrderFollower.INTEGRATORS
    )
)
def test_every_integrator_is_stable_at_every_fixed_T(f: float, zeta: float, r: float, log_t: float, integrator: str) -> None:
    """Spectral radius of the step map < 1 (<= 1 at zeta = 0) for T from 1 us to 100 s."""
    T = 10.0**log_t
    m = SecondOrderFollower(f, zeta, r, integrator=integrator).transition_matrix(T)[0]
    assert np.all(np.isfinite(m))
    rho = np.abs(np.linalg.eigvals(m)).max()
    # damping that one step cannot resolve (zeta w T below rounding) counts as zeta = 0
    undamped = zeta * 2 * math.pi * f * T < 1e-9
    assert rho <= 1.0 + 1e-9 if undamped else rho < 1.0
