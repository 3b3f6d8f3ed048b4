"""servoflow.config.settings: every key defined once, and everything else derived from it.

The dataclasses' defaults, the loader, `servoflow init`'s output, the reload classification
and the reference page all follow the settings table; an input transport is table entries.
"""
from __future__ import annotations

import ast
import dataclasses
import datetime as dt
from pathlib import Path
from typing import Any

import pytest
from test_config import base, dump, only_problem, parse

from servoflow.config import (
    BusConfig,
    ConfigEditError,
    ConfigError,
    DaemonConfig,
    FileChanged,
    GroupConfig,
    InputConfig,
    LeaderConfig,
    OutputConfig,
    JointConfig,
    SafetyConfig,
    TemperatureLimits,
    VoltageLimits,
    ZenohConfig,
    diff_configs,
    parse_config,
    settings,
)
from servoflow.config.generate import ScannedServo, generate_config
from servoflow.config.reference import END, render_page
from servoflow.config.settings import InputTransport
from servoflow.drivers import control_table as tables
from servoflow.drivers.errors import ServoflowError

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "reference" / "config.md"
DATACLASSES = {
    "daemon": DaemonConfig, "bus": BusConfig, "joint": JointConfig, "group": GroupConfig,
    "input": InputConfig, "output": OutputConfig, "leader": LeaderConfig, "safety": SafetyConfig,
    "safety.temperature": TemperatureLimits, "safety.voltage": VoltageLimits, "zenoh": ZenohConfig,
}


def replaced(path: str, **changes: Any) -> tuple[settings.Setting, ...]:
    """The settings table with the key at ``path`` changed."""
    return tuple(dataclasses.replace(st, **changes) if st.path == path else st
                 for st in settings.SETTINGS)


# -- the table and the dataclasses ------------------------------------------------------------

def test_every_dataclass_field_is_one_setting_with_its_default() -> None:
    assert set(DATACLASSES) == set(settings.SECTIONS)
    for section, cls in DATACLASSES.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        keys = [st.name for st in settings.section(section)]
        assert sorted(keys) == sorted(fields), section
        for st in settings.section(section):
            f = fields[st.name]
            if st.kind == "table":
                assert f.default_factory is not dataclasses.MISSING, st.path
            elif st.required:
                assert f.default is dataclasses.MISSING, st.path
            else:
                assert f.default == st.field_default, st.path


