"""A servo that flags a hardware error is the one whose temperature and voltage matter most:
the worker's status check must keep reading them (Protocol 2.0 returns the data with Alert)."""
from __future__ import annotations

import math

from servoflow.daemon.workers.thread import BusWorker
from servoflow.drivers.sim.mock import MockBus


def test_faulted_servo_keeps_reporting_temperature_and_voltage() -> None:
    t = [0.0]
    bus = MockBus({1: "XL430-W250", 2: "XL430-W250"}, clock=lambda: t[0])
    worker = BusWorker("a", bus, [1, 2], feedback_hz=0.0, clock=lambda: t[0])
    worker.prime(0.0)
    bus.set_hardware_error(2, ["overheating"])
    for _ in range(4):                      # two rounds over both servos: the fault confirms
        worker._check_one()
    faulted = worker.health[1]
    assert faulted.faults == ("overheating",)
    assert math.isfinite(faulted.temperature) and faulted.temperature > 0
    assert math.isfinite(faulted.voltage) and faulted.voltage > 0
    assert worker.counters.read_errors == 0
