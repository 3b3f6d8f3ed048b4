"""Physical model of one servo: position, velocity, load, voltage and temperature over time.

Shared by the byte-level emulator and MockBus so both behave the same. Time is passed in
(``step(dt)``), never read from a clock, so tests run in simulated time and the emulator
decides itself how wall time maps onto it.

Everything is kept in physical units inside (ticks, ticks/s, volts, degrees Celsius, load as
a signed fraction of stall torque); the speed/acceleration settings are given in the model's
register units because that is what both callers have at hand.

``position`` is the horn: where the output shaft physically is, in encoder ticks. It is the
one piece of state a hand, an obstacle or a test moves; what a servo *reports* (homing offset,
wrap-around) is the firmware's business, not the physics'. The control law is chosen by
``control`` ("position", "velocity", "pwm"); ``multi_turn`` lets the horn leave the one-turn
range. ``obstacle`` is a hard stop in the horn's way (:meth:`ServoMotion.set_obstacle`):
pressed against it, the load is what a proportional position controller puts out for the
error it is asked to hold. ``torque_cap`` bounds the load (a current or torque limit), and
:meth:`_update_sensors` computes load, voltage and temperature after each step.

Heat: the winding temperature is a first-order lag towards ambient plus a rise that grows
with the load squared (copper losses go with current squared), with the time constant and
full-load rise the model's table gives (``thermal`` there; estimates, see
docs/guides/protecting-servos.md). The model's firmware limits (overheating, overload)
are the emulated servo's business, not the physics'.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from servoflow.drivers.control_table import Model, get_family
from servoflow.drivers.modes import MULTI_TURN_TURNS

# Integration step: small enough that a 1 Mbps bus polled at 1 kHz sees smooth motion,
# large enough that idle catch-up after seconds of silence stays cheap.
SUBSTEP_S = 0.002
# "Unlimited" acceleration still has a motor behind it: no-load speed is reached in this time.
MOTOR_RISE_S = 0.02
# Rise with torque on and no load (electronics, holding current), on top of the model's
# load-driven rise.
HOLDING_RISE_C = 3.0
# Position error (degrees) at which a blocked servo reaches full (stall) load: the
# proportional gain of the servo's position loop, as load per degree.
STALL_ERROR_DEG = 5.0

CONTROLS = ("position", "velocity", "pwm")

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
    """Trapezoidal position tracking, velocity and PWM drive, with plausible sensor readings.

    ``control == "position"``: with torque on, ``position`` moves towards ``goal`` at most at
    the model's no-load speed, further limited by ``profile_velocity`` and
    ``profile_acceleration`` (register units, 0 = unlimited) and braking so it arrives without
    overshoot. ``"velocity"``: the horn runs at ``goal_velocity`` (register units, signed),
    reached at ``profile_acceleration``. ``"pwm"``: the horn runs at ``goal_pwm`` (fraction of
    full duty, signed) times the no-load speed. With torque off it stays where it is unless
    moved by hand. ``blocked`` holds the horn where it is (an object all round it);
    ``obstacle`` stops it at one position from one side. Either way the load climbs with the
    position error, as a stalled motor's would, up to ``torque_cap``.

    ``set_limits`` bounds goals only: limits never move the horn.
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
        self._top_tick = float(model.resolution - 1)    # the highest tick of one turn
        self._top_velocity = model.max_speed_dps * self.units.ticks_per_deg   # ticks/s, no load
        self._top_acceleration = self._top_velocity / MOTOR_RISE_S   # the motor's own, for the load
        self._rng = random.Random(rng_seed)
        self.min_position = 0.0
        self.max_position = float(model.resolution - 1)
        self.control: str = "position"
        self.multi_turn: bool = False
        start = model.centre if position is None else position
        #: the horn, in encoder ticks (see the module docstring)
        self.position: float = self._bound_horn(float(start))
        self._goal: int = round(self.position)
        self.goal_velocity: float = 0.0  # velocity control, speed register units (signed)
        self.goal_pwm: float = 0.0       # PWM control, fraction of full duty (signed)
        self.torque_cap: float = 1.0     # largest load the drive may put out (current limit)
        self.velocity: float = 0.0       # ticks/s
        self.acceleration: float = 0.0   # ticks/s^2, of the last integration step
        self.torque: bool = False
        self.profile_velocity: int = 0
        self.profile_acceleration: int = 0
        # (profile velocity, profile acceleration, what _step_limits works out of them)
        self._limits: tuple[float | None, float | None, tuple[float, float, float, float, float]] = \
            (None, None, (0.0, 0.0, 0.0, 0.0, 0.0))
        self.blocked: bool = False
        #: a hard stop (horn ticks) and the side of it the horn is on (+1 above, -1 below)
        self.obstacle: float | None = None
        self._obstacle_side = 0.0
        self.ambient_c = ambient_c
        self.thermal_tau_s = model.thermal_tau_s
        self.full_load_rise_c = model.thermal_rise_c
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
        # Into the goal range, then the horn's range (every goal write of every servo
        # comes here): min and max written as conditionals, the same results.
        ticks = float(ticks)
        high, low = self.max_position, self.min_position
        ticks = ticks if ticks < high else high
        ticks = ticks if ticks > low else low
        if self.multi_turn:
            self._goal = round(self._bound_horn(ticks))
        else:
            top = self._top_tick
            self._goal = round(0.0 if ticks <= 0.0 else ticks if ticks <= top else top)

    def set_limits(self, min_position: float, max_position: float) -> None:
        """Range goals are clamped into (horn ticks). The horn itself is left where it is."""
        lo, hi = sorted((float(min_position), float(max_position)))
        self.min_position, self.max_position = lo, hi

    def set_control(self, control: str, *, multi_turn: bool) -> None:
        """Switch the control law; the horn holds where it is. Leaving multi-turn folds the
        horn reading into one turn, as the firmware re-reads its absolute encoder."""
        if control not in CONTROLS:
            raise ValueError(f"unknown control {control!r} (expected one of {', '.join(CONTROLS)})")
        self.control = control
        if self.multi_turn and not multi_turn:
            self.position %= self.model.resolution
        self.multi_turn = multi_turn
        self.position = self._bound_horn(self.position)
        self.hold()

    def set_obstacle(self, ticks: float | None) -> None:
        """A hard stop at horn position ``ticks`` (None: remove it). It stops the horn from
        the side the horn is on now (at the stop itself: from below)."""
        if ticks is None:
            self.obstacle = None
            return
        self.obstacle = float(ticks)
        self._obstacle_side = 1.0 if self.position > self.obstacle else -1.0

    @property
    def pressing(self) -> bool:
        """The horn is at the obstacle and driven into it."""
        if self.obstacle is None or self.position != self.obstacle or not self.torque:
            return False
        return self._drive_into() * self._obstacle_side < 0.0

    def _drive_into(self) -> float:
        """Signed drive of the control law now: position error (ticks) or drive velocity."""
        if self.control == "position":
            return self._goal - self.position
        return self._drive_velocity()

    def _stopped_by_obstacle(self, ticks: float) -> float:
        """Where the horn ends up heading for ``ticks``: not past the obstacle."""
        stop = self.obstacle
        if stop is None or (ticks - stop) * self._obstacle_side >= 0.0:
            return ticks
        return stop

    def hold(self) -> None:
        """Stop where the horn is: position goal there, velocity and PWM goals zero."""
        self._goal = round(self.position)
        self.goal_velocity = 0.0
        self.goal_pwm = 0.0

    def moved_by_hand(self, position: float) -> bool:
        """Turn the horn by hand. Torque off: the servo follows (within range) and True is
        returned. Torque on: the servo holds its position; the push only shows as load."""
        if self.torque:
            self._push = math.copysign(1.0, position - self.position) if position != self.position else 0.0
            return False
        self.position = self._stopped_by_obstacle(self._bound_horn(float(position)))
        self.velocity = 0.0
        return True

    # --- derived readings -------------------------------------------------------------
    @property
    def max_velocity(self) -> float:
        """Speed limit now in ticks/s: model no-load speed, capped by profile velocity."""
        top = self._top_velocity
        if self.profile_velocity > 0:
            top = min(top, self.profile_velocity * self.units.velocity_dps * self.units.ticks_per_deg)
        return top

    @property
    def max_acceleration(self) -> float:
        motor = self._top_velocity / MOTOR_RISE_S
        if self.profile_acceleration > 0:
            return min(motor, self.profile_acceleration * self.units.acceleration_dps2 * self.units.ticks_per_deg)
        return motor

    @property
    def no_load_velocity(self) -> float:
        """Top speed of the motor in ticks/s."""
        return self._top_velocity

    @property
    def moving(self) -> bool:
        if abs(self.velocity) > 0.0:
            return True
        if not self.torque or self.blocked or self.pressing:
            return False
        if self.control == "position":
            return abs(self._goal - self.position) >= 0.5
        return self._drive_velocity() != 0.0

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
        if self.control == "position":
            if self.torque and not self.blocked and self.obstacle is None:
                self._track_goal(dt)
            else:
                self._step_position(dt)
        else:
            remaining = dt
            while remaining > 1e-12:
                if self._settled():
                    self.velocity = 0.0
                    self.acceleration = 0.0
                    break
                h = SUBSTEP_S if SUBSTEP_S < remaining else remaining
                self._integrate_velocity(h)
                remaining -= h
        self._update_sensors(dt)

    def _step_position(self, dt: float) -> None:
        """The substeps of :meth:`step` under position control: the same arithmetic as
        :meth:`_settled` and :meth:`_integrate_position`, inlined. A free horn with torque
        on takes :meth:`_track_goal` instead."""
        # The speed and acceleration limits hold for the whole step (registers change
        # between steps): worked out once, not per substep.
        vmax, amax = self.max_velocity, self.max_acceleration
        remaining = dt
        while remaining > 1e-12:
            if not self.torque or self.blocked or (self.obstacle is not None and self.velocity == 0.0
                                                   and self.pressing):
                settled = True
            else:
                settled = self.velocity == 0.0 and self.position == float(self._goal)
            if settled:
                self.velocity = 0.0
                self.acceleration = 0.0
                return
            h = SUBSTEP_S if SUBSTEP_S < remaining else remaining
            self._integrate_position(h, vmax, amax)
            remaining -= h

    def _track_goal(self, dt: float) -> None:
        """:meth:`_step_position` for a free horn with torque on (no obstacle, not blocked),
        the emulator's every step: :meth:`_integrate_position`'s arithmetic, operation for
        operation, on locals, so the results are the same to the bit. The products of the
        acceleration limit and a full substep are kept with the limits (:meth:`_step_limits`)."""
        # Float arithmetic throughout (float - float is the interpreter's fast path).
        at_goal = float(self._goal)
        position, velocity, acceleration = self.position, self.velocity, self.acceleration
        multi_turn, top = self.multi_turn, self._top_tick
        sqrt, copysign = math.sqrt, math.copysign
        vmax = amax = amax8 = full_reach = full_reach2 = 0.0
        limits = False
        remaining = dt
        while remaining > 1e-12:
            if velocity == 0.0 and position == at_goal:
                velocity = acceleration = 0.0
                break
            if not limits:  # only for a horn that moves
                vmax, amax, amax8, full_reach, full_reach2 = self._step_limits()
                limits = True
            if SUBSTEP_S < remaining:
                h, reach, reach2 = SUBSTEP_S, full_reach, full_reach2
            else:
                h = remaining
                reach, reach2 = amax * h, amax * amax * h * h
            distance = at_goal - position     # as goal - position: the int goal is exact as a float
            along = velocity if distance > 0.0 else -velocity
            rest = abs(distance) - 0.5 * along * h
            brake = 0.5 * (sqrt(reach2 + amax8 * rest) - reach) if rest > 0.0 else 0.0
            wanted = copysign(brake if brake < vmax else vmax, distance)
            dv = wanted - velocity
            dv = dv if dv < reach else reach
            dv = dv if dv > -reach else -reach
            v_new = velocity + dv
            new_pos = position + 0.5 * (velocity + v_new) * h
            acceleration = dv / h
            if (at_goal - new_pos) * distance <= 0.0:
                new_pos = at_goal
                v_new = 0.0
            velocity = v_new
            if multi_turn:
                position = self._bound_horn(new_pos)
            else:
                position = 0.0 if new_pos <= 0.0 else new_pos if new_pos <= top else top
            remaining -= h
        self.position, self.velocity, self.acceleration = position, velocity, acceleration

    def _step_limits(self) -> tuple[float, float, float, float, float]:
        """(max_velocity, max_acceleration, 8 amax, amax h, amax^2 h^2 for a full substep h),
        kept until the profile registers change: most steps of a servo see the same."""
        pv, pa = self.profile_velocity, self.profile_acceleration
        cached = self._limits
        if cached[0] != pv or cached[1] != pa:
            vmax, amax = self.max_velocity, self.max_acceleration
            cached = self._limits = (pv, pa, (vmax, amax, 8.0 * amax, amax * SUBSTEP_S,
                                              amax * amax * SUBSTEP_S * SUBSTEP_S))
        return cached[2]

    def _settled(self) -> bool:
        if not self.torque or self.blocked or (self.pressing and self.velocity == 0.0):
            return True
        if self.control != "position":
            return self.velocity == 0.0 and self._drive_velocity() == 0.0
        return self.velocity == 0.0 and self.position == float(self._goal)

    def _drive_velocity(self) -> float:
        """Velocity (ticks/s) the velocity or PWM drive aims at, within the motor's speed."""
        top = self.no_load_velocity
        if self.control == "velocity":
            wanted = self.goal_velocity * self.units.velocity_dps * self.units.ticks_per_deg
        else:
            wanted = self.goal_pwm * top
        return max(-top, min(top, wanted))

    def _integrate_velocity(self, h: float) -> None:
        # PWM is open loop: the motor's own rise time, not the profile, shapes the ramp.
        amax = self.max_acceleration if self.control == "velocity" else self.no_load_velocity / MOTOR_RISE_S
        dv = max(-amax * h, min(amax * h, self._drive_velocity() - self.velocity))
        v_new = self.velocity + dv
        new_pos = self.position + 0.5 * (self.velocity + v_new) * h
        self.acceleration = dv / h
        bounded = self._stopped_by_obstacle(self._bound_horn(new_pos))
        if bounded != new_pos:  # at the end of the encoder's range or an obstacle: stopped there
            v_new = 0.0
        self.velocity = v_new
        self.position = bounded

    def _integrate_position(self, h: float, vmax: float, amax: float) -> None:
        # min/max written as conditionals (the same results, -0.0 included): this runs
        # for every servo and substep.
        goal = self._goal
        position, velocity = self.position, self.velocity
        distance = goal - position
        # Fastest end-of-step speed that still lets the servo stop at the goal braking at
        # amax: the state after this step must lie on v^2 = 2 a d. (Aiming at sqrt(2 a d)
        # of the distance *before* the step brakes too late on a discrete grid.)
        along = velocity if distance > 0 else -velocity  # speed towards the goal
        rest = abs(distance) - 0.5 * along * h
        brake = 0.5 * (math.sqrt(amax * amax * h * h + 8.0 * amax * rest) - amax * h) if rest > 0 else 0.0
        wanted = math.copysign(brake if brake < vmax else vmax, distance)
        reach = amax * h
        dv = wanted - velocity
        dv = dv if dv < reach else reach
        dv = dv if dv > -reach else -reach
        v_new = velocity + dv
        new_pos = position + 0.5 * (velocity + v_new) * h
        self.acceleration = dv / h
        if (goal - new_pos) * distance <= 0.0:
            # Arrived (or would pass it within this step): the position loop settles on it.
            new_pos = float(goal)
            v_new = 0.0
        if self.obstacle is not None:
            stopped = self._stopped_by_obstacle(new_pos)
            if stopped != new_pos:  # hit the obstacle: the horn stops dead there
                new_pos, v_new = stopped, 0.0
                self.acceleration = 0.0
        self.velocity = v_new
        self.position = self._bound_horn(new_pos)

    def _update_sensors(self, dt: float) -> None:
        # Runs after every step of every servo: the clamps are conditionals (the same
        # results as min/max) and the motor's top speed and acceleration are taken from
        # __init__.
        rng = self._rng
        torque = self.torque
        if not torque:
            load = 0.0
        elif self.blocked or (self.obstacle is not None and self.pressing):
            load = self._stall_load()
        else:
            top_v = self._top_velocity
            top_a = self._top_acceleration
            velocity = self.velocity
            friction = math.copysign(0.04, velocity) if velocity else 0.0
            load = friction + 0.15 * velocity / top_v + 0.5 * self.acceleration / top_a
            load += 0.3 * self._push
        self._push = 0.0
        if torque:
            load += rng.gauss(0.0, 0.004)
        cap = self.torque_cap
        cap = cap if cap < 1.0 else 1.0
        cap = cap if cap > 0.0 else 0.0
        load = load if load < cap else cap
        load = load if load > -cap else -cap
        self.load = load
        # Supply sags a little under load; the ADC reading is noisy.
        self.voltage = self.supply_voltage - 0.4 * abs(load) + rng.gauss(0.0, 0.02)
        rise = self.full_load_rise_c * load * load + (HOLDING_RISE_C if torque else 0.0)
        target = self.ambient_c + rise
        self.temperature += (target - self.temperature) * (1.0 - math.exp(-dt / self.thermal_tau_s))

    def _stall_load(self) -> float:
        """Load of a horn that cannot move: proportional to the position error (position
        control) or the drive (velocity, PWM), saturating at full load."""
        if self.control == "position":
            error_deg = (self._goal - self.position) / self.units.ticks_per_deg
            return max(-1.0, min(1.0, error_deg / STALL_ERROR_DEG))
        return max(-1.0, min(1.0, self._drive_velocity() / self.no_load_velocity))

    def _bound_horn(self, ticks: float) -> float:
        """Where the horn can be: one turn, or +-256 turns in multi-turn modes."""
        if self.multi_turn:
            span = float(MULTI_TURN_TURNS * self.model.resolution)
            return max(-span, min(span, ticks))
        top = self._top_tick
        # max(0.0, min(top, ticks)) without the two calls: the same for -0.0 and NaN too
        return 0.0 if ticks <= 0.0 else ticks if ticks <= top else top
