"""The emulator reproduces the documented packets byte for byte, straight over the pty.

Protocol 2.0 and 1.0 vectors are the ROBOTIS e-manual examples (docs/design/wire-protocols.md, sections 1-2,
with its two corrections); the Feetech ones are what scservo_sdk emits (section 4). Each
bus is set up like the example: XM430-W210, firmware 38, ID 1 at position 166, ID 2 at 2079.
"""
from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import serial

from servoflow.drivers.sim.emulator import EmulatedBus


def h(text: str) -> bytes:
    return bytes.fromhex(text)


class Wire:
    """Raw byte exchange with an emulated bus, like a logic analyser on the host side."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 1_000_000, timeout=0.05)

    def exchange(self, packet: bytes, expect: int, timeout: float = 1.0) -> bytes:
        """Send ``packet``; return the reply bytes once ``expect`` arrived (or after a
        short quiet period when nothing, or less, is expected)."""
        self.ser.reset_input_buffer()
        self.ser.write(packet)
        got = bytearray()
        deadline = time.monotonic() + (timeout if expect else 0.1)
        while time.monotonic() < deadline and (not expect or len(got) < expect):
            got += self.ser.read(max(1, expect - len(got)) if expect else 64)
        if expect:  # anything extra would show up within a moment
            time.sleep(0.01)
            got += self.ser.read(self.ser.in_waiting or 0)
        return bytes(got)

    def close(self) -> None:
        self.ser.close()

    def __enter__(self) -> Wire:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture
def p2_bus() -> Iterator[EmulatedBus]:
    with EmulatedBus("dynamixel2", [(1, "XM430-W210"), (2, "XM430-W210")]) as bus:
        for servo_id, position in ((1, 166), (2, 2079)):
            servo = bus.servo(servo_id)
            servo.registers["firmware_version"] = 38
            servo.registers["present_position"] = position
        yield bus


@pytest.fixture
def p2(p2_bus: EmulatedBus) -> Iterator[Wire]:
    with Wire(p2_bus.port) as wire:
        yield wire


P2_OK_ID1 = "FF FF FD 00 01 04 00 55 00 A1 0C"


@pytest.mark.parametrize(
    ("instruction", "status"),
    [
        ("FF FF FD 00 01 03 00 01 19 4E", "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"),
        ("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"),
        ("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89", P2_OK_ID1),
        ("FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC", P2_OK_ID1),
        ("FF FF FD 00 01 08 00 20 01 43 54 52 4C 16 F5", P2_OK_ID1),
    ],
    ids=["ping", "read", "write", "clear", "backup-store"],
)
def test_p2_unicast_vectors(p2: Wire, instruction: str, status: str) -> None:
    assert p2.exchange(h(instruction), len(h(status))) == h(status)


def test_p2_write_applies_goal(p2_bus: EmulatedBus, p2: Wire) -> None:
    p2.exchange(h("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89"), 11)
    assert p2_bus.servo(1).registers["goal_position"] == 512


def test_p2_reg_write_action_reset_reboot_and_restore(p2_bus: EmulatedBus, p2: Wire) -> None:
    assert p2.exchange(h("FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E"), 11) == h(P2_OK_ID1)
    servo = p2_bus.servo(1)
    assert servo.registered and servo.registers["goal_velocity"] == 0
    assert p2.exchange(h("FF FF FD 00 01 03 00 05 02 CE"), 11) == h(P2_OK_ID1)
    assert not servo.registered and servo.registers["goal_velocity"] == 200
    # Backup, change an EEPROM value, restore (the corrected 9E F5 CRC), value comes back.
    assert p2.exchange(h("FF FF FD 00 01 08 00 20 01 43 54 52 4C 16 F5"), 11) == h(P2_OK_ID1)
    servo.registers["return_delay_time"] = 7
    assert p2.exchange(h("FF FF FD 00 01 08 00 20 02 43 54 52 4C 9E F5"), 11) == h(P2_OK_ID1)
    assert servo.registers["return_delay_time"] == 250
    servo.registers["return_delay_time"] = 9
    assert p2.exchange(h("FF FF FD 00 01 04 00 06 01 A1 E6"), 11) == h(P2_OK_ID1)
    assert servo.registers["return_delay_time"] == 250 and servo.id == 1  # 0x01: all but ID
    # The reset also put the baud back to the factory 57600: the servo is deaf at 1 Mbps now.
    assert servo.baudrate == 57_600
    assert p2.exchange(h("FF FF FD 00 01 03 00 01 19 4E"), 0) == b""
    p2.ser.baudrate = 57_600
    servo.registers["torque_enable"] = 1
    assert p2.exchange(h("FF FF FD 00 01 03 00 08 2F 4E"), 11) == h(P2_OK_ID1)
    assert servo.registers["torque_enable"] == 0


def test_p2_broadcast_ping_replies_in_id_order(p2: Wire) -> None:
    expected = h("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D") + h("FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D")
    assert p2.exchange(h("FF FF FD 00 FE 03 00 01 31 42"), len(expected)) == expected


def test_p2_sync_read(p2: Wire) -> None:
    expected = h("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0") + h("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE")
    assert p2.exchange(h("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA"), len(expected)) == expected


def test_p2_sync_write_and_bulk_write_have_no_reply(p2_bus: EmulatedBus, p2: Wire) -> None:
    sync_write = h("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87")
    assert p2.exchange(sync_write, 0) == b""
    assert p2_bus.servo(1).registers["goal_position"] == 150
    assert p2_bus.servo(2).registers["goal_position"] == 170
    bulk_write = h("FF FF FD 00 FE 10 00 93 01 20 00 02 00 A0 00 02 1F 00 01 00 50 B7 68")
    assert p2.exchange(bulk_write, 0) == b""
    assert p2_bus.servo(1).registers["max_voltage_limit"] == 160
    assert p2_bus.servo(2).registers["temperature_limit"] == 80


def test_p2_bulk_read(p2_bus: EmulatedBus, p2: Wire) -> None:
    p2_bus.servo(1).pin("present_input_voltage", 119)   # 11.9 V in the example
    p2_bus.servo(2).pin("present_temperature", 36)
    expected = h("FF FF FD 00 01 06 00 55 00 77 00 C3 69") + h("FF FF FD 00 02 05 00 55 00 24 8B A9")
    request = h("FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05")
    assert p2.exchange(request, len(expected)) == expected


@pytest.fixture
def fast_bus() -> Iterator[EmulatedBus]:
    with EmulatedBus("dynamixel2", [(3, "XM430-W210"), (7, "XM430-W210"), (4, "XM430-W210")]) as bus:
        for servo_id, position in ((3, 166), (7, 2079), (4, 1023)):
            bus.servo(servo_id).registers["present_position"] = position
        yield bus


def test_p2_fast_sync_read(fast_bus: EmulatedBus) -> None:
    expected = h("FF FF FD 00 FE 19 00 55 00 03 A6 00 00 00 84 08 00 07 1F 08 00 00 16 CA 00 04 FF 03 00 00 D1 9E")
    with Wire(fast_bus.port) as wire:
        assert wire.exchange(h("FF FF FD 00 FE 0A 00 8A 84 00 04 00 03 07 04 20 F2"), len(expected)) == expected


def test_p2_fast_bulk_read(fast_bus: EmulatedBus) -> None:
    fast_bus.servo(7).pin("present_pwm", 0x01A5)
    fast_bus.servo(4).pin("present_temperature", 0x1F)
    with Wire(fast_bus.port) as wire:
        request = h("FF FF FD 00 FE 12 00 9A 03 84 00 04 00 07 7C 00 02 00 04 92 00 01 00 DA 2D")
        expected = h("FF FF FD 00 FE 14 00 55 00 03 A6 00 00 00 67 A4 00 07 A5 01 24 74 00 04 1F D9 C1")
        assert wire.exchange(request, len(expected)) == expected


def test_p2_alert_bit_and_stuffed_status(p2_bus: EmulatedBus, p2: Wire) -> None:
    read_id1 = h("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
    p2_bus.servo(1).set_hardware_error(["overload"])
    assert p2.exchange(read_id1, 15) == h("FF FF FD 00 01 08 00 55 80 A6 00 00 00 8F 7C")
    p2_bus.servo(1).clear_hardware_error()
    # Data bytes FF FF FD 00 must go out stuffed (docs/design/wire-protocols.md, section 1, stuffing example).
    p2_bus.servo(1).pin("present_position", int.from_bytes(h("FF FF FD 00"), "little", signed=True))
    expected = h("FF FF FD 00 01 09 00 55 00 FF FF FD FD 00 D8 9C")
    assert p2.exchange(read_id1, len(expected)) == expected


# --- Protocol 1.0 ------------------------------------------------------------------------


@pytest.fixture
def p1_bus() -> Iterator[EmulatedBus]:
    with EmulatedBus("dynamixel1", [(1, "AX-12A")]) as bus:
        yield bus


def test_p1_vectors(p1_bus: EmulatedBus) -> None:
    with Wire(p1_bus.port) as wire:
        servo = p1_bus.servo(1)
        assert wire.exchange(h("FF FF 01 02 01 FB"), 6) == h("FF FF 01 02 00 FC")
        servo.pin("present_temperature", 32)
        assert wire.exchange(h("FF FF 01 04 02 2B 01 CC"), 7) == h("FF FF 01 03 00 20 DB")
        assert wire.exchange(h("FF FF 01 05 03 0C 64 AA DC"), 6) == h("FF FF 01 02 00 FC")
        assert servo.registers["min_voltage_limit"] == 100 and servo.registers["max_voltage_limit"] == 170
        assert wire.exchange(h("FF FF 01 05 04 1E F4 01 E2"), 6) == h("FF FF 01 02 00 FC")
        assert servo.registers["goal_position"] != 500 and servo.registered
        assert wire.exchange(h("FF FF FE 02 05 FA"), 0) == b""
        assert servo.registers["goal_position"] == 500
        servo.set_hardware_error(["overload", "overheating"])
        assert wire.exchange(h("FF FF 01 02 01 FB"), 6) == h("FF FF 01 02 24 D8")


def test_p1_broadcast_id_write_and_reset() -> None:
    with EmulatedBus("dynamixel1", [(0, "AX-12A")]) as bus:
        with Wire(bus.port) as wire:
            assert wire.exchange(h("FF FF 00 02 06 F7"), 6) == h("FF FF 00 02 00 FD")
            assert bus.ids == [1]  # Reset restores ID 1
            bus.servo(1).registers["id"] = 0
            assert wire.exchange(h("FF FF FE 04 03 03 01 F6"), 0) == b""
            assert bus.ids == [1]


def test_p1_sync_write_and_bulk_read() -> None:
    with EmulatedBus("dynamixel1", [(0, "AX-12A"), (1, "MX-28"), (2, "MX-28")]) as bus:
        with Wire(bus.port) as wire:
            request = h("FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67")
            assert wire.exchange(request, 0) == b""
            assert bus.servo(0).registers["goal_position"] == 0x010
            assert bus.servo(0).registers["moving_speed"] == 0x150
            assert bus.servo(1).registers["goal_position"] == 0x220
            assert bus.servo(1).registers["moving_speed"] == 0x360
            # The e-manual's Bulk Read example reads 0x8000 from both: pin those readings.
            bus.servo(1).pin("goal_position", 0x8000)
            bus.servo(2).pin("present_position", 0x8000)
            expected = h("FF FF 01 04 00 00 80 7A") + h("FF FF 02 04 00 00 80 79")
            assert wire.exchange(h("FF FF FE 09 92 00 02 01 1E 02 02 24 1D"), len(expected)) == expected
            # AX firmware has no Bulk Read: it stays silent.
            assert wire.exchange(h("FF FF FE 06 92 00 02 00 24") + bytes([~(0xFE + 6 + 0x92 + 2 + 0x24) & 0xFF]), 0) == b""


# --- Feetech -------------------------------------------------------------------------------


def test_sts_vectors() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215"), (2, "STS3215")]) as bus:
        with Wire(bus.port) as wire:
            servo = bus.servo(1)
            assert wire.exchange(h("FF FF 01 02 01 FB"), 6) == h("FF FF 01 02 00 FC")
            assert wire.exchange(h("FF FF 01 04 02 03 02 F3"), 8) == h("FF FF 01 04 00 09 03 EE")  # 777 LE
            assert wire.exchange(h("FF FF 01 04 02 38 02 BE"), 8) == h("FF FF 01 04 00 00 08 F2")  # 2048
            assert wire.exchange(h("FF FF 01 04 03 28 01 CE"), 6) == h("FF FF 01 02 00 FC")
            assert servo.motion.torque
            assert wire.exchange(h("FF FF 01 05 03 2A 00 08 C4"), 6) == h("FF FF 01 02 00 FC")
            assert servo.registers["goal_position"] == 2048
            assert wire.exchange(h("FF FF 01 0A 03 29 32 64 80 00 00 E8 03 C7"), 6) == h("FF FF 01 02 00 FC")
            assert servo.registers["acceleration"] == 50
            assert servo.registers["goal_position"] == -100   # sign bit 15
            assert servo.registers["goal_speed"] == 1000
            assert servo.motion.goal == 0                     # the servo stays in its range
            assert wire.exchange(h("FF FF FE 0A 83 2A 02 01 00 08 02 FF 07 37"), 0) == b""
            assert servo.registers["goal_position"] == 2048
            assert bus.servo(2).registers["goal_position"] == 2047
            bus.servo(2).registers["present_position"] = 2047
            servo.registers["torque_enable"] = 0
            servo.registers["present_position"] = 2048
            expected = h("FF FF 01 06 00 00 08 00 00 F0") + h("FF FF 02 06 00 FF 07 00 00 F1")
            assert wire.exchange(h("FF FF FE 06 82 38 04 01 02 3A"), len(expected)) == expected


def test_scs_vectors_are_big_endian() -> None:
    with EmulatedBus("feetech-scs", [(1, "SCS0009")]) as bus:
        with Wire(bus.port) as wire:
            assert wire.exchange(h("FF FF 01 04 02 03 02 F3"), 8) == h("FF FF 01 04 00 05 04 F1")  # 1284 BE
            assert wire.exchange(h("FF FF 01 04 02 38 02 BE"), 8) == h("FF FF 01 04 00 02 00 F8")  # 512 BE
            assert wire.exchange(h("FF FF 01 05 03 2A 02 00 CA"), 6) == h("FF FF 01 02 00 FC")
            assert bus.servo(1).registers["goal_position"] == 512


def test_feetech_broadcast_ping_and_sync_read_per_family() -> None:
    """STS answers broadcast Ping and Sync Read; SCS firmware is treated as lacking both
    (as LeRobot does), unless the bus is told otherwise."""
    ping_all = h("FF FF FE 02 01 FE")
    sync_read = h("FF FF FE 05 82 38 02 01 3F")
    with EmulatedBus("feetech-sts", [(2, "STS3215"), (1, "STS3215")]) as bus, Wire(bus.port) as wire:
        expected = h("FF FF 01 02 00 FC") + h("FF FF 02 02 00 FB")
        assert wire.exchange(ping_all, len(expected)) == expected
        assert wire.exchange(sync_read, 8) == h("FF FF 01 04 00 00 08 F2")
    with EmulatedBus("feetech-scs", [(1, "SCS0009")]) as bus, Wire(bus.port) as wire:
        assert wire.exchange(ping_all, 0) == b""
        assert wire.exchange(sync_read, 0) == b""
    with EmulatedBus("feetech-scs", [(1, "SCS0009")], feetech_sync_read=True) as bus, Wire(bus.port) as wire:
        assert wire.exchange(sync_read, 8) == h("FF FF 01 04 00 02 00 F8")
