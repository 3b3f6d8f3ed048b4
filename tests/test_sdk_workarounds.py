"""Each vendor-SDK defect our drivers work around (docs/design/wire-protocols.md, section 5), proven on the
byte-level emulator. Where cheap, the test first shows the defect with the bare SDK, then
that our driver does not have it."""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import scservo_sdk
from dynamixel_sdk import PortHandler, Protocol2PacketHandler
from scservo_sdk import scservo_def

from servoflow.drivers.bus import open_bus
from servoflow.drivers.sim.emulator import EmulatedBus
from servoflow.drivers.errors import BusTimeout, PortGone
from servoflow.drivers.protocols.transport import Timing, default_latency_s, ftdi_latency_ms

HOMING = 20  # X series Homing Offset address


def host_packets(emu: EmulatedBus) -> list[bytes]:
    return [r.data for r in emu.traffic.log if r.direction == "host"]


def wait_for(predicate, timeout: float = 2.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.002)


# --- Protocol 2.0 TX byte stuffing -----------------------------------------------------


def test_p2_payload_with_header_pattern_is_stuffed() -> None:
    """Homing Offset -131073 = FF FF FD FF: the SDK sends it unstuffed, we stuff it."""
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")]) as emu:
        # The defect: the SDK's txPacket ignores addStuffing's result.
        port = PortHandler(emu.port)
        assert port.openPort()
        ph = Protocol2PacketHandler()
        ph.write4ByteTxRx(port, 1, HOMING, (-131073) & 0xFFFFFFFF)
        port.closePort()
        wait_for(lambda: len(host_packets(emu)) >= 1)
        sdk_packet = host_packets(emu)[-1]
        assert b"\xff\xff\xfd\xff" in sdk_packet and b"\xff\xff\xfd\xfd" not in sdk_packet[4:]
        with emu.lock:
            emu.servo(1).registers["homing_offset"] = 0

        with open_bus("dynamixel2", emu.port) as bus:
            bus.write_register(1, "homing_offset", -131073)
            wait_for(lambda: emu.servo(1).registers["homing_offset"] == -131073)
            ours = host_packets(emu)[-1]
            assert b"\xff\xff\xfd\xfd\xff" in ours  # stuffed on the wire
            assert emu.servo(1).registers["homing_offset"] == -131073  # arrived intact
            assert bus.read_register(1, "homing_offset") == -131073  # and de-stuffed on return


# --- scservo_sdk global byte order ------------------------------------------------------------


@pytest.fixture
def restore_scs_end() -> Iterator[None]:
    saved = scservo_def.SCS_END
    yield
    scservo_sdk.scservo_def.SCS_SETEND(saved)


def test_sts_and_scs_buses_in_one_process(restore_scs_end: None) -> None:
    # A goal write switches an STS servo's torque on and it starts to move: on the real clock
    # the second round's read found it a few ticks past 2048 whenever more than about 3 ms
    # passed between the write and the read (a loaded machine). With the motion model's clock
    # frozen the servos stay where they are, so every read must give exactly the value the
    # registers hold, in the bus's own byte order.
    frozen = lambda: 0.0  # noqa: E731
    with EmulatedBus("feetech-sts", [(1, "STS3215")], clock=frozen) as sts_emu, \
            EmulatedBus("feetech-scs", [(1, "SCS0009")], clock=frozen) as scs_emu:
        with open_bus("feetech-sts", sts_emu.port) as sts, \
                open_bus("feetech-scs", scs_emu.port) as scs:
            for end in (0, 1):
                # Another user of the SDK in this process flips the global byte order.
                scservo_sdk.PacketHandler(end)
                assert sts.ping(1).model_number == 777
                assert scs.ping(1).model_number == 1284
                assert sts.read_positions([1]).positions == {1: 2048}
                assert scs.read_positions([1]).positions == {1: 512}
                sts.write_register(1, "goal_position", 3000 + end)
                scs.write_register(1, "goal_position", 700 + end)
                assert sts_emu.servo(1).registers["goal_position"] == 3000 + end
                assert scs_emu.servo(1).registers["goal_position"] == 700 + end


# --- a servo missing from a group read ----------------------------------------------------------


