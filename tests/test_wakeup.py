"""The loop -> bus worker wake-up signal (daemon/base/wakeup.py)."""
from __future__ import annotations

import threading

from servoflow.daemon.base.wakeup import Wakeup


def test_clear_until_set_and_consumed_by_one_wait() -> None:
    w = Wakeup()
    assert not w.is_set()
    assert w.wait(0.0) is False
    w.set()
    w.set()                     # a second set before the wait wakes it once
    assert w.is_set()
    assert w.wait(0.0) is True
    assert not w.is_set()
    assert w.wait(0.0) is False


def test_set_from_other_threads_wakes_a_blocked_wait() -> None:
    w = Wakeup()
    setters = [threading.Thread(target=w.set) for _ in range(8)]
    for t in setters:
        t.start()
    assert w.wait(None) is True          # never raises on concurrent sets
    for t in setters:
        t.join()
    assert w.wait(0.0) in (True, False)  # at most one more wake-up left over
    assert w.wait(0.0) is False
