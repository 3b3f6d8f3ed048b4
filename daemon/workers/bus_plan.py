"""One bus's slice of the robot: which joints it carries, under which servo ids.

The loop builds one :class:`BusPlan` per bus that has joints; start-up reads and prepares
the servos by plan, the worker factory gives each plan its worker, and every tick fills the
plan's buffers with that bus's goal snapshot (preallocated: nothing is built per tick).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from servoflow.config.schema import RobotConfig


class BusPlan:
    """The joints of bus ``name`` (indices into the robot's joint order) and their servo
    ``ids``, with the buffers the loop builds that bus's per-tick snapshot in."""

    def __init__(self, name: str, joints: Sequence[int], ids: Sequence[int]) -> None:
        self.name = name
        self.joints = np.array(joints, dtype=np.intp)
        self.ids = tuple(int(i) for i in ids)
        m = len(self.ids)
        self.goals = np.zeros(m, dtype=np.int64)       # goal ticks, in the order of ids
        self.active = np.zeros(m, dtype=bool)          # which of them are written
        self.received = np.zeros(m)                    # receive times of their targets
        self.fresh = np.zeros(m, dtype=bool)           # targets this write is first to carry


def bus_plans(config: RobotConfig) -> list[BusPlan]:
    """A plan for every bus of ``config`` that carries joints, in the config's order."""
    plans = []
    for bus in config.buses:
        idx = [k for k, j in enumerate(config.joints) if j.bus == bus.name]
        if idx:
            plans.append(BusPlan(bus.name, idx, [config.joints[k].id for k in idx]))
    return plans
