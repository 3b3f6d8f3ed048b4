"""The target shaper's library surface, kept at its documented path: the implementation lives in
:mod:`servoflow.daemon.motion.shaper`; this module only re-exports its public names, so
``from servoflow.daemon.stream import TargetShaper`` keeps working. Code inside the daemon
imports the new home.
"""
from __future__ import annotations

from servoflow.daemon.motion.shaper import FloatArray, JointSelector, Mode, TargetShaper

__all__ = ["FloatArray", "JointSelector", "Mode", "TargetShaper"]
