"""The stream shaper: targets slower than the loop must not kick the follower.

Everything runs in simulated time: a 500 Hz loop (optionally with jittered T), a 30 Hz
sampled 1 Hz sine (optionally with jittered arrival times), the same follower fed the
continuous sine and its true velocity as the reference. "Peak acceleration" is the largest
per-tick change of the follower's output velocity over T, after the transient.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from servoflow.daemon.motion.follower import SecondOrderFollower
from servoflow.daemon.motion.shaper import TargetShaper

F, ZETA, R = 2.0, 0.5, 2.0
W = 2.0 * math.pi * F
LOOP_T = 0.002
STREAM_HZ = 30.0
P = 1.0 / STREAM_HZ
SIGNAL_HZ = 1.0
DURATION = 8.0
SETTLE = 2.0  # the transient of f = 2 Hz, zeta = 0.5 is gone long before this
# One loop tick of either sign, 0.12 input periods: the naive feed lags 17 ms, interpolation 33.
LATENCY_TOL = 0.004


def sine(t):
    return np.sin(2.0 * math.pi * SIGNAL_HZ * t)


def sine_velocity(t):
    return 2.0 * math.pi * SIGNAL_HZ * np.cos(2.0 * math.pi * SIGNAL_HZ * t)


@dataclass
class Run:
    ratio: float  # peak acceleration / the continuous-fed follower's
    lag: float  # seconds the output trails the continuous-fed output (negative: leads)


def phase_lag(t: np.ndarray, y: np.ndarray, ref: np.ndarray) -> float:
    """Delay of y against ref at the signal frequency (whole periods, so no leakage)."""
    c, s = np.cos(2 * math.pi * SIGNAL_HZ * t), np.sin(2 * math.pi * SIGNAL_HZ * t)
    phi_y = math.atan2(float(y @ c), float(y @ s))
    phi_r = math.atan2(float(ref @ c), float(ref @ s))
    return ((phi_r - phi_y + math.pi) % (2 * math.pi) - math.pi) / (2 * math.pi * SIGNAL_HZ)


def simulate(mode: str, *, loop_jitter: float = 0.0, arrival_jitter: float = 0.0, seed: int = 7) -> Run:
    """Sine sampled at 30 Hz (sample k taken at k/30, arriving up to `arrival_jitter` later)."""
    rng = np.random.default_rng(seed)
    ticks = int(DURATION / LOOP_T)
    T = LOOP_T * (1.0 + loop_jitter * rng.uniform(-1.0, 1.0, ticks))
    t = np.cumsum(T)
    n_samples = int(DURATION * STREAM_HZ) + 2
    sampled_at = np.arange(n_samples) / STREAM_HZ
    arrives = sampled_at + arrival_jitter * rng.random(n_samples)
    order = np.argsort(arrives, kind="stable")  # jitter may reorder nothing here, but be safe
    shaper = TargetShaper(1, mode, t0=0.0)  # type: ignore[arg-type]
    shaped = SecondOrderFollower(F, ZETA, R, 0.0)
    reference = SecondOrderFollower(F, ZETA, R, 0.0)
    y, y_ref = np.empty(ticks), np.empty(ticks)
    yd, yd_ref = np.empty(ticks), np.empty(ticks)
    k = 0
    for i in range(ticks):
        while k < n_samples and arrives[order[k]] <= t[i]:
            j = order[k]
            shaper.on_sample(None, [sine(sampled_at[j])], float(arrives[j]))
            k += 1
        x, xd = shaper.at(float(t[i]))
        y[i] = shaped.update(float(T[i]), x, xd)[0]
        yd[i] = shaped.yd[0]
        y_ref[i] = reference.update(float(T[i]), sine(t[i]), sine_velocity(t[i]))[0]
        yd_ref[i] = reference.yd[0]
    acc = np.abs(np.diff(yd)) / T[1:]
    acc_ref = np.abs(np.diff(yd_ref)) / T[1:]
    after = t[1:] > SETTLE
    window = (t > SETTLE) & (t <= SETTLE + math.floor(DURATION - SETTLE - 0.5))
    return Run(float(acc[after].max() / acc_ref[after].max()), phase_lag(t[window], y[window], y_ref[window]))


# -------------------------------------------------------------------- the measurements
@pytest.fixture(scope="module")
def naive() -> Run:
    return simulate("naive")


def test_naive_feed_kicks_every_sample(naive: Run) -> None:
    # The test discriminates: the per-tick estimate dx/T turns each sample into a kick.
    assert naive.ratio > 15.0
    assert naive.lag > 0.010  # and holding samples lags half an input period


def test_extrapolate_no_kicks_no_latency(naive: Run) -> None:
    run = simulate("extrapolate")
    assert run.ratio <= 1.5
    assert abs(run.lag) <= LATENCY_TOL
    assert run.ratio < naive.ratio / 10


def test_interpolate_smoother_one_period_late() -> None:
    run = simulate("interpolate")
    assert run.ratio <= 1.2
    assert abs(run.lag - P) <= LATENCY_TOL


ARRIVAL_JITTER = 0.006  # uniform 0..6 ms after the sample was taken: mean transport 3 ms


@pytest.mark.parametrize("mode", ["extrapolate", "interpolate"])
def test_jittered_loop_and_arrivals(mode: str) -> None:
    run = simulate(mode, loop_jitter=0.5, arrival_jitter=ARRIVAL_JITTER)
    transport = ARRIVAL_JITTER / 2  # latency of the network, not of the shaper
    if mode == "extrapolate":
        assert run.ratio <= 1.5
        assert abs(run.lag - transport) <= LATENCY_TOL
    else:
        assert run.ratio <= 1.2
        assert abs(run.lag - transport - P) <= LATENCY_TOL


def test_jittered_naive_still_kicks() -> None:
    assert simulate("naive", loop_jitter=0.5, arrival_jitter=ARRIVAL_JITTER).ratio > 15.0


# ------------------------------------------------------------------------------ steps
def feed_and_step(mode: str, *, pause: float, step_from_rest: bool = True) -> tuple[float, float, np.ndarray]:
    """Hold 0 at 30 Hz for 1 s, stay silent for `pause` s, then send 1.

    Returns the follower's velocity after the first tick of the step, that of a follower fed
    the raw step (what r asks for), and the shaper's xd on the following ticks."""
    shaper = TargetShaper(1, mode, t0=0.0, step_from_rest=step_from_rest)  # type: ignore[arg-type]
    follower = SecondOrderFollower(F, ZETA, R, 0.0)
    t = 0.0
    next_sample = 0.0
    t_step = 1.0 + pause
    while t < t_step - 1e-9:
        t += LOOP_T
        while next_sample <= t and next_sample < 1.0:
            shaper.on_sample(0, 0.0, next_sample)
            next_sample += P
        x, xd = shaper.at(t)
        follower.update(LOOP_T, x, xd)
    shaper.on_sample(0, 1.0, t_step)
    t += LOOP_T
    x, xd = shaper.at(t)
    follower.update(LOOP_T, x, xd)
    kicked = float(follower.yd[0])
    raw = SecondOrderFollower(F, ZETA, R, 0.0)
    raw.update(LOOP_T, 1.0)
    later = np.array([shaper.at(t + LOOP_T * (k + 1))[1][0] for k in range(5)])
    return kicked, float(raw.yd[0]), later


