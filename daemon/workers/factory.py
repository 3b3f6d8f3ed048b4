"""Building the loop's bus workers: a thread or a process per bus, each started at the
position the loop starts from.

A bus whose config asks for ``worker = "process"`` (or ``"auto"`` at a high loop rate) and
that the daemon can reopen from a :class:`~.bus_process.BusSpec` gets a
:class:`~.bus_process.ProcessBusWorker`, forked by the daemon's fork server when there is
one; every other bus (objects handed in, a mock, a loop serviced inside its tick) gets a
:class:`~.bus_worker.BusWorker` thread. The workers run one real-time step below the loop
(where permitted): the loop's deadline first, then the writes it posted. A leader bus takes
a process by the same rule (:meth:`WorkerSetup.takes_process`; its worker is built by
daemon/loop/leaders.py).
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from servoflow.config.schema import PROCESS_WORKER_HZ, BusConfig, RobotConfig

from .bus_plan import BusPlan
from .process import BusSpec, ProcessBusWorker
from .thread import BusWorker
from ..base.clock import Clock
from ..base.errors import StartError
from .forkserver import ForkServer

Worker = BusWorker | ProcessBusWorker


class WorkerStartError(StartError, RuntimeError):
    """A bus worker process did not come up (its port would not open, it did not answer)."""


def uses_process(bus: BusConfig, rate_hz: float) -> bool:
    """Whether a bus's worker runs in a process of its own (``worker``; "auto": a leader
    bus always, any other by rate)."""
    if bus.worker != "auto":
        return bus.worker == "process"
    return bus.is_leader or rate_hz >= PROCESS_WORKER_HZ


def _below(priority: int | None) -> int | None:
    return None if priority is None else max(1, priority - 1)


def worker_priority(clock: Clock) -> int | None:
    """The real-time priority of every bus worker: one step below the loop's (None: none)."""
    return _below(getattr(clock, "realtime_priority", None))


@dataclass(frozen=True)
class WorkerSetup:
    """What every worker of one loop shares. ``threaded=False``: thread workers are not
    started but serviced inside the loop's tick (deterministic tests), and no bus gets a
    process."""

    config: RobotConfig
    clock: Clock
    period: float
    threaded: bool
    specs: Mapping[str, BusSpec]
    forkserver: ForkServer | None

    def takes_process(self, bus: str) -> bool:
        """Whether ``bus`` (a follower's or a leader's) gets a worker process: its ``worker``
        setting says so, and the daemon can reopen it (a spec) on a real clock."""
        return (self.threaded and bus in self.specs
                and uses_process(self.config.bus(bus), self.config.daemon.rate_hz))


def build_worker(setup: WorkerSetup, plan: BusPlan, bus: Any, model_of: Callable[[int], str]) -> Worker:
    """The worker for ``plan``'s bus (``bus``: the loop's open connection to it;
    ``model_of``: joint index -> model name, for a process that opens its own)."""
    bus_cfg = setup.config.bus(plan.name)
    priority = worker_priority(setup.clock)
    # Joints the daemon protects from heat have their temperature read at least at 2 Hz, and
    # their load and velocity (is the horn held?) in every feedback read.
    hot = tuple(sid for k, sid in zip(plan.joints, plan.ids) if setup.config.joints[int(k)].protected)
    feedback = bus_cfg.feedback
    if hot:
        feedback = (*feedback, *(f for f in ("velocity", "load") if f not in feedback))
    if setup.takes_process(plan.name):
        models = {sid: model_of(int(k)) for k, sid in zip(plan.joints, plan.ids)}
        return ProcessBusWorker(plan.name, replace(setup.specs[plan.name], models=models), plan.ids,
                                feedback_hz=bus_cfg.feedback_hz, period=setup.period,
                                realtime_priority=priority, forkserver=setup.forkserver,
                                feedback=feedback, temperature_ids=hot)
    return BusWorker(plan.name, bus, plan.ids, feedback_hz=bus_cfg.feedback_hz,
                     clock=setup.clock.monotonic, period=setup.period, realtime_priority=priority,
                     feedback=feedback, temperature_ids=hot)


def start_workers(setup: WorkerSetup, plans: Sequence[BusPlan], buses: Mapping[str, Any],
                  model_of: Callable[[int], str], start_ticks: np.ndarray) -> dict[str, Worker]:
    """A started worker per plan, each knowing its servos are at ``start_ticks`` (per joint,
    in the robot's order) and were last told to go there (``model_of``: see
    :func:`build_worker`). Worker processes are launched together (they import and open their ports at once)
    and waited for; when one fails, every worker is stopped and :class:`WorkerStartError`
    raised."""
    now = setup.clock.monotonic()
    workers: dict[str, Worker] = {}
    launched: list[ProcessBusWorker] = []
    try:
        for plan in plans:
            worker = build_worker(setup, plan, buses[plan.name], model_of)
            worker.present[:] = start_ticks[plan.joints]
            worker.present_at[:] = now
            worker.last_goals[:] = start_ticks[plan.joints]
            workers[plan.name] = worker
            if isinstance(worker, ProcessBusWorker):
                worker.launch()
                launched.append(worker)
            elif setup.threaded:
                worker.start()
            else:
                worker.prime(now)
        for proc in launched:
            try:
                proc.wait_ready()
            except BaseException as exc:
                raise WorkerStartError(f"bus worker process: {exc}") from exc
    except BaseException:
        # nobody else holds these workers yet: stop them all, or their threads and
        # processes would outlive the failed start
        for w in workers.values():
            w.stop()
        raise
    return workers
