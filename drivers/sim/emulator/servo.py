"""One emulated servo: its control table memory, the firmware's write rules and its motion.

The control table is a byte array laid out exactly like the real one (from the model's
register table), so reads and writes of any span behave like the firmware's: a sync read of
addresses 126..135 returns load, velocity and position in one go, and every address of the
table answers with its bytes, reserved ones included. Registers that reflect the physical
state (present position, velocity, load, voltage, temperature, moving) are refreshed from
:class:`~servoflow.drivers.sim.motion.ServoMotion` before every read; writes that command it
(torque, operating mode, goals, profile) are pushed into it after every write. Dynamixel
indirect data bytes read and write the address their Indirect Address register names.

The motion model knows only the horn (``motion.position``). What the servo reports is the
horn seen through the homing offset (Feetech: modulo one turn), and goals are turned back
into horn positions the same way, so writing an offset or a limit never moves the horn.

EEPROM keeps two copies: the live bytes the firmware works with and the saved bytes a power
cycle brings back. Dynamixel saves every accepted EEPROM write; Feetech only while Lock is 0
(with Lock = 1 the write still takes effect, until the next power cycle).

Protocol framing lives in :mod:`servoflow.drivers.sim.emulator.firmware`; this module answers
"what would the firmware do with these bytes at this address" with an :class:`Outcome`.
MockBus uses it directly, so both backends share the same register semantics.
"""
from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import NamedTuple

from servoflow.drivers.families import family as family_entry
from servoflow.drivers.sim.motion import ServoMotion
from servoflow.drivers.control_table import Family, Model, Register, from_raw, get_family, pack_raw, to_raw, unpack_raw
from servoflow.drivers.modes import multi_turn_reach

log = logging.getLogger(__name__)


class Outcome(enum.Enum):
    """Result of an instruction as the firmware sees it; each protocol maps it to its ERR."""

    OK = "ok"
    RESULT_FAIL = "result_fail"
    INSTRUCTION = "instruction"
    RANGE = "data_range"     # value not allowed for the register
    LENGTH = "data_length"   # span cuts a multi-byte register / no data
    LIMIT = "data_limit"     # goal outside the position limits
    ACCESS = "access"        # read-only, undefined address, EEPROM while torque on


# Feetech STS Present Current at full load, in its 6.5 mA unit (about 2.6 A stall). Dynamixel
# models with current sensing read their Current Limit default at full load instead.
_FEETECH_STALL_CURRENT = 400


@dataclass(frozen=True)
class ServoRules:
    """How one family's firmware treats host writes, beyond what the control table says.
    Each firmware class (:mod:`.firmware`) carries its family's."""

    #: refuse a write touching a read-only, locked or partly covered register with an error
    #: (Protocol 2.0); otherwise skip those bytes silently (P1, Feetech)
    strict_writes: bool = False
    #: Lock = 1 freezes every register but this address span (inclusive) until power-off
    #: (Protocol 1.0); None: the Lock guards the EEPROM only
    lock_spares: tuple[int, int] | None = None
    #: a goal outside the position limits is refused (Data Limit / Angle Limit error)
    goal_limited: bool = False
    #: both position limits 0 mean wheel mode: no goal check (Protocol 1.0)
    zero_limits_wheel: bool = False
    #: writing a goal switches torque on (Protocol 1.0)
    torque_on_goal: bool = False
    #: Status Return Level takes 0 .. this - 1
    status_return_levels: int = 3
    #: Torque Enable value that makes the present position the centre (Feetech STS: 128)
    recentre_value: int | None = None
    #: present = actual + sign * Homing Offset (Dynamixel +1, Feetech -1)
    homing_offset_sign: int = 1
    #: the present position is read modulo one turn (Feetech: an offset wraps the reading)
    offset_wraps: bool = False
    #: a goal outside the position limits is clamped into them silently (Feetech)
    goal_clamped: bool = False
    #: Lock = 1 only stops EEPROM writes from being saved; they still take effect (Feetech)
    lock_defers_saving: bool = False


#: operating mode name (the tables' ``operating_modes``) -> (control law, horn multi-turn).
#: Current control has no torque model here: it drives like PWM with Goal Current as duty;
#: Feetech step mode (3) is not modelled and acts as position mode.
_MODE_PHYSICS: dict[str, tuple[str, bool]] = {
    "position": ("position", False),
    "extended_position": ("position", True),
    "current_based_position": ("position", True),
    "velocity": ("velocity", True),
    "pwm": ("pwm", True),
    "current": ("pwm", True),
    "step": ("position", False),
}
#: the registers that decide which packets a servo hears (EmulatedServo.identity_changes)
_IDENTITY = frozenset({"id", "baud_rate"})
#: the registers EmulatedServo._derive works its per-step and per-goal rules out of
_DERIVED = frozenset({"temperature_limit", "overload_torque", "protection_time", "min_position_limit",
                      "max_position_limit", "homing_offset"})
_WATCHED = _IDENTITY | _DERIVED
#: Goal PWM / Present PWM full duty (X series: 885 = 100 %)
_FULL_PWM = 885


#: a register of a plain span (EmulatedServo._plain_span): name, its bytes' place in the
#: write (start, stop), the register, whether its value needs from_raw (signed, four bytes),
#: its sign-magnitude sign bit's mask (0: none), its range (lo, hi) and the values it takes
#: (None: any in range)
_PlainRegister = tuple[str, int, int, Register, bool, int, int, int, "frozenset[int] | None"]


