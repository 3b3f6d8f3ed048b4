"""Wire codecs for every servo protocol family, behind one facade. Pure: no I/O.

- :class:`PacketParser` finds packets in a byte stream fed in arbitrary pieces (the
  emulator parses instructions with it, the drivers parse status packets), resyncs after
  noise and reports corrupt packets as :class:`CorruptPacket` items.
- :func:`codec_for` gives a :class:`Codec` per family that builds instruction and status
  packets and packs register values in that bus's byte order (an instance attribute, so
  STS and SCS buses coexist in one process).

The framing details live in ``wire_dxl2`` (Protocol 2.0: CRC, stuffing, fast replies) and
``wire_dxl1`` (Protocol 1.0 and Feetech); both are importable directly for the pure
functions (``crc16``, ``stuff``/``unstuff``, ``checksum``...).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from types import ModuleType
from typing import Literal

from servoflow.drivers import families
from servoflow.drivers.control_table import ByteOrder, Register, get_family, get_model, pack_value
from servoflow.drivers.errors import ServoflowError

from . import wire_dxl1, wire_dxl2
from .wire_packets import (
    CorruptPacket,
    FastEntry,
    FastStatus,
    Instruction,
    Packet,
    ParseResult,
    Status,
    WireError,
)

__all__ = [
    "Codec",
    "CorruptPacket",
    "Dxl1Codec",
    "Dxl2Codec",
    "FastEntry",
    "FastStatus",
    "FeetechCodec",
    "Instruction",
    "Kind",
    "Packet",
    "PacketParser",
    "ParseResult",
    "Status",
    "Unsupported",
    "WireError",
    "codec_for",
    "goal_write_bytes",
]

Kind = Literal["status", "instruction"]


class Unsupported(ServoflowError, NotImplementedError):
    """The protocol family has no such instruction (e.g. Sync Read on Protocol 1.0)."""

    def __init__(self, family: str, what: str) -> None:
        super().__init__(f"{family} has no {what}")
        self.family = family
        self.what = what


class PacketParser:
    """Incremental packet finder for one family's framing.

    ``feed(data)`` returns every complete packet (or :class:`CorruptPacket`) now
    available, keeping partial input for the next call. Bytes that are not part of any
    packet are dropped and counted in ``discarded``. ``kind`` matters for the
    Protocol 1.0 / Feetech framing, which cannot tell an instruction from a status by
    itself; Protocol 2.0 packets are self-describing.
    """

    def __init__(
        self, family: str, kind: Kind = "status", *, max_length: int = wire_dxl2.MAX_LENGTH
    ) -> None:
        self._framing = families.family(family).framing_module
        if kind not in ("status", "instruction"):
            raise ValueError(f"kind must be 'status' or 'instruction', not {kind!r}")
        self.family = family
        self.kind: Kind = kind
        self.max_length = max_length
        self._buf = bytearray()
        self.packets = 0
        self.corrupt = 0
        self.discarded = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[ParseResult]:
        self._buf += data
        out: list[ParseResult] = []
        find = self._framing.find_packet
        while self._buf:
            used, item = find(self._buf, self.kind, self.max_length)
            if used == 0:
                break
            del self._buf[:used]
            if item is None:
                self.discarded += used
            elif isinstance(item, CorruptPacket):
                self.corrupt += 1
                self.discarded += used
                out.append(item)
            else:
                self.packets += 1
                out.append(item)
        return out

    @property
    def pending(self) -> int:
        """Bytes buffered waiting for the rest of a packet."""
        return len(self._buf)

    def pending_bytes(self) -> bytes:
        return bytes(self._buf)

    def flush(self) -> list[ParseResult]:
        """End of input (e.g. a reply timeout): report the buffered partial packet as
        corrupt and salvage any complete packet behind it. Leaves the buffer empty.

        A garbage header with a large LEN makes ``feed`` wait for bytes that never come;
        only the caller knows no more are coming, so it calls this.
        """
        out: list[ParseResult] = []
        header = self._framing.HEADER
        while self._buf:
            if self._buf.startswith(header) and len(self._buf) > len(header):
                self.corrupt += 1
                out.append(CorruptPacket(bytes(self._buf), "incomplete packet"))
            del self._buf[:1]
            self.discarded += 1
            out += self.feed(b"")
        return out

    def reset(self) -> None:
        """Forget buffered input (after a timeout: a partial reply is never completed)."""
        self._buf.clear()


class Codec:
    """Instruction/status building for one family; value packing in its byte order.

    The framing functions come from the family's wire module (``wire_dxl2`` or
    ``wire_dxl1``); subclasses add what only their family has. Instructions a family
    lacks raise :class:`Unsupported`; the ``has_*`` flags say so up front, so drivers
    pick the best read strategy without try/except.
    """

    family: str
    byte_order: ByteOrder
    has_sync_read: bool = False
    has_bulk_read: bool = False
    has_fast_read: bool = False
    has_reboot: bool = False

    def __init__(self, family: str, framing: ModuleType) -> None:
        fam = get_family(family)
        self.family = family
        self.byte_order = fam.byte_order
        self.broadcast_id = fam.broadcast_id
        self.max_id = fam.max_id
        self._framing = framing

    def encode_instruction(self, id_: int, instruction: int, params: bytes = b"") -> bytes:
        return self._framing.encode_instruction(id_, instruction, params)  # type: ignore[no-any-return]

    def encode_status(self, id_: int, error: int, params: bytes = b"") -> bytes:
        return self._framing.encode_status(id_, error, params)  # type: ignore[no-any-return]

    def decode(self, frame: bytes, kind: Kind = "status") -> Packet:
        """One complete frame; :class:`WireError` when it is not valid."""
        return self._framing.decode_frame(frame, kind)  # type: ignore[no-any-return]

    def status_size(self, n_params: int) -> int:
        """Bytes on the wire of a status with ``n_params`` data bytes (no stuffing)."""
        return self._framing.status_size(n_params)  # type: ignore[no-any-return]

    def parser(self, kind: Kind = "status") -> PacketParser:
        return PacketParser(self.family, kind)

    # instructions every family has ---------------------------------------------
    def ping(self, id_: int) -> bytes:
        return self._framing.ping(id_)  # type: ignore[no-any-return]

    def read(self, id_: int, address: int, length: int) -> bytes:
        return self._framing.read(id_, address, length)  # type: ignore[no-any-return]

    def write(self, id_: int, address: int, data: bytes) -> bytes:
        return self._framing.write(id_, address, data)  # type: ignore[no-any-return]

    def reg_write(self, id_: int, address: int, data: bytes) -> bytes:
        return self._framing.reg_write(id_, address, data)  # type: ignore[no-any-return]

    def action(self, id_: int) -> bytes:
        return self._framing.action(id_)  # type: ignore[no-any-return]

    def sync_write(self, address: int, length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
        """ONE broadcast packet writing ``length`` bytes at ``address`` per (id, data)."""
        return self._framing.sync_write(address, length, items)  # type: ignore[no-any-return]

    def factory_reset(self, id_: int) -> bytes:
        return self._framing.reset(id_)  # type: ignore[no-any-return]

    # instructions only some families have --------------------------------------------
    def sync_read(self, address: int, length: int, ids: Iterable[int]) -> bytes:
        raise Unsupported(self.family, "Sync Read")

    def bulk_read(self, items: Iterable[tuple[int, int, int]]) -> bytes:
        raise Unsupported(self.family, "Bulk Read")

    def reboot(self, id_: int) -> bytes:
        raise Unsupported(self.family, "Reboot")

    # register-level helpers ------------------------------------------------------
    def pack(self, register: Register, value: int) -> bytes:
        """Wire bytes of ``value`` for ``register`` in this bus's byte order."""
        return pack_value(register, value, self.byte_order)

    def read_register(self, id_: int, register: Register) -> bytes:
        return self.read(id_, register.address, register.size)

    def write_register(self, id_: int, register: Register, value: int) -> bytes:
        return self.write(id_, register.address, self.pack(register, value))

    def sync_write_values(self, register: Register, values: Mapping[int, int]) -> bytes:
        """ONE sync write of ``register`` for every id -> value."""
        return self.sync_write(
            register.address, register.size, [(i, self.pack(register, v)) for i, v in values.items()]
        )


