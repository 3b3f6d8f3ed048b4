"""Errors to exit codes and messages, in one place for every command.

=====  ==================  ==========================================================
code   name                when
=====  ==================  ==========================================================
0      ``EXIT_OK``         done
1      ``EXIT_FAILED``     it ran and failed: a bus or servo, start-up, a request the
                           daemon could not serve, a file that could not be written
2      ``EXIT_USAGE``      the input was refused: arguments, the robot file, a value,
                           a port that is missing or may not be opened
3      ``EXIT_NOT_RUNNING`` no daemon answers on the control socket
130    ``EXIT_INTERRUPTED`` Ctrl-C
141    ``EXIT_BROKEN_PIPE`` the reader of the output went away (``| head``): 128 + SIGPIPE,
                           as a shell reports a command a closed pipe stopped
=====  ==================  ==========================================================

A command either lets a :class:`~servoflow.drivers.errors.ServoflowError` reach
``servoflow.daemon.cli.main`` or hands it to :func:`fail` with some context; both print
``servoflow COMMAND: message`` on stderr and return :func:`exit_code`.
"""
from __future__ import annotations

import sys
from typing import TextIO

from servoflow.config.loader import ConfigError

from servoflow.drivers.errors import PortNotFound, PortPermissionDenied

from ..base.errors import MessageError, ServoflowError
from ..motion.params import TuningError
from ..service.control_socket import DaemonNotRunning

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_NOT_RUNNING = 3
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141


class CliError(ServoflowError):
    """A command's failure for the user: ``str()`` is the whole message (no traceback), and
    ``code`` the exit code it chose."""

    def __init__(self, message: str, code: int = EXIT_FAILED) -> None:
        super().__init__(message)
        self.code = code


def exit_code(exc: BaseException) -> int:
    if isinstance(exc, CliError):
        return exc.code
    if isinstance(exc, DaemonNotRunning):
        return EXIT_NOT_RUNNING
    # A port that does not exist or may not be opened is the user's input to fix (the path,
    # the dialout group), whichever command met it; a port held by another program is not.
    if isinstance(exc, (ConfigError, TuningError, MessageError, PortNotFound, PortPermissionDenied)):
        return EXIT_USAGE
    return EXIT_FAILED


def fail(command: str, exc: BaseException, stderr: TextIO | None = None, *,
         context: str = "", hint: str = "") -> int:
    """Print ``servoflow COMMAND: {context}{exc}{hint}`` and return the exit code."""
    (stderr or sys.stderr).write(f"servoflow {command}: {context}{exc}{hint}\n")
    return exit_code(exc)
