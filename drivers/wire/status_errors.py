"""What a status packet's ERR byte means, per protocol family, as a typed exception.

* Protocol 2.0: bits 0-6 are an error *number* (Result Fail, Instruction, CRC, Data Range,
  Data Length, Data Limit, Access) -> :class:`ServoCommandError`; bit 7 is the Alert flag,
  which only says "read Hardware Error Status" -> :class:`ServoHardwareError` with those bits.
* Protocol 1.0: a bit field mixing refused instructions (angle limit, range, checksum,
  instruction -> :class:`ServoCommandError`) and faults (voltage, overheating, overload ->
  :class:`ServoHardwareError`).
* Feetech: hardware state only (a refused write is silently ignored by the servo).
"""
from __future__ import annotations

from collections.abc import Callable

from servoflow.drivers.errors import BusError, ServoCommandError, ServoHardwareError
from servoflow.drivers.control_table import Model, get_family

P2_ALERT = 0x80
#: Protocol 1.0 ERR bits that mean "instruction refused": angle limit, range, checksum,
#: instruction.
P1_COMMAND_BITS = (1 << 1) | (1 << 3) | (1 << 4) | (1 << 6)


def status_exception(
    family: str, servo_id: int, err: int, model: Model, value: int | None,
    hardware_bits: Callable[[], int],
) -> BusError | None:
    """The exception for a non-zero ERR byte, None when it reports nothing.

    ``hardware_bits`` reads the servo's Hardware Error Status (Protocol 2.0 Alert only).
    """
    fam = get_family(family)
    if family == "dynamixel2":
        number = err & 0x7F
        if number:
            return ServoCommandError(servo_id, number, fam.status_error_numbers.get(number, f"error_{number}"))
        if err & P2_ALERT:
            bits = hardware_bits()
            return ServoHardwareError(servo_id, bits, model.decode_hardware_error(bits) or ("alert",), value)
        return None
    bits = err & 0x7F
    command = bits & P1_COMMAND_BITS if family == "dynamixel1" else 0
    hardware = bits & ~command
    if hardware:
        return ServoHardwareError(servo_id, hardware, model.decode_hardware_error(hardware), value)
    if command:
        return ServoCommandError(servo_id, command, ", ".join(fam.decode_status_error(command)))
    return None
