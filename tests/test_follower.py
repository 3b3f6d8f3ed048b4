"""SecondOrderFollower: exactness against independent references, API behaviour, stability."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from servoflow.daemon.motion.follower import SecondOrderFollower, critical_timestep, step_metrics, step_response

INTEGRATORS = SecondOrderFollower.INTEGRATORS
# zeta values that stress every closed-form branch and the seams between them
ZETAS = [0.0, 1e-3, 0.5, 1.0 - 1e-6, 1.0 - 1e-9, 1.0, 1.0 + 1e-9, 1.0 + 1e-6, 2.0, 5.0]


def H(f: float, zeta: float, r: float) -> tuple[list[float], list[float]]:
    w = 2 * math.pi * f
    num = [r * zeta * w, w * w] if r * zeta else [w * w]  # no leading 0: scipy warns
    return num, [1.0, 2 * zeta * w, w * w]


def jittered_grid(rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
    """Step lengths on a dt grid: 1..20 dt, with rare 100x spikes (a stalled process)."""
    k = rng.integers(1, 21, n)
    k[rng.random(n) < 0.02] *= 100
    return k * dt


def run(fol: SecondOrderFollower, steps: np.ndarray, targets: np.ndarray) -> np.ndarray:
    return np.array([fol.update(T, x) for T, x in zip(steps, targets)])


def rel_err(y: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(y - ref)) / np.max(np.abs(ref)))


# ---------------------------------------------------------------- exactness


@pytest.mark.parametrize("zeta", ZETAS)
@pytest.mark.parametrize("jitter", [False, True], ids=["uniform", "jitter"])
def test_exact_matches_lsim_of_H(zeta: float, jitter: bool) -> None:
    rng = np.random.default_rng(int(zeta * 1e6) + jitter)
    f, r, dt = 1.5, 1.7, 1e-3
    steps = jittered_grid(rng, 300, dt) if jitter else np.full(600, 4 * dt)
    t = np.concatenate([[0.0], np.cumsum(steps)])
    x = np.concatenate([[0.0], np.cumsum(rng.normal(size=steps.size))])
    fol = SecondOrderFollower(f, zeta, r, x0=0.0)
    y = run(fol, steps, x[1:])[:, 0]
    grid = np.round(t / dt).astype(int)
    tt = np.arange(grid[-1] + 1) * dt
    _, ref, _ = scipy.signal.lsim(scipy.signal.lti(*H(f, zeta, r)).to_ss(), np.interp(tt, t, x), tt)
    assert rel_err(y, ref[grid[1:]]) < 1e-9


def augmented_step(
    f: float, zeta: float, r: float, T: float, state: np.ndarray, x0: float, x1: float, v: float
) -> np.ndarray:
    """Reference step by a generic matrix exponential: states y, yd, p (ramp), slope, v."""
    w = 2 * math.pi * f
    s = (x1 - x0) / T
    m = np.zeros((5, 5))
    m[0, 1] = 1.0
    m[1] = [-w * w, -2 * zeta * w, w * w, 0.0, r * zeta * w]
    m[2, 3] = 1.0
    z = scipy.linalg.expm(m * T) @ np.array([state[0], state[1], x0, s, v])
    return z[:2]


@pytest.mark.parametrize("zeta", [0.0, 0.3, 1.0, 1.0 + 1e-9, 3.0])
def test_exact_feedforward_is_foh_target_with_held_velocity(zeta: float) -> None:
    """With xd given, exact = continuous response to the FOH target plus k3 * (held xd)."""
    rng = np.random.default_rng(7)
    f, r = 2.0, 2.5
    fol = SecondOrderFollower(f, zeta, r)
    state, xp = np.zeros(2), 0.0
    for T in rng.uniform(1e-3, 0.05, 200) * np.where(rng.random(200) < 0.03, 100, 1):
        x, v = xp + rng.normal(), rng.normal() * 5
        fol.update(T, x, xd=v)
        state = augmented_step(f, zeta, r, T, state, xp, x, v)
        xp = x
        assert fol.y[0] == pytest.approx(state[0], rel=1e-9, abs=1e-9)
        assert fol.yd[0] == pytest.approx(state[1], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_xd_equal_to_the_ramp_slope_is_the_default(integrator: str) -> None:
    rng = np.random.default_rng(3)
    a = SecondOrderFollower([1, 5], [0.4, 1.3], [2, -1], integrator=integrator)
    b = SecondOrderFollower([1, 5], [0.4, 1.3], [2, -1], integrator=integrator)
    xp = np.zeros(2)
    for T in rng.uniform(1e-3, 0.02, 50):
        x = xp + rng.normal(size=2)
        np.testing.assert_allclose(a.update(T, x), b.update(T, x, xd=(x - xp) / T), rtol=1e-12, atol=1e-12)
        xp = x


def test_zeta_one_r_one_is_exponential_smoothing() -> None:
    """H = w / (s + w): a held target is approached by y += (1 - exp(-w T)) (x - y), and a
    ramp by the exact first-order-hold recursion of y' = w (x - y)."""
    rng = np.random.default_rng(11)
    f = 3.0
    w = 2 * math.pi * f
    fol = SecondOrderFollower(f, 1.0, 1.0, x0=0.0)
    ema = xp = 0.0
    for T in rng.uniform(1e-4, 0.2, 300):
        x = xp + rng.normal()
        s = (x - xp) / T
        ema = x - s / w + (ema - xp + s / w) * math.exp(-w * T)
        assert fol.update(T, x)[0] == pytest.approx(ema, abs=1e-10)
        xp = x
    fol.reset(0.0)
    ema = 0.0
    fol.update(1e-3, 1.0)  # the step itself ramps over one tick
    ema = fol.y[0]
    for T in rng.uniform(1e-4, 0.2, 100):
        ema += (1.0 - math.exp(-w * T)) * (1.0 - ema)
        assert fol.update(T, 1.0)[0] == pytest.approx(ema, abs=1e-12)


