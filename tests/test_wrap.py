"""The one helper for joints that wrap (daemon/wrap.py): shortest way round, into a turn,
and the one encoding of "does not wrap" (a period of 0.0)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.daemon.motion.wrap import NO_WRAP, PeriodError, Periods, periods

PERIODS = st.sampled_from([360.0, 2.0 * math.pi, 1.0, 4096.0, 0.3])
VALUES = st.floats(-1e4, 1e4, allow_nan=False)


@st.composite
def joints(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """Periods of a few joints (some not wrapping) and one value per joint."""
    n = draw(st.integers(1, 6))
    p = [draw(st.one_of(st.just(NO_WRAP), PERIODS)) for _ in range(n)]
    return np.array(p), np.array([draw(VALUES) for _ in range(n)])


def turns_between(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (a - b) / p


@settings(max_examples=300, deadline=None)
@given(joints())
def test_shortest_is_the_same_angle_within_half_a_turn(case: tuple[np.ndarray, np.ndarray]) -> None:
    p, delta = case
    w = Periods(p)
    got = w.shortest(delta.copy())
    wraps = p > 0
    # joints that do not wrap: untouched, bit for bit
    assert np.array_equal(got[~wraps], delta[~wraps])
    # the others: within half a turn (up to the rounding of the whole turns taken off) ...
    slack = 1e-9 * np.maximum(1.0, np.abs(delta))
    assert (np.abs(got[wraps]) <= p[wraps] / 2 + slack[wraps]).all()
    # ... and the same angle: a whole number of turns away
    k = turns_between(delta[wraps], got[wraps], p[wraps])
    assert np.allclose(k, np.round(k), rtol=0.0, atol=1e-9)
    # the allocating form for a selection of joints agrees
    idx = np.flatnonzero(wraps)
    assert np.array_equal(w.shortest_of(delta[idx], idx), got[idx])


@settings(max_examples=300, deadline=None)
@given(joints())
def test_a_difference_already_within_half_a_turn_comes_back_bit_for_bit(case: tuple[np.ndarray, np.ndarray]) -> None:
    p, raw = case
    wraps = p > 0
    # fold the drawn values strictly inside (-p/2, p/2) for the wrapping joints
    inside = np.where(wraps, np.tanh(raw / 1e3) * 0.499 * np.where(wraps, p, 1.0), raw)
    assert np.array_equal(Periods(p).shortest(inside.copy()), inside)


@settings(max_examples=300, deadline=None)
@given(joints(), st.floats(-500.0, 500.0))
def test_into_turn_keeps_the_angle_and_lands_in_the_turn(case: tuple[np.ndarray, np.ndarray], start: float) -> None:
    p, x = case
    starts = np.full(p.shape, start)
    got = Periods(p).into_turn(x.copy(), starts)
    wraps = p > 0
    assert np.array_equal(got[~wraps], x[~wraps])
    slack = 1e-9 * np.maximum(1.0, np.abs(x - start))
    assert (got[wraps] >= starts[wraps] - slack[wraps]).all()
    assert (got[wraps] < starts[wraps] + p[wraps] + slack[wraps]).all()
    k = turns_between(x[wraps], got[wraps], p[wraps])
    assert np.allclose(k, np.round(k), rtol=0.0, atol=1e-9)


def test_into_turn_leaves_an_angle_inside_its_turn_alone() -> None:
    w = Periods(np.array([360.0, 360.0, 0.0]))
    x = np.array([-179.9, 179.99999, 1e6])
    assert np.array_equal(w.into_turn(x.copy(), np.full(3, -180.0)), x)
    assert w.into_turn(np.array([181.0, -181.0, 5.0]), np.full(3, -180.0)).tolist() == [-179.0, 179.0, 5.0]


def test_shortest_goes_across_the_seam() -> None:
    w = Periods(np.array([360.0, 0.0]))
    assert w.shortest(np.array([350.0, 350.0])).tolist() == [-10.0, 350.0]
    assert w.shortest(np.array([-190.0, -190.0])).tolist() == [170.0, -190.0]
    assert w.shortest(np.array([180.0, 0.0]))[0] == -180.0        # half a turn: [-p/2, p/2)


def test_one_encoding_from_every_spelling_of_no_wrap() -> None:
    assert periods(None, 3).tolist() == [0.0, 0.0, 0.0]
    assert periods(360.0, 2).tolist() == [360.0, 360.0]
    assert periods([360.0, None, math.nan], 3).tolist() == [360.0, NO_WRAP, NO_WRAP]
    assert periods(np.array([math.nan, 2.0]), 2).tolist() == [NO_WRAP, 2.0]
    w = Periods.of([None, 360.0], 2)
    assert w.wraps.tolist() == [False, True] and w.any and w.inverse.tolist() == [0.0, 1.0 / 360.0]
    assert not Periods.of(None, 4).any


@pytest.mark.parametrize("bad", [-1.0, 0.0, math.inf, -math.inf])
def test_a_bad_period_names_its_joint(bad: float) -> None:
    with pytest.raises(PeriodError, match=r"joint 1: period must be finite and > 0") as err:
        periods([360.0, bad, None], 3)
    assert err.value.joint == 1 and (err.value.value == bad)
    with pytest.raises(ValueError):
        Periods(np.array([360.0, -1.0]))