@pytest.mark.parametrize("mode", ["extrapolate", "interpolate"])
def test_step_after_pause_gets_rs_kick(mode: str) -> None:
    kicked, raw, later = feed_and_step(mode, pause=0.5)
    assert kicked == pytest.approx(raw, rel=1e-9)
    # r zeta w per unit step, less what the dynamics take back during the first tick
    assert kicked == pytest.approx(R * ZETA * W, rel=0.05)
    # the kick is one tick long: afterwards the stream's velocity (still: 0)
    assert np.all(later == 0.0)


@pytest.mark.parametrize("mode", ["extrapolate", "interpolate"])
def test_step_from_rest_without_pause_also_kicks(mode: str) -> None:
    # A sender that keeps repeating a pose and then jumps: the jump is a step, not motion.
    kicked, raw, _ = feed_and_step(mode, pause=0.0)
    assert kicked == pytest.approx(raw, rel=1e-9)


def test_step_from_rest_can_be_switched_off() -> None:
    # Without it the jump is motion of the stream: its velocity comes over a period, no kick.
    kicked, raw, later = feed_and_step("extrapolate", pause=0.0, step_from_rest=False)
    assert kicked < 0.2 * raw
    assert later[0] > 0.0


def test_first_sample_ever_is_a_step() -> None:
    shaper = TargetShaper(2, t0=0.0)
    shaper.on_sample(None, [2.0, -1.0], 0.001)
    x, xd = shaper.at(0.002)
    assert x.tolist() == [2.0, -1.0]
    assert xd.tolist() == pytest.approx([2.0 / 0.002, -1.0 / 0.002])