def test_the_loader_reads_every_key_of_the_table() -> None:
    """A robot that sets every key loads (a key the loader did not read would be refused as
    unknown), and every key's value arrives in the config."""
    doc = base()
    doc["daemon"] |= {"units": "deg", "control_socket": "/tmp/sf.sock", "stale_after": 0.25,
                      "target_mode": "interpolate", "integrator": "semi-implicit",
                      "log_level": "debug", "servo_profile": True, "realtime_priority": 10,
                      "input_service": "thread", "set_modes": False, "leader_priority": True}
    doc["bus"][0] |= {"feedback_hz": 25.0, "worker": "thread", "allow_remote": False,
                      "feedback": ["position", "load"], "role": "follower"}
    doc["bus"].append({"name": "hand", "protocol": "feetech-sts", "port": "/dev/ttyUSB9",
                       "baudrate": 1_000_000, "role": "leader"})
    doc["leader"] = [{"joint": "wrist", "bus": "hand", "id": 4, "model": "STS3215", "offset": 2.0,
                      "invert": True, "range": [0.0, 30.0], "smoothing": 0.05}]
    doc["joint"][0] |= {"mode": "position", "offset": 1.0, "invert": True, "max_velocity": 90.0,
                        "max_acceleration": 900.0, "approach_velocity": 10.0, "period": 360.0,
                        "park": 0.0, "temperature": {"warn": 50.0, "limit": 60.0, "action": "release"},
                        "voltage": {"limit_below": 6.0, "warn_below": 6.5, "warn_above": 8.0,
                                    "limit_above": 8.5, "action": "release"},
                        "max_load": 40.0, "max_temperature": 55.0, "on_overheat": "hold",
                        "stall_after": 2.0}
    doc["group"] = [{"name": "neck", "joints": ["wrist", "elbow"], "euler": "zyx", "f": 1.0,
                     "zeta": 1.0, "r": 0.0, "method": "linear"}]
    doc["input"] = [
        {"type": "udp", "bind": "127.0.0.1:9120", "name": "a", "allow_remote": False,
         "max_message_bytes": 512, "max_rate_hz": 100.0},
        {"type": "tcp", "bind": "127.0.0.1:9121", "max_connections": 2, "idle_timeout": 5.0},
        {"type": "unix", "bind": "/tmp/sf-targets.sock", "max_connections": 3},
        {"type": "osc", "bind": "127.0.0.1:9000", "prefix": "/robot"},
        {"type": "serial", "bind": "/dev/ttyACM0", "baudrate": 57600},
    ]
    doc["output"] = [{"type": "osc", "to": "127.0.0.1:9130", "rate_hz": 30.0, "name": "plot",
                      "allow_remote": False}]
    doc["safety"] = {"on_stop": "release", "on_stale": "hold", "park_after": 5.0,
                     "park_timeout": 1.0, "temperature": {"warn": 45.0, "limit": 70.0,
                                                          "action": "hold"},
                     "voltage": {"limit_below": 9.0, "warn_below": 10.0, "warn_above": 13.0,
                                 "limit_above": 14.0, "action": "hold"}}
    doc["zenoh"] = {"robot": "arm1", "mode": "peer", "listen": ["tcp/127.0.0.1:7448"],
                    "connect": ["tcp/[::1]:7447"], "scouting": False, "state_hz": 25.0,
                    "allow_remote": False, "allow_control": True, "max_message_bytes": 1024,
                    "max_rate_hz": 200.0, "ros2_joint_states": True}
    given = {f"{section}.{key}" for section, key in _keys_set(doc)}
    assert given >= {st.path for st in settings.SETTINGS}
    config = parse(doc)  # no unknown key, no problem
    assert config.daemon.realtime_priority == 10 and config.bus("arm").feedback_hz == 25.0
    assert config.joint("shoulder").voltage.limit_above == 8.5
    shoulder = config.joint("shoulder")
    assert (shoulder.max_load, shoulder.max_temperature, shoulder.on_overheat, shoulder.stall_after) == (
        40.0, 55.0, "hold", 2.0)
    assert [i.max_connections for i in config.inputs[1:3]] == [2, 3]
    assert config.inputs[3].prefix == "/robot" and config.inputs[4].baudrate == 57600
    assert config.bus("arm").feedback == ("position", "load")
    assert config.outputs[0].rate_hz == 30.0 and config.outputs[0].name == "plot"
    assert config.zenoh is not None and config.zenoh.listen == ("tcp/127.0.0.1:7448",)
    assert config.zenoh.allow_control and config.zenoh.max_rate_hz == 200.0
    assert config.zenoh.ros2_joint_states


def _keys_set(doc: dict[str, Any]) -> set[tuple[str, str]]:
    """(section, key) for every key ``doc`` sets, sub-tables of joints and safety included."""
    out: set[tuple[str, str]] = set()
    sections = {"daemon": [doc["daemon"]], "safety": [doc["safety"]], "bus": doc["bus"],
                "joint": doc["joint"], "group": doc["group"], "input": doc["input"],
                "output": doc.get("output", []), "zenoh": [doc["zenoh"]], "leader": doc.get("leader", [])}
    for section, tables_ in sections.items():
        for t in tables_:
            for key, value in t.items():
                out.add((section, key))
                if isinstance(value, dict):  # [joint.voltage] takes [safety.voltage]'s keys
                    out |= {(f"safety.{key}", k) for k in value}
    return out


# -- the loader follows the table ---------------------------------------------------------------

def test_a_range_in_the_table_is_the_loaders(monkeypatch: pytest.MonkeyPatch) -> None:
    doc = base()
    doc["daemon"]["realtime_priority"] = 60
    assert parse(doc).daemon.realtime_priority == 60
    monkeypatch.setattr(settings, "SETTINGS", replaced("daemon.realtime_priority", at_most=50))
    p = only_problem(doc)
    assert (p.key, p.reason) == ("daemon.realtime_priority", "must be between 0 and 50, got 60")