@pytest.mark.parametrize("zeta", ZETAS)
def test_exact_poles_and_other_schemes_per_step(zeta: float) -> None:
    """Exact: the step's eigenvalues are exp(s T) for the continuous poles s, at any T.
    Pole matching: the same above w T >= zeta (that is its whole point)."""
    f = 2.0
    w = 2 * math.pi * f
    poles = np.roots([1.0, 2 * zeta * w, w * w])
    for wT in [1e-3, 0.3, 1.0, 10.0, 300.0]:
        T = wT / w
        want = np.sort_complex(np.exp(poles * T))
        for name in ("exact", "pole-matching"):
            if name == "pole-matching" and wT < zeta:
                continue
            m = SecondOrderFollower(f, zeta, 0.5, integrator=name).transition_matrix(T)[0]
            got = np.sort_complex(np.linalg.eigvals(m))
            np.testing.assert_allclose(got, want, atol=1e-6 * max(1.0, abs(want).max()))


def test_exact_zeta_zero_conserves_energy_under_jitter() -> None:
    rng = np.random.default_rng(5)
    f = 4.0
    w = 2 * math.pi * f
    fol = SecondOrderFollower(f, 0.0, 1.0)
    fol.reset(0.0, y=1.0)
    for T in jittered_grid(rng, 20000, 1e-3):
        fol.update(T, 0.0)
    energy = (w * fol.y[0]) ** 2 + fol.yd[0] ** 2
    assert energy == pytest.approx(w * w, rel=1e-10)


def test_exact_huge_step_is_the_continuous_response() -> None:
    """A stalled process (T = 10 s) neither blows up nor is capped: it lands where the
    continuous system would be."""
    fol = SecondOrderFollower([200.0, 0.05], [0.2, 5.0], [3.0, -5.0])
    fol.reset(0.0, y=[1.0, 1.0], yd=[50.0, -2.0])
    fol.update(10.0, 0.0)
    assert np.all(np.isfinite(fol.y)) and abs(fol.y[0]) < 1e-12
    # second joint (over-damped, slow): compare with the augmented reference
    ref = augmented_step(0.05, 5.0, -5.0, 10.0, np.array([1.0, -2.0]), 0.0, 0.0, 0.0)
    assert fol.y[1] == pytest.approx(ref[0], rel=1e-9)


# ---------------------------------------------------------------- API behaviour


