"""Read and validate a robot TOML file into a :class:`~servoflow.config.schema.RobotConfig`.

Validation happens entirely here, before anything moves: a file with any problem is refused
with a :class:`ConfigError` listing every problem found (not just the first), each naming the
file, the key path (``joint[2] 'elbow'.max``) and the reason. Config files are data only:
parsed with ``tomllib``, never evaluated.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import math
import os
import re
import stat
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from servoflow.config import schema as s
from servoflow.config.schema import RobotConfig
from servoflow.drivers import tables
from servoflow.drivers.errors import ServoflowError
from servoflow.drivers.units import JointUnits

# The follower's integrators (servoflow.daemon.follower.SecondOrderFollower.INTEGRATORS);
# listed here so that loading a config never imports the daemon. tests/test_config.py
# checks the two lists agree.
INTEGRATORS: tuple[str, ...] = ("exact", "pole-matching", "semi-implicit", "backward-euler")

# Words people type for our keys; offered before difflib's closest spelling.
_ALIASES: Mapping[str, str] = {
    "damping": "zeta",
    "frequency": "f",
    "freq": "f",
    "response": "r",
    "baud": "baudrate",
    "baud_rate": "baudrate",
    "rate": "rate_hz",
    "servo_id": "id",
    "minimum": "min",
    "maximum": "max",
    "inverted": "invert",
    "reverse": "invert",
    "buses": "bus",
    "joints": "joint",
    "inputs": "input",
    "groups": "group",
    "address": "bind",
    "listen": "bind",
}
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]{0,63}")
_MISSING = object()


@dataclass(frozen=True)
class ConfigProblem:
    """One thing wrong with a config file."""

    file: str
    key: str
    reason: str

    def __str__(self) -> str:
        return f"{self.file}: {self.key}: {self.reason}" if self.key else f"{self.file}: {self.reason}"


class ConfigError(ServoflowError, ValueError):
    """A config file was refused. ``errors`` lists every problem; str() shows them all.

    A :class:`~servoflow.drivers.errors.ServoflowError` (the config branch of the one root)
    that is still the ValueError it always was, so older ``except ValueError`` keeps working.

    ``ConfigError(file, key, reason)`` builds a one-problem error; ``ConfigError.of(problems)``
    one with several. ``file``/``key``/``reason`` are those of the first problem.
    """

    def __init__(self, file: str, key: str = "", reason: str = "") -> None:
        self.errors: list[ConfigProblem] = [ConfigProblem(str(file), key, reason)]
        super().__init__(str(self))

    @classmethod
    def of(cls, problems: Sequence[ConfigProblem]) -> ConfigError:
        if not problems:
            raise ValueError("ConfigError needs at least one problem")
        error = cls(problems[0].file, problems[0].key, problems[0].reason)
        error.errors = list(problems)
        error.args = (str(error),)
        return error

    @property
    def file(self) -> str:
        return self.errors[0].file

    @property
    def key(self) -> str:
        return self.errors[0].key

    @property
    def reason(self) -> str:
        return self.errors[0].reason

    def __str__(self) -> str:
        if len(self.errors) == 1:
            return str(self.errors[0])
        lines = "\n".join(f"  {p}" for p in self.errors)
        return f"{self.file}: {len(self.errors)} problems:\n{lines}"


# Largest robot file we read: the shipped examples are under 4 KB, and parsing a MiB of
# dense TOML already takes about 0.3 s (during a reload, beside the running loop).
MAX_CONFIG_BYTES = 1 << 20
_READ_CHUNK = 1 << 16


def read_config_file(path: str | Path) -> tuple[bytes, os.stat_result]:
    """The bytes of the robot file at ``path`` and its ``fstat``; every reader of a robot
    file (load, reload, check, saves) goes through here.

    Only a regular file of at most :data:`MAX_CONFIG_BYTES` is read, and never more than
    that many bytes, even if it grows while being read: a device, FIFO or runaway file is
    refused with a :class:`ConfigError` naming the file instead of filling memory.
    """
    name = str(path)
    try:
        # stat before open: opening a serial device or a FIFO has effects of its own
        # (a modem-control toggle, waiting for a writer).
        _check_readable(name, os.stat(path))
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as e:
        raise ConfigError(name, "", f"cannot read: {e.strerror or e}") from None
    try:
        info = os.fstat(fd)
        _check_readable(name, info)  # the path may have been swapped since the stat
        chunks: list[bytes] = []
        total = 0
        while chunk := os.read(fd, min(_READ_CHUNK, MAX_CONFIG_BYTES + 1 - total)):
            chunks.append(chunk)
            total += len(chunk)
            if total > MAX_CONFIG_BYTES:
                raise ConfigError(name, "", f"grew beyond {_size_limit()} while being read; "
                                  "a robot file may not be larger")
    except OSError as e:
        raise ConfigError(name, "", f"cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)
    return b"".join(chunks), info


def _check_readable(name: str, info: os.stat_result) -> None:
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(name, "", f"is {_file_kind(info.st_mode)}, not a regular file; "
                          "give the path of the robot's TOML file")
    if info.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(name, "", f"is {info.st_size} bytes; a robot file may be at most "
                          f"{_size_limit()}")


def _size_limit() -> str:
    return f"{MAX_CONFIG_BYTES} bytes ({MAX_CONFIG_BYTES >> 20} MiB)"


def _file_kind(mode: int) -> str:
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
             (stat.S_ISSOCK, "a socket"))
    return next((kind for test, kind in kinds if test(mode)), "a special file")


def load_config(path: str | Path) -> RobotConfig:
    """Read (:func:`read_config_file`), parse and validate the robot file at ``path``."""
    name = str(path)
    data, _ = read_config_file(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(name, "", f"not UTF-8 text (byte {e.start})") from None
    return parse_config(text, name, path=Path(path))


def parse_config(text: str, source: str = "<config>", *, path: Path | None = None) -> RobotConfig:
    """Validate TOML ``text``; ``source`` names it in errors.

    With ``path`` (as ``load_config`` passes), relative socket paths are taken relative to
    the file's folder and ``RobotConfig.source`` is set.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise toml_syntax_error(source, e) from None
    ctx = _Context(source, path.resolve().parent if path is not None else None)
    config = _Parser(ctx).robot(doc)
    if config is None:
        raise ConfigError.of(ctx.problems)
    return dataclasses.replace(config, source=path,
                               digest=hashlib.sha256(text.encode("utf-8")).hexdigest())