def test_a_new_input_transport_is_entries_in_the_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """No loader code names a transport: a toy one is a transport entry, its name among the
    types, and its name on the keys it takes."""
    monkeypatch.setitem(settings.INPUT_TRANSPORTS, "toy",  # type: ignore[index]
                        InputTransport("toy", "address", "tcp", "a toy stream"))
    table = replaced("input.type", choices=(*settings.INPUT_TYPES, "toy"))
    monkeypatch.setattr(settings, "SETTINGS", table)
    monkeypatch.setattr(settings, "SETTINGS", replaced("input.max_connections",
                                                       inputs=("tcp", "unix", "toy")))
    doc = base()
    doc["input"] = [{"type": "toy", "bind": "127.0.0.1:9300", "max_connections": 3}]
    toy = parse(doc).inputs[0]
    assert (toy.name, toy.host, toy.port, toy.max_connections) == ("toy 127.0.0.1:9300", "127.0.0.1", 9300, 3)
    assert toy.baudrate is None  # a key it does not take holds its unset value
    doc["input"][0]["baudrate"] = 9600
    p = only_problem(doc)
    assert (p.key, p.reason) == ("input[0].baudrate", "only applies to serial inputs, this one is toy")
    # Its endpoint is tcp's: the same bind twice clashes.
    doc["input"] = [{"type": "toy", "bind": "127.0.0.1:9300"}, {"type": "tcp", "bind": "127.0.0.1:9300"}]
    assert only_problem(doc).reason == "already used by input[0]"


# -- what else is derived -----------------------------------------------------------------------

def test_reload_classification_is_the_tables(monkeypatch: pytest.MonkeyPatch) -> None:
    old = parse(base())
    new = parse({**base(), "daemon": {"rate_hz": 200, "target_mode": "interpolate"}})
    assert [c.key for c in diff_configs(old, new).restart] == ["daemon.target_mode"]
    monkeypatch.setattr(settings, "SETTINGS", replaced("daemon.target_mode", reload="live"))
    d = diff_configs(old, new)
    assert [c.key for c in d.live] == ["daemon.target_mode"] and not d.restart


def test_init_writes_the_tables_defaults_and_comments(monkeypatch: pytest.MonkeyPatch) -> None:
    xl = tables.get_model("XL430-W250", "dynamixel2")
    servos = [ScannedServo(1, xl, 1060, 46, (0, 4095))]
    now = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    monkeypatch.setattr(settings, "SETTINGS", replaced("daemon.stale_after", default=0.75,
                                                       short="how long a target lasts"))
    monkeypatch.setattr(settings, "SETTINGS", replaced("safety.on_stop", default="release"))
    text = generate_config("dynamixel2", "/dev/ttyUSB0", 1_000_000, servos, now=now)
    lines = text.splitlines()
    assert any(line.startswith("stale_after = 0.75 ") and line.endswith("# how long a target lasts")
               for line in lines), text
    assert any(line.startswith('on_stop = "release" ')
               and line.endswith("# hold | release | park (park needs `park` on every joint)")
               for line in lines), text


# -- the reference page -------------------------------------------------------------------------

REGENERATE = "make config-reference"


def test_reference_page_is_the_rendered_table() -> None:
    text = PAGE.read_text(encoding="utf-8")
    assert render_page(text) == text, (
        f"{PAGE.relative_to(ROOT)} differs from the settings table (config/settings.py); "
        f"regenerate its tables with `{REGENERATE}`")


def test_reference_page_drifts_when_the_table_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    text = PAGE.read_text(encoding="utf-8")
    monkeypatch.setattr(settings, "SETTINGS", replaced("joint.zeta", help="how springy"))
    rendered = render_page(text)
    assert rendered != text and "| `zeta` | number >= 0 |  | required | live | how springy |" in rendered


def test_reference_page_must_hold_every_table() -> None:
    text = PAGE.read_text(encoding="utf-8")
    start = text.index("<!-- generated: group -->")
    without_groups = text[:start] + text[text.index(END, start) + len(END):]
    with pytest.raises(ValueError, match="group"):
        render_page(without_groups)
    with pytest.raises(ValueError, match="unknown generated block 'servo'"):
        render_page(text + f"\n<!-- generated: servo -->\n{END}\n")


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


@pytest.mark.parametrize("key,value,reason", [
    ("max_load", 120.0, "max_load"),
    ("max_load", 0.0, "max_load"),
    ("on_overheat", "melt", "on_overheat"),
    ("stall_after", -1.0, "stall_after"),
    ("max_temperature", 90.0, "Temperature Limit"),
])
def test_protection_keys_are_checked(key: str, value: Any, reason: str) -> None:
    doc = base()
    doc["joint"][0] |= {"model": "XL430-W250", key: value}
    with pytest.raises(ConfigError) as caught:
        parse(doc)
    text = str(caught.value)
    assert f"joint[0].{key}" in text or key in text
    assert reason in text
