"""JointUnits: angle 0 = centre tick, offset, inversion, deg/rad, model resolution, clamping;
and the Feetech sign-magnitude encoding as it reaches the servo."""
from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from servoflow.drivers.sim.mock import MockBus
from servoflow.drivers.control_table import get_model
from servoflow.drivers.units import JointUnits

XL430 = get_model("XL430-W250")
AX12 = get_model("AX-12A")
STS = get_model("STS3215")


def test_angle_zero_is_the_centre_tick() -> None:
    assert JointUnits(XL430).to_ticks(0.0) == 2048
    assert JointUnits(AX12).to_ticks(0.0) == 512
    assert JointUnits(XL430).from_ticks(2048) == 0.0


def test_resolution_and_range_come_from_the_model() -> None:
    assert JointUnits(XL430).to_ticks(90.0) == 2048 + 1024
    assert JointUnits(AX12).to_ticks(150.0) == 1023  # 512 + 150 * 1024/300 = 1024 -> clamped
    assert JointUnits(AX12).to_ticks(30.0) == 512 + round(30 * 1024 / 300)
    assert JointUnits(XL430, units="rad").to_ticks(math.pi / 2) == 3072
    assert JointUnits(XL430).resolution == pytest.approx(360 / 4096)


def test_offset_and_inversion() -> None:
    u = JointUnits(XL430, offset=10.0)
    assert u.to_ticks(0.0) == 2048 + round(10 * 4096 / 360)
    inv = JointUnits(XL430, offset=10.0, invert=True)
    assert inv.to_ticks(0.0) == u.to_ticks(0.0)  # the offset is measured on the servo side
    assert inv.to_ticks(20.0) == 2048 + round(-10 * 4096 / 360)
    assert inv.from_ticks(inv.to_ticks(20.0)) == pytest.approx(20.0, abs=0.09)


def test_clamps_into_the_servo_range_and_rejects_non_finite() -> None:
    u = JointUnits(XL430)
    assert u.to_ticks(1e9) == 4095 and u.to_ticks(-1e9) == 0
    assert u.reach() == pytest.approx((-180.0, 4095 * 360 / 4096 - 180.0))
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="finite"):
            u.to_ticks(bad)
    with pytest.raises(ValueError, match="units"):
        JointUnits(XL430, units="grad")


@given(st.floats(-170, 170), st.floats(-5, 5), st.booleans(), st.sampled_from(["deg", "rad"]),
       st.sampled_from([XL430, AX12, STS]))
def test_round_trip_within_half_a_tick(angle: float, offset: float, invert: bool, units: str, model: object) -> None:
    scale = 1.0 if units == "deg" else math.pi / 180
    u = JointUnits(model, offset * scale, invert, units)  # type: ignore[arg-type]
    a = angle * scale
    ticks = u.to_ticks(a)
    if 0 < ticks < u.max_tick:
        assert abs(u.from_ticks(ticks) - a) <= u.resolution / 2 + 1e-9


def test_feetech_sign_magnitude_on_the_wire() -> None:
    """STS Goal Speed -100: bit 15 set, magnitude 100 (not two's complement)."""
    assert STS.encode("goal_speed", -100) == bytes([100, 0x80])
    assert STS.decode("goal_speed", bytes([100, 0x80])) == -100
    assert STS.encode("homing_offset", -5) == bytes([5, 0x08])  # sign bit 11
    bus = MockBus({1: "STS3215"}, "feetech-sts", clock=lambda: 0.0)
    bus.write_register(1, "goal_speed", -100)
    assert bytes(bus.servo(1).memory[46:48]) == bytes([100, 0x80])
    assert bus.read_register(1, "goal_speed") == -100