def toml_syntax_error(source: str, error: tomllib.TOMLDecodeError) -> ConfigError:
    """A tomllib error as a ConfigError whose key is "line L, column C"."""
    message = str(error)
    where = re.search(r" \(at (line (\d+), column (\d+)|end of document)\)$", message)
    if where is None:
        return ConfigError(source, "", f"TOML syntax error: {message}")
    reason = message[: where.start()]
    return ConfigError(source, where.group(1), f"TOML syntax error: {reason[:1].lower()}{reason[1:]}")


def _describe(value: object) -> str:
    if isinstance(value, bool):
        return f"{str(value).lower()} (a boolean)"
    if isinstance(value, str):
        return f"{value!r} (a string)"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    return f"a {type(value).__name__}"


def _suggest(word: str, known: Iterable[str]) -> str:
    known = list(known)
    alias = _ALIASES.get(word.lower())
    close = [alias] if alias in known else difflib.get_close_matches(word, known, n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _choice_error(value: str, choices: Sequence[str]) -> str:
    listed = ", ".join(repr(c) for c in choices)
    return f"must be one of {listed}, got {value!r}{_suggest(value, choices)}"


class _Context:
    """Where problems are collected while parsing one file."""

    def __init__(self, source: str, base_dir: Path | None) -> None:
        self.source = source
        self.base_dir = base_dir
        self.problems: list[ConfigProblem] = []

    def error(self, key: str, reason: str) -> None:
        self.problems.append(ConfigProblem(self.source, key, reason))

    def resolve(self, path: str) -> str:
        """A filesystem path from the file: ``~`` expanded, relative to the file's folder."""
        expanded = Path(path).expanduser()
        if not expanded.is_absolute() and self.base_dir is not None:
            expanded = self.base_dir / expanded
        return str(expanded)


class _Table:
    """Typed access to one TOML table; every getter records the key as known.

    Getters return None for a missing optional key and for any bad value (after recording
    the problem), so later cross-checks skip what is already reported.
    """

    def __init__(self, ctx: _Context, data: Mapping[str, Any], path: str) -> None:
        self.ctx = ctx
        self.data = data
        self.path = path
        self.known: list[str] = []

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, reason: str) -> None:
        self.ctx.error(self.key(key), reason)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, required: bool = False) -> Any:
        if key not in self.known:
            self.known.append(key)
        if key not in self.data:
            if required:
                self.error(key, "missing required key")
            return _MISSING
        return self.data[key]

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        required: bool = False,
        above: float | None = None,
        at_least: float | None = None,
        at_most: float | None = None,
    ) -> float | None:
        value = self.raw(key, required)
        if value is _MISSING:
            return default
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.error(key, f"must be a number, got {_describe(value)}")
            return None
        if not math.isfinite(value):
            self.error(key, f"must be a finite number, got {value}")
            return None
        if above is not None and not value > above:
            self.error(key, f"must be greater than {above:g}, got {value!r}")
            return None
        if at_least is not None and at_most is not None and not at_least <= value <= at_most:
            self.error(key, f"must be between {at_least:g} and {at_most:g}, got {value!r}")
            return None
        if at_least is not None and value < at_least:
            self.error(key, f"must be at least {at_least:g}, got {value!r}")
            return None
        if at_most is not None and value > at_most:
            self.error(key, f"must be at most {at_most:g}, got {value!r}")
            return None
        return float(value)

    def integer(
        self, key: str, default: int | None = None, *, required: bool = False, lo: int | None = None,
        hi: int | None = None,
    ) -> int | None:
        value = self.raw(key, required)
        if value is _MISSING:
            return default
        if isinstance(value, bool) or not isinstance(value, int):
            self.error(key, f"must be an integer, got {_describe(value)}")
            return None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            span = f"between {lo} and {hi}" if lo is not None and hi is not None else (
                f"at least {lo}" if lo is not None else f"at most {hi}")
            self.error(key, f"must be {span}, got {value}")
            return None
        return value

    def string(
        self, key: str, default: str | None = None, *, required: bool = False,
        choices: Sequence[str] | None = None,
    ) -> str | None:
        value = self.raw(key, required)
        if value is _MISSING:
            return default
        if not isinstance(value, str):
            self.error(key, f"must be a string, got {_describe(value)}")
            return None
        if choices is not None and value not in choices:
            self.error(key, _choice_error(value, choices))
            return None
        if choices is None and not value.strip():
            self.error(key, "must not be empty")
            return None
        return value

    def boolean(self, key: str, default: bool) -> bool | None:
        value = self.raw(key)
        if value is _MISSING:
            return default
        if not isinstance(value, bool):
            self.error(key, f"must be true or false, got {_describe(value)}")
            return None
        return value

    def name(self, key: str = "name") -> str | None:
        value = self.string(key, required=True)
        if value is not None and not _NAME.fullmatch(value):
            self.error(key, "must start with a letter or '_' and hold only letters, digits, "
                       f"'_' and '-' (at most 64), got {value!r}")
            return None
        return value

    def table(self, key: str, path: str | None = None) -> _Table | None:
        value = self.raw(key)
        if value is _MISSING:
            return None
        if not isinstance(value, dict):
            self.error(key, f"must be a table, got {_describe(value)}")
            return None
        return _Table(self.ctx, value, path or self.key(key))

    def finish(self) -> None:
        """Report every key no getter asked for."""
        for key in self.data:
            if key not in self.known:
                self.error(key, f"unknown key{_suggest(key, self.known)}")


