"""Fault injection, wire timing and unplug/replug, seen through the vendor SDKs."""
from __future__ import annotations

import random
import time
import termios
from collections.abc import Iterator

import dynamixel_sdk as dxl
import pytest
import scservo_sdk as scs
import scservo_sdk.scservo_def as scs_def
import serial

from servoflow.drivers.wire import wire_dxl2
from servoflow.drivers.sim.emulator import EmulatedBus, FaultConfig
from servoflow.drivers.control_table import UnknownModel, get_model


SDK_TIMEOUT_MS = 250


@pytest.fixture
def p2() -> Iterator[tuple[EmulatedBus, dxl.PortHandler, dxl.Protocol2PacketHandler]]:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250"), (2, "XL430-W250"), (3, "XL430-W250")], seed=7) as bus:
        port = dxl.PortHandler(bus.port)
        # The SDK's own 34 ms reply budget is a real limit on a loaded 2-core CI box (the
        # emulator thread waits for a core): give every reply the same generous budget, so
        # only faults decide, never the host's load.
        port.setPacketTimeout = lambda _length: port.setPacketTimeoutMillis(SDK_TIMEOUT_MS)
        assert port.openPort()
        yield bus, port, dxl.PacketHandler(2.0)
        if port.is_open:
            port.closePort()


def expected_drops(seed: int, rate: float, replies: int) -> list[bool]:
    """The emulator's drop decisions, replayed: two draws per reply (drop, corrupt)."""
    rng = random.Random(seed)
    out = []
    for _ in range(replies):
        drop, _corrupt = rng.random(), rng.random()
        out.append(drop < rate)
    return out


def ping_decisions(bus: EmulatedBus, count: int) -> list[bool]:
    """Ping servo 1 ``count`` times; for each, whether the emulator dropped its reply.

    Read from the emulator's own counters after it handled each ping, never from a host
    timeout: on a loaded machine a reply that is merely late must not count as a drop."""
    ser = serial.Serial(bus.port, 1_000_000, timeout=5.0)
    out = []
    try:
        for k in range(count):
            before = bus.traffic.faults.dropped
            ser.write(wire_dxl2.ping(1))
            deadline = time.monotonic() + 5.0
            while bus.traffic.instructions < k + 1 and time.monotonic() < deadline:
                time.sleep(0.0005)
            with bus.lock:  # held while the emulator handles an instruction, fault draws included
                dropped = bus.traffic.faults.dropped > before
            if not dropped:  # its reply does arrive, however late
                assert len(ser.read(14)) == 14
            out.append(dropped)
    finally:
        ser.close()
    return out


def test_drop_rate_statistics(p2) -> None:
    bus, port, ph = p2
    port.closePort()
    bus.faults.drop_rate = 0.25
    decisions = ping_decisions(bus, 100)
    assert decisions == expected_drops(7, 0.25, 100)   # the seeded RNG decides, draw by draw
    assert 25 - 13 <= sum(decisions) <= 25 + 13         # 3 sigma of Binomial(100, 0.25)
    assert bus.traffic.faults.dropped == sum(decisions)
    # every other reply went out (counted just after its bytes are written: the last one
    # may have been read here a moment before the emulator's thread counts it)
    deadline = time.monotonic() + 2.0
    while bus.traffic.replies < 100 - sum(decisions) and time.monotonic() < deadline:
        time.sleep(0.001)
    assert bus.traffic.replies == 100 - sum(decisions)
    # ... and a dropped reply is a timeout to the SDK (its 34 ms is plenty for one that
    # is not there at all; only late replies would make this flaky, and none is asked for).
    bus.faults.drop_rate = 1.0
    assert port.openPort()
    assert ph.ping(port, 1)[1] == dxl.COMM_RX_TIMEOUT


def test_fault_draws_are_seeded() -> None:
    def dropped(seed: int) -> list[bool]:
        with EmulatedBus("dynamixel2", [(1, "XL430-W250")], seed=seed,
                         faults=FaultConfig(drop_rate=0.5)) as bus:
            return ping_decisions(bus, 20)

    assert dropped(3) == dropped(3) == expected_drops(3, 0.5, 20)
    assert dropped(3) != dropped(4)


