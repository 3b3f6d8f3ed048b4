"""Limits hold whatever the stream and the personality: random target streams (beyond the
limits too) into very springy followers (zeta near 0, large r) with jittery ticks never make
the loop command a goal past a joint's limits. MockBus + simulated time: deterministic."""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from servoflow.daemon.base.clock import Jitter

from service_rig import joint, make_rig

SPRINGY = st.tuples(
    st.floats(0.5, 8.0),                    # f
    st.floats(0.0, 0.1),                    # zeta near 0: rings for seconds
    st.floats(1.0, 10.0),                   # large r: overshoots every step
)
TARGETS = st.lists(st.floats(-400.0, 400.0), min_size=5, max_size=40)


@settings(max_examples=40)
@given(SPRINGY, SPRINGY, TARGETS, st.floats(0.002, 0.05), st.integers(0, 2**16),
       st.sampled_from([None, 60.0, 400.0]), st.sampled_from(["extrapolate", "interpolate"]))
def test_random_streams_never_command_past_a_limit(p1, p2, targets, gap, seed, vmax, mode) -> None:
    joints = (
        joint("a", 1, min=-30.0, max=45.0, f=p1[0], zeta=p1[1], r=p1[2], max_velocity=vmax),
        joint("b", 2, min=-170.0, max=-100.0, f=p2[0], zeta=p2[1], r=p2[2]),
    )
    rig = make_rig(joints, rate=250.0, positions={"a": {1: 2048, 2: 2048 - 1400}},
                   jitter=Jitter(mean_extra=0.0004, stall_probability=0.01, stall=0.02, seed=seed),
                   daemon={"target_mode": mode})
    for k, t in enumerate(targets):
        rig.send({"a": t, "b": -t if k % 3 else t / 2})
        rig.run(gap)
    rig.run(0.5)
    for name in ("a", "b"):
        jc = rig.config.joint(name)
        units = rig.loop.units_of(name)
        lo_t, hi_t = sorted((units.to_ticks(jc.min), units.to_ticks(jc.max)))
        goals = rig.goal_ticks(name)
        assert goals, name
        assert min(goals) >= lo_t and max(goals) <= hi_t, (name, min(goals), max(goals), lo_t, hi_t)
        assert all(math.isfinite(c) for c in rig.loop.commanded)
        # and the follower did not wind up against the limit: the commanded value is inside
        assert jc.min - 1e-9 <= rig.loop.commanded[rig.loop.index(name)] <= jc.max + 1e-9