class ReadResult(NamedTuple):
    """What a read gets (a named tuple: one is made for every servo's share of every read)."""

    outcome: Outcome
    data: bytes = b""


class EmulatedServo:
    """Firmware state of one servo on an emulated bus."""

    def __init__(self, model: Model, servo_id: int, *, rng_seed: int = 0, clock_start: float = 0.0,
                 rules: ServoRules | None = None) -> None:
        self.model = model
        self.family: Family = get_family(model.family)
        self.rules = rules if rules is not None else family_entry(model.family).firmware_class.rules
        self._order = model.byte_order
        self.memory = model.default_memory()
        self._power_on_memory = bytes(self.memory)
        start = model.reg("present_position").default if model.has("present_position") else model.centre
        self.motion = ServoMotion(model, start or model.centre, rng_seed=rng_seed)
        # Goals are checked (or clamped) against the limit registers here, in the servo's
        # coordinates; the physics keeps no limits of its own.
        self.motion.set_limits(-math.inf, math.inf)
        self._indirect = self._indirect_map()
        self._has_offset = model.has("homing_offset")
        # Looked up on every packet (the firmware's protection): the model's table is fixed.
        self._has_temperature_limit = model.has("temperature_limit")
        self._has_baud = model.has("baud_rate")
        self._has_status_return_level = model.has("status_return_level")
        self._has_overload_registers = model.has("overload_torque") and model.has("protection_time")
        self._slot_cache: dict[tuple[int, int], list[tuple[int, int]]] = {}
        self._hardware_error = 0
        self._persistent_error = 0
        self._overloaded_for = 0.0     # seconds the load has stayed above the overload level
        self._current_cap = 1.0        # torque cap from Goal Current (current-based position)
        self._shutdown = False
        self._pending: tuple[int, bytes] | None = None
        self._backup: bytes | None = None
        self._pinned: dict[str, int] = {}
        self._values: dict[str, int] = {}      # decoded register values, kept in step with memory
        #: counts the changes of ID and Baud Rate, for a bus that caches who hears what; a
        #: bus shares one counter among its servos (a list, so all of them add to it)
        self.identity_changes: list[int] = [0]
        self._derived: tuple[int, float, float, tuple[int, int] | None, int] | None = None
        self._touch_cache: dict[tuple[int, int], list[Register]] = {}
        self._plain_cache: dict[tuple[int, int], tuple[_PlainRegister, ...]] = {}
        self._build_readings()
        self._build_rules()
        self._time = clock_start
        self._boot_time = clock_start
        self._put("id", servo_id)
        self._saved = bytearray(self.memory[: self.family.eeprom_end])
        self._power_on()

    # --- identity and bus-facing properties ---------------------------------------
    @property
    def id(self) -> int:
        value = self._values.get("id")    # asked for every reply: _get only if not decoded yet
        return self._get("id") if value is None else value

    @property
    def baudrate(self) -> int | None:
        """Rate the servo listens at, from its Baud Rate register."""
        return self.model.baud_codes.get(self._get("baud_rate")) if self._has_baud else None

    @property
    def return_delay_s(self) -> float:
        return 2e-6 * self._get("return_delay_time") if self.model.has("return_delay_time") else 0.0

    @property
    def status_return_level(self) -> int:
        if not self._has_status_return_level:
            return 2
        value = self._values.get("status_return_level")    # asked for every reply, as the ID
        return self._get("status_return_level") if value is None else value

    @property
    def firmware_version(self) -> int:
        return self._get_or("firmware_version", 0)

    @property
    def hardware_error(self) -> int:
        return self._hardware_error

    @property
    def registered(self) -> bool:
        """A Reg Write is waiting for Action."""
        return self._pending is not None

    @property
    def registers(self) -> RegisterView:
        """Registers by canonical name: read refreshed values, set values directly (tests)."""
        return RegisterView(self)

    @property
    def horn(self) -> float:
        """Where the horn physically is (encoder ticks, no offset): ``motion.position``."""
        return self.motion.position

    @property
    def saved_eeprom(self) -> bytes:
        """The EEPROM bytes a power cycle restores."""
        return bytes(self._saved)

    # --- time ---------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Run the motion model up to ``now`` (seconds on the bus clock), then the firmware's
        own protection on what it did."""
        dt = now - self._time
        if dt <= 0.0:
            return
        m = self.motion
        m.step(dt)
        self._time = now
        # The firmware's own protection (:meth:`_trip`), checked here, on every step of every
        # servo, against the limits :meth:`_derive` keeps.
        limit, level, after, _clamp, _offset = self._derived or self._derive()
        hot = bool(limit) and m.temperature >= limit
        self._overloaded_for = self._overloaded_for + dt if m.torque and abs(m.load) >= level else 0.0
        overload = self._overloaded_for >= after
        if hot or overload:
            self._trip(hot, overload)

    def _derive(self) -> tuple[int, float, float, tuple[int, int] | None, int]:
        """What every step and every goal go by, out of the registers in ``_DERIVED``, kept
        until one of them is stored (:meth:`_store`) or the memory replaced: the Temperature
        Limit (0: none); overload's load level (fraction of full load) and time (s), from
        Feetech's Overload Torque and Protection Time where the model has them, else from
        the model's table; the angle limits a goal is clamped into (Feetech; None: no
        clamp); the homing offset."""
        limit = self._get("temperature_limit") if self._has_temperature_limit else 0
        if self._has_overload_registers:
            level, after = self._get("overload_torque") / 100.0, self._get("protection_time") * 0.01
        else:
            level, after = self.model.overload_load, self.model.overload_after_s
        clamp = None
        if self._goal_clamped:
            lo, hi = self._get("min_position_limit"), self._get("max_position_limit")
            clamp = None if lo == hi == 0 else (lo, hi)   # both 0: no limits
        self._derived = (limit, level, after, clamp, self._offset())
        return self._derived

    # --- the firmware's own protection -------------------------------------------------
    def _trip(self, hot: bool, overload: bool) -> None:
        """Overheating at the Temperature Limit; overload once the load has stayed at the
        overload level for the overload time (both checked by :meth:`advance`). Each raises
        its hardware error bit as :meth:`set_hardware_error` does (shutdown mask and all);
        the bits stay until a reboot or :meth:`clear_hardware_error`, and the physics sets
        them again if the cause is still there."""
        m = self.motion
        words = [word for word, on in (("overheating", hot), ("overload", overload)) if on]
        by_word = {word: bit for bit, word in self.model.hardware_error_bits.items()}
        bits = 0
        for word in words:
            if word in by_word:
                bits |= 1 << by_word[word]
        if bits & ~self._hardware_error:
            log.info("%s id %d: firmware protection trips: %s (%.1f degC, load %.0f %%)", self.model.name,
                     self.id, ", ".join(words), m.temperature, 100.0 * abs(m.load))
            self._hardware_error |= bits
            if self.model.has("hardware_error_status"):
                self._put("hardware_error_status", self._hardware_error)
            self._check_shutdown()

    def set_obstacle(self, degrees: float | None) -> None:
        """A hard stop where Present Position reads ``degrees`` from the model's centre tick
        (None: take it away). The horn stops there coming from the side it is on now."""
        if degrees is None:
            self.motion.set_obstacle(None)
            return
        ticks_per_deg = self.model.resolution / self.model.range_deg
        present = self.model.centre + float(degrees) * ticks_per_deg
        self.motion.set_obstacle(self._horn_from_present(present))

    # --- faults and handling --------------------------------------------------------
    def set_hardware_error(self, bits: int | Iterable[str], *, persistent: bool = False) -> None:
        """Raise hardware error bits (int, or words such as "overload", "overheating").

        Protocol 2.0: Hardware Error Status (70) gets the bits and every status packet the
        Alert flag; bits in the Shutdown mask (63) turn torque off until a reboot. Protocol
        1.0 and Feetech: the bits appear in every status ERR byte; bits in the shutdown /
        unloading mask turn torque off while the error lasts. A reboot clears the error
        unless ``persistent`` (the cause is still there: the servo trips again).
        """
        value = self._error_bits(bits)
        self._hardware_error = value
        self._persistent_error = value if persistent else 0
        if self.model.has("hardware_error_status"):
            self._put("hardware_error_status", value)
        self._check_shutdown()

    def clear_hardware_error(self) -> None:
        """The cause went away (P1/Feetech recover; Protocol 2.0 still needs a reboot for torque)."""
        self._hardware_error = 0
        self._persistent_error = 0
        self._overloaded_for = 0.0     # seconds the load has stayed above the overload level
        self._current_cap = 1.0        # torque cap from Goal Current (current-based position)
        if self.model.has("hardware_error_status"):
            self._put("hardware_error_status", 0)
        if self.family.eeprom_policy != "torque_off":
            self._shutdown = False

    def pin(self, name: str, value: int) -> None:
        """Hold a register at ``value`` whatever the motion model says (reproducing a
        documented reading, e.g. the e-manual's 11.9 V). ``unpin`` releases it."""
        self._reg(name)
        self._pinned[name] = value
        self._put(name, value)

    def unpin(self, name: str) -> None:
        self._pinned.pop(name, None)

    @property
    def present_ticks(self) -> float:
        """Present Position now, before the register rounds it: the horn seen through the
        homing offset (what a hand moving the servo goes by)."""
        raw = self.motion.position + self.rules.homing_offset_sign * self._offset()
        return raw % self.model.resolution if self.rules.offset_wraps else raw

    def move_by_hand(self, ticks: float) -> bool:
        """Turn the horn by hand until Present Position reads ``ticks``. Only moves with
        torque off (torque on: the push shows as load)."""
        return self.motion.moved_by_hand(self._horn_from_present(ticks))

    def _error_bits(self, bits: int | Iterable[str]) -> int:
        if isinstance(bits, int):
            return bits
        by_word = {word: bit for bit, word in self.model.hardware_error_bits.items()}
        value = 0
        for word in bits:
            if word not in by_word:
                known = ", ".join(sorted(by_word))
                raise ValueError(f"{self.model.name}: unknown hardware error {word!r} (known: {known})")
            value |= 1 << by_word[word]
        return value

    def _shutdown_mask(self) -> int:
        for name in ("shutdown", "unloading_condition"):
            if self.model.has(name):
                return self._get(name)
        return 0

    def _check_shutdown(self) -> None:
        if self._hardware_error & self._shutdown_mask():
            self._shutdown = True
            self._set_torque(False)

    # --- host access --------------------------------------------------------------
    def host_read(self, address: int, length: int) -> ReadResult:
        """Any span inside the table answers with its bytes (reserved ones read 0)."""
        if length <= 0 or address < 0 or address + length > len(self.memory):
            return ReadResult(Outcome.ACCESS)
        self.refresh(address, length)
        slots = self._indirect_slots(address, length) if self._indirect else ()
        if not slots:
            return ReadResult(Outcome.OK, bytes(self.memory[address : address + length]))
        data = bytearray(self.memory[address : address + length])
        for i, slot in slots:
            data[i] = self._indirect_byte(slot)
        return ReadResult(Outcome.OK, bytes(data))

    def host_write(self, address: int, data: bytes) -> Outcome:
        """A Write (or the share of a Sync/Bulk Write) from the host."""
        plain = self._plain_cache.get((address, len(data)))
        if plain is None:
            plain = self._plain_span(address, len(data))
        if plain:
            return self._plain_write(plain, bytes(data))
        outcome, staged = self._stage_host_write(address, bytes(data))
        if outcome is Outcome.OK and staged:
            self._commit(staged)
        return outcome

    def _plain_span(self, address: int, length: int) -> tuple[_PlainRegister, ...]:
        """The registers of a span every write to which :meth:`_stage_write` and
        :meth:`_commit` treat alike whatever the servo's state: whole writable RAM registers,
        no indirect data byte, no Lock or torque rule that could refuse them, none that the
        identity or a derived rule depends on (``_WATCHED``: those go through :meth:`_store`),
        each with what :meth:`_plain_write` needs of it. Empty for any other span. Cached per
        span: the host writes the same goal span every tick."""
        found = self._plain_cache.get((address, length))
        if found is None:
            found = ()
            end = address + length
            touched = self._registers_in(address, length) if 0 <= address and 0 < length and \
                end <= len(self.memory) else []
            if touched and not self._indirect_slots(address, length) and all(
                    r.writable and not r.eeprom and address <= r.address and r.end <= end
                    and r.name not in _WATCHED and self._always_writable(r) for r in touched):
                found = tuple((r.name, r.address - address, r.end - address, r, r.signed or r.size == 4,
                               0 if r.sign_bit is None else 1 << r.sign_bit, *self._bounds[r.name],
                               self._allowed.get(r.name)) for r in touched)
            self._plain_cache[(address, length)] = found
        return found

    def _always_writable(self, r: Register) -> bool:
        """:meth:`_eeprom_writable` is True for the RAM register ``r`` in every state."""
        if self.family.eeprom_policy == "torque_off":
            return r.name not in self._torque_off_only
        return self.rules.lock_defers_saving or self.rules.lock_spares is None

    def _plain_write(self, registers: tuple[_PlainRegister, ...], data: bytes) -> Outcome:
        """A write of a span :meth:`_plain_span` vouches for: the values, the firmware's
        checks (:meth:`_validate`'s, in its order) and the commit, as the general path does
        them. The goal sync write of every tick comes this way, once per servo."""
        order = self._order
        # (name, register, value, the bytes that store it or None: ask _store)
        decoded: list[tuple[str, Register, int, bytes | None]] = []
        for name, start, stop, r, converted, sign, lo, hi, allowed in registers:
            chunk: bytes | None = data[start:stop]
            if converted:
                value = from_raw(r, unpack_raw(chunk, order))
                chunk = None
            else:
                value = int.from_bytes(chunk, order)
                if value & sign:  # from_raw's sign-magnitude case
                    value = -(value & ~sign)
                    chunk = None
            if not lo <= value <= hi or (allowed is not None and value not in allowed):
                return Outcome.RANGE
            decoded.append((name, r, value, chunk))
        if self._goal_limited:  # Dynamixel: a goal is checked against the limits in this write too
            outcome = self._validate({name: value for name, _r, value, _chunk in decoded})
            if outcome is not Outcome.OK:
                return outcome
        memory, values = self.memory, self._values
        for name, r, value, chunk in decoded:
            if chunk is None:
                self._store(r, value)
            else:  # a value that is its own bytes: what _store would write
                memory[r.address : r.address + len(chunk)] = chunk
                values[name] = value
        for name, _r, value, _chunk in decoded:
            if name == "goal_position":
                self._apply_goal(value, from_host=True)
            else:
                self._apply(name, value, from_host=True)
        return Outcome.OK

    def reg_write(self, address: int, data: bytes) -> Outcome:
        """Reg Write: checked now, applied by the next Action."""
        outcome, _ = self._stage_host_write(address, bytes(data))
        if outcome is Outcome.OK:
            self._pending = (address, bytes(data))
            if self.model.has("registered_instruction"):
                self._put("registered_instruction", 1)
        return outcome

    def action(self) -> Outcome:
        if self._pending is None:
            return Outcome.INSTRUCTION
        address, data = self._pending
        self._pending = None
        if self.model.has("registered_instruction"):
            self._put("registered_instruction", 0)
        return self.host_write(address, data)

    def reboot(self) -> None:
        """Power cycle: saved EEPROM and RAM defaults back, torque off, errors cleared,
        goal = present. The horn stays where it is, but a turn count is lost: the encoder
        is absolute over one turn only, so Present Position reads within one turn again
        (ROBOTIS: in extended position mode the turn count is reset when the mode changes or
        the power goes off)."""
        self.motion.position %= self.model.resolution
        eeprom_end = self.family.eeprom_end
        self.memory[:eeprom_end] = self._saved
        self.memory[eeprom_end:] = self._power_on_memory[eeprom_end:]
        self._memory_replaced()
        for name, value in self._pinned.items():
            self._put(name, value)
        self._hardware_error = self._persistent_error
        self._shutdown = False
        self._pending = None
        self._boot_time = self._time
        self._power_on()
        if self._hardware_error:
            self.set_hardware_error(self._hardware_error, persistent=True)

    def factory_reset(self, keep_id: bool, keep_baud: bool) -> None:
        servo_id, baud = self._get("id"), self._get("baud_rate")
        self._power_on_memory = bytes(self.model.default_memory())
        self.memory[:] = self._power_on_memory
        self._memory_replaced()
        if keep_id:
            self._put("id", servo_id)
        if keep_baud:
            self._put("baud_rate", baud)
        self._power_on_memory = bytes(self.memory)
        self._saved[:] = self.memory[: self.family.eeprom_end]
        self.reboot()

    def backup(self, store: bool) -> Outcome:
        """Control Table Backup (P2 0x20): store or restore the EEPROM area."""
        end = self.family.eeprom_end
        if store:
            self._backup = bytes(self.memory[:end])
            return Outcome.OK
        if self._backup is None:
            return Outcome.RESULT_FAIL
        if self.motion.torque:
            return Outcome.ACCESS
        self.memory[:end] = self._backup
        self._saved[:] = self._backup
        self._memory_replaced()
        self._apply_all()
        return Outcome.OK

    def clear_multi_turn(self) -> Outcome:
        """Clear (P2 0x10): refused while moving; otherwise the turn count is dropped, so
        Present Position reads within one turn again (the horn does not move)."""
        m = self.motion
        if m.moving:
            return Outcome.RESULT_FAIL
        if m.multi_turn:
            m.position %= self.model.resolution
            m.hold()
            self._put_clamped("goal_position", self._present_from_horn(m.position))
        return Outcome.OK

    # --- register helpers ---------------------------------------------------------
    def refresh(self, address: int = 0, length: int | None = None) -> None:
        """Write the motion model's readings into the present-value registers (those
        overlapping ``address``..``address + length``, all by default)."""
        todo = self._span_cache.get((address, length))
        if todo is None:
            end = len(self.memory) if length is None else address + length
            todo = [(r, r.name, fn, r.min_value, r.max_value, r.address, r.end, r.size) for r, fn in self._dynamic
                    if r.address < end and r.end > address]
            self._span_cache[(address, length)] = todo
        pinned, values, memory, order = self._pinned, self._values, self.memory, self._order
        for r, name, fn, lo, hi, start, stop, size in todo:
            value = fn()
            value = value if value < hi else hi
            value = value if value > lo else lo
            # An unchanged value is already in memory (every store goes through _store,
            # which keeps _values in step): most readings repeat between two reads.
            if values.get(name) != value and name not in pinned:
                if type(value) is int and value >= 0 and size != 4:
                    # _store's own short case, in place: a feedback read stores most of its values.
                    memory[start:stop] = value.to_bytes(size, order)
                    values[name] = value
                else:
                    self._store(r, value)

    def _build_readings(self) -> None:
        """Register -> reading of the motion model, for the registers this model has."""
        m = self.motion
        units = m.units
        if self.model.has("current_limit"):
            full_current = self.model.reg("current_limit").default
        else:
            full_current = _FEETECH_STALL_CURRENT
        readings: dict[str, Callable[[], int]] = {
            "present_position": lambda: self._present_from_horn(m.position),
            # m.velocity_in_units(), written out
            "present_velocity": lambda: round(m.velocity / units.ticks_per_deg / units.velocity_dps),
            "present_load": lambda: round(m.load * 1000),  # 0.1 % of stall torque
            "present_current": lambda: round(m.load * full_current),
            "present_input_voltage": lambda: round(m.voltage * 10),
            "present_temperature": lambda: round(m.temperature),
            "moving": lambda: 1 if m.moving else 0,
            "moving_status": self._moving_status,
            "present_pwm": lambda: round(m.load * self._get_or("pwm_limit", _FULL_PWM)),
            "realtime_tick": lambda: int((self._time - self._boot_time) * 1000) % 32768,
        }
        self._dynamic = [(self.model.reg(n), fn) for n, fn in readings.items() if self.model.has(n)]
        self._span_cache: dict[tuple[int, int | None], list[tuple[Register, Callable[[], int], int, int]]] = {}

    def _moving_status(self) -> int:
        m = self.motion
        arrived = abs(m.goal - m.position) <= self._get_or("moving_threshold", 10)
        return (0x01 if arrived else 0) | (0x02 if m.moving else 0)

    def _reg(self, name: str) -> Register:
        return self.model.reg(name)

    def _get(self, name: str) -> int:
        value = self._values.get(name)
        if value is None:
            r = self._reg(name)
            value = from_raw(r, unpack_raw(bytes(self.memory[r.address : r.end]), self._order))
            self._values[name] = value
        return value

    def _get_or(self, name: str, default: int) -> int:
        return self._get(name) if self.model.has(name) else default

    def _put(self, name: str, value: int) -> None:
        self._store(self._reg(name), value)

    def _store(self, r: Register, value: int) -> None:
        # The register's end and largest value, looked up rather than computed (properties):
        # every present value changed is stored on every read, every goal on every write.
        end, top = self._extents[r.name]
        if type(value) is int and 0 <= value <= top and r.size != 4:
            # What to_raw and pack_raw give for it, without their checks.
            self.memory[r.address : end] = value.to_bytes(r.size, self._order)
        else:
            self.memory[r.address : r.end] = pack_raw(to_raw(r, value), r.size, self._order)
        name = r.name
        self._values[name] = value
        if name in _WATCHED:
            self._derived = None
            if name in _IDENTITY:
                self.identity_changes[0] += 1

    def _put_clamped(self, name: str, value: int) -> None:
        if self.model.has(name):
            r = self._reg(name)
            self._store(r, max(r.min_value, min(r.max_value, value)))

    def _memory_replaced(self) -> None:
        """After a bulk change of ``memory`` (reboot, reset, restore): drop decoded values."""
        self._values.clear()
        self._derived = None
        self.identity_changes[0] += 1

    def _registers_in(self, address: int, length: int) -> list[Register]:
        key = (address, length)
        found = self._touch_cache.get(key)
        if found is None:
            found = self._touch_cache[key] = self.model.registers_in(address, length)
        return found

    def _power_on(self) -> None:
        """At power-up the goal follows the present position, so nothing moves."""
        self.motion.torque = False
        self.motion.blocked = False
        self._apply_all()
        self.motion.hold()
        self.refresh()
        if self.model.has("goal_position"):
            self._put_clamped("goal_position", self._present_from_horn(self.motion.position))

    # --- coordinates: horn <-> what the servo reports ------------------------------
    def _offset(self) -> int:
        # The decoded value looked up directly: every goal and every position read asks.
        if not self._has_offset:
            return 0
        value = self._values.get("homing_offset")
        return self._get("homing_offset") if value is None else value

    def _present_from_horn(self, horn: float) -> int:
        """Present Position for a horn position: Dynamixel adds the offset, Feetech
        subtracts it and reads modulo one turn (measured on an STS3215: horn 628 with
        offset 904 reads 3820)."""
        raw = round(horn) + self.rules.homing_offset_sign * self._offset()
        return raw % self.model.resolution if self.rules.offset_wraps else raw

    def _horn_from_present(self, present: float) -> float:
        """The horn position that reads ``present`` (the inverse of the above)."""
        horn = present - self.rules.homing_offset_sign * self._offset()
        return horn % self.model.resolution if self.rules.offset_wraps else horn

    # --- indirect addressing (Dynamixel 2.0) ---------------------------------------
    def _indirect_map(self) -> dict[int, int]:
        """Indirect Data address -> address of the Indirect Address register naming it."""
        return {data + k: address + 2 * k for address, data, count in self.model.indirect for k in range(count)}

    def _indirect_slots(self, address: int, length: int) -> list[tuple[int, int]]:
        """(offset in the span, its Indirect Address) for the indirect data bytes in a span;
        cached per span, as the host repeats the same few every cycle."""
        key = (address, length)
        found = self._slot_cache.get(key)
        if found is None:
            found = [(i, self._indirect[address + i]) for i in range(length) if address + i in self._indirect]
            self._slot_cache[key] = found
        return found

    def _indirect_target(self, slot: int) -> int | None:
        """The address an indirect data byte stands for; None if it names nothing readable
        (outside the table, or another indirect data byte)."""
        target = int.from_bytes(self.memory[slot : slot + 2], self._order)
        if target >= len(self.memory) or target in self._indirect:
            return None
        return target

    def _indirect_byte(self, slot: int) -> int:
        target = self._indirect_target(slot)
        if target is None:
            return 0
        self.refresh(target, 1)
        return self.memory[target]

    def _stage_host_write(self, address: int, data: bytes) -> tuple[Outcome, dict[str, int]]:
        """Stage a host write, indirect data bytes redirected to the addresses they name.

        The redirected bytes are regrouped into runs of consecutive target addresses, so
        four indirect bytes naming Goal Position 116..119 write it as one 4-byte value."""
        if not self._indirect_slots(address, len(data)):
            return self._stage_write(address, data)
        runs: list[tuple[int, bytearray]] = []
        for i, byte in enumerate(data):
            slot = self._indirect.get(address + i)
            target = address + i if slot is None else self._indirect_target(slot)
            if target is None:
                return Outcome.ACCESS, {}
            if runs and runs[-1][0] + len(runs[-1][1]) == target:
                runs[-1][1].append(byte)
            else:
                runs.append((target, bytearray([byte])))
        staged: dict[str, int] = {}
        for target, chunk in runs:
            outcome, values = self._stage_write(target, bytes(chunk))
            if outcome is not Outcome.OK:
                return outcome, {}
            staged.update(values)
        outcome = self._validate(staged)
        return outcome, staged if outcome is Outcome.OK else {}

    # --- write rules --------------------------------------------------------------
    def _stage_write(self, address: int, data: bytes) -> tuple[Outcome, dict[str, int]]:
        """Check a write like the firmware; return the register values it would set."""
        strict = self.rules.strict_writes
        end = address + len(data)
        if not data:
            return Outcome.LENGTH, {}
        if address < 0 or end > len(self.memory):
            return Outcome.ACCESS, {}
        touched = self._registers_in(address, len(data))
        if not touched:
            return Outcome.ACCESS, {}
        values: dict[str, int] = {}
        for r in touched:
            if not r.writable:
                if strict:
                    return Outcome.ACCESS, {}
                continue  # P1/Feetech firmware skips read-only bytes silently
            partial = r.address < address or r.end > end
            if partial and strict:
                return Outcome.LENGTH, {}
            if not self._eeprom_writable(r):
                if strict:
                    return Outcome.ACCESS, {}
                log.debug("%s id %d: %s locked, write ignored", self.model.name, self.id, r.name)
                continue
            if partial:  # P1/Feetech: the bytes written land, the others stay
                merged = bytearray(self.memory[r.address : r.end])
                lo, hi = max(r.address, address), min(r.end, end)
                merged[lo - r.address : hi - r.address] = data[lo - address : hi - address]
                raw = bytes(merged)
            else:
                raw = data[r.address - address : r.end - address]
            values[r.name] = from_raw(r, unpack_raw(raw, self._order))
        outcome = self._validate(values)
        return outcome, values if outcome is Outcome.OK else {}

    def _eeprom_writable(self, r: Register) -> bool:
        policy = self.family.eeprom_policy
        if policy == "torque_off":
            # ROBOTIS's indirect_address example turns torque off first because the
            # firmware refuses Indirect Address writes while torque is on.
            return not ((r.eeprom or r.name in self._torque_off_only) and self.motion.torque)
        if self.rules.lock_defers_saving:
            return True
        spares = self.rules.lock_spares
        if spares is not None:
            return not self._get_or("lock", 0) or spares[0] <= r.address <= spares[1]
        return not (r.eeprom and self._get_or("lock", 0))

    def _validate(self, values: Mapping[str, int]) -> Outcome:
        """The firmware's value checks: Data Range for values the register does not take,
        Data Limit (P1: Angle Limit) for a goal outside its limit register."""
        for name, value in values.items():
            lo, hi = self._bounds[name]
            if not lo <= value <= hi:
                return Outcome.RANGE  # e.g. bits above a sign-magnitude field's sign bit
            allowed = self._allowed.get(name)
            if allowed is not None and value not in allowed:
                return Outcome.RANGE
            if self._goal_limited and not self._goal_within_limits(name, value, values):
                return Outcome.LIMIT
        return Outcome.OK

    def _goal_within_limits(self, name: str, value: int, values: Mapping[str, int]) -> bool:
        """Dynamixel goal checks. Position limits hold in single-turn position mode only;
        the multi-turn modes take +-256 turns; velocity, PWM and current goals stay within
        their limit registers."""
        def current(reg: str, default: int) -> int:
            return values.get(reg, self._get_or(reg, default))
        if name == "goal_position":
            if self.motion.multi_turn and self.model.has("operating_mode"):
                return abs(value) <= multi_turn_reach(self.model)
            low, high = current("min_position_limit", 0), current("max_position_limit", self.model.max_tick)
            return (self.rules.zero_limits_wheel and low == high == 0) or low <= value <= high
        limit_of = {"goal_velocity": "velocity_limit", "goal_pwm": "pwm_limit", "goal_current": "current_limit"}
        if name in limit_of and self.model.has(limit_of[name]):
            return abs(value) <= current(limit_of[name], 0)
        return True

    def _build_rules(self) -> None:
        """Per-register value rules, computed once per servo."""
        rules = self.rules
        self._bounds = {name: (r.min_value, r.max_value) for name, r in self.model.registers.items()}
        self._extents = {name: (r.end, r.max_value) for name, r in self.model.registers.items()}
        allowed: dict[str, frozenset[int]] = {
            "id": frozenset(range(self.family.max_id + 1)),
            "baud_rate": frozenset(self.model.baud_codes),
            "status_return_level": frozenset(range(rules.status_return_levels)),
            "torque_enable": frozenset({0, 1} if rules.recentre_value is None else {0, 1, rules.recentre_value}),
        }
        if self.model.operating_modes:
            allowed["operating_mode"] = frozenset(self.model.operating_modes.values())
        self._allowed = {name: values for name, values in allowed.items() if self.model.has(name)}
        self._goal_limited = rules.goal_limited and self.model.has("min_position_limit")
        self._goal_clamped = rules.goal_clamped and self.model.has("min_position_limit")
        self._torque_off_only = frozenset(n for n in self.model.registers if n.startswith("indirect_address_"))

    def _commit(self, values: Mapping[str, int]) -> None:
        # Feetech: whether this write is saved depends on the Lock as the write found it.
        eeprom = [self._reg(name) for name in values if self._reg(name).eeprom]
        saving = bool(eeprom) and not (self.rules.lock_defers_saving and self._get_or("lock", 0))
        for name, value in values.items():
            self._put(name, value)
        if saving:
            for r in eeprom:
                self._save(r)
        for name, value in values.items():
            self._apply(name, value, from_host=True)

    def _save(self, r: Register) -> None:
        if r.eeprom:
            self._saved[r.address : r.end] = self.memory[r.address : r.end]

    def _apply_all(self) -> None:
        for name in ("operating_mode", "goal_current", "torque_limit", "profile_velocity", "moving_speed", "goal_speed",
                     "profile_acceleration", "goal_acceleration", "acceleration", "torque_enable"):
            if self.model.has(name):
                self._apply(name, self._get(name), from_host=False)

    def _apply(self, name: str, value: int, *, from_host: bool) -> None:
        """Push a register the firmware acts on into the motion model. ``from_host``: a
        host write (test setters place state without the firmware's side effects)."""
        m = self.motion
        if name == "torque_enable":
            if self.rules.recentre_value is not None and value == self.rules.recentre_value:
                self._recentre()
                self._put("torque_enable", 1 if m.torque else 0)
            else:
                self._set_torque(bool(value))
        elif name == "goal_position":
            self._apply_goal(value, from_host=from_host)
        elif name == "operating_mode":
            self._set_mode(value)
        elif name == "goal_velocity":
            m.goal_velocity = value
        elif name == "goal_speed":  # Feetech: speed cap in position mode, the goal in wheel mode
            m.profile_velocity = abs(value)
            m.goal_velocity = value
        elif name in ("profile_velocity", "moving_speed"):
            m.profile_velocity = abs(value)
        elif name in ("profile_acceleration", "goal_acceleration", "acceleration"):
            m.profile_acceleration = abs(value)
        elif name == "goal_pwm":
            m.goal_pwm = value / _FULL_PWM
        elif name == "goal_current":
            self._apply_current(value)
        elif name in ("torque_limit", "max_torque"):
            self._update_cap()
        elif name == "present_position":  # test setter only (read-only for the host): the
            # horn is there now, as if turned by hand; the goal register is left alone.
            m.position = m._bound_horn(self._horn_from_present(value))
        elif name in ("shutdown", "unloading_condition"):
            self._check_shutdown()

    def _apply_goal(self, value: int, *, from_host: bool) -> None:
        """Goal Position into the motion model: clamped (Feetech), turned into a horn
        position (Feetech's clamp and :meth:`_horn_from_present`, on what :meth:`_derive`
        keeps: every goal write of every servo comes here)."""
        m = self.motion
        _limit, _level, _after, clamp, offset = self._derived or self._derive()
        if clamp is not None:
            lo, hi = clamp
            value = max(lo, min(hi, value))
        rules = self.rules
        horn = value - rules.homing_offset_sign * offset if self._has_offset else value
        m.goal = round(horn % self.model.resolution if rules.offset_wraps else horn)
        if from_host and rules.torque_on_goal and not m.torque and not self._shutdown:
            # Protocol 1.0 and Feetech STS firmware switch torque on when a goal is written.
            self._set_torque(True)

    def _mode_name(self, value: int) -> str:
        for name, code in self.model.operating_modes.items():
            if code == value:
                return name
        return "position"

    def _set_mode(self, value: int) -> None:
        """Operating Mode: the control law and whether the horn counts turns. The servo
        holds where it is; the goal register follows its reading."""
        control, multi_turn = _MODE_PHYSICS.get(self._mode_name(value), ("position", False))
        self.motion.set_control(control, multi_turn=multi_turn)
        if self.model.has("goal_current"):
            self._apply_current(self._get("goal_current"))
        if self.model.has("goal_position"):
            self._put_clamped("goal_position", self._present_from_horn(self.motion.position))

    def _apply_current(self, value: int) -> None:
        """Goal Current: the torque cap in current-based position mode, the drive in
        current mode (approximated as PWM), nothing otherwise."""
        m = self.motion
        mode = self._mode_name(self._get_or("operating_mode", -1))
        full = max(1, self._get_or("current_limit", 1))
        self._current_cap = min(1.0, abs(value) / full) if mode == "current_based_position" else 1.0
        self._update_cap()
        if mode == "current":
            m.goal_pwm = max(-1.0, min(1.0, value / full))

    def _update_cap(self) -> None:
        """The drive's torque cap: Goal Current's (current-based position) times the Torque
        Limit's (Feetech, Protocol 1.0: out of the factory Max Torque), never above Max Torque."""
        cap = self._current_cap
        if self.model.has("torque_limit"):
            full = max(1, self.model.reg("max_torque").default if self.model.has("max_torque") else 1000)
            allowed = self._get("torque_limit")
            if self.model.has("max_torque"):
                allowed = min(allowed, self._get("max_torque"))
            cap *= min(1.0, allowed / full)
        self.motion.torque_cap = cap

    def _set_torque(self, on: bool) -> None:
        if on and self._shutdown:
            on = False  # shutdown latched: torque stays off
        self.motion.torque = on
        if self.model.has("torque_enable"):
            self._put("torque_enable", 1 if on else 0)

    def _recentre(self) -> None:
        """STS Torque Enable = 128: the offset is set so the horn, where it is, reads 2048."""
        m = self.motion
        r = self._reg("homing_offset")
        offset = self._get("homing_offset") + (self._present_from_horn(m.position) - self.model.centre)
        self._put("homing_offset", max(r.min_value, min(r.max_value, offset)))
        # Saved whatever the Lock says (estimate: FTServo's CalibrationOfs sends this one
        # write, no Lock change, and is used to set the centre for good).
        self._save(r)
        m.hold()
        self._put_clamped("goal_position", self._present_from_horn(m.position))


class RegisterView(Mapping[str, int]):
    """``servo.registers["goal_position"]``; assignment bypasses access rules (test setup)."""

    def __init__(self, servo: EmulatedServo) -> None:
        self._servo = servo

    def __getitem__(self, name: str) -> int:
        self._servo.refresh()
        return self._servo._get(name)

    def __setitem__(self, name: str, value: int) -> None:
        s = self._servo
        s._put(name, value)
        s._save(s._reg(name))  # test setup: the servo was configured so, power cycles included
        s._apply(name, value, from_host=False)

    def __iter__(self) -> Iterator[str]:
        return iter(self._servo.model.registers)

    def __len__(self) -> int:
        return len(self._servo.model.registers)
