"""``servoflow setup``: give a new servo its id and baud, or tune every servo's return delay.

    servoflow setup --port /dev/ttyUSB0 --protocol dynamixel2 --id 3 --baud 1000000
    servoflow setup --port /dev/ttyUSB0 --protocol feetech-sts --return-delay 0

``--id``: connect ONE servo at a time (new servos all come as id 1, so two on the bus would
answer together); it is found at whatever baud it uses (``--current-baud``, default: all
rates), renumbered (and moved to ``--baud``), then pinged at its new id and baud to prove
it. Dynamixel servos get torque off for the EEPROM write; Feetech servos get their Lock
register opened and closed again.

``--return-delay US``: every servo that answers gets its Return Delay Time set (factory
500 us; 0 saves 0.5 ms per servo per read). It lists what it will change and asks first
(``--yes`` to skip the question; required when stdin is not a terminal).
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

from servoflow.daemon.cli.bringup import (
    RETURN_DELAY_UNIT_US,
    BringupError,
    confirm,
    describe,
    eeprom_rules,
    find_servos,
    is_tty,
    nothing_found,
    open_checked,
    return_delay_code,
    write_eeprom,
)
from servoflow.daemon.cli.errors import EXIT_FAILED, EXIT_USAGE, fail
from servoflow.drivers.bus import Bus
from servoflow.drivers.errors import BusError
from servoflow.drivers.scan import Found
from .scan_cmd import baud_arg
from servoflow.drivers.control_table import FAMILIES, Model, get_family


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "setup", help="set a new servo's id and baud, or every servo's return delay",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, help="serial device or pyserial URL")
    p.add_argument("--protocol", required=True, choices=FAMILIES, help="protocol family")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--id", type=int, dest="new_id", metavar="NEW", help="new id of the one servo connected")
    mode.add_argument("--return-delay", type=int, metavar="US",
                      help="set every servo's return delay time to US microseconds (2 us steps)")
    p.add_argument("--baud", type=int, dest="new_baud", metavar="NEW", help="with --id: new baud rate")
    p.add_argument("--current-baud", type=baud_arg, default="all",
                   help="rate the servos use now, or 'all' to look at every rate (default all)")
    p.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    p.add_argument("--progress", action="store_true", help="progress bar even when stderr is not a terminal")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stdin: TextIO | None = None, stdout: TextIO | None = None,
        stderr: TextIO | None = None) -> int:
    inp = stdin or sys.stdin
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    try:
        if args.new_id is not None:
            set_id(args, out, err)
        else:
            if args.new_baud is not None:
                raise BringupError("--baud goes with --id (one servo at a time); to find servos at "
                                   "another rate use --current-baud", EXIT_USAGE)
            set_return_delay(args, inp, out, err)
    except BringupError as exc:
        return fail("setup", exc, err)
    return 0


def _scan(args: argparse.Namespace, err: TextIO) -> list[Found]:
    found = find_servos(args.port, [args.protocol], args.current_baud, err,
                        progress=True if args.progress else None)
    if not found:
        raise nothing_found(args.port, [args.protocol], args.current_baud)
    return found


def _model(f: Found) -> Model:
    if f.info.model is None:
        raise BringupError(f"servo id {f.info.id} reports model number {f.info.model_number}, which has no "
                           f"{f.protocol} table; servoflow cannot set it up")
    return f.info.model


# --- id and baud ---------------------------------------------------------------------------


def set_id(args: argparse.Namespace, out: TextIO, err: TextIO) -> None:
    fam = get_family(args.protocol)
    new_id: int = args.new_id
    if not 0 <= new_id <= fam.max_id:
        raise BringupError(f"--id {new_id}: {args.protocol} ids are 0..{fam.max_id}", EXIT_USAGE)
    found = _scan(args, err)
    if len(found) > 1:
        raise BringupError(
            f"{len(found)} servos answered: {describe(found)}. Connect only the servo to set up "
            "(new servos all answer as the same id), then run this again.")
    f = found[0]
    model = _model(f)
    changes: list[tuple[str, int]] = []
    target_baud = f.baudrate
    if new_id != f.info.id:
        changes.append(("id", new_id))
    if args.new_baud is not None and args.new_baud != f.baudrate:
        try:
            changes.append(("baud_rate", model.baud_code(args.new_baud)))
        except ValueError as exc:
            raise BringupError(f"--baud: {exc}", EXIT_USAGE) from None
        target_baud = args.new_baud
    where = f"{model.name} ({f.protocol})"
    if not changes:
        out.write(f"servo {where} is already id {new_id} at {f.baudrate} bps; nothing to change\n")
        return
    out.write(f"found servo id {f.info.id}, {where} at {f.baudrate} bps\n")
    out.write(f"changing it to id {new_id} at {target_baud} bps\n")
    with open_checked(f.protocol, args.port, f.baudrate, models={f.info.id: model}) as bus:
        result = write_eeprom(bus, f.info.id, changes, log=lambda s: out.write(f"  {s}\n"))
    out.write(f"done: the servo answers as id {result.id} at {result.baudrate} bps "
              "(pinged and read back)\n")


# --- return delay ----------------------------------------------------------------------------


@dataclass(frozen=True)
class DelayChange:
    found: Found
    model: Model
    old: int          # register value (2 us units)
    torque_on: bool


def set_return_delay(args: argparse.Namespace, inp: TextIO, out: TextIO, err: TextIO) -> None:
    try:
        code = return_delay_code(args.return_delay)
    except ValueError as exc:
        raise BringupError(str(exc), EXIT_USAGE) from None
    found = _scan(args, err)
    plan = _plan(args.port, found, out, err)
    todo = [c for c in plan if c.old != code]
    out.write(f"{len(plan)} servo(s) on {args.port}:\n")
    for c in plan:
        i = c.found.info
        note = "" if c in todo else " (already)"
        torque = (" [torque on: off for the write, then back on holding its position]"
                  if c in todo and c.torque_on else "")
        out.write(f"  id {i.id:3d} {c.model.name:12s} @ {c.found.baudrate} bps: return delay "
                  f"{c.old * RETURN_DELAY_UNIT_US} us -> {args.return_delay} us{note}{torque}\n")
    if not todo:
        out.write(f"every servo already has a return delay of {args.return_delay} us; nothing to change\n")
        return
    question = f"change the return delay of {len(todo)} servo(s) to {args.return_delay} us?"
    if not args.yes:
        if not is_tty(inp):
            raise BringupError(f"{question} Not asking: stdin is not a terminal. Add --yes to "
                               "confirm; nothing was changed.", EXIT_USAGE)
        if not confirm(question, inp, out):
            raise BringupError("cancelled; nothing was changed", EXIT_FAILED)
    _apply_delays(args.port, todo, code, out)
    out.write(f"done: {len(todo)} servo(s) now wait {args.return_delay} us before replying\n")


def _plan(port: str, found: Sequence[Found], out: TextIO, err: TextIO) -> list[DelayChange]:
    plan: list[DelayChange] = []
    for (protocol, baudrate), group in _by_bus(found).items():
        known = [(f, f.info.model) for f in group if f.info.model is not None]
        for f in group:
            if f.info.model is None:
                err.write(f"servoflow setup: id {f.info.id} reports model number {f.info.model_number} "
                          "(no table); skipped\n")
        torque_off = eeprom_rules(protocol).torque_off
        with open_checked(protocol, port, baudrate, models={f.info.id: m for f, m in known}) as bus:
            for f, model in known:
                if not model.has("return_delay_time"):
                    err.write(f"servoflow setup: id {f.info.id} ({model.name}) has no return delay; skipped\n")
                    continue
                try:
                    old = bus.read_register(f.info.id, "return_delay_time")
                    torque = torque_off and bool(bus.read_register(f.info.id, "torque_enable"))
                except BusError as exc:
                    raise BringupError(f"id {f.info.id}: {exc}") from None
                plan.append(DelayChange(f, model, old, torque))
    return plan


def _apply_delays(port: str, todo: Sequence[DelayChange], code: int, out: TextIO) -> None:
    for (protocol, baudrate), group in _by_bus([c.found for c in todo]).items():
        changes = [c for c in todo if c.found in group]
        bus: Bus
        with open_checked(protocol, port, baudrate,
                          models={c.found.info.id: c.model for c in changes}) as bus:
            for c in changes:
                write_eeprom(bus, c.found.info.id, [("return_delay_time", code)],
                             log=lambda s: out.write(f"  {s}\n"))
                out.write(f"  id {c.found.info.id}: return delay {c.old * RETURN_DELAY_UNIT_US} us -> "
                          f"{code * RETURN_DELAY_UNIT_US} us (read back)\n")


def _by_bus(found: Sequence[Found]) -> dict[tuple[str, int], list[Found]]:
    groups: dict[tuple[str, int], list[Found]] = {}
    for f in found:
        groups.setdefault((f.protocol, f.baudrate), []).append(f)
    return groups