def test_silent_servo_times_out_and_breaks_the_group(p2) -> None:
    bus, port, ph = p2
    bus.faults.silent_ids.add(2)
    assert ph.ping(port, 2)[1] == dxl.COMM_RX_TIMEOUT
    assert ph.ping(port, 3)[1] == dxl.COMM_SUCCESS
    assert ph.write1ByteTxRx(port, 2, 65, 1)[0] == dxl.COMM_RX_TIMEOUT
    assert bus.servo(2).registers["led"] == 1  # it heard the write, it just cannot answer
    group = dxl.GroupSyncRead(port, ph, 132, 4)
    for servo_id in (1, 2, 3):
        group.addParam(servo_id)
    assert group.txRxPacket() == dxl.COMM_RX_TIMEOUT
    assert not group.isAvailable(3, 132, 4)  # the SDK gives up on the whole group
    bus.faults.silent_ids.clear()
    assert group.txRxPacket() == dxl.COMM_SUCCESS


def test_missing_servo_leaves_fast_sync_read_short(p2) -> None:
    bus, port, ph = p2
    bus.faults.silent_ids.add(2)
    group = dxl.GroupSyncRead(port, ph, 132, 4)
    for servo_id in (1, 2, 3):
        group.addParam(servo_id)
    assert group.fastSyncRead() in (dxl.COMM_RX_CORRUPT, dxl.COMM_RX_TIMEOUT)


def test_corrupted_reply_is_rx_corrupt(p2) -> None:
    bus, port, ph = p2
    bus.faults.corrupt_rate = 1.0
    assert ph.ping(port, 1)[1] == dxl.COMM_RX_CORRUPT
    assert ph.read4ByteTxRx(port, 1, 132)[1] == dxl.COMM_RX_CORRUPT
    assert bus.traffic.faults.corrupted == 2
    bus.faults.corrupt_rate = 0.0
    assert ph.read4ByteTxRx(port, 1, 132)[1] == dxl.COMM_SUCCESS


def test_corrupted_feetech_reply_is_rx_corrupt() -> None:
    before = scs_def.SCS_GETEND()
    try:
        with EmulatedBus("feetech-sts", [(1, "STS3215")], faults=FaultConfig(corrupt_rate=1.0)) as bus:
            port = scs.PortHandler(bus.port)
            assert port.openPort()
            ph = scs.PacketHandler(0)
            assert ph.read2ByteTxRx(port, 1, 56)[1] == scs.COMM_RX_CORRUPT
            port.closePort()
    finally:
        scs_def.SCS_SETEND(before)


