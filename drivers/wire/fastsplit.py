"""Fast path for the every-tick group read: split a complete burst of equal-size replies.

A sync read of N servos brings N status packets of the same size back to back, in the
order the instruction listed the ids (each servo answers in its turn on the half-duplex
line). When the whole expected byte count has arrived (the normal case), one splitter per
(ids, size) -- built once, cached by the driver -- checks the burst and slices it:

* every constant byte of every frame (header, id, LEN, INST; the ERR flag bit where the
  framing has one) in three C-level operations: the burst as one integer, AND a mask,
  compare with the expected integer;
* every checksum / CRC, per frame;
* then slices ERR and data out at fixed offsets.

Anything unusual -- a missing or extra byte, a stuffed Protocol 2.0 payload (longer frame),
a bad checksum, an unexpected id or order -- returns None and the caller falls back to the
general parser (the SDK's ``rxPacket`` or :class:`servoflow.drivers.wire.codec.PacketParser`), so
the fast path never decides anything the general one would decide differently.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from servoflow.drivers.wire.wire_dxl2 import BROADCAST_ID as P2_BROADCAST
from servoflow.drivers.wire.wire_dxl2 import HEADER as P2_HEADER
from servoflow.drivers.wire.wire_dxl2 import STATUS as P2_STATUS
from servoflow.drivers.wire.wire_dxl2 import TABLE16, crc16

Replies = tuple[dict[int, bytes], dict[int, int]]  # ({id: data}, {id: ERR byte}), as _sync_read returns


def keep_in_order(order: Mapping[int, int], servo_id: int, *accepted: dict[int, Any]) -> int:
    """Make room for a group-read reply from ``servo_id`` (``order``: id -> its place in the
    instruction); returns how many replies taken so far turned out stale and were dropped.

    The servos of one Sync/Bulk Read answer one after another in the instruction's order, so
    a reply from an id at or after this one's place that came *before* it cannot belong to
    this round: it is a late reply of an earlier transaction (e.g. the last servo of the
    previous round) and is dropped from every map in ``accepted`` (the general parsers'
    per-id results), as is an earlier reply from the same id.
    """
    place = order[servo_id]
    stale = [i for i in accepted[0] if order[i] >= place]
    for i in stale:
        for m in accepted:
            m.pop(i, None)
    return len(stale)


class _Burst:
    """Common part: the constant-byte template and the frame offsets."""

    def __init__(self, ids: Sequence[int], size: int, step: int, err_at: int, data_at: int,
                 head: int = 0) -> None:
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate ids in {list(ids)}")
        self.ids = tuple(ids)
        self.size = size
        self.step = step  # bytes per servo; the servos' parts start after ``head`` bytes
        self.length = head + step * len(ids)
        self._starts = range(head, self.length, step)
        self._mask = bytearray(self.length)
        self._expect = bytearray(self.length)
        self._err_at = err_at  # offsets of ERR and of the data in a frame
        self._data_at = data_at

    def _constant(self, at: int, value: bytes, mask: bytes | None = None) -> None:
        self._expect[at : at + len(value)] = value
        self._mask[at : at + len(value)] = mask if mask is not None else b"\xff" * len(value)

    def _freeze(self) -> None:
        self._mask_int = int.from_bytes(self._mask, "big")
        self._expect_int = int.from_bytes(self._expect, "big")
        self._frames = tuple(zip(self.ids, self._starts))

    def _template_ok(self, buf: bytes) -> bool:
        return len(buf) == self.length and int.from_bytes(buf, "big") & self._mask_int == self._expect_int

    def _slices(self, buf: bytes) -> Replies:
        err, first, last = self._err_at, self._data_at, self._data_at + self.size
        return ({i: buf[k + first : k + last] for i, k in self._frames},
                {i: buf[k + err] for i, k in self._frames})


class P1Burst(_Burst):
    """``FF FF ID LEN ERR data CHK`` per servo (Protocol 1.0 and Feetech). ERR bit 7 is
    never set in a status packet, so it is part of the template."""

    def __init__(self, ids: Sequence[int], size: int) -> None:
        super().__init__(ids, size, 6 + size, 4, 5)
        for servo_id, k in zip(self.ids, self._starts):
            self._constant(k, bytes([0xFF, 0xFF, servo_id, size + 2]))
            self._constant(k + 4, b"\x00", b"\x80")
        self._freeze()
        self._sums = tuple(slice(k + 2, k + self.step) for k in self._starts)

    def split(self, buf: bytes) -> Replies | None:
        if not self._template_ok(buf):
            return None
        for frame in self._sums:  # ~(ID + LEN + ERR + data) == CHK  <=>  the sum with CHK is 0xFF
            if sum(buf[frame]) & 0xFF != 0xFF:
                return None
        return self._slices(buf)


class P2Burst(_Burst):
    """``FF FF FD 00 ID LEN_L LEN_H 55 ERR data CRC_L CRC_H`` per servo, unstuffed.

    The CRC (init 0, no xorout) is linear, and leading zero bytes leave a zero-init CRC at
    zero, so CRC(frame) = CRC(its first 8 bytes followed by zeros) ^ CRC(ERR + data): the
    first part is a constant per frame, so only ERR + data are CRC'd per tick.
    """

    def __init__(self, ids: Sequence[int], size: int) -> None:
        super().__init__(ids, size, 11 + size, 8, 9)
        length = (size + 4).to_bytes(2, "little")
        zeros = bytes(1 + size)
        crcs = []
        for servo_id, k in zip(self.ids, self._starts):
            head = P2_HEADER + bytes([servo_id]) + length + bytes([P2_STATUS])
            self._constant(k, head)
            crcs.append((k, crc16(head + zeros)))
        self._freeze()
        self._crcs = tuple(crcs)

    def split(self, buf: bytes) -> Replies | None:
        if not self._template_ok(buf):
            return None
        end = self.step - 2
        for k, head_crc in self._crcs:
            if head_crc ^ crc16(buf[k + 8 : k + end]) != buf[k + end] | buf[k + end + 1] << 8:
                return None
        return self._slices(buf)


class FastBurst(_Burst):
    """A whole Fast Sync Read reply: ``FF FF FD 00 FE LEN_L LEN_H 55`` then per device
    ``ERR ID data CRC_L CRC_H``, each CRC the running CRC of the frame so far (earlier CRC
    fields included; never stuffed). The same checks as ``wire_dxl2.split_fast_status``,
    plus the ids and their order."""

    def __init__(self, ids: Sequence[int], size: int) -> None:
        super().__init__(ids, size, 4 + size, 0, 2, head=8)
        head = P2_HEADER + bytes([P2_BROADCAST]) + (1 + self.step * len(ids)).to_bytes(2, "little") + bytes([P2_STATUS])
        self._constant(0, head)
        for servo_id, k in zip(self.ids, self._starts):
            self._constant(k + 1, bytes([servo_id]))
        self._freeze()
        self._head_crc = crc16(head)

    def split(self, buf: bytes) -> Replies | None:
        if not self._template_ok(buf):
            return None
        crc = self._head_crc
        end = 2 + self.size
        table = TABLE16
        for _id, k in self._frames:
            crc = crc16(buf[k : k + end], crc)
            if crc != buf[k + end] | buf[k + end + 1] << 8:
                return None
            # the running CRC goes on over the two CRC bytes: one 16-bit table step
            crc = table[crc ^ ((crc & 0xFF) << 8 | crc >> 8)]
        return self._slices(buf)
