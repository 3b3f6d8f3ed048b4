"""``servoflow init``: scan a bus and write a commented robot config for what answered.

    servoflow init --port /dev/ttyUSB0 --out robot.toml
    servoflow init --port /dev/ttyUSB0 --protocol feetech-sts --baud all --out robot.toml

One ``[[bus]]``, one ``[[joint]]`` per servo found (named j<ID>, model filled in, min/max
from the servo's own position limit registers), a UDP input on loopback and calm default
dynamics. An existing file is never overwritten unless ``--force`` is given; the file
appears atomically (complete or not at all).
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from servoflow.config.edit import ConfigEditError, create_file_atomically
from servoflow.config.generate import ScannedServo, generate_config, stable_port
from servoflow.daemon.cli.bringup import (
    BringupError,
    describe,
    find_servos,
    nothing_found,
    open_checked,
)
from servoflow.daemon.cli.errors import EXIT_FAILED, fail
from servoflow.drivers.errors import BusError
from servoflow.drivers.scan import SCAN_ORDER, Found
from .scan_cmd import baud_arg, format_table
from servoflow.drivers.control_table import FAMILIES

DEFAULT_BAUD = "1000000"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "init", help="scan a bus and write a commented robot config", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, help="serial device or pyserial URL")
    p.add_argument("--protocol", choices=FAMILIES, help="protocol family (default: try all)")
    p.add_argument("--baud", type=baud_arg, default=DEFAULT_BAUD,
                   help="bits per second, or 'all' to try every rate (default 1000000)")
    p.add_argument("--out", required=True, type=Path, help="config file to write, e.g. robot.toml")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--units", choices=("deg", "rad"), default="deg", help="joint angle units (default deg)")
    p.add_argument("--progress", action="store_true", help="progress bar even when stderr is not a terminal")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    try:
        path = init(args, out, err)
    except BringupError as exc:
        return fail("init", exc, err)
    out.write(f"wrote {path}. Next: rename the joints, then `servoflow calibrate --config {path}`\n")
    return 0


def init(args: argparse.Namespace, out: TextIO, err: TextIO) -> Path:
    path: Path = args.out
    if path.exists() and not args.force:
        raise BringupError(f"{path} exists; nothing written (use --force to overwrite it, or "
                           "choose another --out)")
    protocols = [args.protocol] if args.protocol else list(SCAN_ORDER)
    found = find_servos(args.port, protocols, args.baud, err, progress=True if args.progress else None)
    if not found:
        raise nothing_found(args.port, protocols, args.baud)
    out.write(format_table(found) + "\n")
    protocol, baudrate = one_bus(found)
    servos = read_limits(args.port, protocol, baudrate, found, err)
    for s in servos:
        if s.model is None:
            err.write(f"servoflow init: id {s.id} reports model number {s.model_number}, which has no "
                      f"{protocol} table; it is left out of the config\n")
    port = stable_port(args.port)
    try:
        text = generate_config(protocol, port, baudrate, servos, units=args.units,
                               out_name=str(path), scanned_port=args.port)
    except ValueError as exc:
        raise BringupError(f"nothing to write: {exc}") from None
    try:
        create_file_atomically(path, text.encode("utf-8"), overwrite=args.force)
    except FileExistsError:
        raise BringupError(f"{path} appeared while scanning; nothing written (use --force)") from None
    except ConfigEditError as exc:
        raise BringupError(str(exc), EXIT_FAILED) from None
    joints = ", ".join(f"j{s.id} ({s.model.name})" for s in servos if s.model is not None)
    out.write(f"{protocol} @ {baudrate} bps on {port}: joints {joints}\n")
    return path


def one_bus(found: Sequence[Found]) -> tuple[str, int]:
    """The (protocol, baud) every servo shares; a config bus has exactly one of each."""
    groups = sorted({(f.protocol, f.baudrate) for f in found})
    if len(groups) == 1:
        return groups[0]
    raise BringupError(
        f"the servos on this port do not share one protocol and baud rate: {describe(found)}. "
        "A bus runs at one rate: give them the same baud with `servoflow setup --id ID --baud "
        "RATE` (one servo connected at a time), then run init again.")


def read_limits(port: str, protocol: str, baudrate: int, found: Sequence[Found],
                err: TextIO) -> list[ScannedServo]:
    """Each servo's position limit registers (where its model has them)."""
    mine = [f for f in found if f.protocol == protocol and f.baudrate == baudrate]
    models = {f.info.id: f.info.model for f in mine if f.info.model is not None}
    out: list[ScannedServo] = []
    with open_checked(protocol, port, baudrate, models=models) as bus:
        for f in mine:
            info, limits = f.info, None
            model = info.model
            if model is not None and model.has("min_position_limit") and model.has("max_position_limit"):
                try:
                    limits = (bus.read_register(info.id, "min_position_limit"),
                              bus.read_register(info.id, "max_position_limit"))
                except BusError as exc:
                    err.write(f"servoflow init: id {info.id}: cannot read its limits ({exc}); "
                              "using the full range\n")
            out.append(ScannedServo(info.id, model, info.model_number, info.firmware, limits))
    return out