def test_step_with_sender_velocity_continues_at_it() -> None:
    shaper = TargetShaper(1, t0=0.0)
    for k in range(10):
        shaper.on_sample(0, 0.0, k * P)
        shaper.at(k * P)
    t_step = 9 * P + 1.0  # after a pause
    shaper.at(t_step)
    shaper.on_sample(0, 1.0, t_step, velocities=0.5)
    x, xd = shaper.at(t_step + LOOP_T)
    assert xd[0] == pytest.approx((x[0] - 0.0) / LOOP_T)  # the kick
    x2, xd2 = shaper.at(t_step + 2 * LOOP_T)
    assert xd2[0] == pytest.approx(0.5)
    assert x2[0] == pytest.approx(1.0 + 0.5 * 2 * LOOP_T)


# --------------------------------------------------------------------------- bounds
@pytest.mark.parametrize("mode", ["extrapolate", "interpolate"])
def test_stale_stream_holds_instead_of_running_away(mode: str) -> None:
    shaper = TargetShaper(1, mode, t0=0.0, horizon=1.5)  # type: ignore[arg-type]
    v = 3.0
    for k in range(20):
        shaper.on_sample(0, v * k * P, k * P)
    last_t, last_x = 19 * P, v * 19 * P
    xs, xds = [], []
    for t in np.arange(last_t, last_t + 2.0, LOOP_T):
        x, xd = shaper.at(float(t))
        xs.append(x[0])
        xds.append(xd[0])
    xs_a, xds_a = np.array(xs), np.array(xds)
    assert xs_a.max() <= last_x + v * 1.5 * P * 1.01  # never past ~horizon periods of motion
    assert np.all(xds_a[-100:] == 0.0)  # held, no feed-forward
    assert np.all(np.diff(xs_a[-100:]) == 0.0)


def test_partial_updates_keep_per_joint_timing() -> None:
    shaper = TargetShaper(3, x0=[0.0, 0.0, 7.0], t0=0.0)
    t = 0.0
    for i in range(1, 1001):
        t = i * LOOP_T
        if i % 16 == 0:
            shaper.on_sample([0], [math.sin(t)], t)
        if i % 50 == 0:
            shaper.on_sample(np.array([False, True, False]), [0.1 * t], t)
        x, xd = shaper.at(t)
    assert shaper.period[0] == pytest.approx(16 * LOOP_T, rel=1e-6)
    assert shaper.period[1] == pytest.approx(50 * LOOP_T, rel=1e-6)
    assert math.isnan(shaper.period[2])
    assert x[2] == 7.0 and xd[2] == 0.0  # never updated: holds its start value
    assert xd[1] == pytest.approx(0.1, rel=1e-6)  # a ramp: its own slope, from its own period
    assert shaper.age(t)[2] == math.inf


def test_period_estimate_through_jitter_and_rate_change() -> None:
    rng = np.random.default_rng(3)
    shaper = TargetShaper(1)
    for k in range(300):
        shaper.on_sample(0, 0.0, k * P + 0.008 * rng.random())
    assert shaper.period[0] == pytest.approx(P, rel=0.02)
    base = 300 * P
    for k in range(60):  # the sender switches to 60 Hz
        shaper.on_sample(0, 0.0, base + k / 60.0)
    assert shaper.period[0] == pytest.approx(1 / 60.0, rel=0.02)
    base += 60 / 60.0
    for k in range(10):  # and then to 5 Hz, moving: six old periods per sample, beyond `pause`
        shaper.on_sample(0, 0.1 * k, base + k / 5.0)
    assert shaper.period[0] == pytest.approx(0.2, rel=0.02)
    t = base + 10 / 5.0
    shaper.at(t - LOOP_T)
    shaper.on_sample(0, 1.0, t)  # recognised as the new rate: motion, not a step
    _, xd = shaper.at(t + LOOP_T)
    assert xd[0] == pytest.approx(0.1 / 0.2, rel=0.05)


