"""Typed errors of the drivers, under servoflow's one root: every failure a caller can act
on has its own class, and each keeps the builtin base it always had (a bad value is still a
ValueError, a wrong name a LookupError), so existing ``except`` clauses keep working.

This module imports nothing of servoflow: the tables, the registry, the wire codecs and the
buses all import their errors from here.

The vendor SDKs return integer result codes (COMM_RX_TIMEOUT = -3001 / -6 ...) that are easy
to ignore; their ``readNByteTxRx`` helpers even return 0 as the "value" on failure. The
drivers translate every such code into one of these exceptions, so a missed reply can never
masquerade as a position of 0.
"""
from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "ServoflowError", "TableError", "UnknownFamily",
    "BusClosed", "BusError", "BusTimeout", "CorruptReply", "EepromLocked", "InvalidId", "NotSupported",
    "PortError", "PortGone", "PortInUse", "PortNotFound", "PortPermissionDenied", "ReadOnlyRegister",
    "RegisterValueError", "ServoCommandError", "ServoError", "ServoHardwareError",
    "UnknownModel", "UnknownRegister", "ValueOutOfRange",
]


class ServoflowError(Exception):
    """The root of every error servoflow raises on purpose (bus, config, input, control,
    bring-up): one ``except`` catches them all, and the CLI maps its branches to exit codes.
    It lives in the lowest layer so that every package can derive from it."""


class UnknownFamily(ServoflowError, ValueError):
    """No protocol family of that name is registered (:mod:`servoflow.drivers.families`)."""


# --- lookups in the control tables (raised by servoflow.drivers.control_table) -----------


class TableError(ServoflowError, LookupError):
    """A model or register lookup failed: a wrong name is a programming or configuration
    error, not a bus condition, hence a LookupError and not a BusError."""


class UnknownModel(TableError):
    """No model of that name (or family) exists in the tables."""

    def __init__(
        self, name: str, family: str | None = None, known: Iterable[str] = (), reason: str = ""
    ) -> None:
        where = f" in family {family!r}" if family else ""
        hint = f" (known: {', '.join(sorted(set(known)))})" if known else ""
        super().__init__(reason or f"unknown servo model {name!r}{where}{hint}")
        self.name = name
        self.family = family


class UnknownRegister(TableError):
    """The model has no register of that name."""

    def __init__(self, model: str, family: str, register: str) -> None:
        super().__init__(f"model {model} ({family}) has no register {register!r}")
        self.model = model
        self.family = family
        self.register = register


class RegisterValueError(ServoflowError, ValueError):
    """A value does not fit the register's encoding (size, sign)."""

    def __init__(self, register: str, value: int, reason: str) -> None:
        super().__init__(f"register {register}: value {value} {reason}")
        self.register = register
        self.value = value


# --- the bus ------------------------------------------------------------------------------


class BusError(ServoflowError):
    """Base class of everything a bus raises."""


class BusClosed(BusError):
    """An operation on a bus that was closed (or never opened)."""


class PortError(BusError):
    """The port could not be opened. ``reason`` is the short cause, ``hint`` the fix."""

    def __init__(self, port: str, reason: str, hint: str = "") -> None:
        self.port = port
        self.reason = reason
        self.hint = hint
        super().__init__(f"{port}: {reason}" + (f" ({hint})" if hint else ""))


class PortNotFound(PortError):
    """No such device (unplugged adapter, wrong path)."""


class PortPermissionDenied(PortError):
    """The device exists but this user may not open it (on Linux: not in ``dialout``)."""


class PortInUse(PortError):
    """Another process holds the port's lock (see :mod:`servoflow.drivers.protocols.portlock`).

    ``pid`` and ``command`` name the holder (None / "" when it could not be read), ``role``
    is what it said it is (``"daemon"`` for a servoflow daemon)."""

    def __init__(self, port: str, pid: int | None, command: str = "", role: str = "") -> None:
        self.pid = pid
        self.command = command
        self.role = role
        who = "the servoflow daemon" if role == "daemon" else "another process"
        if pid is not None:
            who += f" (pid {pid}" + (f": {command})" if command else ")")
        if role == "daemon":
            hint = ("stop the daemon first (`sudo systemctl stop servoflow`, or Ctrl-C its "
                    "`servoflow run`), or work through it: `servoflow status`, `servoflow tune`, "
                    "`servoflow reboot JOINT`")
        else:
            hint = "stop that program first; only one program may drive a port"
        super().__init__(port, f"in use by {who}", hint)


class PortGone(BusError):
    """The port vanished mid-transaction (USB unplug) and could not be reopened yet."""

    def __init__(self, port: str, detail: str = "") -> None:
        self.port = port
        super().__init__(f"{port}: port gone" + (f": {detail}" if detail else ""))


class BusTimeout(BusError):
    """No (complete) reply within the deadline from the servos in ``ids``."""

    def __init__(self, ids: Iterable[int], operation: str = "", timeout_s: float | None = None) -> None:
        self.ids = frozenset(ids)
        self.operation = operation
        self.timeout_s = timeout_s
        who = ", ".join(str(i) for i in sorted(self.ids)) or "?"
        what = f"{operation} " if operation else ""
        within = f" within {timeout_s * 1e3:.1f} ms" if timeout_s is not None else ""
        super().__init__(f"{what}no reply from servo {who}{within}")


class CorruptReply(BusError):
    """A reply arrived but failed its checksum/CRC, was truncated or malformed."""

    def __init__(self, id: int | None, detail: str, data: bytes = b"") -> None:
        self.id = id
        self.detail = detail
        self.data = bytes(data)
        who = f"servo {id}" if id is not None else "bus"
        super().__init__(f"corrupt reply from {who}: {detail}" + (f" [{self.data.hex(' ')}]" if data else ""))


class ServoError(BusError):
    """Base of errors a servo reports in its status packet."""

    def __init__(self, id: int, message: str) -> None:
        self.id = id
        super().__init__(message)


class ServoHardwareError(ServoError):
    """The servo reports a hardware fault (overload, overheating, ...).

    ``bits`` is the raw bit field (Hardware Error Status on Protocol 2.0, the status ERR byte
    on Protocol 1.0/Feetech) and ``words`` its decoding. ``value`` carries the data of the
    transaction that reported it when there was any (the read itself succeeded).
    """

    def __init__(self, id: int, bits: int, words: Iterable[str], value: int | None = None) -> None:
        self.bits = bits
        self.words = tuple(words)
        self.value = value
        super().__init__(id, f"servo {id} hardware error 0x{bits:02X}: {', '.join(self.words) or 'unknown'}")


class ServoCommandError(ServoError):
    """The servo rejected the instruction (Protocol 2.0 error number: Access, Data Range...)."""

    def __init__(self, id: int, code: int, word: str) -> None:
        self.code = code
        self.word = word
        super().__init__(id, f"servo {id} rejected the instruction: {word} (error {code})")


class EepromLocked(BusError):
    """The servo's EEPROM cannot be written now (Protocol 1.0 Lock = 1 until a power cycle)."""


class ValueOutOfRange(BusError, ValueError):
    """A value that does not fit the register or the servo's range; nothing was sent."""


class InvalidId(BusError, ValueError):
    """A servo id outside the protocol's range (or the broadcast id where not allowed)."""


class ReadOnlyRegister(BusError, ValueError):
    """A write to a register the model marks read-only; nothing was sent."""


class NotSupported(BusError):
    """The protocol family has no such instruction (e.g. reboot on Protocol 1.0)."""

