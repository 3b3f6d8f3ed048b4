"""Byte-exact tests of servoflow.drivers.wire.codec against the e-manual / SDK vectors
(docs/design/wire-protocols.md, sections 1, 2 and 4), round trips, stuffing and stream resync."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.drivers import control_table as tables
from servoflow.drivers.wire import wire_dxl1, wire_dxl2
from servoflow.drivers.wire.codec import (
    CorruptPacket,
    FastStatus,
    Instruction,
    PacketParser,
    Status,
    Unsupported,
    WireError,
    codec_for,
)


def h(text: str) -> bytes:
    return bytes.fromhex(text)


OK = "FF FF FD 00 01 04 00 55 00 A1 0C"  # empty OK status from ID 1


# --- Protocol 2.0 e-manual vectors -------------------------------------------------

P2_INSTRUCTIONS = [
    (wire_dxl2.ping(1), "FF FF FD 00 01 03 00 01 19 4E"),
    (wire_dxl2.ping(0xFE), "FF FF FD 00 FE 03 00 01 31 42"),
    (wire_dxl2.read(1, 132, 4), "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"),
    (wire_dxl2.write(1, 116, (512).to_bytes(4, "little")), "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89"),
    (wire_dxl2.reg_write(1, 104, (200).to_bytes(4, "little")), "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E"),
    (wire_dxl2.action(1), "FF FF FD 00 01 03 00 05 02 CE"),
    (wire_dxl2.factory_reset(1, 0x01), "FF FF FD 00 01 04 00 06 01 A1 E6"),
    (wire_dxl2.reboot(1), "FF FF FD 00 01 03 00 08 2F 4E"),
    (wire_dxl2.clear(1), "FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC"),
    (wire_dxl2.backup(1), "FF FF FD 00 01 08 00 20 01 43 54 52 4C 16 F5"),
    # the e-manual prints 92 F5 here, which is wrong
    (wire_dxl2.backup(1, restore=True), "FF FF FD 00 01 08 00 20 02 43 54 52 4C 9E F5"),
    (wire_dxl2.sync_read(132, 4, [1, 2]), "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA"),
    (
        wire_dxl2.sync_write(116, 4, [(1, (150).to_bytes(4, "little")), (2, (170).to_bytes(4, "little"))]),
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
    ),
    (wire_dxl2.bulk_read([(1, 144, 2), (2, 146, 1)]), "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05"),
    (
        wire_dxl2.bulk_write([(1, 0x20, h("A0 00")), (2, 0x1F, h("50"))]),
        "FF FF FD 00 FE 10 00 93 01 20 00 02 00 A0 00 02 1F 00 01 00 50 B7 68",
    ),
    (wire_dxl2.fast_sync_read(132, 4, [3, 7, 4]), "FF FF FD 00 FE 0A 00 8A 84 00 04 00 03 07 04 20 F2"),
    # the e-manual copies 20 F2 from the row above; DA 2D is right (and what the SDK sends)
    (
        wire_dxl2.fast_bulk_read([(3, 132, 4), (7, 124, 2), (4, 146, 1)]),
        "FF FF FD 00 FE 12 00 9A 03 84 00 04 00 07 7C 00 02 00 04 92 00 01 00 DA 2D",
    ),
]

P2_STATUSES = [
    ((1, 0, h("06 04 26")), "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"),
    ((2, 0, h("06 04 26")), "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D"),
    ((1, 0, h("A6 00 00 00")), "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"),
    ((1, 0, b""), OK),
    ((2, 0, h("1F 08 00 00")), "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE"),
    ((1, 0, h("77 00")), "FF FF FD 00 01 06 00 55 00 77 00 C3 69"),
    ((2, 0, h("24")), "FF FF FD 00 02 05 00 55 00 24 8B A9"),
    ((1, 0x80, h("A6 00 00 00")), "FF FF FD 00 01 08 00 55 80 A6 00 00 00 8F 7C"),  # Alert
    ((1, 0, h("FF FF FD 00")), "FF FF FD 00 01 09 00 55 00 FF FF FD FD 00 D8 9C"),  # stuffed
]

FAST_SYNC_REPLY = "FF FF FD 00 FE 19 00 55 00 03 A6 00 00 00 84 08 00 07 1F 08 00 00 16 CA 00 04 FF 03 00 00 D1 9E"
FAST_BULK_REPLY = "FF FF FD 00 FE 14 00 55 00 03 A6 00 00 00 67 A4 00 07 A5 01 24 74 00 04 1F D9 C1"


@pytest.mark.parametrize("built,expected", P2_INSTRUCTIONS, ids=lambda x: x if isinstance(x, str) else "")
def test_p2_instruction_vectors(built: bytes, expected: str) -> None:
    assert built == h(expected)
    decoded = wire_dxl2.decode(h(expected))
    assert isinstance(decoded, Instruction) and decoded.stuffing_ok
    assert wire_dxl2.encode_instruction(decoded.id, decoded.instruction, decoded.params) == h(expected)


@pytest.mark.parametrize("args,expected", P2_STATUSES, ids=[v for _a, v in P2_STATUSES])
def test_p2_status_vectors(args: tuple[int, int, bytes], expected: str) -> None:
    assert wire_dxl2.encode_status(*args) == h(expected)
    assert wire_dxl2.decode(h(expected)) == Status(*args)


def test_p2_alert_decodes_to_words() -> None:
    status = wire_dxl2.decode(h("FF FF FD 00 01 08 00 55 80 A6 00 00 00 8F 7C"))
    assert isinstance(status, Status)
    assert tables.get_family("dynamixel2").decode_status_error(status.error) == ("alert",)
    assert int.from_bytes(status.params, "little") == 166  # data still delivered


def test_fast_sync_read_reply() -> None:
    entries = [(3, 0, h("A6 00 00 00")), (7, 0, h("1F 08 00 00")), (4, 0, h("FF 03 00 00"))]
    assert wire_dxl2.encode_fast_status(entries) == h(FAST_SYNC_REPLY)
    reply = wire_dxl2.decode(h(FAST_SYNC_REPLY))
    assert isinstance(reply, FastStatus) and reply.error == 0
    got = wire_dxl2.split_fast_status(reply, [4, 4, 4])
    assert [(e.id, e.error, e.data) for e in got] == entries
    assert [int.from_bytes(e.data, "little") for e in got] == [166, 2079, 1023]


def test_fast_bulk_read_reply() -> None:
    entries = [(3, 0, h("A6 00 00 00")), (7, 0, h("A5 01")), (4, 0, h("1F"))]
    assert wire_dxl2.encode_fast_status(entries) == h(FAST_BULK_REPLY)
    reply = wire_dxl2.decode(h(FAST_BULK_REPLY))
    assert isinstance(reply, FastStatus)
    assert [(e.id, e.error, e.data) for e in wire_dxl2.split_fast_status(reply, [4, 2, 1])] == entries


def test_fast_reply_checks_every_device_crc() -> None:
    bad = bytearray(h(FAST_SYNC_REPLY))
    bad[14] ^= 0x01  # first device's CRC; the packet CRC is recomputed so only it is wrong
    bad[-2:] = wire_dxl2.crc16(bad[:-2]).to_bytes(2, "little")
    reply = wire_dxl2.decode(bytes(bad))
    assert isinstance(reply, FastStatus)
    with pytest.raises(WireError, match="device 3"):
        wire_dxl2.split_fast_status(reply, [4, 4, 4])
    with pytest.raises(WireError, match="beyond"):
        wire_dxl2.split_fast_status(wire_dxl2.decode(h(FAST_SYNC_REPLY)), [4, 4])  # type: ignore[arg-type]
    with pytest.raises(WireError, match="too short"):
        wire_dxl2.split_fast_status(wire_dxl2.decode(h(FAST_SYNC_REPLY)), [4, 4, 4, 4])  # type: ignore[arg-type]


def test_fast_reply_is_not_unstuffed() -> None:
    data = h("FF FF FD 00")  # would be stuffed in a normal status
    frame = wire_dxl2.encode_fast_status([(1, 0, data)])
    assert b"\xff\xff\xfd\xfd" not in frame
    reply = PacketParser("dynamixel2").feed(frame)
    assert len(reply) == 1 and isinstance(reply[0], FastStatus)
    assert wire_dxl2.split_fast_status(reply[0], [4])[0].data == data


def test_p2_parameter_parsers() -> None:
    def params(frame: str) -> bytes:
        p = wire_dxl2.decode(h(frame))
        assert isinstance(p, Instruction)
        return p.params

    assert wire_dxl2.parse_read(params(P2_INSTRUCTIONS[2][1])) == (132, 4)
    assert wire_dxl2.parse_write(params(P2_INSTRUCTIONS[3][1])) == (116, h("00 02 00 00"))
    assert wire_dxl2.parse_sync_read(params(P2_INSTRUCTIONS[11][1])) == (132, 4, [1, 2])
    assert wire_dxl2.parse_sync_write(params(P2_INSTRUCTIONS[12][1])) == (
        116, 4, [(1, h("96 00 00 00")), (2, h("AA 00 00 00"))]
    )  # fmt: skip
    assert wire_dxl2.parse_bulk_read(params(P2_INSTRUCTIONS[13][1])) == [(1, 144, 2), (2, 146, 1)]
    assert wire_dxl2.parse_bulk_write(params(P2_INSTRUCTIONS[14][1])) == [(1, 0x20, h("A0 00")), (2, 0x1F, h("50"))]
    assert wire_dxl2.parse_bulk_read(params(P2_INSTRUCTIONS[16][1])) == [(3, 132, 4), (7, 124, 2), (4, 146, 1)]
    with pytest.raises(WireError, match="multiple"):
        wire_dxl2.parse_sync_write(h("74 00 04 00 01 96 00"))
    with pytest.raises(WireError):
        wire_dxl2.parse_bulk_write(h("01 20 00 02 00 A0"))
    with pytest.raises(WireError):
        wire_dxl2.parse_read(h("84 00 04"))


def test_builders_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="expected 4"):
        wire_dxl2.sync_write(116, 4, [(1, b"\x00\x00")])
    with pytest.raises(ValueError, match="duplicate"):
        wire_dxl2.sync_read(132, 4, [1, 1])
    with pytest.raises(ValueError, match="id"):
        wire_dxl2.ping(300)
    with pytest.raises(ValueError, match="duplicate"):
        wire_dxl1.sync_write(30, 2, [(1, b"\x00\x00"), (1, b"\x00\x00")])


# --- stuffing ----------------------------------------------------------------------


def test_homing_offset_minus_131073_is_stuffed() -> None:
    data = tables.get_model("XM430-W350").encode("homing_offset", -131073)
    assert data == h("FF FF FD FF")
    packet = wire_dxl2.write(1, 20, data)
    body = h("03 14 00 FF FF FD FD FF")  # INST addr data, with the stuffing FD
    head = h("FF FF FD 00 01") + (len(body) + 2).to_bytes(2, "little") + body
    assert packet == head + wire_dxl2.crc16(head).to_bytes(2, "little")
    decoded = wire_dxl2.decode(packet)
    assert isinstance(decoded, Instruction) and decoded.params == h("14 00 FF FF FD FF")


def test_sdk_lossy_unstuff_example_round_trips() -> None:
    data = h("FF FF FD FF FD FD")
    assert wire_dxl2.unstuff(wire_dxl2.stuff(data)) == data
    status = wire_dxl2.encode_status(1, 0, data)
    assert wire_dxl2.decode(status) == Status(1, 0, data)


def test_sdk_remove_stuffing_really_is_lossy() -> None:
    """The defect our codec works around: dynamixel_sdk 4.1.0 drops a byte here."""
    from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

    packet = list(wire_dxl2.encode_status(1, 0, h("FF FF FD FF FD FD")))
    packet += [0] * 16
    Protocol2PacketHandler().removeStuffing(packet)
    length = packet[5] | packet[6] << 8
    assert bytes(packet[9 : 7 + length - 2]) != h("FF FF FD FF FD FD")


def test_sdk_unstuffed_tx_is_flagged() -> None:
    # what dynamixel_sdk 4.1.0 sends for "write FF FF FD 00 to 116" (stuffing dropped)
    head = h("FF FF FD 00 01 09 00 03 74 00 FF FF FD 00")
    frame = head + wire_dxl2.crc16(head).to_bytes(2, "little")
    assert frame[-2:] == h("C9 07")
    packet = wire_dxl2.decode(frame)
    assert isinstance(packet, Instruction) and not packet.stuffing_ok
    assert packet.params == h("74 00 FF FF FD 00")
    with pytest.raises(WireError, match="stuffing"):
        wire_dxl2.unstuff(h("03 74 00 FF FF FD 00"), strict=True)


@given(st.binary(max_size=64).map(lambda b: b.replace(b"\x00", b"\xfd")) | st.binary(max_size=64))
def test_stuff_round_trip(data: bytes) -> None:
    stuffed = wire_dxl2.stuff(data)
    assert wire_dxl2.unstuff(stuffed, strict=True) == data
    assert b"\xff\xff\xfd\x00" not in stuffed  # a header can never appear inside


def test_crc_matches_sdk() -> None:
    from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

    sdk = Protocol2PacketHandler()
    for n in range(0, 300, 7):
        data = bytes((i * 37 + n) & 0xFF for i in range(n))
        assert wire_dxl2.crc16(data) == sdk.updateCRC(0, list(data), len(data))
    assert wire_dxl2.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value


# --- Protocol 1.0 vectors ------------------------------------------------------------

P1_INSTRUCTIONS = [
    (wire_dxl1.write(1, 0x0C, h("64 AA")), "FF FF 01 05 03 0C 64 AA DC"),
    (wire_dxl1.ping(1), "FF FF 01 02 01 FB"),
    (wire_dxl1.read(1, 43, 1), "FF FF 01 04 02 2B 01 CC"),
    (wire_dxl1.write(0xFE, 3, h("01")), "FF FF FE 04 03 03 01 F6"),
    (wire_dxl1.reg_write(1, 30, (500).to_bytes(2, "little")), "FF FF 01 05 04 1E F4 01 E2"),
    (wire_dxl1.action(), "FF FF FE 02 05 FA"),
    (wire_dxl1.reset(0), "FF FF 00 02 06 F7"),
    (
        wire_dxl1.sync_write(30, 4, [(0, h("10 00 50 01")), (1, h("20 02 60 03"))]),
        "FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67",
    ),
    (wire_dxl1.bulk_read([(1, 0x1E, 2), (2, 0x24, 2)]), "FF FF FE 09 92 00 02 01 1E 02 02 24 1D"),
    (wire_dxl1.read(1, 0, 2), "FF FF 01 04 02 00 02 F6"),  # the SDK's extra model read after ping
]

P1_STATUSES = [
    ((1, 0, b""), "FF FF 01 02 00 FC"),
    ((1, 0, h("20")), "FF FF 01 03 00 20 DB"),
    ((0, 0, b""), "FF FF 00 02 00 FD"),
    ((1, 0, h("00 80")), "FF FF 01 04 00 00 80 7A"),
    ((2, 0, h("00 80")), "FF FF 02 04 00 00 80 79"),
    ((1, 0x24, b""), "FF FF 01 02 24 D8"),
]


@pytest.mark.parametrize("built,expected", P1_INSTRUCTIONS, ids=lambda x: x if isinstance(x, str) else "")
def test_p1_instruction_vectors(built: bytes, expected: str) -> None:
    assert built == h(expected)
    decoded = wire_dxl1.decode(h(expected), "instruction")
    assert isinstance(decoded, Instruction)
    assert wire_dxl1.encode_instruction(decoded.id, decoded.instruction, decoded.params) == h(expected)


@pytest.mark.parametrize("args,expected", P1_STATUSES, ids=[v for _a, v in P1_STATUSES])
def test_p1_status_vectors(args: tuple[int, int, bytes], expected: str) -> None:
    assert wire_dxl1.encode_status(*args) == h(expected)
    assert wire_dxl1.decode(h(expected)) == Status(*args)


def test_p1_error_example_words() -> None:
    status = wire_dxl1.decode(h("FF FF 01 02 24 D8"))
    assert isinstance(status, Status)
    assert tables.get_family("dynamixel1").decode_status_error(status.error) == ("overheating", "overload")


def test_p1_parameter_parsers() -> None:
    assert wire_dxl1.parse_bulk_read(h("00 02 01 1E 02 02 24")) == [(1, 0x1E, 2), (2, 0x24, 2)]
    assert wire_dxl1.parse_sync_write(h("1E 04 00 10 00 50 01 01 20 02 60 03")) == (
        30, 4, [(0, h("10 00 50 01")), (1, h("20 02 60 03"))]
    )  # fmt: skip
    assert wire_dxl1.parse_read(h("2B 01")) == (43, 1)
    assert wire_dxl1.parse_write(h("1E F4 01")) == (30, h("F4 01"))
    with pytest.raises(WireError):
        wire_dxl1.parse_bulk_read(h("00 02 01"))


# --- Feetech vectors ------------------------------------------------------------------


def test_feetech_sts_vectors() -> None:
    sts = tables.get_model("STS3215")
    c = codec_for("feetech-sts")
    assert c.ping(1) == h("FF FF 01 02 01 FB")
    assert c.encode_status(1, 0) == h("FF FF 01 02 00 FC")
    assert c.read_register(1, sts.reg("model_number")) == h("FF FF 01 04 02 03 02 F3")
    assert c.read_register(1, sts.reg("present_position")) == h("FF FF 01 04 02 38 02 BE")
    reply = c.decode(h("FF FF 01 04 00 00 08 F2"))
    assert isinstance(reply, Status) and sts.decode("present_position", reply.params) == 2048
    assert c.write_register(1, sts.reg("torque_enable"), 1) == h("FF FF 01 04 03 28 01 CE")
    assert c.write_register(1, sts.reg("goal_position"), 2048) == h("FF FF 01 05 03 2A 00 08 C4")
    # WritePosEx(pos -100, speed 1000, acc 50): acceleration .. goal_speed in one write
    block = (
        sts.encode("acceleration", 50) + sts.encode("goal_position", -100)
        + sts.encode("goal_time", 0) + sts.encode("goal_speed", 1000)
    )  # fmt: skip
    assert c.write(1, sts.reg("acceleration").address, block) == h("FF FF 01 0A 03 29 32 64 80 00 00 E8 03 C7")
    assert c.sync_write_values(sts.reg("goal_position"), {1: 2048, 2: 2047}) == h(
        "FF FF FE 0A 83 2A 02 01 00 08 02 FF 07 37"
    )
    assert c.sync_read(56, 4, [1, 2]) == h("FF FF FE 06 82 38 04 01 02 3A")
    assert wire_dxl1.parse_sync_read(h("38 04 01 02")) == (56, 4, [1, 2])


def test_feetech_scs_big_endian_in_same_process() -> None:
    sts, scs = codec_for("feetech-sts"), codec_for("feetech-scs")
    goal_scs = tables.get_model("SCS0009").reg("goal_position")
    goal_sts = tables.get_model("STS3215").reg("goal_position")
    assert scs.write_register(1, goal_scs, 512) == h("FF FF 01 05 03 2A 02 00 CA")
    # an SCS codec existing changes nothing for STS (unlike scservo_sdk's global SCS_END)
    assert sts.write_register(1, goal_sts, 2048) == h("FF FF 01 05 03 2A 00 08 C4")
    assert scs.byte_order == "big" and sts.byte_order == "little"


def test_codec_capabilities() -> None:
    p1 = codec_for("dynamixel1")
    assert not p1.has_sync_read and p1.has_bulk_read
    with pytest.raises(Unsupported, match="dynamixel1 has no Sync Read"):
        p1.sync_read(36, 2, [1, 2])
    with pytest.raises(Unsupported, match="Reboot"):
        codec_for("feetech-sts").reboot(1)
    with pytest.raises(Unsupported, match="Bulk Read"):
        codec_for("feetech-scs").bulk_read([(1, 56, 2)])
    assert codec_for("dynamixel2").reboot(1) == h("FF FF FD 00 01 03 00 08 2F 4E")
    assert codec_for("feetech-sts").factory_reset(1) == wire_dxl1.encode_instruction(1, 0x0A)
    assert codec_for("dynamixel1").factory_reset(0) == h("FF FF 00 02 06 F7")
    assert codec_for("dynamixel2").status_size(4) == 15
    assert codec_for("feetech-sts").status_size(2) == 8
    with pytest.raises(ValueError, match="family"):
        codec_for("dynamixel3")


# --- round trips (hypothesis) -------------------------------------------------------

ids = st.integers(0, 0xFE)
payloads = st.binary(max_size=40) | st.lists(st.sampled_from([0xFF, 0xFD, 0x00]), max_size=40).map(bytes)


@given(ids, st.integers(0, 0xFF).filter(lambda i: i != 0x55), payloads)
def test_p2_instruction_round_trip(id_: int, inst: int, params: bytes) -> None:
    frame = wire_dxl2.encode_instruction(id_, inst, params)
    assert wire_dxl2.decode(frame) == Instruction(id_, inst, params)


@given(st.integers(0, 0xFD), st.integers(0, 0xFF), payloads)
def test_p2_status_round_trip(id_: int, err: int, params: bytes) -> None:
    assert wire_dxl2.decode(wire_dxl2.encode_status(id_, err, params)) == Status(id_, err, params)


@given(st.lists(st.tuples(ids, st.integers(0, 0xFF), st.binary(min_size=1, max_size=8)), min_size=1, max_size=6))
def test_fast_status_round_trip(entries: list[tuple[int, int, bytes]]) -> None:
    reply = wire_dxl2.decode(wire_dxl2.encode_fast_status(entries))
    assert isinstance(reply, FastStatus)
    got = wire_dxl2.split_fast_status(reply, [len(d) for _i, _e, d in entries])
    assert [(e.id, e.error, e.data) for e in got] == entries


@given(ids, st.integers(0, 0xFF), st.binary(max_size=40))
def test_p1_round_trip(id_: int, code: int, params: bytes) -> None:
    assert wire_dxl1.decode(wire_dxl1.encode_instruction(id_, code, params), "instruction") == Instruction(
        id_, code, params
    )
    assert wire_dxl1.decode(wire_dxl1.encode_status(id_, code, params)) == Status(id_, code, params)


# --- stream parser ---------------------------------------------------------------------


def _feed_in_pieces(parser: PacketParser, data: bytes, cuts: list[int]) -> list[object]:
    out: list[object] = []
    prev = 0
    for cut in sorted(c % (len(data) + 1) for c in cuts) + [len(data)]:
        out += parser.feed(data[prev:cut])
        prev = max(prev, cut)
    return out


@settings(max_examples=60)
@given(
    st.lists(st.tuples(st.integers(0, 0xFD), st.integers(0, 0x7F), payloads), min_size=1, max_size=5),
    st.binary(max_size=20).map(lambda b: b.replace(b"\xff", b"")),
    st.lists(st.integers(0, 400), max_size=8),
)
def test_p2_parser_resyncs_after_garbage_and_split_feeds(
    packets: list[tuple[int, int, bytes]], garbage: bytes, cuts: list[int]
) -> None:
    stream = garbage + b"".join(garbage + wire_dxl2.encode_status(*p) for p in packets)
    parser = PacketParser("dynamixel2")
    got = _feed_in_pieces(parser, stream, cuts)
    assert got == [Status(*p) for p in packets]
    assert parser.discarded == len(garbage) * (len(packets) + 1) and parser.pending == 0


@settings(max_examples=60)
@given(
    st.lists(st.tuples(st.integers(0, 0xFD), st.integers(0, 0x7F), st.binary(max_size=20)), min_size=1, max_size=5),
    st.binary(max_size=20).map(lambda b: b.replace(b"\xff", b"")),
    st.lists(st.integers(0, 400), max_size=8),
)
def test_p1_parser_resyncs_after_garbage_and_split_feeds(
    packets: list[tuple[int, int, bytes]], garbage: bytes, cuts: list[int]
) -> None:
    stream = b"".join(garbage + wire_dxl1.encode_status(*p) for p in packets)
    got = _feed_in_pieces(PacketParser("feetech-sts"), stream, cuts)
    assert got == [Status(*p) for p in packets]


def test_p2_parser_reports_corrupt_then_recovers() -> None:
    good = h(P2_STATUSES[2][1])
    bad = bytearray(good)
    bad[9] ^= 0xFF
    parser = PacketParser("dynamixel2")
    out = parser.feed(bytes(bad) + b"\x00\x13" + good)
    assert isinstance(out[0], CorruptPacket) and out[0].reason == "CRC mismatch"
    assert out[1:] == [wire_dxl2.decode(good)]
    assert (parser.packets, parser.corrupt) == (1, 1)


def test_parser_finds_packet_hidden_in_corrupt_one() -> None:
    good = h(OK)
    # a truncated packet whose LEN swallows the start of the next, real one
    truncated = h("FF FF FD 00 01 08 00 55 00")
    out = PacketParser("dynamixel2").feed(truncated + good + good)
    assert out[0].__class__ is CorruptPacket
    assert [p for p in out if isinstance(p, Status)] == [Status(1, 0, b"")] * 2


def test_parser_flush_salvages_after_bogus_length() -> None:
    good = h(OK)
    parser = PacketParser("dynamixel2")
    assert parser.feed(h("FF FF FD 00 01 00 02") + good) == []  # waits for a 512-byte packet
    assert parser.pending > 0
    out = parser.flush()
    assert isinstance(out[0], CorruptPacket) and "incomplete" in out[0].reason
    assert out[1:] == [Status(1, 0, b"")] and parser.pending == 0


def test_parser_rejects_implausible_length() -> None:
    out = PacketParser("dynamixel2", max_length=256).feed(h("FF FF FD 00 01 FF FF") + h(OK))
    assert isinstance(out[0], CorruptPacket) and "LEN" in out[0].reason
    assert out[-1] == Status(1, 0, b"")


def test_p2_parser_instruction_stream_with_stuffing() -> None:
    frame = wire_dxl2.write(1, 20, h("FF FF FD FF"))
    out = _feed_in_pieces(PacketParser("dynamixel2", "instruction"), frame * 3, [1, 5, 9, 13, 30])
    assert out == [Instruction(1, 0x03, h("14 00 FF FF FD FF"))] * 3


def test_p1_parser_header_slide_and_bad_err() -> None:
    reply = h("FF FF 01 02 00 FC")
    parser = PacketParser("dynamixel1")
    assert parser.feed(b"\xff" + reply) == [Status(1, 0, b"")]
    noisy = wire_dxl1.encode_status(1, 0x80)
    out = parser.feed(noisy + reply)
    assert isinstance(out[0], CorruptPacket) and "bit 7" in out[0].reason
    assert out[-1] == Status(1, 0, b"")
    bad = bytearray(reply)
    bad[-1] ^= 1
    out = parser.feed(bytes(bad) + reply)
    assert isinstance(out[0], CorruptPacket) and out[-1] == Status(1, 0, b"")


def test_p1_parser_instruction_kind() -> None:
    parser = PacketParser("feetech-scs", "instruction")
    assert parser.feed(h("FF FF FE 06 82 38 04 01 02 3A")) == [Instruction(0xFE, 0x82, h("38 04 01 02"))]
    with pytest.raises(ValueError, match="kind"):
        PacketParser("feetech-scs", "reply")  # type: ignore[arg-type]


@settings(max_examples=80)
@given(
    st.sampled_from(["dynamixel2", "feetech-sts"]),
    st.binary(min_size=1, max_size=12),
    st.integers(2, 40),
    st.integers(1, 255),
    st.lists(st.integers(0, 60), max_size=4),
)
def test_parser_recovers_after_any_single_byte_corruption(
    family: str, data: bytes, where: int, flip: int, cuts: list[int]
) -> None:
    codec = codec_for(family)
    first, second = codec.encode_status(1, 0, data), codec.encode_status(2, 0, data)
    bad = bytearray(first)
    bad[where % len(bad)] ^= flip
    parser = PacketParser(family)
    out = _feed_in_pieces(parser, bytes(bad) + second, cuts) + parser.flush()
    assert out[-1] == Status(2, 0, data)
    assert Status(1, 0, data) not in out
    assert parser.pending == 0
