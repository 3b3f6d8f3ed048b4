"""The servo families servoflow drives: one registry entry per family names its parts.

An entry says where a family's pieces live -- its control table (a TOML file under
``drivers/tables/``), its bus driver, its wire codec and framing, the decoder of its
status ERR byte, the emulator's firmware for it -- and the few facts code elsewhere asks
about (default model for the emulator, place in a scan over every family, whether a
hardware fault latches until a reboot). Code asks the entry, never compares the family's
name. Instruction support (reboot, broadcast ping, EEPROM Lock handling) is a fact of the
driver class and is read from it.

The parts are named as ``"module:attribute"`` strings and imported on first use, as
python-can names its backends: looking a family up never loads a vendor SDK, and the
registry imports nothing of servoflow but its errors, so every drivers module may use it.

Adding a family: docs/reference/drivers.md, "Adding a servo family".
"""
from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, overload

from servoflow.drivers.errors import UnknownFamily

# The registry sits below everything it names (bus.py and the tables look families up here),
# so it refers to the family's pieces by "module:attr" strings, resolved on first use, and
# types them loosely: importing their classes, even for annotations only, would make the
# registry and the modules it names import each other.

__all__ = ["FAMILIES", "SCAN_ORDER", "ServoFamily", "family", "register_family", "unregister_family"]


#: a part of a family: ``"module:attribute"`` (``"module"`` for a module), or the object
Ref = Any


@functools.cache  # a memo of imported attributes: parsers are built per transaction
def _resolve(ref: Ref) -> Any:
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    target: Any = importlib.import_module(module)
    return getattr(target, attr) if attr else target


@dataclass(frozen=True)
class ServoFamily:
    """One protocol family (see the module docstring). ``table`` is a file name under
    ``drivers/tables/`` or a path; the other parts are :data:`Ref` s."""

    name: str
    table: str | Path
    #: its :class:`~servoflow.drivers.bus.Bus` driver class
    bus: Ref
    #: its :class:`~servoflow.drivers.wire.codec.Codec` class, built as ``codec(name)``
    codec: Ref
    #: the wire module that frames its packets (``find_packet``, ``decode_frame``,
    #: ``HEADER``); families sharing one hear each other's pings
    framing: str
    #: its :data:`~servoflow.drivers.wire.status_errors.StatusDecoder`
    status_errors: Ref
    #: the emulator's :class:`~servoflow.drivers.sim.emulator.firmware.Firmware` class
    firmware: Ref
    #: the model the emulator gives a joint whose config names none
    default_model: str
    #: order in a scan over every family (lower first)
    scan_rank: int
    #: a hardware fault keeps torque off until a reboot (Dynamixel 2.0); otherwise the servo
    #: takes torque back by itself once the cause is gone
    fault_latches: bool = False

    @property
    def bus_class(self) -> type[Any]:
        return _resolve(self.bus)  # type: ignore[no-any-return]

    @property
    def codec_class(self) -> type[Any]:
        return _resolve(self.codec)  # type: ignore[no-any-return]

    @property
    def framing_module(self) -> ModuleType:
        return _resolve(self.framing)  # type: ignore[no-any-return]

    @property
    def status_decoder(self) -> Any:
        return _resolve(self.status_errors)  # type: ignore[no-any-return]

    @property
    def firmware_class(self) -> type[Any]:
        return _resolve(self.firmware)  # type: ignore[no-any-return]

    @property
    def has_reboot(self) -> bool:
        return self.bus_class.has_reboot

    @property
    def has_broadcast_ping(self) -> bool:
        return self.bus_class.has_broadcast_ping


_P = "servoflow.drivers.protocols"
_W = "servoflow.drivers.wire"
_F = "servoflow.drivers.sim.emulator.firmware"

_BUILTIN = (
    ServoFamily("dynamixel2", "dynamixel2.toml", f"{_P}.dynamixel2:Dynamixel2Bus", f"{_W}.codec:Dxl2Codec",
                f"{_W}.wire_dxl2", f"{_W}.status_errors:p2_status_error", f"{_F}:Dxl2Firmware",
                default_model="XL430-W250", scan_rank=0, fault_latches=True),
    ServoFamily("dynamixel1", "dynamixel1.toml", f"{_P}.dynamixel1:Dynamixel1Bus", f"{_W}.codec:Dxl1Codec",
                f"{_W}.wire_dxl1", f"{_W}.status_errors:p1_status_error", f"{_F}:Dxl1Firmware",
                default_model="AX-12A", scan_rank=3),
    ServoFamily("feetech-sts", "feetech_sts.toml", f"{_P}.feetech:FeetechSTSBus", f"{_W}.codec:FeetechCodec",
                f"{_W}.wire_dxl1", f"{_W}.status_errors:feetech_status_error", f"{_F}:FeetechSTSFirmware",
                default_model="STS3215", scan_rank=1),
    ServoFamily("feetech-scs", "feetech_scs.toml", f"{_P}.feetech:FeetechSCSBus", f"{_W}.codec:FeetechCodec",
                f"{_W}.wire_dxl1", f"{_W}.status_errors:feetech_status_error", f"{_F}:FeetechSCSFirmware",
                default_model="SCS0009", scan_rank=2),
)

# The one registry of the process, as python-can's BACKENDS: a name -> entry table that
# register_family extends (plug-in families, tests' toy families).
_REGISTRY: dict[str, ServoFamily] = {f.name: f for f in _BUILTIN}


def family(name: str) -> ServoFamily:
    """The entry of family ``name``; :class:`UnknownFamily` (a ValueError) naming the known
    ones otherwise."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownFamily(f"unknown protocol family {name!r} (expected one of {', '.join(_REGISTRY)})") from None


def register_family(entry: ServoFamily) -> None:
    """Add a family; ValueError if the name is taken."""
    if entry.name in _REGISTRY:
        raise ValueError(f"protocol family {entry.name!r} is already registered")
    _REGISTRY[entry.name] = entry


def unregister_family(name: str) -> None:
    """Remove a family added with :func:`register_family` (the built-in ones stay)."""
    if any(f.name == name for f in _BUILTIN):
        raise ValueError(f"{name!r} is a built-in family")
    _REGISTRY.pop(name, None)


class _Names(Sequence[str]):
    """Family names as a live tuple-like view of the registry (choices for argparse and the
    config loader), optionally in scan order."""

    def __init__(self, key: Callable[[ServoFamily], int] | None = None) -> None:
        self._key = key

    def _names(self) -> list[str]:
        entries = list(_REGISTRY.values())
        if self._key is not None:
            entries.sort(key=self._key)
        return [f.name for f in entries]

    @overload
    def __getitem__(self, index: int) -> str: ...

    @overload
    def __getitem__(self, index: slice) -> Sequence[str]: ...

    def __getitem__(self, index: int | slice) -> str | Sequence[str]:
        return self._names()[index]

    def __len__(self) -> int:
        return len(_REGISTRY)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __contains__(self, name: object) -> bool:
        return name in _REGISTRY

    def __repr__(self) -> str:
        return repr(tuple(self._names()))


#: Every family name, in registration order.
FAMILIES: Sequence[str] = _Names()
#: Every family name in the order a scan over all of them tries: Protocol 2.0 first (its
#: broadcast ping is cheap and unambiguous), then the Feetech and Protocol 1.0 framings.
SCAN_ORDER: Sequence[str] = _Names(key=lambda f: f.scan_rank)