def test_vectorised_joints_match_single_joint_followers() -> None:
    f, zeta, r = [0.5, 2.0, 20.0, 1.0], [0.0, 0.7, 1.0, 3.0], [1.0, -1.0, 2.0, 0.0]
    rng = np.random.default_rng(2)
    multi = SecondOrderFollower(f, zeta, r, x0=[1, 2, 3, 4])
    singles = [SecondOrderFollower(*p, x0=x0) for p, x0 in zip(zip(f, zeta, r), [1, 2, 3, 4])]
    for T in rng.uniform(1e-3, 0.05, 100):
        x = rng.normal(size=4)
        got = multi.update(T, x)
        want = [s.update(T, xi)[0] for s, xi in zip(singles, x)]
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


def test_no_kick_after_construction_or_reset() -> None:
    fol = SecondOrderFollower(2.0, 0.5, 3.0, x0=40.0)
    assert fol.update(0.002, 40.0)[0] == 40.0 and fol.yd[0] == 0.0
    fol.update(0.002, 50.0)
    fol.reset(-10.0)
    assert fol.update(0.002, -10.0)[0] == -10.0 and fol.yd[0] == 0.0
    fol.reset(5.0, y=1.0, yd=2.0)
    assert (fol.y[0], fol.yd[0]) == (1.0, 2.0)
    # from a teleported state, the next step equals a fresh follower started there
    fresh = SecondOrderFollower(2.0, 0.5, 3.0, x0=5.0)
    fresh.reset(5.0, y=1.0, yd=2.0)
    assert fol.update(0.01, 6.0)[0] == fresh.update(0.01, 6.0)[0]


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_set_params_keeps_y_and_yd_continuous(integrator: str) -> None:
    fol = SecondOrderFollower([1.0, 3.0], [0.3, 2.0], [2.0, 0.0], integrator=integrator)
    for _ in range(50):
        fol.update(0.005, [1.0, -1.0])
    y, yd = fol.y.copy(), fol.yd.copy()
    fol.set_params(f=[5.0, 0.5], zeta=1.0, r=-2.0)
    np.testing.assert_array_equal(fol.y, y)
    np.testing.assert_array_equal(fol.yd, yd)
    fol.update(1e-6, [1.0, -1.0])
    np.testing.assert_allclose(fol.y, y, atol=1e-4)
    np.testing.assert_array_equal(fol.f, [5.0, 0.5])
    assert fol.r.tolist() == [-2.0, -2.0]


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_k3_keeps_zeta_for_every_integrator(integrator: str) -> None:
    """A unit step over a tiny tick gives the initial slope r zeta w (not r / w or r w)."""
    f, zeta, r = 2.0, 0.4, 1.5
    fol = SecondOrderFollower(f, zeta, r, integrator=integrator)
    fol.update(1e-7, 1.0)
    assert fol.yd[0] == pytest.approx(r * zeta * 2 * math.pi * f, rel=1e-3)


def test_wrap_chases_the_short_way_and_keeps_velocity_across_the_seam() -> None:
    wrapped = SecondOrderFollower(2.0, 0.7, 1.5, x0=355.0, period=360.0)
    plain = SecondOrderFollower(2.0, 0.7, 1.5, x0=355.0)
    # target sweeps 355 -> 365 (= 5) one degree per tick, reported modulo 360
    for k in range(1, 200):
        target = 355.0 + min(k, 10)
        y_w = wrapped.update(0.01, target % 360.0)[0]
        y_p = plain.update(0.01, target)[0]
        assert 0.0 <= y_w < 360.0
        assert math.isclose((y_w - y_p + 180.0) % 360.0 - 180.0, 0.0, abs_tol=1e-9)
    assert wrapped.yd[0] == pytest.approx(plain.yd[0], abs=1e-9)
    # a step from 10 to 350 goes -20 degrees, not +340
    fol = SecondOrderFollower(1.0, 1.0, 0.0, x0=10.0, period=360.0)
    ys = [fol.update(0.01, 350.0)[0] for _ in range(500)]
    dist = [(y - 10.0 + 180.0) % 360.0 - 180.0 for y in ys]
    assert min(dist) >= -20.0 - 1e-9 and dist[-1] == pytest.approx(-20.0, abs=1e-6)


