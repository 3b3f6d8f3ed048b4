"""OSC over UDP: `/servoflow/<joint> <number>` and `/servoflow/<group> w x y z`.

TouchDesigner, Max/MSP, Pure Data and friends speak this natively. A bundle (nested or not)
is one atomic update: if any message in it is bad, none of it is applied. Bundle time tags
are ignored: a target is applied when it arrives, because a late target is still the
freshest one.

The packet structure (strings, bundle elements) is walked here rather than by python-osc's
`OscMessage`/`OscBundle`: on hostile input that parser lets `UnicodeDecodeError` escape and
logs a root-logger warning for every unknown type tag, which would let one datagram write
hundreds of log lines. python-osc's fixed-width argument decoders are used as they are.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pythonosc.parsing import osc_types

from servoflow.config.schema import DEFAULT_OSC_PREFIX
from servoflow.daemon.loop.targets import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ErrorCode,
    InputError,
    TargetMessage,
    TargetSchema,
    as_number,
    unit_quaternion,
)

_BUNDLE = b"#bundle\x00"
_MAX_BUNDLE_DEPTH = 8
_NUMERIC: dict[str, Callable[[bytes, int], tuple[Any, int]]] = {
    "i": osc_types.get_int,
    "h": osc_types.get_int64,
    "f": osc_types.get_float,
    "d": osc_types.get_double,
}
_OSC_TYPE_NAMES = {"s": "string", "b": "blob", "T": "true", "F": "false", "N": "nil",
                   "I": "impulse", "t": "time tag", "m": "MIDI", "r": "colour", "c": "char",
                   "S": "symbol", "[": "array", "]": "array"}


def _string(data: bytes, start: int, what: str) -> tuple[str, int]:
    """An OSC string: bytes up to a NUL, padded with NULs to a multiple of 4."""
    end = data.find(b"\x00", start)
    if end < 0:
        raise InputError("message", f"{what} is not NUL-terminated", ErrorCode.SYNTAX)
    try:
        text = data[start:end].decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("message", f"{what} is not valid UTF-8", ErrorCode.ENCODING) from None
    return text, start + ((end - start) // 4 + 1) * 4


def _message(data: bytes, prefix: str, out: dict[str, list[Any]]) -> None:
    address, index = _string(data, 0, "OSC address")
    field = address if address.isprintable() and len(address) <= 60 else "OSC address"
    if not address.startswith(prefix + "/"):
        raise InputError(field, f"address outside {prefix}/ (expected {prefix}/<joint>)",
                         ErrorCode.UNKNOWN)
    name = address[len(prefix) + 1:]
    if index >= len(data):
        raise InputError(field, "no arguments (expected a number)", ErrorCode.TYPE)
    tags, index = _string(data, index, "OSC type tag")
    if not tags.startswith(","):
        raise InputError(field, "type tag string must start with ','", ErrorCode.SYNTAX)
    args: list[Any] = []
    for k, tag in enumerate(tags[1:]):
        decode = _NUMERIC.get(tag)
        if decode is None:
            kind = _OSC_TYPE_NAMES.get(tag, repr(tag))
            raise InputError(field, f"argument {k} is an OSC {kind}; expected a number "
                                    "(i, h, f or d)", ErrorCode.TYPE)
        try:
            value, index = decode(data, index)
        except osc_types.ParseError:
            raise InputError(field, f"argument {k} is truncated", ErrorCode.SYNTAX) from None
        args.append(value)
    if name in out:
        raise InputError(field, "named twice in one bundle", ErrorCode.DUPLICATE)
    out[name] = args


def _bundle(data: bytes, prefix: str, out: dict[str, list[Any]], depth: int) -> None:
    if depth > _MAX_BUNDLE_DEPTH:
        raise InputError("message", f"bundles nested deeper than {_MAX_BUNDLE_DEPTH}",
                         ErrorCode.SYNTAX)
    index = len(_BUNDLE) + 8  # skip the time tag: targets apply on arrival
    if len(data) < index:
        raise InputError("message", "bundle is truncated", ErrorCode.SYNTAX)
    while index < len(data):
        if index + 4 > len(data):
            raise InputError("message", "bundle element size is truncated", ErrorCode.SYNTAX)
        size = int.from_bytes(data[index:index + 4], "big", signed=True)
        index += 4
        if size <= 0 or size % 4 or index + size > len(data):
            raise InputError("message", f"bundle element has a bad size ({size})",
                             ErrorCode.SYNTAX)
        _element(data[index:index + size], prefix, out, depth + 1)
        index += size


def _element(data: bytes, prefix: str, out: dict[str, list[Any]], depth: int) -> None:
    if data.startswith(_BUNDLE):
        _bundle(data, prefix, out, depth)
    elif data.startswith(b"/"):
        _message(data, prefix, out)
    else:
        raise InputError("message", "not an OSC message or bundle", ErrorCode.SYNTAX)


def parse_osc_packet(
    data: bytes,
    schema: TargetSchema,
    received: float,
    source: str,
    *,
    prefix: str = DEFAULT_OSC_PREFIX,
    max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> TargetMessage:
    """Decode one OSC datagram (message or bundle) into one atomic TargetMessage."""
    if len(data) > max_bytes:
        raise InputError("message", f"too large ({len(data)} bytes; at most {max_bytes})",
                         ErrorCode.SIZE)
    prefix = prefix.rstrip("/")
    named: dict[str, list[Any]] = {}
    _element(bytes(data), prefix, named, 0)
    targets: dict[str, float] = {}
    orientations: dict[str, tuple[float, float, float, float]] = {}
    clamped: list[str] = []
    for name, args in named.items():
        field = f"{prefix}/{name}"
        if schema.is_joint(name):
            if len(args) != 1:
                raise InputError(field, f"expected 1 number (got {len(args)})", ErrorCode.TYPE)
            value = as_number(field, args[0])
            if schema.check_target(field, name, value):
                clamped.append(name)
            targets[name] = value
        elif schema.is_group(name):
            if len(args) != 4:
                raise InputError(field, f"orientation group expects 4 numbers w x y z (got "
                                        f"{len(args)})", ErrorCode.QUATERNION)
            orientations[name] = unit_quaternion(field, args)
        else:
            raise schema.unknown(field if field.isprintable() and len(field) <= 60
                                 else "OSC address", name)
    schema.check_conflicts(targets, orientations)
    return TargetMessage(targets, {}, orientations, received, source, tuple(clamped))
