"""The `servoflow` command: one subcommand per module.

Each subcommand lives in its own module exposing ``register(subparsers)``, which adds a
parser and sets ``func`` (a callable taking the parsed namespace and returning an exit
code; a :class:`~servoflow.drivers.errors.ServoflowError` it raises becomes a message and
an exit code through :mod:`.errors`). Modules are imported only when listed here, so a broken optional dependency in
one command cannot take the others down with it.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
from collections.abc import Sequence

from ..workers.forkserver import without_blas_threads

# (subcommand module, one-line help) in the order shown by --help.
COMMANDS: tuple[str, ...] = (
    "servoflow.daemon.cli.demo_cmd",
    "servoflow.daemon.cli.run_cmd",
    "servoflow.daemon.cli.check_cmd",
    "servoflow.daemon.cli.status_cmd",
    "servoflow.daemon.cli.reboot_cmd",
    "servoflow.daemon.cli.preview_cmd",
    "servoflow.daemon.cli.tune_cmd",
    "servoflow.daemon.cli.record_cmd",
    "servoflow.daemon.cli.sim_cmd",
    "servoflow.daemon.cli.scan_cmd",
    "servoflow.daemon.cli.init_cmd",
    "servoflow.daemon.cli.setup_cmd",
    "servoflow.daemon.cli.calibrate_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="servoflow",
        description="Smooth servo targets with a second-order follower and drive "
        "Dynamixel/Feetech serial-bus servos.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def main(argv: Sequence[str] | None = None) -> int:
    # Importing the commands (numpy, the SDKs) takes most of a second; a stop signal in that
    # window would kill a command before it can clean up (e.g. `sim` removing its links).
    # Hold the signals back until the command either installs its own handlers (it sets
    # handles_stop_signals and unblocks them itself) or runs with the default behaviour.
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    # Before numpy's first import: a daemon without a BLAS pool can fork its bus workers'
    # server while it has a single thread (daemon/workers/forkserver.py).
    without_blas_threads()
    owned = False
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        owned = bool(getattr(args, "handles_stop_signals", False))
    finally:
        if not owned:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose > 1 else logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from servoflow.drivers.errors import ServoflowError

    from .errors import fail

    try:
        return int(args.func(args) or 0)
    except ServoflowError as exc:    # what a command left to us: its message, the table's code
        return fail(args.command, exc)
    finally:
        if owned:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)


if __name__ == "__main__":
    raise SystemExit(main())
