"""Talking to a running daemon from the tuning commands: find its socket, ask, explain failures.

The socket is found by :func:`socket_path`, as ``servoflow status`` finds it (``--socket``,
else the config's ``daemon.control_socket``, else the systemd default); requests go through
:func:`~servoflow.daemon.service.control_socket.request`, one connection each (a local Unix socket connects in tens of
microseconds, and the daemon keeps no per-client state to lose).
"""
from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from typing import Any

from ..service.control_socket import DaemonNotRunning, request
from .errors import EXIT_FAILED, EXIT_NOT_RUNNING, EXIT_USAGE, CliError

TIMEOUT = 3.0


class CommandError(CliError):
    """A command talking to the daemon failed; the message is for the user as is."""


def socket_path(args: argparse.Namespace) -> str:
    """The control socket: --socket, else the config's daemon.control_socket, else the default."""
    if args.socket:
        return str(args.socket)
    if args.config:
        from servoflow.config.loader import load_config

        return load_config(args.config).daemon.control_socket
    from servoflow.config.schema import DEFAULT_CONTROL_SOCKET

    return DEFAULT_CONTROL_SOCKET


class ControlClient:
    """Request/reply with one daemon. Errors become :class:`CommandError` with a clear message."""

    def __init__(self, path: str, *, config: str | None = None, timeout: float = TIMEOUT) -> None:
        self.path = path
        self.config = config
        self.timeout = timeout

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ControlClient:
        from servoflow.config.loader import ConfigError

        try:
            return cls(socket_path(args), config=getattr(args, "config", None))
        except ConfigError as exc:
            raise CommandError(str(exc), EXIT_USAGE) from None

    def not_running(self) -> str:
        how = f"servoflow run --config {self.config or 'robot.toml'}"
        return f"no daemon answering on {self.path} (is `{how}` running?)"

    def call(self, cmd: str, **fields: Any) -> dict[str, Any]:
        """Send ``{"cmd": cmd, **fields}``; the reply without ``ok``, or CommandError."""
        req: Mapping[str, Any] = {"cmd": cmd, **fields}
        try:
            reply = request(self.path, req, timeout=self.timeout)
        except DaemonNotRunning as exc:
            if os.path.exists(self.path) and not os.access(self.path, os.R_OK | os.W_OK):
                raise CommandError(str(exc), EXIT_NOT_RUNNING) from None  # permissions: its message says why
            raise CommandError(self.not_running(), EXIT_NOT_RUNNING) from None
        except TimeoutError:
            raise CommandError(f"the daemon on {self.path} did not answer within {self.timeout:g} s", EXIT_FAILED) from None
        except (OSError, ValueError) as exc:
            raise CommandError(f"{self.path}: {exc}", EXIT_FAILED) from None
        if not reply.get("ok"):
            error = str(reply.get("error", "request failed"))
            if error.startswith("cmd: unknown command"):
                error = (f"the daemon on {self.path} does not know {cmd!r}: it is an older "
                         "servoflow; restart it with this version")
            raise CommandError(error, EXIT_USAGE)
        return reply
