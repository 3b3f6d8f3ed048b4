"""The daemon's layout: the documented library imports keep working after the move."""
from __future__ import annotations


def test_documented_library_surface_imports() -> None:
    from servoflow.daemon.follower import QuaternionFollower, SecondOrderFollower, critical_timestep
    from servoflow.daemon.motion.follower import SecondOrderFollower as Scalar
    from servoflow.daemon.motion.quaternion import QuaternionFollower as Orientation
    from servoflow.daemon.motion.shaper import TargetShaper as Shaper
    from servoflow.daemon.stream import TargetShaper

    assert (SecondOrderFollower, QuaternionFollower, TargetShaper) == (Scalar, Orientation, Shaper)
    assert critical_timestep(5.0, 0.5) > 0
