"""Physical model of one servo: position, velocity, load, voltage and temperature over time.

Shared by the byte-level emulator and MockBus so both behave the same. Time is passed in
(``step(dt)``), never read from a clock, so tests run in simulated time and the emulator
decides itself how wall time maps onto it.

Everything is kept in physical units inside (ticks, ticks/s, volts, degrees Celsius, load as
a signed fraction of stall torque); the speed/acceleration settings are given in the model's
register units because that is what both callers have at hand.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from servoflow.drivers.control_table import Model, get_family

# Integration step: small enough that a 1 Mbps bus polled at 1 kHz sees smooth motion,
# large enough that idle catch-up after seconds of silence stays cheap.
SUBSTEP_S = 0.002
# "Unlimited" acceleration still has a motor behind it: no-load speed is reached in this time.
MOTOR_RISE_S = 0.02
# Thermal model: first-order towards ambient + rise; rise at full load and time constant.
FULL_LOAD_RISE_C = 45.0
HOLDING_RISE_C = 3.0
THERMAL_TAU_S = 240.0
# Position error (degrees) at which a blocked servo reaches full (stall) load.
STALL_ERROR_DEG = 5.0

@dataclass(frozen=True)
class MotionUnits:
    """Register units of one model, for converting settings and present values."""

    ticks_per_deg: float
    velocity_dps: float       # deg/s per unit of the speed / profile velocity register
    acceleration_dps2: float  # deg/s^2 per unit of the acceleration register


def motion_units(model: Model) -> MotionUnits:
    """The model's units: velocity from its table, acceleration from its family's."""
    accel = get_family(model.family).acceleration_unit_dps2
    return MotionUnits(model.resolution / model.range_deg, float(model.velocity_unit_dps), float(accel))


def _register_default(model: Model, name: str, fallback: float) -> float:
    reg = model.registers.get(name)
    return float(reg.default) if reg is not None and reg.default else fallback


class ServoMotion:
    """Trapezoidal position tracking with plausible sensor readings.

    With torque on, ``position`` moves towards ``goal`` at most at the model's no-load speed,
    further limited by ``profile_velocity`` and ``profile_acceleration`` (register units,
    0 = unlimited) and braking so it arrives without overshoot. With torque off it stays
    where it is unless moved by hand. ``blocked`` simulates an obstacle: the servo cannot
    move and its load climbs with the position error, as a stalled motor's would.
    """

    def __init__(
        self,
        model: Model,
        position: int | None = None,
        *,
        rng_seed: int = 0,
        ambient_c: float = 25.0,
        supply_voltage: float | None = None,
    ) -> None:
        self.model = model
        self.units = motion_units(model)
        self._rng = random.Random(rng_seed)
        self.min_position = 0.0
        self.max_position = float(model.resolution - 1)
        start = model.centre if position is None else position
        self.position: float = self._clamp(float(start))
        self._goal: int = round(self.position)
        self.velocity: float = 0.0       # ticks/s
        self.acceleration: float = 0.0   # ticks/s^2, of the last integration step
        self.torque: bool = False
        self.profile_velocity: int = 0
        self.profile_acceleration: int = 0
        self.blocked: bool = False
        self.ambient_c = ambient_c
        # Nominal supply: the model's factory "present voltage" reading (0.1 V) if it has one.
        self.supply_voltage = (
            supply_voltage
            if supply_voltage is not None
            else _register_default(model, "present_input_voltage", 120.0) / 10.0
        )
        self.load: float = 0.0           # signed fraction of stall torque, -1..1
        self.voltage: float = self.supply_voltage
        self.temperature: float = ambient_c
        self._push: float = 0.0          # load from a hand push against held torque

    # --- settings ---------------------------------------------------------------------
    @property
    def goal(self) -> int:
        return self._goal

    @goal.setter
    def goal(self, ticks: int) -> None:
        self._goal = round(self._clamp(float(ticks)))

    def set_limits(self, min_position: float, max_position: float) -> None:
        """Position range the servo stays in (its angle limit registers)."""
        lo, hi = sorted((float(min_position), float(max_position)))
        self.min_position = max(0.0, lo)
        self.max_position = min(float(self.model.resolution - 1), hi)
        self.position = self._clamp(self.position)
        self._goal = round(self._clamp(float(self._goal)))

    def moved_by_hand(self, position: float) -> bool:
        """Turn the horn by hand. Torque off: the servo follows (within range) and True is
        returned. Torque on: the servo holds its position; the push only shows as load."""
        if self.torque:
            self._push = math.copysign(1.0, position - self.position) if position != self.position else 0.0
            return False
        self.position = self._clamp(float(position))
        self.velocity = 0.0
        return True

    # --- derived readings -------------------------------------------------------------
    @property
    def max_velocity(self) -> float:
        """Speed limit now in ticks/s: model no-load speed, capped by profile velocity."""
        top = self.model.max_speed_dps * self.units.ticks_per_deg
        if self.profile_velocity > 0:
            top = min(top, self.profile_velocity * self.units.velocity_dps * self.units.ticks_per_deg)
        return top

    @property
    def max_acceleration(self) -> float:
        motor = self.model.max_speed_dps * self.units.ticks_per_deg / MOTOR_RISE_S
        if self.profile_acceleration > 0:
            return min(motor, self.profile_acceleration * self.units.acceleration_dps2 * self.units.ticks_per_deg)
        return motor

    @property
    def moving(self) -> bool:
        return abs(self.velocity) > 0.0 or (self.torque and not self.blocked and abs(self._goal - self.position) >= 0.5)

    @property
    def present_position(self) -> int:
        return round(self.position)

    def velocity_in_units(self) -> float:
        """Present velocity in the model's speed register unit (signed)."""
        return self.velocity / self.units.ticks_per_deg / self.units.velocity_dps

    # --- time -------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        if dt <= 0.0:
            return
        remaining = dt
        while remaining > 1e-12:
            if self._settled():
                self.velocity = 0.0
                self.acceleration = 0.0
                break
            h = min(SUBSTEP_S, remaining)
            self._integrate(h)
            remaining -= h
        self._update_sensors(dt)

    def _settled(self) -> bool:
        if not self.torque or self.blocked:
            return True
        return self.velocity == 0.0 and self.position == float(self._goal)

    def _integrate(self, h: float) -> None:
        distance = self._goal - self.position
        vmax = self.max_velocity
        amax = self.max_acceleration
        # Fastest end-of-step speed that still lets the servo stop at the goal braking at
        # amax: the state after this step must lie on v^2 = 2 a d. (Aiming at sqrt(2 a d)
        # of the distance *before* the step brakes too late on a discrete grid.)
        along = self.velocity if distance > 0 else -self.velocity  # speed towards the goal
        rest = abs(distance) - 0.5 * along * h
        brake = 0.5 * (math.sqrt(amax * amax * h * h + 8.0 * amax * rest) - amax * h) if rest > 0 else 0.0
        wanted = math.copysign(min(vmax, brake), distance)
        dv = max(-amax * h, min(amax * h, wanted - self.velocity))
        v_new = self.velocity + dv
        new_pos = self.position + 0.5 * (self.velocity + v_new) * h
        self.acceleration = dv / h
        if (self._goal - new_pos) * distance <= 0.0:
            # Arrived (or would pass it within this step): the position loop settles on it.
            new_pos = float(self._goal)
            v_new = 0.0
        self.velocity = v_new
        self.position = self._clamp(new_pos)

    def _update_sensors(self, dt: float) -> None:
        rng = self._rng
        if not self.torque:
            load = 0.0
        elif self.blocked:
            error_deg = (self._goal - self.position) / self.units.ticks_per_deg
            load = max(-1.0, min(1.0, error_deg / STALL_ERROR_DEG))
        else:
            top_v = self.model.max_speed_dps * self.units.ticks_per_deg
            top_a = top_v / MOTOR_RISE_S
            friction = math.copysign(0.04, self.velocity) if self.velocity else 0.0
            load = friction + 0.15 * self.velocity / top_v + 0.5 * self.acceleration / top_a
            load += 0.3 * self._push
        self._push = 0.0
        if self.torque:
            load += rng.gauss(0.0, 0.004)
        self.load = max(-1.0, min(1.0, load))
        # Supply sags a little under load; the ADC reading is noisy.
        self.voltage = self.supply_voltage - 0.4 * abs(self.load) + rng.gauss(0.0, 0.02)
        rise = FULL_LOAD_RISE_C * self.load * self.load + (HOLDING_RISE_C if self.torque else 0.0)
        target = self.ambient_c + rise
        self.temperature += (target - self.temperature) * (1.0 - math.exp(-dt / THERMAL_TAU_S))

    def _clamp(self, ticks: float) -> float:
        return max(self.min_position, min(self.max_position, ticks))