@pytest.mark.parametrize("family,model", [
    ("feetech-sts", "STS3215"), ("dynamixel2", "XM430-W350"), ("dynamixel1", "MX-28"),
])
def test_missing_servo_in_group_read_never_yields_stale_data(family: str, model: str) -> None:
    """Feetech GroupSyncRead would return servo 3's old value; DXL GroupSyncRead would drop
    servos 1 and 3 too. We report 2 missing and 1 and 3 with this round's data."""
    with EmulatedBus(family, [(1, model), (2, model), (3, model)]) as emu:
        with open_bus(family, emu.port) as bus:
            assert bus.read_positions([1, 2, 3]).positions == {1: 2048, 2: 2048, 3: 2048}
            with emu.lock:
                emu.servo(3).move_by_hand(300)
                emu.servo(1).move_by_hand(1000)
            emu.faults.silent_ids.add(2)
            result = bus.read_positions([1, 2, 3])
            assert result.missing == {2}
            assert result.positions == {1: 1000, 3: 300}
            emu.faults.silent_ids.clear()
            assert bus.read_positions([1, 2, 3]).positions == {1: 1000, 2: 2048, 3: 300}


def test_p2_fast_sync_read_recovers_devices_before_a_missing_one() -> None:
    with EmulatedBus("dynamixel2", [(i, "XM430-W350") for i in (1, 2, 3, 4)]) as emu:
        with open_bus("dynamixel2", emu.port, fast_sync_read=True) as bus:
            assert bus.read_positions([1, 2, 3, 4]).complete
            fast_before = emu.traffic.by_instruction[0x8A]
            with emu.lock:
                emu.servo(4).move_by_hand(400)
            emu.faults.silent_ids.add(2)
            result = bus.read_positions([1, 2, 3, 4])
            assert result.missing == {2}
            assert result.positions == {1: 2048, 3: 2048, 4: 400}
            assert emu.traffic.by_instruction[0x8A] == fast_before + 1


# --- waiting does not spin a core ----------------------------------------------------------------


def test_waiting_for_a_missing_servo_does_not_spin() -> None:
    """The SDKs poll a timeout=0 port; we block in select. Generous bound: the precise
    number is in bench/bus.py."""
    with EmulatedBus("feetech-sts", [(1, "STS3215")]) as emu:
        with open_bus("feetech-sts", emu.port, margin_s=0.1, retries=0) as bus:
            bus.ping(1)
            emu.faults.silent_ids.add(1)
            wall0, cpu0 = time.monotonic(), time.thread_time()
            for _ in range(3):
                with pytest.raises(BusTimeout):
                    bus.read_register(1, "present_position")
            wall, cpu = time.monotonic() - wall0, time.thread_time() - cpu0
    assert wall >= 0.3
    assert cpu < 0.25 * wall, f"{cpu * 1e3:.1f} ms CPU in {wall * 1e3:.0f} ms of waiting"


# --- the port vanishes mid-transaction --------------------------------------------------------------


@pytest.mark.parametrize("family,model", [("feetech-sts", "STS3215"), ("dynamixel2", "XL430-W250")])
def test_bus_recovers_after_the_port_vanished_mid_transaction(tmp_path: Path, family: str, model: str) -> None:
    link = tmp_path / "ttySERVO"
    with EmulatedBus(family, [(1, model), (2, model)], link=str(link)) as emu:
        with open_bus(family, str(link), margin_s=0.3, retries=0) as bus:
            assert bus.read_positions([1, 2]).complete
            emu.faults.silent_ids.add(2)  # a transaction that is still waiting ...
            outcome: list[BaseException] = []

            def waiting_read() -> None:
                try:
                    bus.read_register(2, "present_position")
                except BaseException as exc:  # noqa: BLE001 (collected for the assert)
                    outcome.append(exc)

            reader = threading.Thread(target=waiting_read)
            reader.start()
            time.sleep(0.05)
            emu.unplug()  # ... when the adapter is pulled
            reader.join(2.0)
            assert outcome and isinstance(outcome[0], PortGone)
            with pytest.raises(PortGone):
                bus.read_positions([1])  # still gone: a typed error, quickly
            emu.faults.silent_ids.clear()
            emu.replug()
            bus.sdk_port.is_using = True  # the SDK flag that sticks after an exception
            deadline = time.monotonic() + 2.0
            while True:
                try:
                    result = bus.read_positions([1, 2])
                    break
                except PortGone:
                    assert time.monotonic() < deadline, "bus did not come back"
                    time.sleep(0.06)
            assert result.complete
            assert bus.stats.reopens >= 1 and bus.stats.port_gone >= 2


# --- reply timeouts follow baud and adapter latency ----------------------------------------------


