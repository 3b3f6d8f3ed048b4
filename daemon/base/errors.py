"""The daemon's branches of the error tree. Every error servoflow raises on purpose derives from
:class:`~servoflow.drivers.errors.ServoflowError`:

* ``BusError`` (drivers): a bus, a port or a servo failed;
* ``ConfigError`` (config): a robot file or one of its values was refused;
* :class:`StartError`: the daemon, or a part of it, could not start (the loop, an input, the
  control socket, the fork server, the demo's emulator);
* :class:`MessageError`: a message from outside (a target, a control request) was refused;
* :class:`RequestError`: a control request cannot be served, or no daemon answers it;
* the command line's own (``servoflow.daemon.cli.errors.CliError``: bring-up, client).

The concrete classes live beside the code that raises them and keep the builtin base code
already catches them by (``RuntimeError``, ``ValueError``, ``OSError``).
"""
from __future__ import annotations

from servoflow.drivers.errors import ServoflowError

__all__ = ["MessageError", "RequestError", "ServoflowError", "StartError"]


class StartError(ServoflowError):
    """Something the daemon needs could not be started; nothing was left half started."""


class MessageError(ServoflowError, ValueError):
    """A message from outside the daemon was refused; the message says which field and why."""


class RequestError(ServoflowError):
    """A request to the daemon cannot be served, or there is no daemon to serve it."""