def test_burst_after_stall_is_not_a_rate_change() -> None:
    shaper = TargetShaper(1, t0=0.0)
    for k in range(30):
        shaper.on_sample(0, k * 0.1, k * P)
    late = 30 * P + 0.05  # three samples held up by the network, delivered together
    for j in range(3):
        shaper.on_sample(0, (30 + j) * 0.1, late)
    assert shaper.period[0] == pytest.approx(P, rel=0.02)
    x, xd = shaper.at(late + LOOP_T)
    assert np.isfinite(x).all() and xd[0] == pytest.approx(0.1 / P, rel=0.05)


def test_sender_velocity_is_used() -> None:
    shaper = TargetShaper(2, t0=0.0)
    for k in range(5):
        # joint 0: velocity sent (and deliberately not what the positions say); joint 1: NaN
        shaper.on_sample(None, [1.0, k * 0.1], k * P, velocities=[0.25, math.nan])
        shaper.at(k * P + LOOP_T)
    _, xd = shaper.at(4 * P + LOOP_T)
    assert xd[0] == pytest.approx(0.25)
    assert xd[1] == pytest.approx(0.1 / P, rel=1e-6)


def test_wrapping_joint_estimates_the_short_way_round() -> None:
    shaper = TargetShaper(1, wrap=360.0, t0=0.0)
    for k, angle in enumerate([340.0, 350.0, 0.0, 10.0]):
        shaper.on_sample(0, angle, k * P)
        shaper.at(k * P + LOOP_T)
    _, xd = shaper.at(3 * P + LOOP_T)
    assert xd[0] == pytest.approx(10.0 / P, rel=1e-6)


@pytest.mark.parametrize("mode", TargetShaper.MODES)
def test_wrapping_joint_away_from_its_seam_is_shaped_exactly_like_a_bounded_one(mode: str) -> None:
    """The short way round adds no rounding: a joint that wraps and one that does not, fed
    the same samples far from the seam, get the same targets and velocities bit for bit."""
    shaper = TargetShaper(2, mode, wrap=[360.0, None], t0=0.0)  # type: ignore[arg-type]
    for k in range(40):
        angle = 30.0 * math.sin(0.3 * k) + 0.1
        shaper.on_sample(None, [angle, angle], k * P)
        for j in range(1, 4):
            x, xd = shaper.at(k * P + j * LOOP_T)
            assert x[0] == x[1] and xd[0] == xd[1], (k, j)


def test_interpolate_is_continuous() -> None:
    shaper = TargetShaper(1, "interpolate", t0=0.0)
    xs, xds = [], []
    k = 0
    for i in range(1, 3000):
        t = i * LOOP_T
        while k * P <= t:
            shaper.on_sample(0, math.sin(2 * math.pi * k * P), k * P)
            k += 1
        x, xd = shaper.at(t)
        xs.append(x[0])
        xds.append(xd[0])
    xs_a, xds_a = np.array(xs[200:]), np.array(xds[200:])
    # position moves by at most its velocity times a tick; velocity changes by at most a
    # smooth signal's acceleration times a tick (no jumps at sample arrivals)
    assert np.abs(np.diff(xs_a)).max() <= 2 * math.pi * LOOP_T * 1.1
    assert np.abs(np.diff(xds_a)).max() <= (2 * math.pi) ** 2 * LOOP_T * 1.5


def test_returned_arrays_are_the_callers() -> None:
    shaper = TargetShaper(2, x0=1.0, t0=0.0)
    x, xd = shaper.at(0.002)
    x[:] = 99.0
    xd[:] = 99.0
    x2, xd2 = shaper.at(0.004)
    assert x2.tolist() == [1.0, 1.0] and xd2.tolist() == [0.0, 0.0]