def test_timeouts_follow_baud_and_latency() -> None:
    fast = Timing(1_000_000, latency_s=0.001, return_delay_s=0.0, margin_s=0.001)
    slow = fast.with_baudrate(57_600)
    # a ping: 6 bytes out, 6 back
    assert fast.reply_timeout(6, 6) == pytest.approx(12e-5 + 0.002 + 0.001)
    assert slow.reply_timeout(6, 6) == pytest.approx(12 * 10 / 57_600 + 0.003)
    ftdi16 = Timing(1_000_000, latency_s=0.016, return_delay_s=0.0, margin_s=0.001)
    assert ftdi16.reply_timeout(6, 6) > 0.03  # what the SDK always assumes
    assert fast.reply_timeout(6, 6) < 0.0035  # vs 34 ms in the SDK


def test_missing_servo_costs_the_computed_timeout_not_34ms() -> None:
    with EmulatedBus("dynamixel2", [(1, "XL430-W250")]) as emu:
        with open_bus("dynamixel2", emu.port, margin_s=0.002, retries=0) as bus:
            expected = bus.timing.reply_timeout(10, 14)
            t0 = time.monotonic()
            with pytest.raises(BusTimeout) as exc:
                bus.ping(9)
            waited = time.monotonic() - t0
            # The wait's deadline, as the SDK packet handler set it through our port (its own
            # would be 34 ms after the send); asserted on the deadline, not on wall time, which
            # a loaded machine stretches (the measured wait is in bench/bus.py).
            deadline_after_send = bus.sdk_port.deadline - bus.sdk_port.sent_at
    assert expected < 0.01 and exc.value.timeout_s == pytest.approx(expected)
    assert expected <= deadline_after_send < 0.034
    assert waited >= expected  # it did wait that long (a lower bound: load only adds)


def make_sysfs(root: Path, tty: str, value: int) -> Path:
    d = root / "bus" / "usb-serial" / "devices" / tty
    d.mkdir(parents=True)
    (d / "latency_timer").write_text(f"{value}\n")
    return d / "latency_timer"


def test_ftdi_latency_timer_is_read_and_warned_about(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = make_sysfs(tmp_path, "ttyUSB0", 16)
    make_sysfs(tmp_path, "ttyUSB1", 1)
    assert ftdi_latency_ms("/dev/ttyUSB0", tmp_path) == (16, path)
    assert ftdi_latency_ms("spy:///dev/ttyUSB0", tmp_path) == (16, path)
    assert ftdi_latency_ms("socket://host:4000", tmp_path) is None
    with caplog.at_level(logging.WARNING, logger="servoflow.drivers.protocols.transport"):
        assert default_latency_s("/dev/ttyUSB0", tmp_path) == 0.016
        assert default_latency_s("/dev/ttyUSB1", tmp_path) == 0.001
        assert default_latency_s("/dev/ttyACM0", tmp_path) == 0.001  # no timer: 1 ms assumed
        assert default_latency_s("socket://bridge:4000", tmp_path) == 0.010
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1
    assert f"echo 1 | sudo tee {path}" in warnings[0] and "99-servoflow.rules" in warnings[0]


# --- stale input is cleared before each transaction ---------------------------------------------------


def test_late_reply_is_not_taken_as_the_next_answer() -> None:
    """A reply arriving after its timeout sits in the input buffer. scservo_sdk's clearPort
    (flush) keeps it and the next read would parse it; ours discards it."""
    with EmulatedBus("feetech-sts", [(1, "STS3215")]) as emu:
        # deadlines of servo firmware (no allowance for an emulator's scheduling): the
        # 0.1 s delay below is then a reply that came too late
        with open_bus("feetech-sts", emu.port, margin_s=0.02, scheduling_s=0.0, retries=0) as bus:
            bus.ping(1)
            emu.faults.delay_s = 0.1
            replies = emu.traffic.replies
            with pytest.raises(BusTimeout):
                bus.read_register(1, "present_temperature")  # 1 byte: 30 degrees C
            # the late reply is now waiting in the input buffer (once the emulator sent it: on
            # a busy machine its thread may send it well after the 0.1 s it was told)
            wait_for(lambda: emu.traffic.replies > replies, timeout=5.0)
            assert emu.traffic.replies == replies + 1
            emu.faults.delay_s = 0.0
            with emu.lock:
                emu.servo(1).move_by_hand(1234)
            assert bus.read_register(1, "present_position") == 1234
