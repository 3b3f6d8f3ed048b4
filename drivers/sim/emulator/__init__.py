"""Byte-exact servo-bus emulator on pseudo-terminals (``servoflow sim``).

Clients (the vendor SDKs, our drivers, pyserial) open :attr:`EmulatedBus.port` exactly as a
USB adapter; the emulator answers as Dynamixel Protocol 1.0 / 2.0 or Feetech STS / SCS
servos would, with a motion model behind every servo and live fault injection.
"""
from __future__ import annotations

from servoflow.drivers.sim.emulator.bus import EmulatedBus, EmulatedRobot, Traffic, TrafficRecord, bus_summary
from servoflow.drivers.sim.emulator.faults import FaultConfig, FaultCounters
from servoflow.drivers.sim.emulator.pty_link import LinkInUse, PtyLink
from servoflow.drivers.sim.emulator.servo import EmulatedServo, Outcome, RegisterView

__all__ = [
    "EmulatedBus",
    "EmulatedRobot",
    "EmulatedServo",
    "FaultConfig",
    "FaultCounters",
    "LinkInUse",
    "Outcome",
    "PtyLink",
    "RegisterView",
    "Traffic",
    "TrafficRecord",
    "bus_summary",
]