def test_hardware_error_alert_and_shutdown_until_reboot(p2) -> None:
    bus, port, ph = p2
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (dxl.COMM_SUCCESS, 0)
    bus.set_hardware_error(1, ["overheating"])  # in the default Shutdown mask (52)
    position, result, error = ph.read4ByteTxRx(port, 1, 132)
    assert (result, error) == (dxl.COMM_SUCCESS, 0x80)  # data still arrives, with Alert
    assert ph.read1ByteTxRx(port, 1, 70) == (0x04, dxl.COMM_SUCCESS, 0x80)
    assert ph.read1ByteTxRx(port, 1, 64)[0] == 0      # shut down: torque off
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (dxl.COMM_SUCCESS, 0x80)
    assert ph.read1ByteTxRx(port, 1, 64)[0] == 0      # and it stays off
    assert ph.reboot(port, 1) == (dxl.COMM_SUCCESS, 0x80)
    assert ph.read1ByteTxRx(port, 1, 70) == (0, dxl.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (dxl.COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 1, 64)[0] == 1
    # A bit outside the Shutdown mask raises the Alert but keeps torque.
    bus.servo(2).registers["torque_enable"] = 1
    bus.servo(2).set_hardware_error(1 << 3)  # motor encoder: not in mask 52
    assert ph.read1ByteTxRx(port, 2, 64) == (1, dxl.COMM_SUCCESS, 0x80)
    with pytest.raises(ValueError, match="unknown hardware error 'melting'"):
        bus.servo(2).set_hardware_error(["melting"])


def test_extra_delay_is_applied(p2) -> None:
    bus, port, ph = p2
    bus.faults.delay_s = 0.01
    start = time.monotonic()
    assert ph.ping(port, 1)[1] == dxl.COMM_SUCCESS
    assert time.monotonic() - start >= 0.01
    bus.faults.delay_s = 4 * SDK_TIMEOUT_MS / 1000  # far beyond the reply budget: a timeout
    assert ph.ping(port, 1)[1] == dxl.COMM_RX_TIMEOUT


def test_unplug_fails_the_sdk_and_replug_works_at_the_same_path(tmp_path) -> None:
    link = tmp_path / "ttyDXL"
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], link=link) as bus:
        assert bus.port == str(link) and link.is_symlink()
        port = dxl.PortHandler(str(link))
        assert port.openPort()
        ph = dxl.PacketHandler(2.0)
        assert ph.ping(port, 1)[1] == dxl.COMM_SUCCESS
        bus.unplug()
        assert not link.exists() and not bus.plugged
        # pyserial raises SerialException (an OSError) from read/write and termios.error
        # from tcflush on the hung-up tty, exactly as with a pulled USB adapter.
        with pytest.raises((OSError, termios.error)):
            ph.ping(port, 1)
        assert port.is_using  # the SDK busy flag sticks after the exception
        with pytest.raises(OSError):
            serial.Serial(str(link), 1_000_000)
        bus.replug()
        assert link.is_symlink() and bus.plugged
        fresh = dxl.PortHandler(str(link))
        assert fresh.openPort()
        assert ph.ping(fresh, 1) == (1060, dxl.COMM_SUCCESS, 0)
        fresh.closePort()
    assert not link.exists()  # stop removes the link


def test_link_refuses_to_replace_a_real_file(tmp_path) -> None:
    path = tmp_path / "ttyUSB0"
    path.write_text("not a tty")
    bus = EmulatedBus("dynamixel2", [(1, "XL430-W250")], link=path)
    with pytest.raises(FileExistsError, match=r"exists \(a file\)"):
        bus.start()
    bus.stop()
    assert path.read_text() == "not a tty"


def test_wire_timing_lower_bound_and_baud_mismatch() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=57_600, wire_timing=True) as bus:
        ser = serial.Serial(bus.port, 57_600, timeout=0.5)
        ping, reply_len = wire_dxl2.ping(1), 14
        start = time.monotonic()
        ser.write(ping)
        reply = ser.read(reply_len)
        elapsed = time.monotonic() - start
        assert len(reply) == reply_len
        # 10 request + 14 reply bytes at 10 bits/byte, plus Return Delay Time 250 x 2 us.
        assert elapsed >= (10 + 14) * 10 / 57_600 + 500e-6
        ser.close()
        # A host at the wrong speed gets nothing back (a real bus would see garbage).
        wrong = serial.Serial(bus.port, 1_000_000, timeout=0.1)
        wrong.write(ping)
        assert wrong.read(reply_len) == b""
        wrong.close()
        # The servo follows its own Baud Rate register: move it to 1M and talk at 1M.
        bus.servo(1).registers["baud_rate"] = 3
        right = serial.Serial(bus.port, 1_000_000, timeout=0.5)
        right.write(ping)
        assert len(right.read(reply_len)) == reply_len
        right.close()


def test_invalid_fault_values_are_refused() -> None:
    with pytest.raises(ValueError, match="drop_rate: 1.5"):
        EmulatedBus("dynamixel2", [(1, "XL430-W250")], faults=FaultConfig(drop_rate=1.5))
    with pytest.raises(ValueError, match="already on bus"):
        EmulatedBus("dynamixel2", [(1, "XL430-W250"), (1, "XL430-W250")])
    with pytest.raises(ValueError, match="feetech-sts servo, not dynamixel2"):
        EmulatedBus("dynamixel2", [(1, get_model("STS3215"))])
    with pytest.raises(UnknownModel, match="unknown servo model 'STS3215' in family 'dynamixel2'"):
        EmulatedBus("dynamixel2", [(1, "STS3215")])
    with pytest.raises(ValueError, match="does not support 76800"):
        EmulatedBus("dynamixel2", [(1, "XL430-W250")], baudrate=76_800)
