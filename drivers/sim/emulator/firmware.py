"""What the servos on a bus answer to one instruction packet, per protocol family.

Each handler takes a decoded instruction and the servos that hear it and returns the status
packets they send, in the order they go on the wire. Timing and faults are the bus's job;
the control-table rules are :class:`~servoflow.drivers.sim.emulator.servo.EmulatedServo`'s.
Framing comes from ``servoflow.drivers.wire.wire_dxl2`` / ``wire_dxl1``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar, NamedTuple

from servoflow.drivers.families import family as family_entry
from servoflow.drivers.sim.emulator.servo import EmulatedServo, Outcome, ServoRules
from servoflow.drivers.wire import wire_dxl1, wire_dxl2
from servoflow.drivers.wire.wire_dxl1 import FeetechInst, P1Inst
from servoflow.drivers.wire.wire_dxl2 import Inst
from servoflow.drivers.wire.wire_packets import CorruptPacket, Instruction, ParseResult, WireError

BROADCAST_ID = 0xFE


class Reply(NamedTuple):
    """Bytes one servo puts on the wire (a named tuple: one is made for every status packet).

    ``follows``: continues the previous reply without its own return delay (the later
    devices' parts of a Fast Sync/Bulk Read reply).
    """

    servo: EmulatedServo
    data: bytes
    follows: bool = False


class Firmware(ABC):
    """Instruction handling of one protocol family, and (``rules``) how its servos treat
    writes. ``sync_read`` is for firmware that may lack Sync Read (Feetech); the others
    ignore it."""

    family: str
    rules: ClassVar[ServoRules]
    #: bytes at the front of a status packet a corruption fault leaves alone
    header_len: int
    #: Status Return Level needed for a reply to a read / to any other instruction
    srl_read: int
    srl_other: int

    def __init__(self, family: str, *, sync_read: bool | None = None) -> None:
        self.family = family
        self._index: dict[int, list[EmulatedServo]] = {}

    def handle(self, packet: ParseResult, servos: Sequence[EmulatedServo],
               index: dict[int, list[EmulatedServo]] | None = None) -> list[Reply]:
        """The replies to ``packet`` from ``servos``; ``index``: :func:`servo_index` of them,
        if the caller keeps one (it is not changed here)."""
        self._index = servo_index(servos) if index is None else index
        if isinstance(packet, CorruptPacket):
            return self.corrupt(packet, servos)
        if not isinstance(packet, Instruction):
            return []  # another device's status packet on the bus: not for us
        return self.instruction(packet, servos)

    @abstractmethod
    def instruction(self, packet: Instruction, servos: Sequence[EmulatedServo]) -> list[Reply]:
        ...

    def corrupt(self, packet: CorruptPacket, servos: Sequence[EmulatedServo]) -> list[Reply]:
        return []

    @abstractmethod
    def error_byte(self, servo: EmulatedServo, outcome: Outcome) -> int:
        ...

    @abstractmethod
    def status(self, servo: EmulatedServo, error: int, params: bytes = b"", reply_id: int | None = None) -> bytes:
        ...

    # shared helpers ------------------------------------------------------------
    def targets(self, packet_id: int) -> list[EmulatedServo]:
        """Servos an instruction to ``packet_id`` reaches; broadcast: all, in ID order."""
        if packet_id == BROADCAST_ID:
            return [s for servo_id in sorted(self._index) for s in self._index[servo_id]]
        return self.by_id(packet_id)

    def by_id(self, servo_id: int) -> list[EmulatedServo]:
        """Servos answering to ``servo_id`` (several if IDs collide, as on a real bus).

        Looked up in the index of IDs as the packet arrived, so a Sync Write that renumbers
        a servo does not make it answer twice."""
        return self._index.get(servo_id, [])

    def reply(self, servo: EmulatedServo, outcome: Outcome, params: bytes = b"", *, read: bool,
              before: tuple[int, int] | None = None) -> list[Reply]:
        """The status for ``outcome`` if the Status Return Level allows it.

        ``before``: (ID, Status Return Level) as the instruction found them. A write that
        renumbers the servo or lowers its level is still answered, from the addressed ID.
        """
        reply_id: int | None = None
        level = servo.status_return_level
        if before is not None:
            reply_id, level = before
        if level < (self.srl_read if read else self.srl_other):
            return []
        return [Reply(servo, self.status(servo, self.error_byte(servo, outcome), params, reply_id))]

    def read_reply(self, servo: EmulatedServo, address: int, length: int) -> list[Reply]:
        """:meth:`reply` to a read, in place (every servo's share of every feedback read)."""
        outcome, data = servo.host_read(address, length)
        if servo.status_return_level < self.srl_read:
            return []
        return [Reply(servo, self.status(servo, self.error_byte(servo, outcome), data))]


def servo_index(servos: Sequence[EmulatedServo]) -> dict[int, list[EmulatedServo]]:
    """ID -> the servos answering to it, in bus order."""
    index: dict[int, list[EmulatedServo]] = {}
    for s in servos:
        index.setdefault(s.id, []).append(s)
    return index


# --- Dynamixel Protocol 2.0 -----------------------------------------------------------

_P2_ERROR_NUMBER = {
    Outcome.OK: 0,
    Outcome.RESULT_FAIL: 1,
    Outcome.INSTRUCTION: 2,
    Outcome.RANGE: 4,
    Outcome.LENGTH: 5,
    Outcome.LIMIT: 6,
    Outcome.ACCESS: 7,
}
_P2_CRC_ERROR = 3
_ALERT = 0x80
_FACTORY_ALL, _FACTORY_KEEP_ID, _FACTORY_KEEP_ID_BAUD = 0xFF, 0x01, 0x02
_CLEAR_MAGIC = b"\x01\x44\x58\x4c\x22"
_BACKUP_MAGIC = b"CTRL"


class Dxl2Firmware(Firmware):
    rules = ServoRules(strict_writes=True, goal_limited=True)
    header_len = 8  # FF FF FD 00 ID LEN LEN 55
    srl_read = 1
    srl_other = 2

    def error_byte(self, servo: EmulatedServo, outcome: Outcome) -> int:
        return _P2_ERROR_NUMBER[outcome] | (_ALERT if servo.hardware_error else 0)

    def status(self, servo: EmulatedServo, error: int, params: bytes = b"", reply_id: int | None = None) -> bytes:
        return wire_dxl2.encode_status(servo.id if reply_id is None else reply_id, error, params)

    def corrupt(self, packet: CorruptPacket, servos: Sequence[EmulatedServo]) -> list[Reply]:
        # A packet with a bad CRC whose ID still reads right gets a CRC error status.
        raw = packet.raw
        if len(raw) < 8 or raw[4] == BROADCAST_ID or "CRC" not in packet.reason:
            return []
        return [r for s in self.by_id(raw[4]) for r in self._error(s, _P2_CRC_ERROR)]

    def _error(self, servo: EmulatedServo, number: int) -> list[Reply]:
        if servo.status_return_level < self.srl_other:
            return []
        err = number | (_ALERT if servo.hardware_error else 0)
        return [Reply(servo, self.status(servo, err))]

    def instruction(self, packet: Instruction, servos: Sequence[EmulatedServo]) -> list[Reply]:
        if not packet.stuffing_ok:
            # FF FF FD inside the payload without the stuffing byte: a real receiver takes
            # it for a new header and loses the packet (the dynamixel-sdk TX defect).
            return []
        inst, params, broadcast = packet.instruction, packet.params, packet.id == BROADCAST_ID
        try:
            if inst == Inst.PING:
                return [r for s in self.targets(packet.id) for r in self._ping(s)]
            if inst in (Inst.SYNC_READ, Inst.FAST_SYNC_READ):
                address, length, ids = wire_dxl2.parse_sync_read(params)
                items = [(i, address, length) for i in ids]
                return self._group_read(items, servos, fast=inst == Inst.FAST_SYNC_READ) if broadcast else []
            if inst in (Inst.BULK_READ, Inst.FAST_BULK_READ):
                items = wire_dxl2.parse_bulk_read(params)
                return self._group_read(items, servos, fast=inst == Inst.FAST_BULK_READ) if broadcast else []
            if inst == Inst.SYNC_WRITE:
                address, _length, writes = wire_dxl2.parse_sync_write(params)
                for servo_id, data in writes:
                    for s in self.by_id(servo_id):
                        s.host_write(address, data)
                return []
            if inst == Inst.BULK_WRITE:
                for servo_id, address, data in wire_dxl2.parse_bulk_write(params):
                    for s in self.by_id(servo_id):
                        s.host_write(address, data)
                return []
        except WireError:
            return []  # a malformed broadcast gets no reply from anyone
        out: list[Reply] = []
        for s in self.targets(packet.id):
            replies = self._unicast(s, inst, params, broadcast)
            if not broadcast:
                out.extend(replies)
        return out

    def _ping(self, s: EmulatedServo) -> list[Reply]:
        # Ping is answered at every Status Return Level.
        params = s.model.number.to_bytes(2, "little") + bytes([s.firmware_version])
        return [Reply(s, self.status(s, self.error_byte(s, Outcome.OK), params))]

    def _unicast(self, s: EmulatedServo, inst: int, params: bytes, broadcast: bool) -> list[Reply]:
        try:
            if inst == Inst.READ:
                if broadcast:
                    return []
                address, length = wire_dxl2.parse_read(params)
                return self.read_reply(s, address, length)
            if inst == Inst.WRITE:
                address, data = wire_dxl2.parse_write(params)
                before = (s.id, s.status_return_level)
                return self.reply(s, s.host_write(address, data), read=False, before=before)
            if inst == Inst.REG_WRITE:
                address, data = wire_dxl2.parse_write(params)
                return self.reply(s, s.reg_write(address, data), read=False)
        except WireError:
            return self.reply(s, Outcome.LENGTH, read=False)
        if inst == Inst.ACTION:
            if broadcast and not s.registered:
                return []
            return self.reply(s, s.action(), read=False)
        if inst == Inst.REBOOT:
            out = self.reply(s, Outcome.OK, read=False)  # answered before the restart
            s.reboot()
            return out
        if inst == Inst.FACTORY_RESET:
            if len(params) != 1 or params[0] not in (_FACTORY_ALL, _FACTORY_KEEP_ID, _FACTORY_KEEP_ID_BAUD):
                return self.reply(s, Outcome.RANGE, read=False)
            if broadcast and params[0] == _FACTORY_ALL:
                return []  # ignored since FW 42: it would give every servo ID 1
            out = self.reply(s, Outcome.OK, read=False)
            s.factory_reset(keep_id=params[0] != _FACTORY_ALL, keep_baud=params[0] == _FACTORY_KEEP_ID_BAUD)
            return out
        if inst == Inst.CLEAR:
            if params != _CLEAR_MAGIC:
                return self.reply(s, Outcome.RANGE, read=False)
            return self.reply(s, s.clear_multi_turn(), read=False)
        if inst == Inst.BACKUP:
            if len(params) != 5 or params[1:] != _BACKUP_MAGIC or params[0] not in (1, 2):
                return self.reply(s, Outcome.RANGE, read=False)
            return self.reply(s, s.backup(store=params[0] == 1), read=False)
        return self.reply(s, Outcome.INSTRUCTION, read=False)

    def _group_read(self, items: list[tuple[int, int, int]], servos: Sequence[EmulatedServo], *, fast: bool) -> list[Reply]:
        if not fast:
            return [r for servo_id, address, length in items for s in self.by_id(servo_id)
                    for r in self.read_reply(s, address, length)]
        return self._fast_read(items, servos)

    def _fast_read(self, items: list[tuple[int, int, int]], servos: Sequence[EmulatedServo]) -> list[Reply]:
        """One packet, ID 0xFE; each device sends its own ERR ID data CRC part in turn.

        The LEN in the header counts every listed device. A device that does not answer
        leaves its part out, so the host sees a short packet, as on a real bus.
        """
        present: list[EmulatedServo | None] = []
        entries: list[tuple[int, int, bytes]] = []
        table = max((len(s.memory) for s in servos), default=0)
        if any(length > table for _sid, _address, length in items):
            return []  # more data than any control table holds: no device can start answering
        for servo_id, address, length in items:
            found = self.by_id(servo_id)
            s = found[0] if found and found[0].status_return_level >= self.srl_read else None
            present.append(s)
            if s is None:
                entries.append((servo_id, 0, bytes(length)))
                continue
            result = s.host_read(address, length)
            data = result.data if result.outcome is Outcome.OK else bytes(length)
            entries.append((servo_id, self.error_byte(s, result.outcome), data))
        if not entries:
            return []
        frame = wire_dxl2.encode_fast_status(entries)
        out: list[Reply] = []
        pos = 0
        for k, ((_sid, _err, data), s) in enumerate(zip(entries, present)):
            end = (8 if k == 0 else pos) + 2 + len(data) + 2
            part = frame[pos:end]
            pos = end
            if s is not None:
                out.append(Reply(s, part, follows=bool(out)))
        return out


# --- Protocol 1.0 framing: Dynamixel 1.0 and Feetech -----------------------------------

_P1_BITS = {
    Outcome.OK: 0,
    Outcome.RANGE: 1 << 3,
    Outcome.ACCESS: 1 << 3,
    Outcome.LENGTH: 1 << 3,
    Outcome.LIMIT: 1 << 1,       # Angle Limit error
    Outcome.INSTRUCTION: 1 << 6,
    Outcome.RESULT_FAIL: 1 << 6,
}
_P1_CHECKSUM_BIT = 1 << 4
# Bulk Read exists on MX and X firmware only, not on AX (docs/design/wire-protocols.md, section 2).
_P1_NO_BULK_READ = frozenset({"AX-12A"})


class _FF1Firmware(Firmware):
    header_len = 5  # FF FF ID LEN ERR: never set bit 7 of ERR, the SDKs would call it noise

    def status(self, servo: EmulatedServo, error: int, params: bytes = b"", reply_id: int | None = None) -> bytes:
        return wire_dxl1.encode_status(servo.id if reply_id is None else reply_id, error, params)

    def _ping_replies(self, packet: Instruction, servos: Sequence[EmulatedServo], broadcast_ok: bool) -> list[Reply]:
        if packet.id == BROADCAST_ID and not broadcast_ok:
            return []
        return [Reply(s, self.status(s, self.error_byte(s, Outcome.OK))) for s in self.targets(packet.id)]

    def _common(self, packet: Instruction, servos: Sequence[EmulatedServo]) -> list[Reply] | None:
        """Read, Write, Reg Write, Action and Sync Write: identical in both vendors."""
        inst, params, broadcast = packet.instruction, packet.params, packet.id == BROADCAST_ID
        try:
            if inst == P1Inst.SYNC_WRITE:
                address, _length, writes = wire_dxl1.parse_sync_write(params)
                for servo_id, data in writes:
                    for s in self.by_id(servo_id):
                        s.host_write(address, data)
                return []
            if inst not in (P1Inst.READ, P1Inst.WRITE, P1Inst.REG_WRITE, P1Inst.ACTION):
                return None
            out: list[Reply] = []
            for s in self.targets(packet.id):
                if inst == P1Inst.READ:
                    replies = [] if broadcast else self.read_reply(s, *wire_dxl1.parse_read(params))
                elif inst == P1Inst.WRITE:
                    before = (s.id, s.status_return_level)
                    replies = self.reply(s, s.host_write(*wire_dxl1.parse_write(params)), read=False,
                                         before=before)
                elif inst == P1Inst.REG_WRITE:
                    replies = self.reply(s, s.reg_write(*wire_dxl1.parse_write(params)), read=False)
                else:
                    if broadcast and not s.registered:
                        continue
                    replies = self.reply(s, s.action(), read=False)
                if not broadcast:
                    out.extend(replies)
            return out
        except WireError:
            return [r for s in self.targets(packet.id) if packet.id != BROADCAST_ID
                    for r in self.reply(s, Outcome.LENGTH, read=False)]


class Dxl1Firmware(_FF1Firmware):
    # Lock (47) = 1 freezes everything but addresses 24..35 until power-off; a goal write
    # switches torque on; both position limits 0 is wheel mode (no goal check).
    rules = ServoRules(lock_spares=(24, 35), goal_limited=True, zero_limits_wheel=True, torque_on_goal=True)
    srl_read = 1
    srl_other = 2

    def error_byte(self, servo: EmulatedServo, outcome: Outcome) -> int:
        return (servo.hardware_error | _P1_BITS[outcome]) & 0x7F

    def corrupt(self, packet: CorruptPacket, servos: Sequence[EmulatedServo]) -> list[Reply]:
        raw = packet.raw
        if len(raw) < 6 or raw[2] == BROADCAST_ID or "checksum" not in packet.reason:
            return []
        out: list[Reply] = []
        for s in self.by_id(raw[2]):
            if s.status_return_level >= self.srl_other:
                out.append(Reply(s, self.status(s, self.error_byte(s, Outcome.OK) | _P1_CHECKSUM_BIT)))
        return out

    def instruction(self, packet: Instruction, servos: Sequence[EmulatedServo]) -> list[Reply]:
        inst, broadcast = packet.instruction, packet.id == BROADCAST_ID
        if inst == P1Inst.PING:
            return self._ping_replies(packet, servos, broadcast_ok=False)
        common = self._common(packet, servos)
        if common is not None:
            return common
        if inst == P1Inst.BULK_READ:
            if not broadcast:
                return []
            try:
                items = wire_dxl1.parse_bulk_read(packet.params)
            except WireError:
                return []
            return [r for servo_id, address, length in items for s in self.by_id(servo_id)
                    if s.model.name not in _P1_NO_BULK_READ for r in self.read_reply(s, address, length)]
        out: list[Reply] = []
        for s in self.targets(packet.id):
            if inst == P1Inst.RESET:
                replies = self.reply(s, Outcome.OK, read=False)
                s.factory_reset(keep_id=False, keep_baud=False)
            else:
                replies = self.reply(s, Outcome.INSTRUCTION, read=False)
            if not broadcast:
                out.extend(replies)
        return out


class FeetechFirmware(_FF1Firmware):
    """STS/SMS and SCS. Status Return Level 0 answers Ping and Read only, 1 everything.

    ``sync_read``: whether the servos answer Sync Read (0x82) and broadcast Ping. STS do;
    SCS firmware is treated as lacking both, as LeRobot does (docs/design/wire-protocols.md, section 4).
    """

    srl_read = 0
    srl_other = 1
    #: whether this firmware answers Sync Read and broadcast Ping unless told otherwise
    answers_sync_read: ClassVar[bool] = False

    def __init__(self, family: str, *, sync_read: bool | None = None) -> None:
        super().__init__(family)
        self.sync_read = self.answers_sync_read if sync_read is None else sync_read

    def error_byte(self, servo: EmulatedServo, outcome: Outcome) -> int:
        # Feetech status bits report hardware state only; a refused write is just ignored.
        return servo.hardware_error & 0x7F

    def instruction(self, packet: Instruction, servos: Sequence[EmulatedServo]) -> list[Reply]:
        inst = packet.instruction
        if inst == FeetechInst.PING:
            return self._ping_replies(packet, servos, broadcast_ok=self.sync_read)
        common = self._common(packet, servos)
        if common is not None:
            return common
        if inst == P1Inst.RESET:
            return self._factory_reset(packet)
        if inst == FeetechInst.SYNC_READ and self.sync_read and packet.id == BROADCAST_ID:
            try:
                address, length, ids = wire_dxl1.parse_sync_read(packet.params)
            except WireError:
                return []
            return [r for servo_id in ids for s in self.by_id(servo_id)
                    for r in self.read_reply(s, address, length)]
        return []  # unknown instructions are ignored

    def _factory_reset(self, packet: Instruction) -> list[Reply]:
        """RESET (0x06, no parameters, as feetech-cli sends it): answered from the old ID,
        then the whole table goes back to its factory values, ID 1 and 1 Mbps included
        (feetech-cli: "the servo returns to id 1 at 1000000 baud"). Whether a unit keeps
        its factory offset calibration is not known; the table's default is restored."""
        out: list[Reply] = []
        for s in self.targets(packet.id):
            replies = self.reply(s, Outcome.OK, read=False)
            s.factory_reset(keep_id=False, keep_baud=False)
            if packet.id != BROADCAST_ID:
                out.extend(replies)
        return out


# Feetech write rules: present = (horn - offset) modulo one turn, goals clamped into the angle
# limits, Lock = 1 only defers saving EEPROM writes.
_FEETECH_RULES = {"status_return_levels": 2, "homing_offset_sign": -1, "offset_wraps": True,
                  "goal_clamped": True, "lock_defers_saving": True}


class FeetechSTSFirmware(FeetechFirmware):
    """STS/SMS: Sync Read, broadcast Ping, Torque Enable = 128 recentres, and a goal write
    switches the output stage on (measured on an STS3215)."""

    rules = ServoRules(recentre_value=128, torque_on_goal=True, **_FEETECH_RULES)  # type: ignore[arg-type]
    answers_sync_read = True


class FeetechSCSFirmware(FeetechFirmware):
    """SCS: neither Sync Read nor broadcast Ping unless told otherwise. Whether a goal write
    switches torque on was measured on STS only, so SCS keeps torque as written."""

    rules = ServoRules(**_FEETECH_RULES)  # type: ignore[arg-type]


def firmware_for(family: str, *, feetech_sync_read: bool | None = None) -> Firmware:
    """The firmware of ``family``'s registry entry; ``feetech_sync_read`` as ``sync_read``."""
    return family_entry(family).firmware_class(family, sync_read=feetech_sync_read)
