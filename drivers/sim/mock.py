"""MockBus: the bus interface in-process, without bytes, for fast tests of the control loop.

Each servo is an :class:`~servoflow.drivers.sim.emulator.EmulatedServo` -- the same control
table, register semantics (torque, EEPROM access rules, hardware-error shutdown) and
:class:`~servoflow.drivers.sim.motion.ServoMotion` physics as the byte-level emulator -- but the
hooks call it directly instead of encoding packets. Everything above the hooks (id and value
checks, register encoding, status-error decoding, statistics) is the shared :class:`Bus`
code, so MockBus behaves like the real drivers in all but timing.

Time comes from the injectable ``clock`` (seconds); the motion model is advanced to
``clock()`` before every access, so a test with a fake clock is fully deterministic.
Every write is recorded in :attr:`MockBus.writes` with its time, register and values.

Fault knobs: ``silent_ids`` (servos that never answer: BusTimeout / missing),
``set_hardware_error(id, bits)``, ``unplugged`` (every call raises PortGone until cleared).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

from servoflow.drivers.bus import Bus
from servoflow.drivers.sim.emulator.firmware import Firmware, firmware_for
from servoflow.drivers.sim.emulator.servo import EmulatedServo, Outcome
from servoflow.drivers.errors import BusTimeout, PortGone
from servoflow.drivers.families import family as family_entry
from servoflow.drivers.control_table import Model, get_model


@dataclass(frozen=True)
class WriteRecord:
    """One write as the servos received it: ``kind`` is "sync_write" (one packet for all
    ``values``) or "write" (one servo, with a status reply)."""

    time: float
    kind: str
    register: str
    values: Mapping[int, int]


class MockBus(Bus):
    """See the module docstring. ``servos``: id -> model name/Model, or (id, model) pairs."""

    family: ClassVar[str] = "dynamixel2"

    def __init__(
        self,
        servos: Mapping[int, str | Model] | Iterable[tuple[int, str | Model]],
        family: str | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        positions: Mapping[int, int] | None = None,
        seed: int = 0,
        **kwargs: Any,
    ) -> None:
        pairs = list(servos.items() if isinstance(servos, Mapping) else servos)
        if family is None:
            first = pairs[0][1] if pairs else None
            family = first.family if isinstance(first, Model) else "dynamixel2"
        self.family = family  # type: ignore[misc]  # per instance: one class for every family
        super().__init__(clock=clock, **kwargs)
        driver = family_entry(family).bus_class  # the real driver's instruction support
        self.has_broadcast_ping = driver.has_broadcast_ping  # type: ignore[misc]
        self.has_reboot = driver.has_reboot  # type: ignore[misc]
        self.unlock_eeprom = driver.unlock_eeprom  # type: ignore[misc]
        self._firmware: Firmware = firmware_for(family)
        self._servos: dict[int, EmulatedServo] = {}
        now = clock()
        for servo_id, model in pairs:
            self._check_id(servo_id)
            m = get_model(model, family) if isinstance(model, str) else model
            servo = EmulatedServo(m, servo_id, rng_seed=seed * 1009 + servo_id, clock_start=now,
                                  rules=self._firmware.rules)
            self._servos[servo_id] = servo
            self.set_model(servo_id, m)
        for servo_id, ticks in (positions or {}).items():
            # Where the horn was left at power-up: present and goal both there, no motion.
            servo = self._servos[servo_id]
            servo.move_by_hand(float(ticks))
            if servo.model.has("goal_position"):
                servo.registers["goal_position"] = int(ticks)
        self.silent_ids: set[int] = set()
        self.unplugged = False
        self.writes: list[WriteRecord] = []

    # -- test API ---------------------------------------------------------------------
    def servo(self, servo_id: int) -> EmulatedServo:
        """The simulated servo (``.motion``, ``.registers[name]``...)."""
        self._advance()
        return self._servos[servo_id]

    def set_hardware_error(self, servo_id: int, bits: int | Iterable[str]) -> None:
        self._servos[servo_id].set_hardware_error(bits)

    def sync_writes(self, register: str = "goal_position") -> list[WriteRecord]:
        """The sync write packets to ``register`` so far, oldest first."""
        return [w for w in self.writes if w.kind == "sync_write" and w.register == register]

    # -- hooks ------------------------------------------------------------------------
    def _advance(self) -> None:
        now = self.clock()
        for servo in self._servos.values():
            servo.advance(now)

    def _target(self, servo_id: int, op: str) -> EmulatedServo:
        if self.unplugged:
            raise PortGone("mock://", "unplugged")
        servo = self._servos.get(servo_id)
        if servo is None or servo_id in self.silent_ids:
            raise BusTimeout([servo_id], op, 0.0)
        self._advance()
        return servo

    def _err(self, servo: EmulatedServo, outcome: Outcome) -> int:
        return self._firmware.error_byte(servo, outcome)

    def _ping(self, servo_id: int) -> tuple[int, int | None, int]:
        servo = self._target(servo_id, "ping")
        return servo.model.number, servo.firmware_version, self._err(servo, Outcome.OK)

    def _broadcast_ping(self, last_id: int) -> tuple[list[tuple[int, int, int | None]], bool]:
        if self.unplugged:
            raise PortGone("mock://", "unplugged")
        return [
            (i, s.model.number, s.firmware_version)
            for i, s in sorted(self._servos.items()) if i not in self.silent_ids and i <= last_id
        ], True

    def _read(self, servo_id: int, address: int, size: int) -> tuple[bytes, int]:
        servo = self._target(servo_id, "read")
        result = servo.host_read(address, size)
        return result.data, self._err(servo, result.outcome)

    def _write(self, servo_id: int, address: int, data: bytes) -> int:
        servo = self._target(servo_id, "write")
        outcome = servo.host_write(address, data)
        self._record("write", address, [(servo_id, data)])
        return self._err(servo, outcome)

    def _sync_read(self, ids: Sequence[int], address: int, size: int) -> tuple[dict[int, bytes], dict[int, int]]:
        if self.unplugged:
            raise PortGone("mock://", "unplugged")
        got: dict[int, bytes] = {}
        errs: dict[int, int] = {}
        for servo_id in ids:
            try:
                got[servo_id], errs[servo_id] = self._read(servo_id, address, size)
            except BusTimeout:
                continue
        return got, errs

    def _sync_write(self, address: int, size: int, items: Sequence[tuple[int, bytes]]) -> None:
        if self.unplugged:
            raise PortGone("mock://", "unplugged")
        self._advance()
        for servo_id, data in items:
            servo = self._servos.get(servo_id)
            if servo is not None:  # a sync write to an absent id just goes nowhere
                servo.host_write(address, data)
        self._record("sync_write", address, items)

    def _reboot(self, servo_id: int) -> None:
        self._target(servo_id, "reboot").reboot()

    def _record(self, kind: str, address: int, items: Sequence[tuple[int, bytes]]) -> None:
        values: dict[int, int] = {}
        name = "?"
        for servo_id, data in items:
            model = self._models.get(servo_id)
            regs = model.registers_in(address, len(data)) if model is not None else []
            if len(regs) == 1 and regs[0].size == len(data):
                name = regs[0].name
                values[servo_id] = model.decode(name, data)  # type: ignore[union-attr]
            else:
                name = f"@{address}"
                values[servo_id] = int.from_bytes(data, "little")
        self.writes.append(WriteRecord(self.clock(), kind, name, MappingProxyType(values)))