def test_wrap_is_per_joint_and_reset_picks_the_near_copy() -> None:
    fol = SecondOrderFollower(1.0, 1.0, 0.0, x0=[350.0, 350.0], period=[360.0, None])
    for _ in range(400):
        fol.update(0.01, [10.0, 10.0])
    assert fol.y[0] == pytest.approx(10.0, abs=1e-6)  # went up through 360
    assert fol.y[1] == pytest.approx(10.0, abs=1e-6)  # went down 340 degrees
    np.testing.assert_array_equal(np.isnan(fol.period), [False, True])
    fol.reset([720.0 + 5.0, 5.0], y=[355.0, 5.0])
    assert fol.y[0] == 355.0
    for _ in range(400):
        fol.update(0.01, [5.0, 5.0])
    assert fol.y[0] == pytest.approx(5.0, abs=1e-6)
    assert max(abs(fol.yd)) < 1e-6


def test_update_returns_a_copy_and_state_is_read_only() -> None:
    fol = SecondOrderFollower(1.0, 0.5, 1.0, x0=[0.0, 0.0])
    out = fol.update(0.01, [1.0, 1.0])
    out[:] = 99.0
    assert fol.y[0] != 99.0
    with pytest.raises(ValueError):
        fol.yd[0] = 1.0
    assert fol.n == 2 and fol.update(0.01, 1.0).shape == (2,)


@pytest.mark.parametrize("T", [0.0, -0.01, math.nan, math.inf, -math.inf])
def test_bad_T_leaves_state_unchanged(T: float) -> None:
    fol = SecondOrderFollower(1.0, 0.5, 1.0, x0=[0.0, 1.0])
    fol.update(0.01, [2.0, 3.0])
    y, yd, xp = fol.y.copy(), fol.yd.copy(), fol.x_prev.copy()
    np.testing.assert_array_equal(fol.update(T, [50.0, 60.0]), y)
    np.testing.assert_array_equal(fol.yd, yd)
    np.testing.assert_array_equal(fol.x_prev, xp)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"f": [1.0, 0.0, 1.0]}, "joint 1: f must be finite and > 0 (got 0.0)"),
        ({"f": [1.0, 1.0, -3.0]}, "joint 2: f must be finite and > 0 (got -3.0)"),
        ({"zeta": [0.5, -0.1, 1.0]}, "joint 1: zeta must be finite and >= 0 (got -0.1)"),
        ({"zeta": [math.inf, 1.0, 1.0]}, "joint 0: zeta must be finite and >= 0 (got inf)"),
        ({"r": [0.0, 0.0, math.nan]}, "joint 2: r must be finite (got nan)"),
        ({"x0": [0.0, math.inf, 0.0]}, "joint 1: x must be finite (got inf)"),
        ({"period": [360.0, -1.0, None]}, "joint 1: period must be finite and > 0"),
        ({"f": [1.0, 2.0]}, "f has 2 values for 3 joints"),
    ],
)
def test_bad_parameters_name_the_joint(kwargs: dict, message: str) -> None:
    args = {"f": 1.0, "zeta": 0.5, "r": 1.0, "x0": [0.0, 0.0, 0.0]} | kwargs
    period = args.pop("period", None)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SecondOrderFollower(args["f"], args["zeta"], args["r"], args["x0"], period=period)