class Dxl2Codec(Codec):
    """Dynamixel Protocol 2.0 (adds Reboot, Bulk Write and the Fast reads)."""

    has_sync_read = has_bulk_read = has_fast_read = has_reboot = True

    def __init__(self, family: str = "dynamixel2") -> None:
        super().__init__(family, wire_dxl2)

    def factory_reset(self, id_: int, mode: int = 0xFF) -> bytes:
        """mode 0xFF all, 0x01 all but ID, 0x02 all but ID and baud."""
        return wire_dxl2.factory_reset(id_, mode)

    def reboot(self, id_: int) -> bytes:
        return wire_dxl2.reboot(id_)

    def sync_read(self, address: int, length: int, ids: Iterable[int]) -> bytes:
        return wire_dxl2.sync_read(address, length, ids)

    def bulk_read(self, items: Iterable[tuple[int, int, int]]) -> bytes:
        return wire_dxl2.bulk_read(items)

    def bulk_write(self, items: Iterable[tuple[int, int, bytes]]) -> bytes:
        return wire_dxl2.bulk_write(items)

    def fast_sync_read(self, address: int, length: int, ids: Iterable[int]) -> bytes:
        return wire_dxl2.fast_sync_read(address, length, ids)

    def fast_bulk_read(self, items: Iterable[tuple[int, int, int]]) -> bytes:
        return wire_dxl2.fast_bulk_read(items)

    def encode_fast_status(self, entries: Sequence[tuple[int, int, bytes]]) -> bytes:
        return wire_dxl2.encode_fast_status(entries)

    def split_fast_status(self, reply: FastStatus, lengths: Sequence[int]) -> list[FastEntry]:
        return wire_dxl2.split_fast_status(reply, lengths)


