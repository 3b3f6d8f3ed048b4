"""servoflow.config: its errors under the one root, and what the package may not do."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
from test_config import dump

from servoflow.config import ConfigEditError, ConfigError, FileChanged, parse_config
from servoflow.drivers.errors import ServoflowError

ROOT = Path(__file__).resolve().parents[1]


# -- errors and layering ------------------------------------------------------------------------

def test_config_errors_are_servoflow_errors_and_still_value_errors() -> None:
    for cls in (ConfigError, ConfigEditError, FileChanged):
        assert issubclass(cls, ServoflowError) and issubclass(cls, ValueError), cls
    with pytest.raises(ServoflowError):
        parse_config(dump({"daemon": {"rate_hz": 0}}), "robot.toml")


def test_config_imports_no_daemon_module_and_neither_prints_nor_reads_argv() -> None:
    for path in sorted((ROOT / "config").glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                names = []
            assert not any(n.startswith("servoflow.daemon") or n == "argparse" for n in names), path
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id != "print", f"{path.name}:{node.lineno} prints"
            if isinstance(node, ast.Attribute) and node.attr == "argv":
                raise AssertionError(f"{path.name}:{node.lineno} reads argv")