class _Parser:
    """Builds the config section by section.

    Each section returns only its valid entries; problems go to the context. Cross-checks
    use what is valid, and names that are declared but invalid (``declared``) do not cause
    follow-on "no such bus" errors.
    """

    def __init__(self, ctx: _Context) -> None:
        self.ctx = ctx
        self.labels: dict[str, str] = {}  # joint name -> "joint[2] 'elbow'"

    # -- whole file ---------------------------------------------------------------------

    def robot(self, doc: Mapping[str, Any]) -> RobotConfig | None:
        top = _Table(self.ctx, doc, "")
        daemon_table = top.table("daemon")
        if daemon_table is None and not top.has("daemon"):
            self.ctx.error("daemon", "missing required table [daemon] (it holds rate_hz)")
        daemon = self.daemon(daemon_table) if daemon_table is not None else None
        safety = self.safety(top.table("safety"), daemon)
        bus_items = self.array(top, "bus", required=True)
        buses = self.buses(bus_items, daemon)
        joint_items = self.array(top, "joint", required=True)
        joints = self.joints(joint_items, buses, _declared(bus_items), safety, daemon)
        groups = self.groups(self.array(top, "group"), joints, _declared(joint_items))
        inputs = self.inputs(self.array(top, "input"), daemon, buses)
        top.finish()
        if safety is not None:
            self.park_poses(safety, joints)
        if self.ctx.problems or daemon is None or safety is None:
            return None
        return s.RobotConfig(daemon=daemon, buses=buses, joints=joints, groups=groups,
                             inputs=inputs, safety=safety)

    def array(self, top: _Table, key: str, *, required: bool = False) -> list[_Table]:
        value = top.raw(key)
        if value is _MISSING or (required and value == []):
            if required:
                self.ctx.error(key, f"missing: at least one [[{key}]] is required")
            return []
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.ctx.error(key, f"must be an array of tables ([[{key}]]), got {_describe(value)}")
            return []
        out = []
        for i, item in enumerate(value):
            name = item.get("name")
            label = f"{key}[{i}] {name!r}" if isinstance(name, str) else f"{key}[{i}]"
            out.append(_Table(self.ctx, item, label))
        return out

    # -- sections -----------------------------------------------------------------------

    def daemon(self, t: _Table) -> s.DaemonConfig | None:
        lo, hi = s.DEFAULT_RATE_LIMITS
        values = dict(
            rate_hz=t.number("rate_hz", required=True, at_least=lo, at_most=hi),
            units=t.string("units", "deg", choices=s.UNITS),
            control_socket=t.string("control_socket", s.DEFAULT_CONTROL_SOCKET),
            stale_after=t.number("stale_after", 0.5, above=0.0),
            target_mode=t.string("target_mode", "extrapolate", choices=s.TARGET_MODES),
            integrator=t.string("integrator", "exact", choices=INTEGRATORS),
            log_level=t.string("log_level", "info", choices=s.LOG_LEVELS),
            servo_profile=t.boolean("servo_profile", False),
            realtime_priority=t.integer("realtime_priority", 0, lo=0, hi=99),
            input_service=t.string("input_service", "auto", choices=s.INPUT_SERVICES),
        )
        t.finish()
        if any(v is None for v in values.values()):
            return None
        values["control_socket"] = self.ctx.resolve(values["control_socket"])
        return s.DaemonConfig(**values)  # type: ignore[arg-type]

    def buses(self, items: list[_Table], daemon: s.DaemonConfig | None) -> tuple[s.BusConfig, ...]:
        out: list[s.BusConfig] = []
        names: dict[str, str] = {}
        ports: dict[str, str] = {}
        for t in items:
            name = t.name()
            protocol = t.string("protocol", required=True, choices=s.PROTOCOLS)
            port = t.string("port", required=True)
            baudrate = t.integer("baudrate", required=True, lo=1)
            rate = daemon.rate_hz if daemon is not None else None
            feedback = t.number("feedback_hz", None, above=0.0)
            if feedback is not None and rate is not None and feedback > rate:
                t.error("feedback_hz", f"must be at most daemon.rate_hz ({rate:g}), got {feedback!r}")
                feedback = None
            worker = t.string("worker", "auto", choices=s.BUS_WORKERS)
            allow_remote = t.boolean("allow_remote", False)
            t.finish()
            if port is not None and not _url_stays_local(t, "port", port, allow_remote, "bus"):
                port = None
            if name is not None:
                if name in names:
                    t.error("name", f"duplicate bus name (also {names[name]})")
                names.setdefault(name, t.path)
            if port is not None:
                if port in ports:
                    t.error("port", f"already used by {ports[port]}; one bus per port")
                ports.setdefault(port, t.path)
            if None in (name, protocol, port, baudrate, worker, allow_remote) or (
                    t.has("feedback_hz") and feedback is None):
                continue
            if feedback is None:
                feedback = min(50.0, rate) if rate is not None else 50.0
            out.append(s.BusConfig(name=name, protocol=protocol, port=port,  # type: ignore[arg-type]
                                   baudrate=baudrate, feedback_hz=feedback,  # type: ignore[arg-type]
                                   worker=worker, allow_remote=allow_remote))  # type: ignore[arg-type]
        return tuple(out)

    def joints(
        self,
        items: list[_Table],
        buses: tuple[s.BusConfig, ...],
        declared_buses: set[str],
        safety: s.SafetyConfig | None,
        daemon: s.DaemonConfig | None,
    ) -> tuple[s.JointConfig, ...]:
        bus_by_name = {b.name: b for b in buses}
        out: list[s.JointConfig] = []
        ids: dict[tuple[str, int], str] = {}
        checked_bauds: set[tuple[str, str]] = set()
        for t in items:
            name = t.name()
            bus_name = t.string("bus", required=True)
            bus = bus_by_name.get(bus_name) if bus_name is not None else None
            if bus_name is not None and bus_name not in declared_buses:
                t.error("bus", f"no bus named {bus_name!r}{_suggest(bus_name, declared_buses)}"
                        f" (buses: {', '.join(sorted(declared_buses)) or 'none'})")
            max_id = tables.get_family(bus.protocol).max_id if bus is not None else 253
            servo_id = t.integer("id", required=True, lo=0, hi=max_id)
            model = self.model(t, bus)
            lo = t.number("min", required=True)
            hi = t.number("max", required=True)
            if lo is not None and hi is not None and not hi > lo:
                t.error("max", f"must be greater than min ({lo!r}), got {hi!r}")
            values = dict(
                offset=t.number("offset", 0.0),
                invert=t.boolean("invert", False),
                f=t.number("f", required=True, above=0.0),
                zeta=t.number("zeta", required=True, at_least=0.0),
                r=t.number("r", required=True),
            )
            optional = dict(
                max_velocity=t.number("max_velocity", above=0.0),
                max_acceleration=t.number("max_acceleration", above=0.0),
                approach_velocity=t.number("approach_velocity", above=0.0),
                period=t.number("period", above=0.0),
                park=t.number("park"),
            )
            vmax, approach = optional["max_velocity"], optional["approach_velocity"]
            if vmax is not None and approach is not None and approach > vmax:
                t.error("approach_velocity", f"must be at most max_velocity ({vmax:g}), got {approach!r}")
            park = optional["park"]
            if park is not None and lo is not None and hi is not None and not lo <= park <= hi:
                t.error("park", f"must be within min and max ({lo!r} .. {hi!r}), got {park!r}")
            temperature = self.temperature(t.table("temperature"),
                                           safety.temperature if safety else s.TemperatureLimits())
            voltage = self.voltage(t.table("voltage"), safety.voltage if safety else s.VoltageLimits())
            t.finish()
            if name is not None:
                if name in self.labels:
                    t.error("name", f"duplicate joint name (also {self.labels[name]})")
                self.labels.setdefault(name, t.path)
            if bus is not None and servo_id is not None:
                other = ids.setdefault((bus.name, servo_id), t.path)
                if other != t.path:
                    t.error("id", f"duplicate id {servo_id} on bus {bus.name!r} (also {other})")
            if model is not None and bus is not None and (bus.name, model.name) not in checked_bauds:
                checked_bauds.add((bus.name, model.name))
                if bus.baudrate not in model.baud_codes.values():
                    rates = ", ".join(str(b) for b in sorted(model.baud_codes.values()))
                    t.error("model", f"{model.name} cannot talk at bus {bus.name!r} baudrate "
                            f"{bus.baudrate} (it supports {rates})")
            required = (name, bus, servo_id, lo, hi, temperature, voltage, *values.values())
            if (any(v is None for v in required) or (t.has("model") and model is None)
                    or any(optional[k] is None and t.has(k) for k in optional) or not hi > lo):  # type: ignore[operator]
                continue
            if model is not None and optional["period"] is None and daemon is not None:
                self.physical_range(t, model, lo, hi, values["offset"], values["invert"],  # type: ignore[arg-type]
                                    daemon.units)
            out.append(s.JointConfig(name=name, bus=bus.name, id=servo_id,  # type: ignore[arg-type,union-attr]
                                     model=model.name if model else None, min=lo, max=hi,
                                     temperature=temperature, voltage=voltage,
                                     **values, **optional))  # type: ignore[arg-type]
        return tuple(out)

    def model(self, t: _Table, bus: s.BusConfig | None) -> tables.Model | None:
        name = t.string("model")
        if name is None:
            return None
        found: dict[str, tables.Model] = {}
        for family in tables.FAMILIES:
            try:
                found[family] = tables.get_model(name, family)
            except tables.UnknownModel:
                pass
        if bus is not None and bus.protocol in found:
            return found[bus.protocol]
        if not found:
            family = bus.protocol if bus is not None else None
            known = [m.name for m in tables.models(family)]
            listed = f" (known {family} models: {', '.join(known)})" if family else ""
            t.error("model", f"unknown servo model {name!r}{_suggest(name, known)}{listed}")
        elif bus is not None:
            other = next(iter(found.values()))
            t.error("model", f"{other.name} is a {' and '.join(found)} servo, but bus "
                    f"{bus.name!r} is {bus.protocol}")
        return None  # or the joint's bus is invalid: that is reported already

    def physical_range(self, t: _Table, model: tables.Model, lo: float, hi: float, offset: float,
                       invert: bool, units: str) -> None:
        """Limits must lie inside what the servo reaches in single-turn position mode."""
        convert = JointUnits(model, offset, invert, units=units)
        ends = convert.reach()
        # Half a tick of slack: a limit written from a reading of the end tick is accepted.
        slack = convert.resolution / 2
        where = f"{model.name} with offset {offset!r}" + (" and invert" if invert else "")
        if lo < ends[0] - slack:
            t.error("min", f"beyond the reach of {where}: at least {ends[0]:.6g}, got {lo!r}")
        if hi > ends[1] + slack:
            t.error("max", f"beyond the reach of {where}: at most {ends[1]:.6g}, got {hi!r}")

    def temperature(self, t: _Table | None, base: s.TemperatureLimits) -> s.TemperatureLimits | None:
        if t is None:
            return base
        warn = t.number("warn", base.warn)
        limit = t.number("limit", base.limit)
        action = t.string("action", base.action, choices=s.LIMIT_ACTIONS)
        t.finish()
        if action is None or (t.has("warn") and warn is None) or (t.has("limit") and limit is None):
            return None
        if warn is not None and limit is not None and not warn < limit:
            t.error("limit", f"must be greater than warn ({warn!r}), got {limit!r}")
            return None
        return s.TemperatureLimits(warn=warn, limit=limit, action=action)

    def voltage(self, t: _Table | None, base: s.VoltageLimits) -> s.VoltageLimits | None:
        if t is None:
            return base
        order = ("limit_below", "warn_below", "warn_above", "limit_above")
        levels = {k: t.number(k, getattr(base, k), above=0.0) for k in order}
        action = t.string("action", base.action, choices=s.LIMIT_ACTIONS)
        t.finish()
        if action is None or any(levels[k] is None and t.has(k) for k in order):
            return None
        ordered = [(k, v) for k, v in levels.items() if v is not None]
        for (k1, v1), (k2, v2) in zip(ordered, ordered[1:]):
            if not v1 < v2:
                t.error(k2, f"must be greater than {k1} ({v1!r}), got {v2!r}")
                return None
        return s.VoltageLimits(action=action, **levels)

    def groups(self, items: list[_Table], joints: tuple[s.JointConfig, ...],
               declared_joints: set[str]) -> tuple[s.GroupConfig, ...]:
        valid_joints = {j.name for j in joints}
        owner: dict[str, str] = {}
        names: set[str] = set()
        out: list[s.GroupConfig] = []
        for t in items:
            name = t.name()
            if name is not None:
                if name in names:
                    t.error("name", "duplicate group name")
                elif name in declared_joints:
                    t.error("name", f"{name!r} is already a joint name; targets share one namespace")
                names.add(name)
            members = self.group_joints(t, declared_joints, owner)
            euler = t.string("euler", required=True)
            if euler is not None and not _valid_euler(euler):
                t.error("euler", "must be three axes from x, y, z with no axis twice in a row "
                        f"(e.g. 'zyx' yaw-pitch-roll, 'zxz'), got {euler!r}")
                euler = None
            values = dict(
                f=t.number("f", required=True, above=0.0),
                zeta=t.number("zeta", required=True, at_least=0.0),
                r=t.number("r", required=True),
                method=t.string("method", "geodesic", choices=s.QUATERNION_METHODS),
            )
            t.finish()
            if None in (name, members, euler, *values.values()) or not set(members) <= valid_joints:  # type: ignore[arg-type]
                continue
            out.append(s.GroupConfig(name=name, joints=members, euler=euler,  # type: ignore[arg-type]
                                     **values))  # type: ignore[arg-type]
        return tuple(out)

    def group_joints(self, t: _Table, declared_joints: set[str],
                     owner: dict[str, str]) -> tuple[str, ...] | None:
        value = t.raw("joints", required=True)
        if value is _MISSING:
            return None
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            t.error("joints", f"must be an array of joint names, got {_describe(value)}")
            return None
        if len(value) not in (2, 3):
            t.error("joints", f"must name 2 or 3 joints (one per Euler angle), got {len(value)}")
            return None
        ok = True
        for n in dict.fromkeys(value):
            if value.count(n) > 1:
                t.error("joints", f"joint {n!r} is listed twice")
                ok = False
            elif n not in declared_joints:
                t.error("joints", f"no joint named {n!r}{_suggest(n, declared_joints)}")
                ok = False
            elif n in owner:
                t.error("joints", f"joint {n!r} is already in {owner[n]}")
                ok = False
            else:
                owner[n] = t.path
        return tuple(value) if ok else None

    def inputs(self, items: list[_Table], daemon: s.DaemonConfig | None,
               buses: tuple[s.BusConfig, ...]) -> tuple[s.InputConfig, ...]:
        out: list[s.InputConfig] = []
        names: set[str] = set()
        endpoints: dict[tuple[str, str], str] = {}
        bus_ports = {b.port: b.name for b in buses}
        for t in items:
            kind = t.string("type", required=True, choices=s.INPUT_TYPES)
            bind = t.string("bind", required=True)
            explicit_name: str | None = ""
            if t.has("name"):
                explicit_name = t.name()
            else:
                t.raw("name")  # a known key, for suggestions
            allow_remote = t.boolean("allow_remote", False)
            cap = 65507 if kind in ("udp", "osc") else 1 << 20  # 65507: largest UDP payload
            values: dict[str, Any] = dict(
                max_message_bytes=t.integer("max_message_bytes", s.DEFAULT_MAX_MESSAGE_BYTES,
                                            lo=64, hi=cap),
                max_rate_hz=t.number("max_rate_hz", 1000.0, above=0.0),
                max_connections=self.only_for(t, kind, s.STREAM_INPUTS, "max_connections", 8,
                                              lambda: t.integer("max_connections", 8, lo=1, hi=1024)),
                idle_timeout=self.only_for(t, kind, s.STREAM_INPUTS, "idle_timeout",
                                           s.DEFAULT_IDLE_TIMEOUT,
                                           lambda: t.number("idle_timeout", s.DEFAULT_IDLE_TIMEOUT,
                                                            above=0.0)),
                baudrate=self.only_for(t, kind, ("serial",), "baudrate", None,
                                       lambda: t.integer("baudrate", s.DEFAULT_SERIAL_INPUT_BAUD, lo=1)),
                prefix=self.only_for(t, kind, ("osc",), "prefix", None,
                                     lambda: self.osc_prefix(t) or s.DEFAULT_OSC_PREFIX),
            )
            t.finish()
            if kind is None or bind is None:
                continue
            try:
                where = s.parse_bind(kind, bind)
            except ValueError as e:
                t.error("bind", str(e))
                continue
            if kind == "unix":
                bind = self.ctx.resolve(bind)
                if daemon is not None and bind == daemon.control_socket:
                    t.error("bind", "is the control socket's path (daemon.control_socket)")
            if kind == "serial" and bind in bus_ports:
                t.error("bind", f"is the port of bus {bus_ports[bind]!r}")
            if kind == "serial" and not _url_stays_local(t, "bind", bind, allow_remote, "input"):
                continue
            if where.host is not None and not s.is_loopback(where.host) and allow_remote is False:
                t.error("bind", f"{where.host!r} is not a loopback address, so other machines could "
                        "drive the robot; set allow_remote = true on this input if that is intended")
            endpoint = ("udp" if kind in ("udp", "osc") else kind, bind)
            if where.port != 0:  # port 0: the OS picks a free port each time
                if endpoint in endpoints:
                    t.error("bind", f"already used by {endpoints[endpoint]}")
                endpoints.setdefault(endpoint, t.path)
            name = explicit_name or f"{kind} {bind}"
            if explicit_name is not None and name in names:
                t.error("name", f"duplicate input name {name!r}")
            names.add(name)
            if explicit_name is None or allow_remote is None or any(
                    v is None and t.has(k) for k, v in values.items()):
                continue
            out.append(s.InputConfig(type=kind, bind=bind, name=name, allow_remote=allow_remote,
                                     **values))
        return tuple(out)

    @staticmethod
    def only_for(t: _Table, kind: str | None, kinds: Sequence[str], key: str, default: Any,
                 get: Callable[[], Any]) -> Any:
        """``get()`` for inputs of ``kinds``; elsewhere the key is refused and ``default`` used."""
        if kind is None or kind in kinds:
            return get()
        if t.raw(key) is not _MISSING:
            t.error(key, f"only applies to {' and '.join(kinds)} inputs, this one is {kind}")
            return None
        return default

    @staticmethod
    def osc_prefix(t: _Table) -> str | None:
        prefix = t.string("prefix")
        if prefix is not None and not re.fullmatch(r"(/[A-Za-z0-9_.-]+)+", prefix):
            t.error("prefix", f"must be an OSC address like '/servoflow' (no trailing '/'), "
                    f"got {prefix!r}")
            return None
        return prefix

    def safety(self, t: _Table | None, daemon: s.DaemonConfig | None) -> s.SafetyConfig | None:
        defaults = s.SafetyConfig()
        if t is None:
            return defaults
        values = dict(
            on_stop=t.string("on_stop", defaults.on_stop, choices=s.STOP_ACTIONS),
            on_stale=t.string("on_stale", defaults.on_stale, choices=s.STALE_ACTIONS),
            park_after=t.number("park_after", defaults.park_after, above=0.0),
            park_timeout=t.number("park_timeout", defaults.park_timeout, above=0.0),
        )
        temperature = self.temperature(t.table("temperature"), defaults.temperature)
        voltage = self.voltage(t.table("voltage"), defaults.voltage)
        t.finish()
        if any(v is None for v in values.values()) or temperature is None or voltage is None:
            return None
        park_after = values["park_after"]
        if values["on_stale"] == "park" and daemon is not None and park_after <= daemon.stale_after:  # type: ignore[operator]
            t.error("park_after", f"must be greater than daemon.stale_after ({daemon.stale_after!r}) "
                    f"for on_stale = 'park', got {park_after!r}")
            return None
        return s.SafetyConfig(temperature=temperature, voltage=voltage, **values)  # type: ignore[arg-type]

    def park_poses(self, safety: s.SafetyConfig, joints: tuple[s.JointConfig, ...]) -> None:
        policy = next((f"safety.{k} = 'park'" for k in ("on_stop", "on_stale")
                       if getattr(safety, k) == "park"), None)
        if policy is None:
            return
        for j in joints:
            if j.park is None:
                self.ctx.error(f"{self.labels[j.name]}.park",
                               f"missing: {policy} needs a park pose on every joint")