class Dxl1Codec(Codec):
    """Dynamixel Protocol 1.0 (no Sync Read; Bulk Read on MX only; no Reboot)."""

    has_bulk_read = True

    def __init__(self, family: str = "dynamixel1") -> None:
        super().__init__(family, wire_dxl1)

    def bulk_read(self, items: Iterable[tuple[int, int, int]]) -> bytes:
        return wire_dxl1.bulk_read(items)


class FeetechCodec(Codec):
    """Feetech STS/SMS (little-endian) or SCS (big-endian), chosen per instance."""

    has_sync_read = True

    def __init__(self, family: str = "feetech-sts") -> None:
        super().__init__(family, wire_dxl1)

    def factory_reset(self, id_: int) -> bytes:
        return wire_dxl1.reset(id_, feetech=True)

    def sync_read(self, address: int, length: int, ids: Iterable[int]) -> bytes:
        return wire_dxl1.sync_read(address, length, ids)


def codec_for(family: str) -> Codec:
    """A new codec for ``family`` (its registry entry's codec class)."""
    return families.family(family).codec_class(family)  # type: ignore[call-arg]


def goal_write_bytes(family: str, servos: int) -> int:
    """Bytes on the wire of one Goal Position sync write to ``servos`` servos of the family's
    default model (14 + 5N on Protocol 2.0, 8 + 3N on the 1.0 framing)."""
    goal = get_model(families.family(family).default_model, family).reg("goal_position")
    codec = codec_for(family)
    return len(codec.sync_write(goal.address, goal.size, [(i, bytes(goal.size)) for i in range(servos)]))
