"""Dynamixel Protocol 2.0 wire codec: CRC-16, byte stuffing, packet encode/decode.

Pure functions over bytes (docs/design/wire-protocols.md, section 1). Unlike dynamixel-sdk 4.1.0 this codec
really stuffs what it sends (LEN and CRC computed after stuffing) and unstuffs losslessly.
Fast Sync/Bulk Read replies are not stuffed and carry a running CRC per device; see
:func:`encode_fast_status` and :func:`split_fast_status`.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from enum import IntEnum

from .wire_packets import (
    CorruptPacket,
    FastEntry,
    FastStatus,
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
    "HEADER",
    "Inst",
    "action",
    "backup",
    "bulk_read",
    "bulk_write",
    "clear",
    "crc16",
    "decode",
    "encode_fast_status",
    "encode_instruction",
    "encode_status",
    "factory_reset",
    "fast_bulk_read",
    "fast_sync_read",
    "parse_bulk_read",
    "parse_bulk_write",
    "parse_read",
    "parse_sync_read",
    "parse_sync_write",
    "parse_write",
    "ping",
    "read",
    "reboot",
    "reg_write",
    "scan",
    "split_fast_status",
    "status_size",
    "stuff",
    "sync_read",
    "sync_write",
    "SyncWriteEncoder",
    "unstuff",
    "write",
]

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
STATUS = 0x55
_PATTERN = b"\xff\xff\xfd"
_STUFFED = b"\xff\xff\xfd\xfd"
#: Longest LEN accepted by the stream parser: a garbage LEN must not swallow the stream.
MAX_LENGTH = 4096


class Inst(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    BACKUP = 0x20
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()
# Two bytes per step: a 16-bit CRC register is shifted out completely by 16 message bits,
# so the new register depends only on (register ^ next big-endian word). The 65536-entry
# table follows from the byte table by linearity (init 0, no xorout: T[a ^ b] = T[a] ^ T[b]):
# T16[hi << 8 | lo] = ((T[hi] << 8) & 0xFFFF) ^ T[T[hi] >> 8] ^ T[lo]. In pure Python this
# is about 3x faster per byte than the byte loop, which was the driver's largest single
# cost per tick (every packet is CRC'd once each way).
TABLE16 = [d ^ t for d in [((t << 8) & 0xFFFF) ^ _TABLE[t >> 8] for t in _TABLE] for t in _TABLE]
#: big-endian word unpackers by word count, for packets up to 512 bytes (longer: built per call)
_WORDS = tuple(struct.Struct(f">{n}H").unpack_from for n in range(257))


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, no reflection); ``crc`` continues a running CRC."""
    n = len(data)
    table = TABLE16
    words = _WORDS[n >> 1] if n < 514 else struct.Struct(f">{n >> 1}H").unpack_from
    for w in words(data):
        crc = table[crc ^ w]
    if n & 1:
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[(crc >> 8) ^ data[n - 1]]
    return crc


def stuff(payload: bytes) -> bytes:
    """Append FD after every FF FF FD (payload = INST/ERR .. last parameter).

    The pattern cannot overlap itself and an inserted FD cannot complete a new one, so a
    plain left-to-right replacement is exact.
    """
    return payload.replace(_PATTERN, _STUFFED)


def unstuff(payload: bytes, strict: bool = False) -> bytes:
    """Inverse of :func:`stuff` (lossless, unlike the SDK's ``removeStuffing``).

    With ``strict`` a FF FF FD not followed by the stuffing FD raises :class:`WireError`.
    """
    if strict and payload.count(_PATTERN) != payload.count(_STUFFED):
        raise WireError("FF FF FD in payload without stuffing byte", payload)
    return payload.replace(_STUFFED, _PATTERN)


def _frame(id_: int, body: bytes) -> bytes:
    if not 0 <= id_ <= 0xFE:
        raise ValueError(f"Protocol 2.0 id must be 0..254, not {id_}")
    stuffed = stuff(body)
    packet = HEADER + bytes([id_]) + (len(stuffed) + 2).to_bytes(2, "little") + stuffed
    return packet + crc16(packet).to_bytes(2, "little")