def test_bad_targets_and_retunes_raise_before_changing_anything() -> None:
    fol = SecondOrderFollower(1.0, 0.5, 1.0, x0=[0.0, 0.0, 0.0])
    fol.update(0.01, [1.0, 1.0, 1.0])
    y = fol.y.copy()
    for bad, msg in [([1.0, math.nan, 1.0], "joint 1: x must be finite"), ([1.0, 1.0, -math.inf], "joint 2: x")]:
        with pytest.raises(ValueError, match=msg):
            fol.update(0.01, bad)
    with pytest.raises(ValueError, match="joint 0: xd must be finite"):
        fol.update(0.01, [1.0, 1.0, 1.0], xd=[math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="x must be a scalar or have 3 values"):
        fol.update(0.01, [1.0, 1.0])
    with pytest.raises(ValueError, match="joint 2: f must be finite and > 0"):
        fol.set_params(f=[1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="integrator must be one of"):
        SecondOrderFollower(1.0, 0.5, 1.0, integrator="euler")
    np.testing.assert_array_equal(fol.y, y)
    assert fol.f.tolist() == [1.0, 1.0, 1.0]


# ---------------------------------------------------------------- stability facts


def implicit_damping_matrix(f: float, zeta: float, T: float) -> np.ndarray:
    """The circulating "fully implicit" step: y += T yd; yd = (k2 yd - T y) / (k2 + T k1)."""
    w = 2 * math.pi * f
    k1, k2 = 2 * zeta / w, 1 / w**2
    d = k2 + T * k1
    return np.array([[1.0, T], [-T / d, (k2 - T * T) / d]])


def spectral_radius(m: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.eigvals(m)).max(axis=-1)


def test_implicit_damping_diverges_where_the_reference_says_and_offered_schemes_do_not() -> None:
    f = 1.0
    w = 2 * math.pi * f
    w_t = np.logspace(-3, 3, 61)
    zetas = [0.0, 1e-3, 0.1, 0.5, 1.0, 2.0, 5.0]
    for zeta in zetas:
        k1, k2 = 2 * zeta / w, 1 / w**2
        for x in w_t:
            T = x / w
            rho = spectral_radius(implicit_damping_matrix(f, zeta, T))
            if T * T > 4 * k2 + 2 * T * k1:
                assert rho > 1.0
            if x <= zeta:
                assert rho < 1.0
        for name in INTEGRATORS:
            fol = SecondOrderFollower(f, zeta, 1.0, integrator=name)
            rho = np.array([spectral_radius(fol.transition_matrix(x / w)[0]) for x in w_t])
            if zeta > 0:
                assert rho.max() < 1.0, (name, zeta)
            else:
                assert rho.max() <= 1.0 + 1e-9, (name, zeta)
    # the figures quoted in docs/design/follower.md, "Stability facts"
    assert spectral_radius(implicit_damping_matrix(1.0, 1.0, 10.0 / w)) == pytest.approx(3.7, abs=0.05)
    assert spectral_radius(implicit_damping_matrix(10.0, 0.5, 0.1)) == pytest.approx(4.25, abs=0.05)


def test_critical_timestep_is_where_the_unclamped_scheme_turns_unstable() -> None:
    for f, zeta in [(1.0, 0.0), (2.0, 0.5), (10.0, 1.0), (0.3, 5.0), (50.0, 1e3)]:
        w = 2 * math.pi * f
        k1, k2 = 2 * zeta / w, 1 / w**2
        t_crit = critical_timestep(f, zeta)
        assert t_crit == pytest.approx(math.sqrt(4 * k2 + k1 * k1) - k1, rel=1e-6)

        def unclamped(T: float) -> np.ndarray:
            return np.array([[1.0, T], [-T / k2, 1 - T * (T + k1) / k2]])

        assert spectral_radius(unclamped(t_crit * 0.999)) <= 1.0 + 1e-9
        assert spectral_radius(unclamped(t_crit * 1.001)) > 1.0
    assert critical_timestep(1.0, 0.0) == pytest.approx(1 / math.pi)  # 2 / w
    np.testing.assert_allclose(critical_timestep([1.0, 2.0], 0.0), [1 / math.pi, 0.5 / math.pi])
    with pytest.raises(ValueError, match="f must be finite and > 0"):
        critical_timestep(0.0, 1.0)


@pytest.mark.parametrize("integrator", ["semi-implicit", "pole-matching"])
def test_explicit_position_schemes_pump_energy_under_jitter_at_zero_damping(integrator: str) -> None:
    """A documented fact, not a wish: with zeta = 0 these schemes have |eigenvalue| = 1 for
    every T, but the invariant they conserve depends on T, so a jittering T pumps energy in.
    exact conserves the true energy and backward-euler only removes it (docs/design/follower.md)."""
    rng = np.random.default_rng(0)
    f = 3.0
    w = 2 * math.pi * f
    fols = {name: SecondOrderFollower(f, 0.0, 0.0, integrator=name) for name in (integrator, "exact", "backward-euler")}
    for fol in fols.values():
        fol.reset(0.0, y=1.0)
    energy: dict[str, list[float]] = {name: [] for name in fols}
    for T in 1.0 / w * rng.uniform(0.5, 1.5, 4000):
        for name, fol in fols.items():
            fol.update(T, 0.0)
            energy[name].append((w * fol.y[0]) ** 2 + fol.yd[0] ** 2)
    assert max(energy[integrator]) > 100 * w * w
    assert max(energy["exact"]) == pytest.approx(w * w, rel=1e-9)
    assert np.all(np.diff(energy["backward-euler"]) <= 1e-12)


@pytest.mark.parametrize(("integrator", "f"), [("semi-implicit", 20.0), ("pole-matching", 3.0)])
def test_explicit_position_schemes_blow_up_with_stalls_at_low_damping(integrator: str, f: float) -> None:
    """Damping does not save them: a 500 Hz loop that stalls for 100 ticks now and then (2 %)
    drives zeta = 0.1 to astronomic energy, while exact and backward-euler only lose energy."""
    rng = np.random.default_rng(0)
    w = 2 * math.pi * f
    fols = {name: SecondOrderFollower(f, 0.1, 0.0, integrator=name) for name in (integrator, *SecondOrderFollower.JITTER_SAFE)}
    peak = dict.fromkeys(fols, 0.0)
    with np.errstate(over="ignore", invalid="ignore"):
        for fol in fols.values():
            fol.reset(0.0, y=1.0)
        for T in 0.002 * np.where(rng.random(3000) < 0.02, 100.0, 1.0):
            for name, fol in fols.items():
                fol.update(T, 0.0)
                energy = (w * fol.y[0]) ** 2 + fol.yd[0] ** 2
                peak[name] = max(peak[name], energy) if math.isfinite(energy) else math.inf
    assert peak[integrator] > 1e20 * w * w
    assert integrator not in SecondOrderFollower.JITTER_SAFE
    for name in SecondOrderFollower.JITTER_SAFE:
        assert peak[name] <= w * w * (1 + 1e-9)


# ---------------------------------------------------------------- continuous response helpers


@pytest.mark.parametrize("zeta", ZETAS)
@pytest.mark.parametrize("r", [-2.0, 0.0, 1.0, 3.0])
def test_step_response_matches_scipy(zeta: float, r: float) -> None:
    f = 1.3
    t = np.linspace(0, 4, 400)
    _, ref = scipy.signal.step(scipy.signal.lti(*H(f, zeta, r)), T=t)
    got = step_response(f, zeta, r, t)
    np.testing.assert_allclose(got, ref, atol=1e-9)
    # initial slope r zeta w (the circulating r zeta / w is dimensionally wrong)
    h = 1e-7
    assert (step_response(f, zeta, r, h) / h) == pytest.approx(r * zeta * 2 * math.pi * f, rel=1e-5, abs=1e-5)
    assert step_response(f, zeta, r, -1.0) == 0.0


def brute_metrics(f: float, zeta: float, r: float, t_end: float) -> tuple[float, float, float]:
    t = np.linspace(0, t_end, 400_001)
    y = step_response(f, zeta, r, t)
    outside = np.flatnonzero(np.abs(y - 1) > 0.02)
    rise = t[np.argmax(y >= 0.9)] - t[np.argmax(y >= 0.1)]
    return max(y.max() - 1, 0.0), rise, t[outside[-1]]


@pytest.mark.parametrize(
    ("f", "zeta", "r"),
    [(2, 0.5, 2), (1, 0.2, 0), (1, 1.0, 1), (1, 1.0, 0), (0.5, 3.0, -1), (1, 0.7, -2), (1, 1 - 1e-9, 0.5), (1, 1 + 1e-9, 0.5)],
)
def test_step_metrics_against_brute_force(f: float, zeta: float, r: float) -> None:
    m = step_metrics(f, zeta, r)
    over, rise, settle = brute_metrics(f, zeta, r, 3 * m.settling_time)
    dt = 3 * m.settling_time / 400_000
    assert m.overshoot == pytest.approx(over, abs=1e-6)
    assert m.rise_time == pytest.approx(rise, abs=2 * dt)
    assert m.settling_time == pytest.approx(settle, abs=2 * dt)


def test_step_metrics_closed_forms_and_zeta_zero() -> None:
    zeta = 0.3
    m = step_metrics(1.0, zeta, 0.0)  # plain second order: textbook overshoot
    assert m.overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=1e-12)
    assert m.peak_time == pytest.approx(math.pi / (2 * math.pi * math.sqrt(1 - zeta**2)), rel=1e-12)
    w = 2 * math.pi * 2.0
    assert step_metrics(2.0, 1.0, 1.0).rise_time == pytest.approx(math.log(9) / w, rel=1e-12)
    ring = step_metrics(2.0, 0.0, 1.0)
    assert ring.settling_time == math.inf and ring.overshoot == pytest.approx(1.0)
    assert step_metrics(1.0, 0.7, -2.0).undershoot > 0.1
    # tiny damping: millions of oscillations before settling, still found analytically
    slow = step_metrics(1.0, 1e-6, 0.0)
    assert slow.settling_time == pytest.approx(math.log(50) / (1e-6 * 2 * math.pi), rel=1e-3)
    with pytest.raises(ValueError, match="^zeta must be finite and >= 0"):
        step_metrics(1.0, -1.0, 0.0)


# ---------------------------------------------------------------- batched step vs scalar references
#
# update() evaluates every scheme as one batched product with precomputed gains. These tests
# recompute single steps from the formulas of docs/design/follower.md, one joint at a time, in
# extended precision (exact) or plain scalar arithmetic (the others), for a follower that
# mixes every regime, with a new T every step, with and without xd.

LD = np.longdouble
MIXED_ZETAS = [0.0, 0.3, 1.0 - 1e-6, 1.0, 1.0 + 1e-6, 2.0, 5.0]


def exact_step_ld(f: float, zeta: float, r: float, T: float, ey: float, yd: float, dx: float,
                  v: float) -> tuple[LD, LD]:
    """(y1 - x, yd1) of the exact FOH step from the textbook C, S (cos/cosh), in long double."""
    f_, z, r_, T_ = LD(f), LD(zeta), LD(r), LD(T)
    w = 2 * LD(math.pi) * f_
    zw, k1, k3 = z * w, 2 * z / w, r_ * z / w
    decay = np.exp(-zw * T_)
    if z < 1:
        d = w * np.sqrt(1 - z * z)
        c, s = decay * np.cos(d * T_), decay * np.sin(d * T_) / d
    elif z == 1:
        c, s = decay, T_ * decay
    else:
        d = w * np.sqrt(z * z - 1)
        c, s = decay * np.cosh(d * T_), decay * np.sinh(d * T_) / d
    q = LD(dx) / T_
    e0, ed0 = LD(ey) - k3 * LD(v) + k1 * q, LD(yd) - q
    e1, ed1 = (c + zw * s) * e0 + s * ed0, -w * w * s * e0 + (c - zw * s) * ed0
    return k3 * LD(v) - k1 * q + e1, q + ed1


def scalar_step(name: str, f: float, zeta: float, r: float, T: float, y: float, yd: float, x: float,
                v: float) -> tuple[float, float]:
    """One step of the semi-implicit family / backward Euler, as docs/design/follower.md writes them."""
    w = 2 * math.pi * f
    k1, k2, k3 = 2 * zeta / w, 1 / w**2, r * zeta / w
    if name == "backward-euler":
        yd = (k2 * yd + T * (x + k3 * v - y)) / (k2 + T * k1 + T * T)
        return y + T * yd, yd
    if name == "semi-implicit":
        k1s, k2s = k1, max(k2, T * T / 2 + T * k1 / 2, T * k1)
    elif w * T < zeta:  # pole-matching, implicit damping
        k1s, k2s = k1, k2 + T * k1
    else:
        t1 = math.exp(-zeta * w * T)
        if zeta < 1:
            alpha = 2 * t1 * math.cos(T * w * math.sqrt(1 - zeta * zeta))
        else:  # 2 t1 cosh(d T), without overflowing
            d = w * math.sqrt(zeta * zeta - 1)
            alpha = math.exp(-(zeta * w - d) * T) + math.exp(-(zeta * w + d) * T)
        beta = t1 * t1
        t2 = T / max(1 + beta - alpha, 1e-300)
        k1s, k2s = (1 - beta) * t2, T * t2
    y = y + T * yd
    return y, yd + T * (x + k3 * v - y - k1s * yd) / k2s


@pytest.mark.parametrize("feedforward", [False, True], ids=["dx/T", "xd"])
def test_exact_batched_step_equals_the_closed_form_in_long_double(feedforward: bool) -> None:
    rng = np.random.default_rng(11)
    zeta = np.array(MIXED_ZETAS * 2)
    n = zeta.size
    f = 10.0 ** rng.uniform(math.log10(0.05), math.log10(200.0), n)
    r = rng.uniform(-5.0, 5.0, n)
    w = 2 * math.pi * f
    fol = SecondOrderFollower(f, zeta, r)
    for _ in range(60):
        T = 10.0 ** rng.uniform(-4.0, -1.0) * (100.0 if rng.random() < 0.1 else 1.0)
        ey0, yd0, xp = fol.y - fol.x_prev, fol.yd.copy(), fol.x_prev.copy()
        x = xp + rng.uniform(-1.0, 1.0, n)
        xd = rng.uniform(-5.0, 5.0, n) if feedforward else None
        y = fol.update(T, x, xd)
        for j in range(n):
            dx = x[j] - xp[j]
            v = xd[j] if feedforward else dx / T
            ref_e, ref_yd = exact_step_ld(f[j], zeta[j], r[j], T, ey0[j], yd0[j], dx, v)
            # the rounding floor: the largest term the step combines, as a position
            k1, k3 = 2 * zeta[j] / w[j], abs(r[j]) * zeta[j] / w[j]
            scale = abs(ey0[j]) + abs(yd0[j]) / w[j] + abs(dx) + (k1 + k3) * (abs(dx) / T + abs(v)) + abs(x[j])
            assert abs(float(LD(y[j]) - LD(x[j]) - ref_e)) <= 1e-13 * scale, (j, T)
            speed = w[j] * scale + abs(dx) / T + abs(v)
            assert abs(float(LD(fol.yd[j]) - ref_yd)) <= 1e-13 * speed, (j, T)


@pytest.mark.parametrize("name", ["semi-implicit", "pole-matching", "backward-euler"])
@pytest.mark.parametrize("feedforward", [False, True], ids=["dx/T", "xd"])
def test_other_schemes_batched_step_equals_the_scalar_formulas(name: str, feedforward: bool) -> None:
    rng = np.random.default_rng(12)
    zeta = np.array(MIXED_ZETAS * 2)
    n = zeta.size
    f = 10.0 ** rng.uniform(math.log10(0.05), math.log10(200.0), n)
    r = rng.uniform(-5.0, 5.0, n)
    fol = SecondOrderFollower(f, zeta, r, integrator=name)
    for _ in range(60):
        T = 10.0 ** rng.uniform(-4.0, -1.0) * (100.0 if rng.random() < 0.1 else 1.0)
        y0, yd0, xp = fol.y.copy(), fol.yd.copy(), fol.x_prev.copy()
        x = xp + rng.uniform(-1.0, 1.0, n)
        xd = rng.uniform(-5.0, 5.0, n) if feedforward else None
        fol.update(T, x, xd)
        for j in range(n):
            v = xd[j] if feedforward else (x[j] - xp[j]) / T
            ref_y, ref_yd = scalar_step(name, f[j], zeta[j], r[j], T, y0[j], yd0[j], x[j], v)
            scale = 1.0 + abs(y0[j]) + abs(x[j]) + T * abs(yd0[j])
            assert fol.y[j] == pytest.approx(ref_y, rel=1e-12, abs=1e-12 * scale), (name, j)
            assert fol.yd[j] == pytest.approx(ref_yd, rel=1e-9, abs=1e-12 * scale / T), (name, j)
        # keep the state O(1): these schemes are not bounded under jitter (see below)
        fol.reset(rng.uniform(-1.0, 1.0, n), y=rng.uniform(-1.0, 1.0, n), yd=rng.uniform(-1.0, 1.0, n))


def test_a_rejected_xd_does_not_leak_into_later_steps() -> None:
    fol, clean = SecondOrderFollower([1.0, 2.0], 0.5, 2.0), SecondOrderFollower([1.0, 2.0], 0.5, 2.0)
    for bad in ([math.nan, 0.0], [0.0, math.inf], [1.0, 2.0, 3.0], "fast"):
        with pytest.raises(ValueError):
            fol.update(0.01, [1.0, 1.0], xd=bad)
    for T in (0.01, 0.012, 0.009):
        np.testing.assert_array_equal(fol.update(T, [1.0, 1.0]), clean.update(T, [1.0, 1.0]))
    np.testing.assert_array_equal(fol.yd, clean.yd)
