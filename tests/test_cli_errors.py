"""One error root, a few branches, one table of exit codes."""
from __future__ import annotations

import errno
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

import servoflow.daemon
from servoflow.config.loader import ConfigError
from servoflow.daemon.base.errors import MessageError, RequestError, StartError
from servoflow.daemon.cli.bringup import BringupError
from servoflow.daemon.cli.control_client import CommandError
from servoflow.daemon.cli.demo_cmd import EmulatorStartError
from servoflow.daemon.cli.errors import EXIT_FAILED, EXIT_NOT_RUNNING, EXIT_USAGE, CliError, exit_code
from servoflow.daemon.cli.main import main
from servoflow.daemon.inputs.common import InputStartError
from servoflow.daemon.loop.jsondepth import TooDeep
from servoflow.daemon.loop.loop import StartupError
from servoflow.daemon.loop.targets import InputError
from servoflow.daemon.motion.params import TuningError
from servoflow.daemon.service.control_socket import ControlError, DaemonNotRunning, SocketInUse
from servoflow.daemon.workers.forkserver import ForkServerError
from servoflow.drivers.errors import BusError, PortInUse, ServoflowError


def daemon_exceptions() -> list[type[BaseException]]:
    found = []
    for info in pkgutil.walk_packages(servoflow.daemon.__path__, "servoflow.daemon."):
        if info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        found += [c for _, c in inspect.getmembers(module, inspect.isclass)
                  if issubclass(c, BaseException) and c.__module__ == module.__name__]
    return found


def test_every_daemon_exception_has_the_one_root() -> None:
    classes = daemon_exceptions()
    assert len(classes) >= 14
    assert [c.__qualname__ for c in classes if not issubclass(c, ServoflowError)] == []
    assert issubclass(ConfigError, ServoflowError)


@pytest.mark.parametrize(("cls", "branch", "builtin"), [
    (StartupError, StartError, RuntimeError),
    (InputStartError, StartError, RuntimeError),
    (ForkServerError, StartError, RuntimeError),
    (EmulatorStartError, StartError, RuntimeError),
    (SocketInUse, StartError, OSError),
    (InputError, MessageError, ValueError),
    (TooDeep, MessageError, ValueError),
    (ControlError, RequestError, Exception),
    (TuningError, RequestError, ValueError),
    (DaemonNotRunning, RequestError, ConnectionError),
    (CommandError, CliError, Exception),
    (BringupError, CliError, Exception),
    (ConfigError, ServoflowError, ValueError),
])
def test_branches_keep_the_builtin_bases_code_catches(cls: type, branch: type, builtin: type) -> None:
    assert issubclass(cls, branch) and issubclass(cls, builtin)


def test_a_socket_in_use_is_still_an_os_error_with_its_errno() -> None:
    exc = SocketInUse(errno.EADDRINUSE, "another servoflow daemon is listening on /x")
    assert exc.errno == errno.EADDRINUSE and str(exc) == "[Errno 98] another servoflow daemon is listening on /x"


@pytest.mark.parametrize(("exc", "code"), [
    (ConfigError("robot.toml", "rate_hz", "must be > 0"), EXIT_USAGE),
    (TuningError("elbow: f must be finite and > 0"), EXIT_USAGE),
    (InputError("targets.elbow", "not a number"), EXIT_USAGE),
    (DaemonNotRunning("no servoflow daemon is listening on /x"), EXIT_NOT_RUNNING),
    (StartupError("no servo answered"), EXIT_FAILED),
    (PortInUse("/dev/ttyUSB0", "held by pid 7"), EXIT_FAILED),
    (BusError("timeout"), EXIT_FAILED),
    (OSError("disk full"), EXIT_FAILED),
    (CommandError("refused", EXIT_USAGE), EXIT_USAGE),
    (BringupError("no servo"), EXIT_FAILED),
])
def test_the_exit_code_table(exc: BaseException, code: int) -> None:
    assert exit_code(exc) == code


def test_a_refused_config_exits_2_with_its_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.toml"
    assert main(["run", "--config", str(missing)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("servoflow run: ") and "nope.toml" in err and "Traceback" not in err
