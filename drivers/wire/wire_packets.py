"""Decoded packet values shared by the Protocol 2.0 and Protocol 1.0/Feetech codecs.

Pure data: what an instruction or status packet says once its framing, checksum and
stuffing are dealt with, the error raised for a frame that cannot be decoded, the marker
the stream parser emits for a corrupt packet, and the (id, data) block layout that Sync
Write uses in every family. No I/O, no state.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Union

from servoflow.drivers.errors import ServoflowError

__all__ = [
    "CorruptPacket",
    "FastEntry",
    "FastStatus",
    "Instruction",
    "Packet",
    "ParseResult",
    "Status",
    "SyncItemsPacker",
    "WireError",
    "join_sync_items",
    "split_sync_items",
]


class WireError(ServoflowError, ValueError):
    """A frame or parameter block is malformed; ``reason`` says how."""

    def __init__(self, reason: str, frame: bytes = b"") -> None:
        shown = f" [{frame.hex(' ')}]" if frame else ""
        super().__init__(f"{reason}{shown}")
        self.reason = reason
        self.frame = frame


@dataclass(frozen=True, slots=True)
class Instruction:
    """An instruction packet: ``params`` are unstuffed (Protocol 2.0)."""

    id: int
    instruction: int
    params: bytes = b""
    #: False when a Protocol 2.0 payload held FF FF FD without the stuffing FD (the
    #: dynamixel-sdk 4.1.0 TX defect); params are then taken as they arrived.
    stuffing_ok: bool = True


@dataclass(frozen=True, slots=True)
class Status:
    """A status (reply) packet. ``error`` is the ERR byte as sent."""

    id: int
    error: int
    params: bytes = b""
    stuffing_ok: bool = True


@dataclass(frozen=True, slots=True)
class FastEntry:
    """One device's part of a Fast Sync/Bulk Read reply."""

    id: int
    error: int
    data: bytes


@dataclass(frozen=True, slots=True)
class FastStatus:
    """A Protocol 2.0 Fast Sync/Bulk Read reply (ID 0xFE, never stuffed).

    Its split into devices depends on the requested lengths, so it is kept whole;
    ``servoflow.drivers.wire.wire_dxl2.split_fast_status`` checks every per-device CRC.
    """

    frame: bytes

    @property
    def error(self) -> int:
        """The packet's ERR field, which is the first device's ERR."""
        return self.frame[8]


@dataclass(frozen=True, slots=True)
class CorruptPacket:
    """A header was found but the packet failed its checks (checksum, length...)."""

    raw: bytes
    reason: str


Packet = Union[Instruction, Status, FastStatus]
ParseResult = Union[Instruction, Status, FastStatus, CorruptPacket]


def join_sync_items(length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
    """``[ID, length data bytes]...`` for a Sync Write; rejects wrong sizes and repeats."""
    out = bytearray()
    seen: set[int] = set()
    for id_, data in items:
        if len(data) != length:
            raise ValueError(f"sync write id {id_}: {len(data)} bytes, expected {length}")
        if id_ in seen:
            raise ValueError(f"sync write: duplicate id {id_}")
        seen.add(id_)
        out += bytes([id_]) + bytes(data)
    return bytes(out)


class SyncItemsPacker:
    """``[ID, value]...`` of one fixed id list with one ``struct`` call per packet.

    The every-tick Sync Write carries the same ids each tick; only the values change.
    Values are unsigned raw register contents of ``size`` (1, 2 or 4) bytes in
    ``byte_order``; one that does not fit raises :class:`ValueError`.
    """

    _CODES = {1: "B", 2: "H", 4: "I"}

    def __init__(self, ids: Sequence[int], size: int, byte_order: str = "little") -> None:
        if len(set(ids)) != len(ids):
            raise ValueError(f"sync write: duplicate ids in {list(ids)}")
        if size not in self._CODES or byte_order not in ("little", "big"):
            raise ValueError(f"no packer for {size}-byte {byte_order}-endian values")
        self.ids = tuple(ids)
        self.size = size
        self._struct = struct.Struct(("<" if byte_order == "little" else ">") + ("B" + self._CODES[size]) * len(ids))
        self._args: list[int] = [0] * (2 * len(ids))
        self._args[0::2] = self.ids

    def pack(self, values: Sequence[int]) -> bytes:
        if len(values) != len(self.ids):
            raise ValueError(f"sync write: {len(values)} values for {len(self.ids)} ids")
        args = self._args
        args[1::2] = values
        try:
            return self._struct.pack(*args)
        except struct.error as exc:
            raise ValueError(f"sync write: a value does not fit {self.size} bytes ({exc})") from None


def split_sync_items(body: bytes, length: int, params: bytes) -> list[tuple[int, bytes]]:
    """Inverse of :func:`join_sync_items`; ``params`` (the whole block) for the error."""
    step = length + 1
    if length == 0 or not body or len(body) % step:
        raise WireError(f"sync write: {len(body)} data bytes is not a multiple of {step}", params)
    return [(body[i], bytes(body[i + 1 : i + step])) for i in range(0, len(body), step)]
