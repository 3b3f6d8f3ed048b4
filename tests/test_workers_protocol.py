"""Both kinds of bus worker offer everything the Worker protocol promises the code above
them, with the same call signatures."""
from __future__ import annotations

import inspect

import pytest

from servoflow.daemon.workers import protocol
from servoflow.daemon.workers.process import GoalPoster, ProcessBusWorker
from servoflow.daemon.workers.thread import BusWorker, GoalMailbox


def members(proto: type) -> set[str]:
    own = set(vars(proto)) | set(getattr(proto, "__annotations__", {}))
    return {m for m in own if not m.startswith("_")}


def attributes_of(cls: type) -> set[str]:
    """Class members plus the attributes its __init__ assigns (self.X = / self.X: ...)."""
    source = inspect.getsource(cls)
    assigned = {line.split("self.", 1)[1].split("=")[0].split(":")[0].strip()
                for line in source.splitlines() if line.strip().startswith("self.") and "=" in line}
    return set(dir(cls)) | assigned


@pytest.mark.parametrize("cls", [BusWorker, ProcessBusWorker], ids=["thread", "process"])
def test_each_worker_provides_the_protocol(cls: type) -> None:
    assert members(protocol.Worker) - attributes_of(cls) == set()
    for name in members(protocol.Worker):
        wanted = getattr(protocol.Worker, name, None)
        if inspect.isfunction(wanted):
            got = getattr(cls, name)
            assert list(inspect.signature(got).parameters) == list(inspect.signature(wanted).parameters), name


@pytest.mark.parametrize("cls", [GoalMailbox, GoalPoster], ids=["thread", "process"])
def test_each_goal_slot_provides_the_protocol(cls: type) -> None:
    assert members(protocol.GoalSlot) - attributes_of(cls) == set()
    assert (list(inspect.signature(cls.post).parameters)
            == list(inspect.signature(protocol.GoalSlot.post).parameters))


def test_the_checker_sees_a_missing_member() -> None:
    class Partial:
        def __init__(self) -> None:
            self.name = "x"

    assert "call" in members(protocol.Worker) - attributes_of(Partial)
