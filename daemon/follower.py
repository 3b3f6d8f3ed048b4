"""The follower's library surface, kept at its documented path: the implementation lives in
:mod:`servoflow.daemon.motion.follower` (scalar follower, step response) and
:mod:`servoflow.daemon.motion.quaternion` (orientations); this module only re-exports them, so

    from servoflow.daemon.follower import SecondOrderFollower, QuaternionFollower, critical_timestep

keeps working. Code inside the daemon imports the new homes.
"""
from __future__ import annotations

from servoflow.daemon.motion.follower import (
    SecondOrderFollower,
    StepMetrics,
    critical_timestep,
    step_metrics,
    step_response,
)
from servoflow.daemon.motion.quaternion import QuaternionFollower

__all__ = [
    "SecondOrderFollower",
    "QuaternionFollower",
    "StepMetrics",
    "critical_timestep",
    "step_metrics",
    "step_response",
]
