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

from servoflow.drivers import families
from servoflow.drivers.control_table import Family, Model, get_family
from servoflow.drivers.errors import BusError, ServoCommandError, ServoHardwareError

P2_ALERT = 0x80
#: Protocol 1.0 ERR bits that mean "instruction refused": angle limit, range, checksum,
#: instruction.
P1_COMMAND_BITS = (1 << 1) | (1 << 3) | (1 << 4) | (1 << 6)


#: ``(family, servo id, ERR byte, model, value read, hardware bits reader)`` -> the exception,
#: None when the ERR byte reports nothing; one per family in its registry entry.
StatusDecoder = Callable[[Family, int, int, Model, "int | None", Callable[[], int]], "BusError | None"]


def status_exception(
    family: str, servo_id: int, err: int, model: Model, value: int | None,
    hardware_bits: Callable[[], int],
) -> BusError | None:
    """The exception for a non-zero ERR byte, None when it reports nothing.

    ``hardware_bits`` reads the servo's Hardware Error Status (Protocol 2.0 Alert only).
    """
    return families.family(family).status_decoder(get_family(family), servo_id, err, model, value, hardware_bits)


def p2_status_error(fam: Family, servo_id: int, err: int, model: Model, value: int | None,
                    hardware_bits: Callable[[], int]) -> BusError | None:
    """Protocol 2.0: an error number in bits 0-6, the Alert flag in bit 7."""
    number = err & 0x7F
    if number:
        return ServoCommandError(servo_id, number, fam.status_error_numbers.get(number, f"error_{number}"))
    if err & P2_ALERT:
        bits = hardware_bits()
        return ServoHardwareError(servo_id, bits, model.decode_hardware_error(bits) or ("alert",), value)
    return None


def p1_status_error(fam: Family, servo_id: int, err: int, model: Model, value: int | None,
                    hardware_bits: Callable[[], int]) -> BusError | None:
    """Protocol 1.0: refused instructions and hardware faults in one bit field."""
    return _bit_field_error(fam, servo_id, err, model, value, P1_COMMAND_BITS)


def feetech_status_error(fam: Family, servo_id: int, err: int, model: Model, value: int | None,
                         hardware_bits: Callable[[], int]) -> BusError | None:
    """Feetech: hardware state only."""
    return _bit_field_error(fam, servo_id, err, model, value, 0)


def _bit_field_error(fam: Family, servo_id: int, err: int, model: Model, value: int | None,
                     command_bits: int) -> BusError | None:
    bits = err & 0x7F
    command = bits & command_bits
    hardware = bits & ~command
    if hardware:
        return ServoHardwareError(servo_id, hardware, model.decode_hardware_error(hardware), value)
    if command:
        return ServoCommandError(servo_id, command, ", ".join(fam.decode_status_error(command)))
    return None