# ------------------------------------------------------------------------- bad input
def test_bad_values_name_the_joint_and_change_nothing() -> None:
    shaper = TargetShaper(3, t0=0.0)
    shaper.on_sample(None, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(ValueError, match="joint 2"):
        shaper.on_sample([0, 2], [5.0, math.inf], 0.01)
    with pytest.raises(ValueError, match="joint 1"):
        shaper.on_sample(None, [5.0, math.nan, 1.0], 0.01)
    assert shaper.at(0.02)[0].tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": 0}, "n:"),
        ({"n": 2, "mode": "cubic"}, "mode"),
        ({"n": 2, "pause": 0.5}, "pause"),
        ({"n": 2, "horizon": math.nan}, "horizon"),
        ({"n": 2, "wrap": [360.0, -1.0]}, r"wrap\[1\]"),
        ({"n": 2, "x0": [0.0, math.inf]}, "joint 1"),
    ],
)
def test_bad_construction(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TargetShaper(**kwargs)


@pytest.mark.parametrize("joints", [5, [0, 0], np.array([True, False]), "a"])
def test_bad_joint_selection(joints) -> None:
    shaper = TargetShaper(3)
    with pytest.raises(ValueError, match="joints"):
        shaper.on_sample(joints, 1.0, 0.0)


def test_empty_selection_is_a_no_op() -> None:
    shaper = TargetShaper(2, x0=3.0, t0=0.0)
    shaper.on_sample([], [], 0.01)
    shaper.on_sample(np.zeros(2, dtype=bool), [], 0.01)
    assert shaper.at(0.02)[0].tolist() == [3.0, 3.0]
    assert math.isinf(shaper.age(0.02)[0])


def test_bad_time() -> None:
    with pytest.raises(ValueError, match="finite time"):
        TargetShaper(1).at(math.nan)


# -------------------------------------------------------------------- the steady fast path
def _state(shaper: TargetShaper) -> list[np.ndarray]:
    names = ("_hist", "_vhist", "_run", "_arrival", "_that", "_period", "_nfit", "_gaps", "_s0", "_c",
             "_s_end", "_s_hold", "_v_end", "_dur", "_tail", "_dc", "_kick")
    return [getattr(shaper, name) for name in names]


@pytest.mark.parametrize("mode", ["extrapolate", "interpolate", "naive"])
def test_steady_fast_path_matches_the_general_path_to_the_bit(mode: str) -> None:
    """A 100 Hz stream of 4 joints (one wrapping) with arrival jitter, a burst, a pause, a
    rate change, a joint standing still and then moving, partial updates and sent
    velocities: the fast path must take most samples and change nothing in the results."""
    rng = np.random.default_rng(3)
    wrap = [np.nan, 360.0, np.nan, np.nan]
    fast = TargetShaper(4, mode, t0=0.0, wrap=wrap)  # type: ignore[arg-type]
    general = TargetShaper(4, mode, t0=0.0, wrap=wrap)  # type: ignore[arg-type]
    general._fast = False
    taken = 0
    original = fast._on_steady_sample

    def counting(*args):  # type: ignore[no-untyped-def]
        nonlocal taken
        done = original(*args)
        taken += done
        return done

    fast._on_steady_sample = counting  # type: ignore[method-assign]
    t, period, samples = 0.0, 0.01, 0
    for k in range(1500):
        if k == 600:
            t += 0.3                      # a pause
        elif k == 900:
            period = 0.02                 # the sender slows down
        elif k in (400, 401):
            t -= 0.008                    # a burst after a stall
        t += period
        arrival = t + rng.uniform(0.0, 0.002)
        values = 40.0 * np.sin(2 * math.pi * 0.5 * arrival + np.arange(4)) + np.array([0.0, 170.0, 0.0, 0.0])
        if 1000 <= k < 1100:
            values[2] = 5.0               # stands still, then moves again
        joints: np.ndarray | None = None
        velocities = None
        if k % 97 == 0:
            joints = np.array([True, False, True, True])
        if k % 211 == 0:
            velocities = np.array([1.0, np.nan, np.nan, 2.0])
        for shaper in (fast, general):
            sel = slice(None) if joints is None else joints
            shaper.on_sample(joints, values[sel], arrival, None if velocities is None else velocities[sel])
        samples += 1
        for tick in (0.003, 0.007):
            a, b = fast.at(arrival + tick), general.at(arrival + tick)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), k
        for x, y in zip(_state(fast), _state(general)):
            assert np.array_equal(x, y, equal_nan=True), k
    assert taken > 0.8 * samples