def _url_stays_local(t: _Table, key: str, port: str, allow_remote: bool | None, what: str) -> bool:
    """False (with the problem recorded) for a malformed pyserial URL, and for one that
    reaches another machine without ``allow_remote = true`` on the ``what`` (bus or input)."""
    try:
        host = s.port_host(port)
    except ValueError as e:
        t.error(key, str(e))
        return False
    if host is not None and not s.is_loopback(host) and allow_remote is False:
        risk = "drives the servos" if what == "bus" else "can move the robot"
        t.error(key, f"{port!r} connects to {host!r}, another machine, and whoever controls that "
                f"end {risk}; set allow_remote = true on this {what} if that is intended")
        return False
    return True


def remote_endpoints(config: RobotConfig, *, listening: bool = True) -> tuple[str, ...]:
    """A warning for each address of ``config`` that reaches beyond this machine (all carry
    ``allow_remote = true``, or the config would not have loaded). ``listening=False`` leaves
    out network input binds: the inputs warn about those themselves when they bind."""
    out: list[str] = []
    for b in config.buses:
        host = s.port_host(b.port)
        if host is not None and not s.is_loopback(host):
            out.append(f"bus {b.name!r}: port {b.port!r} connects to {host}: whoever controls "
                       "that end drives the servos")
    for i in config.inputs:
        if i.type == "serial":
            host = s.port_host(i.bind)
            if host is not None and not s.is_loopback(host):
                out.append(f"input {i.name!r}: {i.bind!r} connects to {host}: whoever controls "
                           "that end can move the robot")
        elif listening and i.host is not None and not s.is_loopback(i.host):
            out.append(f"input {i.name!r}: listening on non-loopback address {i.bind}: anyone "
                       "who can reach it can move the robot")
    return tuple(out)


def _declared(items: list[_Table]) -> set[str]:
    """Names given in a section, valid entries or not."""
    return {t.data["name"] for t in items if isinstance(t.data.get("name"), str)}


def _valid_euler(order: str) -> bool:
    return (len(order) == 3 and set(order) <= set("xyz") and order[0] != order[1]
            and order[1] != order[2])
