"""The daemon's side of ``servoflow reboot JOINT``: clear a servo's hardware-error fault and
restart its joint from where it is, while the other joints keep running.

For the joint named in the request:

1. stop commanding the joint (if it still was),
2. send the Reboot instruction and wait for the servo to answer again,
3. check that the error is gone -- if the servo trips again, the cause is still there, and
   the joint stays faulted with that reason,
4. read the present position, set goal := present, torque on, and restart the joint's
   follower there (no jump).

Protocol 1.0 and Feetech servos have no Reboot instruction: their error bits clear when the
cause goes away. For them the joint is re-armed from its present position once the servo no
longer reports an error; otherwise the reply says what to do.

Every bus transaction runs as a job on the bus's own worker, between its regular writes, so
the loop and the other joints on that bus never wait for the reboot.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from servoflow.drivers.errors import BusError

from .control_socket import ControlError
from .safety import rearm_servo

if TYPE_CHECKING:
    from ..loop.loop import ControlLoop
    from .safety import SafetySupervisor

REBOOT_WAIT = 3.0        # seconds for the servo to answer after the Reboot instruction
PROBE_EVERY = 0.05
JOB_TIMEOUT = 2.0
# The longest a reboot request can take to be answered (a client waits this long).
LONGEST_REBOOT = REBOOT_WAIT + 3 * JOB_TIMEOUT


def _on_worker(worker: Any, fn: Callable[[Any], Any], what: str) -> Any:
    fut = worker.call(fn)
    try:
        return fut.result(timeout=JOB_TIMEOUT)
    except TimeoutError:
        raise ControlError(f"{what}: bus {worker.name} did not run the request within {JOB_TIMEOUT:g} s") from None


def handle_reboot(loop: ControlLoop, supervisor: SafetySupervisor, req: Mapping[str, Any],
                  *, sleep: Callable[[float], None] = time.sleep) -> dict[str, Any]:
    """The control command ``{"cmd": "reboot", "joint": NAME}`` (control-socket thread) on
    the running loop."""
    name = req.get("joint")
    if not isinstance(name, str) or name not in loop.names:
        raise ControlError(f"joint: unknown joint {name!r} (joints: {', '.join(loop.names)})")
    k = loop.index(name)
    jc = loop.config.joints[k]
    family = loop.config.bus(jc.bus).protocol
    worker = loop.workers[jc.bus]
    servo_id = jc.id
    pos = supervisor.joints[k].pos
    if not worker.up:
        raise ControlError(f"{name}: bus {jc.bus} is down ({worker.counters.last_error or 'port gone'}); "
                           "the joint restarts by itself when the bus is back")
    was = supervisor.joints[k].state
    rebooted = False
    if family == "dynamixel2":
        loop.submit(lambda: supervisor.suspend(k, "rebooting")).result(JOB_TIMEOUT)
        try:
            _on_worker(worker, lambda bus: bus.reboot(servo_id), f"{name}: reboot")
            bits, words = _wait_answer(worker, servo_id, name, sleep)
        except (BusError, ControlError) as exc:
            failed = f"reboot failed: {exc}"     # bound now: `exc` is gone when the loop runs this
            loop.submit(lambda: supervisor.suspend(k, failed))
            raise ControlError(f"{name}: {failed}") from None
        rebooted = True
        if bits:
            reason = f"hardware error after reboot: {', '.join(words) or hex(bits)}"
            loop.submit(lambda: supervisor.suspend(k, reason))
            raise ControlError(f"{name}: servo {servo_id} still reports {', '.join(words) or hex(bits)} "
                               "after the reboot: the cause is still there (load, heat, supply); the "
                               "joint stays faulted")
    else:
        try:
            status = _on_worker(worker, lambda bus: bus.read_hardware_error(servo_id), f"{name}: status")
        except BusError as exc:
            raise ControlError(f"{name}: cannot read servo {servo_id}: {exc}") from None
        if status.bits:
            raise ControlError(
                f"{name}: {family} servos have no reboot instruction (Protocol 2.0 only), and servo "
                f"{servo_id} still reports {', '.join(status.words) or hex(status.bits)}: remove the "
                "cause (let it cool, free the load, check the supply) or power-cycle it, then run "
                f"`servoflow reboot {name}` again to restart the joint")
        if was == "ok":
            return {"joint": name, "rebooted": False,
                    "message": f"{name}: no fault to clear ({family} has no reboot instruction)"}

    def rearm_at_present(bus: Any) -> int:
        # The joint is not commanded yet: goal := present and torque on first, then the loop
        # takes over from the same position (no jump at either step).
        read = bus.read_positions([servo_id])
        if servo_id not in read.positions:
            raise ControlError(f"{name}: servo {servo_id} gave no present position")
        ticks = int(read.positions[servo_id])
        rearm_servo(bus, servo_id, ticks)
        return ticks

    try:
        ticks = _on_worker(worker, rearm_at_present, f"{name}: re-arm")
    except BusError as exc:
        raise ControlError(f"{name}: cannot re-arm servo {servo_id}: {exc}") from None
    worker.forget_fault(pos)
    why = "rebooted" if rebooted else "re-armed"
    rec = loop.submit(lambda: supervisor.clear_fault(k, ticks, why, rearm=False)).result(JOB_TIMEOUT)
    what = "rebooted" if rebooted else "re-armed (no reboot needed: the servo reports no error)"
    return {"joint": name, "rebooted": rebooted, "present": rec.present,
            "message": f"{name}: {what}; restarted from its present position {rec.present:.2f}"}


def _wait_answer(worker: Any, servo_id: int, name: str,
                 sleep: Callable[[float], None]) -> tuple[int, tuple[str, ...]]:
    """Probe until the rebooted servo answers; returns its hardware error bits and words."""
    deadline = time.monotonic() + REBOOT_WAIT
    last: Exception | None = None
    while time.monotonic() < deadline:
        sleep(PROBE_EVERY)
        try:
            status = _on_worker(worker, lambda bus: bus.read_hardware_error(servo_id), f"{name}: probe")
            return int(status.bits), tuple(status.words)
        except BusError as exc:
            last = exc
    raise ControlError(f"servo {servo_id} did not answer within {REBOOT_WAIT:g} s after the reboot"
                       + (f" ({last})" if last else ""))
