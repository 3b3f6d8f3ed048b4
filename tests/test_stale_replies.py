"""A reply that comes after its transaction's timeout is never the answer to the next one.

The scene, on the emulator: request A times out (the emulator's ``delay_s`` holds its reply
back far longer than the driver waits), then request B goes out with a generous deadline
and an even longer delay, so A's late reply reaches the port after B's input clear and
before B's own reply -- the window in which, under load, the daemon took a 4-byte position
as the answer to a 1-byte read. B must get its own answer (the late one is counted in
``stale_replies``), on every path: single read, write, ping, group reads (Sync Read, Bulk
Read, Fast Sync Read, sequential reads) of every family.

Nothing here depends on speed: the delays only order the two replies (A's is due 0.2 s
before B's, which a starved machine does not reorder), and the asserts are about values
and counters, not time.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from servoflow.drivers.bus import Bus, open_bus
from servoflow.drivers.sim.emulator import EmulatedBus
from servoflow.drivers.errors import BusTimeout
from servoflow.drivers.control_table import get_model

def wait_for(predicate: Callable[[], bool], timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.002)


LATE_S = 0.15       # A's reply: long after A's deadline (a few ms)
OWN_S = 0.35        # B's reply: after A's late one
GENEROUS_S = 3.0    # B's deadline margin: B waits for its own reply however loaded the host

FAMILIES = [
    ("dynamixel2", "XL430-W250", {}),
    ("dynamixel2", "XL430-W250", {"fast_sync_read": True}),
    ("dynamixel1", "MX-28", {}),        # Bulk Read
    ("dynamixel1", "AX-12A", {}),       # sequential reads
    ("feetech-sts", "STS3215", {}),     # Sync Read
    ("feetech-scs", "SCS0009", {}),     # sequential reads
]
IDS = (1, 2, 3)


@pytest.fixture(params=FAMILIES, ids=lambda f: f"{f[0]}-{f[1]}{'-fast' if f[2] else ''}")
def rig(request: pytest.FixtureRequest) -> Iterator[tuple[EmulatedBus, Bus, str]]:
    family, model, options = request.param
    with EmulatedBus(family, [(i, model) for i in IDS]) as emu:
        with open_bus(family, emu.port, models={i: model for i in IDS}, retries=0, **options) as bus:
            yield emu, bus, model


def late_then(emu: EmulatedBus, bus: Bus, first: Callable[[], Any], second: Callable[[], Any]) -> Any:
    """Run ``first`` so that it times out with its reply still on the way, then ``second``
    while that reply arrives; returns what ``second`` returned."""
    emu.faults.delay_s = LATE_S
    try:
        first()
    except BusTimeout:
        pass
    emu.faults.delay_s = OWN_S
    normal = bus.timing  # type: ignore[attr-defined]
    patient = dataclasses.replace(normal, margin_s=GENEROUS_S)
    bus.timing = bus.sdk_port.timing = patient  # type: ignore[attr-defined]
    try:
        return second()
    finally:
        bus.timing = bus.sdk_port.timing = normal  # type: ignore[attr-defined]
        emu.faults.delay_s = 0.0


def test_single_read_gets_its_own_reply_not_a_late_position(rig) -> None:  # type: ignore[no-untyped-def]
    emu, bus, _model = rig
    value = late_then(emu, bus, lambda: bus.read_register(1, "present_position"),
                      lambda: bus.read_register(1, "id"))
    assert value == 1
    assert bus.stats.stale_replies == 1


def test_write_waits_for_its_own_status(rig) -> None:  # type: ignore[no-untyped-def]
    emu, bus, model = rig
    centre = get_model(model, emu.protocol).centre
    bus.write_register(1, "goal_position", centre)  # first contact: learns the Status Return Level
    late_then(emu, bus, lambda: bus.read_register(1, "present_position"),
              lambda: bus.write_register(1, "goal_position", centre))
    assert bus.stats.stale_replies == 1
    # The write's own status was its answer: nothing of it is left to arrive later (before
    # the fix the write returned on the late read reply and its own status came after).
    wait_for(lambda: not emu._outbox)  # the emulator has sent everything it owed
    time.sleep(0.01)
    assert bus.transport.in_waiting() == 0  # type: ignore[attr-defined]


def test_ping_reports_its_own_model_number(rig) -> None:  # type: ignore[no-untyped-def]
    emu, bus, model = rig
    info = late_then(emu, bus, lambda: bus.read_register(1, "present_position"), lambda: bus.ping(1))
    assert info.model_number == get_model(model, emu.protocol).number
    assert bus.stats.stale_replies >= 1


def test_group_read_drops_a_late_reply_that_comes_out_of_order(rig) -> None:  # type: ignore[no-untyped-def]
    """Id 3's late reply has the position's length but another register's value; it comes
    before id 1's reply of this round, which no reply of this round can."""
    emu, bus, model = rig
    m = get_model(model, emu.protocol)
    decoy = next(n for n in ("velocity_limit", "max_torque")
                 if m.has(n) and m.reg(n).size == m.reg("present_position").size)
    assert m.reg(decoy).default != m.centre
    read = late_then(emu, bus, lambda: bus.read_register(3, decoy), lambda: bus.read_positions(IDS))
    assert read.complete, read
    assert dict(read.positions) == {i: m.centre for i in IDS}
    assert bus.stats.stale_replies >= 1


def test_group_read_drops_a_late_reply_of_another_length(rig) -> None:  # type: ignore[no-untyped-def]
    emu, bus, model = rig
    centre = get_model(model, emu.protocol).centre
    read = late_then(emu, bus, lambda: bus.read_register(3, "id"), lambda: bus.read_positions(IDS))
    assert read.complete, read
    assert dict(read.positions) == {i: centre for i in IDS}
    assert bus.stats.stale_replies >= 1


def test_fast_sync_read_drops_a_late_fast_reply_of_another_group() -> None:
    """A Fast Sync Read reply of two devices, late, before this round's reply of three."""
    with EmulatedBus("dynamixel2", [(i, "XM430-W350") for i in IDS]) as emu:
        with open_bus("dynamixel2", emu.port, models={i: "XM430-W350" for i in IDS}, retries=0,
                      fast_sync_read=True) as bus:
            address = get_model("XM430-W350", "dynamixel2").reg("present_position").address
            read = late_then(emu, bus, lambda: bus._sync_read([1, 2], address, 4),  # type: ignore[attr-defined]
                             lambda: bus.read_positions(IDS))
            assert read.complete, read
            assert dict(read.positions) == {i: 2048 for i in IDS}
            assert bus.stats.stale_replies >= 1
            assert emu.traffic.by_instruction[0x8A] == 2  # both rounds really were Fast Sync Reads
