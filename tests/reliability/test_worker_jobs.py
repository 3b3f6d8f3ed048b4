"""A job on a bus worker (re-arm, reboot probe) must not make the worker write goals that
went stale while the job ran: the servos would jump by the motion of the job's duration."""
from __future__ import annotations

import numpy as np

from servoflow.daemon.workers.thread import BusWorker
from servoflow.drivers.sim.mock import MockBus


def test_goals_posted_during_a_job_supersede_the_ones_taken_before() -> None:
    t = [0.0]
    bus = MockBus({1: "XL430-W250", 2: "XL430-W250"}, clock=lambda: t[0])
    worker = BusWorker("a", bus, [1, 2], feedback_hz=0.0, clock=lambda: t[0])
    worker.prime(0.0)
    active = np.ones(2, dtype=bool)
    worker.mailbox.post(np.array([2000, 2000]), active, float("nan"), 0.0)

    def slow_job(_bus: object) -> None:
        t[0] += 0.03                                   # 30 ms of probing a rebooting servo
        worker.mailbox.post(np.array([2100, 1900]), active, float("nan"), t[0])   # the loop moved on

    fut = worker.call(slow_job)
    worker.service()
    assert fut.done()
    written = [dict(w.values) for w in bus.sync_writes()]
    assert written and written[0] == {1: 2100, 2: 1900}, written
