"""The emulated bus keeps who hears a packet (and its index by ID) between packets: a change
of ID or Baud Rate, however it comes, must show on the very next packet."""
from __future__ import annotations

import os
import termios
import tty
from collections.abc import Iterator
from contextlib import contextmanager

from servoflow.drivers.sim.emulator import EmulatedBus
from servoflow.drivers.wire import wire_dxl1
from servoflow.drivers.wire.codec import PacketParser
from servoflow.drivers.wire.wire_packets import Status

PING = wire_dxl1.P1Inst.PING


@contextmanager
def client(bus: EmulatedBus, speed: int = termios.B1000000) -> Iterator[int]:
    fd = os.open(bus.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        set_speed(fd, speed)
        yield fd
    finally:
        os.close(fd)


def set_speed(fd: int, speed: int) -> None:
    attrs = termios.tcgetattr(fd)
    attrs[4] = attrs[5] = speed
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


def ask(bus: EmulatedBus, fd: int, packet: bytes) -> list[int]:
    """IDs of the status packets that answer ``packet``."""
    os.write(fd, packet)
    bus.settle()
    data = b""
    try:
        while chunk := os.read(fd, 4096):
            data += chunk
    except BlockingIOError:
        pass
    return [p.id for p in PacketParser("feetech-sts", "status").feed(data) if isinstance(p, Status)]


def ping(servo_id: int) -> bytes:
    return wire_dxl1.encode_instruction(servo_id, PING)


def test_a_renumbered_servo_answers_at_its_new_id_on_the_next_packet() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215"), (2, "STS3215")]) as bus, client(bus) as fd:
        assert ask(bus, fd, ping(1)) == [1]
        assert ask(bus, fd, wire_dxl1.write(1, 5, bytes([7]))) == [1]   # answered from the old ID
        assert ask(bus, fd, ping(1)) == []
        assert ask(bus, fd, ping(7)) == [7]
        bus.servo(7).registers["id"] = 9                                  # a test setter, too
        assert ask(bus, fd, ping(7)) == [] and ask(bus, fd, ping(9)) == [9]


def test_a_reboot_brings_back_the_saved_id_at_once() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215")]) as bus, client(bus) as fd:
        servo = bus.servo(1)
        assert ask(bus, fd, wire_dxl1.write(1, 55, bytes([1]))) == [1]  # Lock: the ID is not saved
        assert ask(bus, fd, wire_dxl1.write(1, 5, bytes([3]))) == [1]
        assert ask(bus, fd, ping(3)) == [3]
        with bus.lock:
            servo.reboot()
        assert ask(bus, fd, ping(3)) == [] and ask(bus, fd, ping(1)) == [1]


def test_a_baud_change_is_heard_on_the_next_packet_and_so_is_the_port_speed() -> None:
    with EmulatedBus("feetech-sts", [(1, "STS3215"), (2, "STS3215")]) as bus, client(bus) as fd:
        code = bus.servo(2).model.baud_code(500_000)
        assert ask(bus, fd, wire_dxl1.write(2, 6, bytes([code]))) == [2]
        assert ask(bus, fd, ping(2)) == [] and ask(bus, fd, ping(1)) == [1]
        set_speed(fd, termios.B500000)
        assert ask(bus, fd, ping(2)) == [2] and ask(bus, fd, ping(1)) == []
        set_speed(fd, termios.B1000000)
        assert ask(bus, fd, ping(1)) == [1]
