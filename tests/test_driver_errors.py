"""Every error the drivers raise on purpose derives from ServoflowError and keeps its builtin
base; errors.py sits below the modules that raise them (it imports nothing of servoflow)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from servoflow.drivers import errors
from servoflow.drivers.errors import (
    RegisterValueError,
    ServoflowError,
    TableError,
    UnknownFamily,
    UnknownModel,
    UnknownRegister,
)
from servoflow.drivers.families import family
from servoflow.drivers.control_table import get_model
from servoflow.drivers.sim.emulator.pty_link import LinkInUse
from servoflow.drivers.wire.codec import Unsupported, codec_for
from servoflow.drivers.wire.wire_packets import WireError
from servoflow.drivers.wire.wire_dxl1 import decode


@pytest.mark.parametrize(("cls", "builtin"), [
    (TableError, LookupError), (UnknownModel, LookupError), (UnknownRegister, LookupError),
    (RegisterValueError, ValueError), (UnknownFamily, ValueError), (WireError, ValueError),
    (Unsupported, NotImplementedError), (LinkInUse, FileExistsError),
])
def test_under_the_root_with_the_builtin_base_kept(cls: type[Exception], builtin: type[Exception]) -> None:
    assert issubclass(cls, ServoflowError) and issubclass(cls, builtin)


def test_the_raised_errors_are_caught_by_the_root() -> None:
    with pytest.raises(ServoflowError):
        get_model("no-such-servo")
    with pytest.raises(ServoflowError):
        get_model("XL430-W250").reg("no_such_register")
    with pytest.raises(ServoflowError):
        get_model("XL430-W250").encode("goal_position", 1 << 40)
    with pytest.raises(ServoflowError):
        family("no-such-family")
    with pytest.raises(ServoflowError):
        codec_for("dynamixel1").reboot(1)
    with pytest.raises(ServoflowError):
        decode(b"\x00\x01")


def test_errors_module_imports_nothing_of_servoflow() -> None:
    tree = ast.parse(Path(errors.__file__).read_text(encoding="utf-8"))
    imported = [("." * n.level) + (n.module or "") for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert [m for m in imported if m.startswith(("servoflow", "."))] == []