def encode_instruction(id_: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete, stuffed instruction packet."""
    return _frame(id_, bytes([instruction]) + bytes(params))


def encode_status(id_: int, error: int, params: bytes = b"") -> bytes:
    """A complete, stuffed status packet."""
    return _frame(id_, bytes([STATUS, error]) + bytes(params))


def status_size(n_params: int) -> int:
    """Bytes on the wire of an unstuffed status packet with ``n_params`` data bytes."""
    return 11 + n_params


# --- instruction builders --------------------------------------------------------


def _u16(v: int) -> bytes:
    if not 0 <= v <= 0xFFFF:
        raise ValueError(f"value {v} does not fit 16 bits")
    return v.to_bytes(2, "little")


def ping(id_: int) -> bytes:
    return encode_instruction(id_, Inst.PING)


def read(id_: int, address: int, length: int) -> bytes:
    return encode_instruction(id_, Inst.READ, _u16(address) + _u16(length))


def write(id_: int, address: int, data: bytes) -> bytes:
    return encode_instruction(id_, Inst.WRITE, _u16(address) + bytes(data))


def reg_write(id_: int, address: int, data: bytes) -> bytes:
    return encode_instruction(id_, Inst.REG_WRITE, _u16(address) + bytes(data))


def action(id_: int) -> bytes:
    return encode_instruction(id_, Inst.ACTION)


def factory_reset(id_: int, mode: int = 0xFF) -> bytes:
    """mode 0xFF all, 0x01 all but ID, 0x02 all but ID and baud."""
    return encode_instruction(id_, Inst.FACTORY_RESET, bytes([mode]))


def reboot(id_: int) -> bytes:
    return encode_instruction(id_, Inst.REBOOT)


def clear(id_: int) -> bytes:
    """Clear the multi-turn revolution count (fails while the servo moves)."""
    return encode_instruction(id_, Inst.CLEAR, b"\x01\x44\x58\x4c\x22")


def backup(id_: int, restore: bool = False) -> bytes:
    """Control Table Backup: store (default) or restore."""
    return encode_instruction(id_, Inst.BACKUP, bytes([2 if restore else 1]) + b"CTRL")


def _ids(ids: Iterable[int]) -> bytes:
    out = bytes(ids)
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate ids in {list(out)}")
    return out


def sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    return encode_instruction(BROADCAST_ID, Inst.SYNC_READ, _u16(address) + _u16(length) + _ids(ids))


def fast_sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    return encode_instruction(
        BROADCAST_ID, Inst.FAST_SYNC_READ, _u16(address) + _u16(length) + _ids(ids)
    )


def sync_write(address: int, length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
    """One packet writing ``length`` bytes at ``address`` on every (id, data)."""
    params = _u16(address) + _u16(length) + join_sync_items(length, items)
    return encode_instruction(BROADCAST_ID, Inst.SYNC_WRITE, params)


class SyncWriteEncoder:
    """Sync Writes of one fixed (address, size, ids): the every-tick goal packet.

    Equal to :func:`sync_write` byte for byte. Header, LEN and the CRC of the constant head
    (up to the data length) are computed once; a packet packs the values with one
    ``struct`` call and CRCs only the servo part. Should the data contain FF FF FD (never
    for single-turn goals, but for any value it may), the general, stuffing encoder frames
    it instead.
    """

    def __init__(self, address: int, size: int, ids: Sequence[int]) -> None:
        self._packer = SyncItemsPacker(ids, size, "little")
        self.address, self.size = address, size
        self._head = HEADER + bytes([BROADCAST_ID]) + (1 + 4 + (1 + size) * len(ids) + 2).to_bytes(2, "little") \
            + bytes([Inst.SYNC_WRITE]) + _u16(address) + _u16(size)
        self._head_crc = crc16(self._head)

    def encode(self, values: Sequence[int]) -> bytes:
        """The packet for ``values`` (unsigned raw, in id order)."""
        body = self._packer.pack(values)
        payload = self._head[7:] + body  # INST .. last parameter: what stuffing applies to
        if _PATTERN in payload:
            return encode_instruction(BROADCAST_ID, Inst.SYNC_WRITE, payload[1:])
        return self._head + body + crc16(body, self._head_crc).to_bytes(2, "little")


def _bulk_read_params(items: Iterable[tuple[int, int, int]]) -> bytes:
    params = bytearray()
    for id_, address, length in items:
        params += bytes([id_]) + _u16(address) + _u16(length)
    _ids(params[::5])
    return bytes(params)


def bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """(id, address, length) per device."""
    return encode_instruction(BROADCAST_ID, Inst.BULK_READ, _bulk_read_params(items))


def fast_bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    return encode_instruction(BROADCAST_ID, Inst.FAST_BULK_READ, _bulk_read_params(items))


def bulk_write(items: Iterable[tuple[int, int, bytes]]) -> bytes:
    """(id, address, data) per device."""
    params = bytearray()
    for id_, address, data in items:
        params += bytes([id_]) + _u16(address) + _u16(len(data)) + bytes(data)
    return encode_instruction(BROADCAST_ID, Inst.BULK_WRITE, bytes(params))


# --- instruction parameter parsers (emulator side) -------------------------------


def _need(params: bytes, n: int, what: str) -> None:
    if len(params) < n:
        raise WireError(f"{what}: {len(params)} parameter bytes, need {n}", params)


def _le(params: bytes, at: int) -> int:
    return int.from_bytes(params[at : at + 2], "little")


def parse_read(params: bytes) -> tuple[int, int]:
    """(address, length) of a Read."""
    _need(params, 4, "read")
    if len(params) != 4:
        raise WireError("read: expected 4 parameter bytes", params)
    return int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")


def parse_write(params: bytes) -> tuple[int, bytes]:
    """(address, data) of a Write / Reg Write."""
    _need(params, 3, "write")
    return int.from_bytes(params[:2], "little"), bytes(params[2:])


def parse_sync_read(params: bytes) -> tuple[int, int, list[int]]:
    """(address, length, ids) of a (Fast) Sync Read."""
    _need(params, 5, "sync read")
    return int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little"), list(params[4:])


def parse_sync_write(params: bytes) -> tuple[int, int, list[tuple[int, bytes]]]:
    """(address, length, [(id, data)]) of a Sync Write."""
    _need(params, 4, "sync write")
    address, length = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
    return address, length, split_sync_items(params[4:], length, params)


def parse_bulk_read(params: bytes) -> list[tuple[int, int, int]]:
    """[(id, address, length)] of a (Fast) Bulk Read."""
    if not params or len(params) % 5:
        raise WireError("bulk read: parameters are not a multiple of 5 bytes", params)
    return [(params[i], _le(params, i + 1), _le(params, i + 3)) for i in range(0, len(params), 5)]


def parse_bulk_write(params: bytes) -> list[tuple[int, int, bytes]]:
    """[(id, address, data)] of a Bulk Write."""
    out: list[tuple[int, int, bytes]] = []
    i = 0
    while i < len(params):
        _need(params[i:], 5, "bulk write")
        length = _le(params, i + 3)
        _need(params[i + 5 :], length, "bulk write data")
        out.append((params[i], _le(params, i + 1), bytes(params[i + 5 : i + 5 + length])))
        i += 5 + length
    if not out:
        raise WireError("bulk write: no devices", params)
    return out


# --- Fast Sync/Bulk Read replies ---------------------------------------------------


def encode_fast_status(entries: Sequence[tuple[int, int, bytes]]) -> bytes:
    """The single Fast Sync/Bulk Read reply for (id, error, data) per device.

    Not stuffed. Each device's CRC is the running CRC of the packet from the first FF up
    to its last data byte (earlier CRC fields included), with the total LEN in the header;
    the last device's CRC is the packet CRC.
    """
    if not entries:
        raise ValueError("fast status needs at least one device")
    length = 1 + sum(4 + len(data) for _id, _err, data in entries)
    packet = bytearray(HEADER + bytes([BROADCAST_ID]) + length.to_bytes(2, "little") + bytes([STATUS]))
    for id_, error, data in entries:
        packet += bytes([error, id_]) + bytes(data)
        packet += crc16(packet).to_bytes(2, "little")
    return bytes(packet)


def split_fast_status(reply: FastStatus, lengths: Sequence[int]) -> list[FastEntry]:
    """Devices of a Fast reply, given each device's data length in request order.

    Raises :class:`WireError` when the sizes disagree or a per-device CRC is wrong.
    """
    frame = reply.frame
    pos = 8
    crc = crc16(frame[:pos])
    out: list[FastEntry] = []
    for length in lengths:
        end = pos + 2 + length
        if end + 2 > len(frame):
            raise WireError(f"fast status too short for {len(lengths)} devices", frame)
        crc = crc16(frame[pos:end], crc)
        if crc != int.from_bytes(frame[end : end + 2], "little"):
            raise WireError(f"fast status: CRC of device {frame[pos + 1]} (entry {len(out)}) wrong", frame)
        out.append(FastEntry(id=frame[pos + 1], error=frame[pos], data=bytes(frame[pos + 2 : end])))
        crc = crc16(frame[end : end + 2], crc)
        pos = end + 2
    if pos != len(frame):
        raise WireError(f"fast status has {len(frame) - pos} bytes beyond {len(lengths)} devices", frame)
    return out


# --- decoding ----------------------------------------------------------------------


def decode(frame: bytes) -> Instruction | Status | FastStatus:
    """Decode one complete frame (header through CRC); :class:`WireError` if invalid."""
    frame = bytes(frame)
    if len(frame) < 10 or not frame.startswith(HEADER):
        raise WireError("not a Protocol 2.0 frame", frame)
    length = int.from_bytes(frame[5:7], "little")
    if len(frame) != 7 + length:
        raise WireError(f"LEN {length} does not match frame size {len(frame)}", frame)
    if crc16(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
        raise WireError("CRC mismatch", frame)
    return _decode_checked(frame)


def _decode_checked(frame: bytes) -> Instruction | Status | FastStatus:
    id_, body = frame[4], frame[7:-2]
    if body[0] == STATUS:
        if len(body) < 2:
            raise WireError("status packet without ERR byte", frame)
        if id_ == BROADCAST_ID:
            return FastStatus(frame)
    stuffing_ok = body.count(_PATTERN) == body.count(_STUFFED)
    params = unstuff(body)
    if params[0] == STATUS:
        return Status(id_, params[1], params[2:], stuffing_ok)
    return Instruction(id_, params[0], params[1:], stuffing_ok)


def scan(buf: bytes | bytearray, max_length: int = MAX_LENGTH) -> tuple[int, ParseResult | None]:
    """Find the next packet at the front of ``buf``.

    Returns (bytes consumed, result). (0, None) means "need more bytes"; (n, None) means
    n bytes of noise before a possible header were skipped. After a corrupt packet only
    its first byte is consumed, so a real packet hidden inside it is still found.
    """
    start = buf.find(HEADER)
    if start < 0:
        # Keep a tail that may be the start of a header split across feeds.
        keep = next((k for k in (3, 2, 1) if buf.endswith(HEADER[:k])), 0)
        return len(buf) - keep, None
    if start > 0:
        return start, None
    if len(buf) < 7:
        return 0, None
    length = int.from_bytes(buf[5:7], "little")
    if length < 3 or length > max_length:
        return 1, CorruptPacket(bytes(buf[:7]), f"implausible LEN {length}")
    total = 7 + length
    if len(buf) < total:
        return 0, None
    frame = bytes(buf[:total])
    if crc16(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
        return 1, CorruptPacket(frame, "CRC mismatch")
    try:
        return total, _decode_checked(frame)
    except WireError as exc:
        return 1, CorruptPacket(frame, exc.reason)


# --- the framing interface every wire module offers (see servoflow.drivers.families) ----


def find_packet(buf: bytes | bytearray, kind: str, max_length: int) -> tuple[int, ParseResult | None]:
    """:func:`scan` behind the common signature; ``kind`` is moot (packets say what they are)."""
    return scan(buf, max_length)


def decode_frame(frame: bytes, kind: str) -> Instruction | Status | FastStatus:
    """:func:`decode` behind the common signature."""
    return decode(frame)
