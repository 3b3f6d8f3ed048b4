"""A robot on MockBus with a simulated clock, with the safety supervisor attached.

Shared by the service/safety/reload tests and tests/reliability/ (deterministic: the loop
runs with ``threaded=False``, so bus workers and their jobs run inside each tick).
"""
from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servoflow.config.schema import (
    BusConfig, DaemonConfig, JointConfig, RobotConfig, SafetyConfig, TemperatureLimits, VoltageLimits,
)
from servoflow.daemon.base.clock import Jitter, SimClock
from servoflow.daemon.loop.loop import ControlLoop
from servoflow.daemon.service.safety import SafetySupervisor
from servoflow.daemon.loop.targets import TargetInbox, TargetMessage, TargetSchema
from servoflow.drivers.sim.mock import MockBus

MODEL = "XL430-W250"


def joint(name: str, id: int, bus: str = "a", **kw: Any) -> JointConfig:
    base: dict[str, Any] = dict(name=name, bus=bus, id=id, model=MODEL, min=-90.0, max=90.0,
                                f=2.0, zeta=0.7, r=0.0)
    base.update(kw)
    return JointConfig(**base)


def config(joints: tuple[JointConfig, ...], *, rate: float = 250.0, safety: SafetyConfig | None = None,
           daemon: dict[str, Any] | None = None, feedback_hz: float = 50.0) -> RobotConfig:
    buses = sorted({j.bus for j in joints})
    return RobotConfig(
        daemon=DaemonConfig(rate_hz=rate, **(daemon or {})),
        buses=tuple(BusConfig(name=b, protocol="dynamixel2", port=f"mock-{b}", baudrate=1_000_000,
                              feedback_hz=feedback_hz) for b in buses),
        joints=joints,
        safety=safety or SafetyConfig(),
    )


@dataclass
class Rig:
    loop: ControlLoop
    clock: SimClock
    buses: dict[str, MockBus]
    inbox: TargetInbox
    config: RobotConfig
    supervisor: SafetySupervisor
    steps: dict[str, list[int]] = field(default_factory=dict)

    def send(self, targets: dict[str, float]) -> None:
        self.inbox.put(TargetMessage(targets, {}, {}, self.clock.monotonic(), "test"))

    def run(self, seconds: float, each: Any = None) -> None:
        end = self.clock.monotonic() + seconds
        while self.clock.monotonic() < end:
            self.loop.tick()
            if each is not None:
                each()

    def servo(self, name: str) -> Any:
        j = self.config.joint(name)
        return self.buses[j.bus].servo(j.id)

    def goal_ticks(self, name: str) -> list[int]:
        """Every goal the sync writes sent to this joint's servo, oldest first."""
        j = self.config.joint(name)
        return [w.values[j.id] for w in self.buses[j.bus].sync_writes() if j.id in w.values]

    def angle(self, name: str, ticks: float) -> float:
        return float(self.loop.units_of(name).from_ticks(int(round(ticks))))

    def present(self, name: str) -> float:
        return self.angle(name, self.servo(name).motion.position)

    def state(self, name: str) -> str:
        return self.supervisor.joints[self.loop.index(name)].state


def make_rig(joints: tuple[JointConfig, ...], *, rate: float = 250.0, safety: SafetyConfig | None = None,
             positions: dict[str, dict[int, int]] | None = None, jitter: Jitter | None = None,
             daemon: dict[str, Any] | None = None) -> Rig:
    return rig_for(config(joints, rate=rate, safety=safety, daemon=daemon), positions=positions, jitter=jitter)


def rig_for(cfg: RobotConfig, *, positions: dict[str, dict[int, int]] | None = None,
            jitter: Jitter | None = None) -> Rig:
    """A rig running ``cfg`` (its buses replaced by MockBuses)."""
    clock = SimClock(start=100.0, jitter=jitter)
    joints = cfg.joints
    buses = {
        b.name: MockBus({j.id: j.model for j in joints if j.bus == b.name}, "dynamixel2",
                        clock=clock.monotonic, positions=(positions or {}).get(b.name))
        for b in cfg.buses
    }
    inbox = TargetInbox(TargetSchema.from_config(cfg))
    loop = ControlLoop(cfg, buses, inbox, clock=clock, threaded=False)
    loop.start()
    sup = SafetySupervisor(loop)
    sup.attach()
    return Rig(loop, clock, buses, inbox, cfg, sup)


class DaemonThread:
    """``daemon.run()`` on a background thread (as the tests drive a live daemon), started
    and waited for until it is running; exceptions out of ``run`` land in ``errors``."""

    def __init__(self, daemon: Any, *, seconds: float = 600.0, timeout: float = 15.0) -> None:
        self.daemon = daemon
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, args=(seconds,), daemon=True)
        self.thread.start()
        deadline = time.monotonic() + timeout
        while daemon.state != "running":
            if daemon.state not in ("created", "starting"):
                self.thread.join(5.0)  # so the reason it stopped is in errors
                raise AssertionError(f"daemon {daemon.state} instead of running: {self.errors}")
            assert time.monotonic() < deadline, "daemon did not start"
            time.sleep(0.01)

    def _run(self, seconds: float) -> None:
        try:
            self.daemon.run(seconds=seconds)
        except BaseException as exc:  # reported by the test
            self.errors.append(exc)

    @property
    def alive(self) -> bool:
        return self.thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        self.daemon.request_stop("tests done")
        self.thread.join(timeout)


# A small robot file (two XL430 on one bus) for tests that need a file on disk.
ROBOT_TOML = """
[daemon]
rate_hz = 250
stale_after = 0.5

[safety]
on_stale = "hold"

[[bus]]
name = "a"
protocol = "dynamixel2"
port = "/dev/ttyUSB0"
baudrate = 1000000

[[joint]]
name = "shoulder"
bus = "a"
id = 1
model = "XL430-W250"
min = -90.0
max = 90.0
f = 2.0
zeta = 0.7
r = 0.0
park = 0.0

[[joint]]
name = "elbow"
bus = "a"
id = 2
model = "XL430-W250"
min = -90.0
max = 90.0
f = 2.0
zeta = 0.7
r = 0.0
park = 10.0
"""


def max_goal_step(ticks: list[int]) -> int:
    return int(np.max(np.abs(np.diff(ticks)))) if len(ticks) > 1 else 0


__all__ = ["DaemonThread", "ROBOT_TOML", "Rig", "config", "joint", "make_rig", "rig_for", "max_goal_step", "SafetyConfig", "TemperatureLimits",
           "VoltageLimits", "dataclasses"]
