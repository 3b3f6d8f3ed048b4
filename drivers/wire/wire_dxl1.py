"""Dynamixel Protocol 1.0 and Feetech SMS/STS/SCS wire codec (shared framing).

``FF FF ID LEN INST|ERR params ~sum`` (docs/design/wire-protocols.md, sections 2 and 4). The framing is the
same for both vendors; the instruction sets differ (Feetech has Sync Read 0x82 and its
own Reset, Protocol 1.0 has Bulk Read 0x92). Multi-byte register *values* are not
touched here: callers pack them with ``servoflow.drivers.control_table`` in the bus's byte order,
so an STS and an SCS bus never share any byte-order state.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from enum import IntEnum

from .wire_packets import (
    CorruptPacket,
    Instruction,
    ParseResult,
    Status,
    SyncItemsPacker,
    WireError,
    join_sync_items,
    split_sync_items,
)

__all__ = [
    "BROADCAST_ID",
    "FeetechInst",
    "HEADER",
    "P1Inst",
    "action",
    "bulk_read",
    "checksum",
    "decode",
    "encode_instruction",
    "encode_status",
    "parse_bulk_read",
    "parse_read",
    "parse_sync_read",
    "parse_sync_write",
    "parse_write",
    "ping",
    "read",
    "reg_write",
    "reset",
    "scan",
    "status_size",
    "sync_read",
    "sync_write",
    "SyncWriteEncoder",
    "write",
]

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE


class P1Inst(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RESET = 0x06
    SYNC_WRITE = 0x83
    BULK_READ = 0x92


class FeetechInst(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    RESET = 0x0A  # FTServo SDK "reset"; not in scservo_sdk 1.0.0
    OFFSET_CALIBRATION = 0x0B  # FTServo: set current position as centre


def checksum(body: bytes | bytearray | memoryview) -> int:
    """``~(ID + LEN + INST/ERR + params) & 0xFF``."""
    return ~sum(body) & 0xFF


def _frame(id_: int, code: int, params: bytes) -> bytes:
    if not 0 <= id_ <= 0xFE:
        raise ValueError(f"id must be 0..254, not {id_}")
    if len(params) > 253:
        raise ValueError(f"{len(params)} parameter bytes do not fit one packet (max 253)")
    body = bytes([id_, len(params) + 2, code]) + bytes(params)
    return HEADER + body + bytes([checksum(body)])


def encode_instruction(id_: int, instruction: int, params: bytes = b"") -> bytes:
    return _frame(id_, instruction, params)


def encode_status(id_: int, error: int, params: bytes = b"") -> bytes:
    return _frame(id_, error, params)


def status_size(n_params: int) -> int:
    """Bytes on the wire of a status packet with ``n_params`` data bytes."""
    return 6 + n_params


def _u8(v: int, what: str) -> int:
    if not 0 <= v <= 0xFF:
        raise ValueError(f"{what} {v} does not fit one byte")
    return v


# --- instruction builders (instruction codes are equal in both vendors) -----------


def ping(id_: int) -> bytes:
    return encode_instruction(id_, P1Inst.PING)


def read(id_: int, address: int, length: int) -> bytes:
    return encode_instruction(id_, P1Inst.READ, bytes([_u8(address, "address"), _u8(length, "length")]))


def write(id_: int, address: int, data: bytes) -> bytes:
    return encode_instruction(id_, P1Inst.WRITE, bytes([_u8(address, "address")]) + bytes(data))


def reg_write(id_: int, address: int, data: bytes) -> bytes:
    return encode_instruction(id_, P1Inst.REG_WRITE, bytes([_u8(address, "address")]) + bytes(data))


def action(id_: int = BROADCAST_ID) -> bytes:
    return encode_instruction(id_, P1Inst.ACTION)


def reset(id_: int, feetech: bool = False) -> bytes:
    """Factory reset: 0x06 on Dynamixel 1.0, 0x0A on Feetech."""
    return encode_instruction(id_, FeetechInst.RESET if feetech else P1Inst.RESET)


def sync_write(address: int, length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
    """``addr, L, [ID, L bytes]...`` to the broadcast id."""
    params = bytes([_u8(address, "address"), _u8(length, "length")]) + join_sync_items(length, items)
    return encode_instruction(BROADCAST_ID, P1Inst.SYNC_WRITE, params)


class SyncWriteEncoder:
    """Sync Writes of one fixed (address, size, ids), the every-tick goal packet, in the
    bus's ``byte_order`` (Protocol 1.0 and STS little, SCS big). Equal to
    :func:`sync_write` byte for byte; the header and the checksum's constant part are
    computed once, a packet is one ``struct`` call and one ``sum``."""

    def __init__(self, address: int, size: int, ids: Sequence[int], byte_order: str = "little") -> None:
        self._packer = SyncItemsPacker(ids, size, byte_order)
        params = 2 + (1 + size) * len(ids)
        if params > 253:
            raise ValueError(f"{params} parameter bytes do not fit one packet (max 253)")
        self._head = HEADER + bytes([BROADCAST_ID, params + 2, P1Inst.SYNC_WRITE,
                                     _u8(address, "address"), _u8(size, "length")])
        self._head_sum = sum(self._head[2:])

    def encode(self, values: Sequence[int]) -> bytes:
        """The packet for ``values`` (unsigned raw, in id order)."""
        body = self._packer.pack(values)
        return self._head + body + bytes((~(self._head_sum + sum(body)) & 0xFF,))


def sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """Feetech Sync Read (0x82): every listed servo answers with its own status packet."""
    id_bytes = bytes(ids)
    if len(set(id_bytes)) != len(id_bytes):
        raise ValueError(f"duplicate ids in {list(id_bytes)}")
    params = bytes([_u8(address, "address"), _u8(length, "length")]) + id_bytes
    return encode_instruction(BROADCAST_ID, FeetechInst.SYNC_READ, params)


def bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """Protocol 1.0 Bulk Read (MX/X only): (id, address, length) per device."""
    params = bytearray([0])
    for id_, address, length in items:
        params += bytes([_u8(length, "length"), id_, _u8(address, "address")])
    return encode_instruction(BROADCAST_ID, P1Inst.BULK_READ, bytes(params))


# --- instruction parameter parsers (emulator side) --------------------------------


def parse_read(params: bytes) -> tuple[int, int]:
    if len(params) != 2:
        raise WireError("read: expected 2 parameter bytes", params)
    return params[0], params[1]


def parse_write(params: bytes) -> tuple[int, bytes]:
    if len(params) < 2:
        raise WireError("write: needs an address and at least one data byte", params)
    return params[0], bytes(params[1:])


def parse_sync_read(params: bytes) -> tuple[int, int, list[int]]:
    if len(params) < 3:
        raise WireError("sync read: needs address, length and at least one id", params)
    return params[0], params[1], list(params[2:])


def parse_sync_write(params: bytes) -> tuple[int, int, list[tuple[int, bytes]]]:
    if len(params) < 2:
        raise WireError("sync write: needs address and length", params)
    address, length = params[0], params[1]
    return address, length, split_sync_items(params[2:], length, params)


def parse_bulk_read(params: bytes) -> list[tuple[int, int, int]]:
    """[(id, address, length)] of a Protocol 1.0 Bulk Read."""
    if len(params) < 4 or (len(params) - 1) % 3:
        raise WireError("bulk read: expected 00 then 3 bytes per device", params)
    return [(params[i + 1], params[i + 2], params[i]) for i in range(1, len(params), 3)]


# --- decoding ----------------------------------------------------------------------


def _to_packet(frame: bytes, kind: str) -> Instruction | Status:
    if kind == "status":
        return Status(frame[2], frame[4], frame[5:-1])
    return Instruction(frame[2], frame[4], frame[5:-1])


def decode(frame: bytes, kind: str = "status") -> Instruction | Status:
    """Decode one complete frame. ``kind`` ("status"/"instruction") says which it is:
    the framing itself does not tell INST from ERR."""
    frame = bytes(frame)
    if len(frame) < 6 or not frame.startswith(HEADER):
        raise WireError("not a Protocol 1.0 / Feetech frame", frame)
    if frame[3] + 4 != len(frame):
        raise WireError(f"LEN {frame[3]} does not match frame size {len(frame)}", frame)
    if checksum(frame[2:-1]) != frame[-1]:
        raise WireError("checksum mismatch", frame)
    return _to_packet(frame, kind)


def scan(buf: bytes | bytearray, kind: str = "status") -> tuple[int, ParseResult | None]:
    """Find the next packet at the front of ``buf``; same contract as ``wire_dxl2.scan``.

    Status packets with ERR bit 7 set are reported corrupt, as the vendor SDKs treat them
    as noise.
    """
    start = buf.find(HEADER)
    if start < 0:
        return (len(buf) - 1, None) if buf.endswith(b"\xff") else (len(buf), None)
    if start > 0:
        return start, None
    if len(buf) < 4:
        return 0, None
    if buf[2] == 0xFF:  # FF FF FF...: the header starts one byte later
        return 1, None
    length = buf[3]
    if length < 2:
        return 1, CorruptPacket(bytes(buf[:4]), f"implausible LEN {length}")
    total = length + 4
    if len(buf) < total:
        return 0, None
    frame = bytes(buf[:total])
    if checksum(frame[2:-1]) != frame[-1]:
        return 1, CorruptPacket(frame, "checksum mismatch")
    if kind == "status" and frame[4] & 0x80:
        return 1, CorruptPacket(frame, "ERR byte has bit 7 set")
    return total, _to_packet(frame, kind)


# --- the framing interface every wire module offers (see servoflow.drivers.families) ----


def find_packet(buf: bytes | bytearray, kind: str, max_length: int) -> tuple[int, ParseResult | None]:
    """:func:`scan` behind the common signature; ``max_length`` is moot (LEN is one byte)."""
    return scan(buf, kind)


def decode_frame(frame: bytes, kind: str) -> Instruction | Status:
    """:func:`decode` behind the common signature."""
    return decode(frame, kind)
