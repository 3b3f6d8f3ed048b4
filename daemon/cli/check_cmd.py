"""``servoflow check --config robot.toml``: validate a robot file and open nothing.

    servoflow check --config /etc/servoflow/robot.toml

The file goes through the same reader and validation as ``run`` and a reload, and nothing
else happens: no port, socket or servo is touched, so it is safe beside a running daemon
(the systemd unit runs it as ``ExecStartPre``). Exit 0 with a one-line summary, or 2 with
every problem (file, key, reason) on stderr. Addresses that reach another machine (allowed
by ``allow_remote = true``) are listed as warnings.
"""
from __future__ import annotations

import argparse
import sys
from typing import TextIO

from servoflow.config.loader import ConfigError, load_config, remote_endpoints
from servoflow.config.schema import RobotConfig

from .common_args import add_config
from .errors import EXIT_USAGE



def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "check", help="validate a robot file without opening anything", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config(p, required=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        for problem in exc.errors:
            err.write(f"{problem}\n")
        count = len(exc.errors)
        err.write(f"servoflow check: {args.config}: refused, {count} problem{_s(count)}\n")
        return EXIT_USAGE
    for warning in remote_endpoints(config):
        err.write(f"servoflow check: {args.config}: warning: {warning}\n")
    out.write(f"{args.config}: OK: {summary(config)}\n")
    return 0


def summary(config: RobotConfig) -> str:
    """``"3 joints, 1 bus, 2 inputs, 250 Hz"`` (groups only when there are some)."""
    counts = [(len(config.joints), "joint"), (len(config.buses), "bus"),
              (len(config.groups), "group"), (len(config.inputs), "input")]
    parts = [f"{n} {word}{_s(n, 'es' if word == 'bus' else 's')}" for n, word in counts
             if n or word != "group"]
    return ", ".join([*parts, f"{config.daemon.rate_hz:g} Hz"])


def _s(n: int, plural: str = "s") -> str:
    return "" if n == 1 else plural
