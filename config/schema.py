"""The robot config as values: frozen dataclasses whose defaults come from the settings table.

A robot is one TOML file; ``servoflow.config.loader`` turns it into a :class:`RobotConfig`
after validating everything. The dataclasses can also be built directly (tests, `servoflow
init`), so every optional field carries its default, taken from
:mod:`servoflow.config.settings` (where each key is defined once).

Angles (``min``, ``max``, ``offset``, ``park``, ``period``) are in the robot's ``units``;
velocities and accelerations are per second in the same units. Temperatures are degrees
Celsius and voltages volts, as the servos report them, whatever ``units`` says.

Joint angle convention (implemented by ``servoflow.drivers.units.JointUnits``): angle 0 is
the servo's centre tick moved by ``offset``; ``invert`` flips the direction.
"""
from __future__ import annotations

import ipaddress
import math
import re
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from servoflow.config.settings import (
    BUS_WORKERS,
    DEFAULT_APPROACH_DEG_S,
    INPUT_SERVICES,
    INPUT_TRANSPORTS,
    INPUT_TYPES,
    INTEGRATORS,
    LIMIT_ACTIONS,
    LOG_LEVELS,
    LOOP_INPUTS_HZ,
    PROCESS_WORKER_HZ,
    PROTOCOLS,
    QUATERNION_METHODS,
    STALE_ACTIONS,
    STOP_ACTIONS,
    TARGET_MODES,
    UNITS,
    ZENOH_HOST_PROTOCOLS,
    ZENOH_LOCAL_PROTOCOLS,
    default,
    setting,
)

__all__ = [
    "BUS_WORKERS", "DEFAULT_APPROACH_DEG_S", "DEFAULT_MAX_MESSAGE_BYTES",
    "DEFAULT_OSC_PREFIX", "DEFAULT_SERIAL_INPUT_BAUD", "INPUT_SERVICES", "INPUT_TYPES", "INTEGRATORS", "LIMIT_ACTIONS",
    "LOG_LEVELS", "LOOP_INPUTS_HZ", "PROCESS_WORKER_HZ", "PROTOCOLS", "QUATERNION_METHODS",
    "STALE_ACTIONS", "STOP_ACTIONS", "TARGET_MODES", "UNITS",
    "Bind", "BusConfig", "DaemonConfig", "GroupConfig", "InputConfig", "JointConfig", "LeaderConfig",
    "RobotConfig", "SafetyConfig", "TemperatureLimits", "VoltageLimits", "ZenohConfig",
    "default_approach_velocity", "endpoint_host", "is_loopback", "parse_address", "parse_bind",
    "port_host", "remote_endpoints",
]

# Named for the daemon modules that need them; the values live in the settings table.
DEFAULT_MAX_MESSAGE_BYTES: int = default("input.max_message_bytes")
DEFAULT_SERIAL_INPUT_BAUD: int = setting("input.baudrate").default
DEFAULT_OSC_PREFIX: str = setting("input.prefix").default


# Each field's default (and what it means) is the settings table's entry of the same name.

@dataclass(frozen=True, kw_only=True)
class DaemonConfig:
    """``[daemon]``: the control loop and how it treats the target stream."""

    rate_hz: float
    units: str = default("daemon.units")
    control_socket: str | None = default("daemon.control_socket")  # None: by rule
    stale_after: float = default("daemon.stale_after")
    target_mode: str = default("daemon.target_mode")
    integrator: str = default("daemon.integrator")
    log_level: str = default("daemon.log_level")
    servo_profile: bool = default("daemon.servo_profile")
    realtime_priority: int = default("daemon.realtime_priority")
    input_service: str = default("daemon.input_service")
    set_modes: bool = default("daemon.set_modes")
    leader_priority: bool = default("daemon.leader_priority")


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """``[[bus]]``: one serial bus (one port, one protocol family)."""

    name: str
    protocol: str
    port: str
    baudrate: int
    feedback_hz: float = default("bus.feedback_hz")
    feedback: tuple[str, ...] = default("bus.feedback")  # drivers/feedback.py: what a read carries
    worker: str = default("bus.worker")  # daemon/workers/process.py runs "process" workers
    allow_remote: bool = default("bus.allow_remote")
    role: str = default("bus.role")  # "leader": read only, servos named by [[leader]] entries

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"


@dataclass(frozen=True, kw_only=True)
class TemperatureLimits:
    """Servo temperature thresholds (degrees Celsius); None disables that level."""

    warn: float | None = default("safety.temperature.warn")
    limit: float | None = default("safety.temperature.limit")
    action: str = default("safety.temperature.action")


@dataclass(frozen=True, kw_only=True)
class VoltageLimits:
    """Servo supply voltage thresholds (volts); off unless configured (supplies differ)."""

    warn_below: float | None = default("safety.voltage.warn_below")
    limit_below: float | None = default("safety.voltage.limit_below")
    warn_above: float | None = default("safety.voltage.warn_above")
    limit_above: float | None = default("safety.voltage.limit_above")
    action: str = default("safety.voltage.action")


@dataclass(frozen=True, kw_only=True)
class JointConfig:
    """``[[joint]]``: one servo and the personality of its follower.

    ``temperature`` and ``voltage`` are the effective thresholds: the robot-wide
    ``[safety.temperature]`` / ``[safety.voltage]`` with this joint's own overrides on top.
    A wheel (``mode = "wheel"``) is driven by velocity: its ``min``/``max`` and targets are
    velocities (units/s) and ``max_acceleration`` caps their rate of change.
    """

    name: str
    bus: str
    id: int
    model: str | None = default("joint.model")  # None: detected by ping at start
    mode: str = default("joint.mode")  # drivers/modes.py: position, multi-turn, wheel
    min: float
    max: float
    offset: float = default("joint.offset")
    invert: bool = default("joint.invert")
    f: float
    zeta: float
    r: float
    max_velocity: float | None = default("joint.max_velocity")
    max_acceleration: float | None = default("joint.max_acceleration")
    # None: default_approach_velocity(units), or max_velocity when that is lower.
    approach_velocity: float | None = default("joint.approach_velocity")
    period: float | None = default("joint.period")
    park: float | None = default("joint.park")
    temperature: TemperatureLimits = field(default_factory=TemperatureLimits)
    voltage: VoltageLimits = field(default_factory=VoltageLimits)
    max_load: float | None = default("joint.max_load")
    # None: the model's Temperature Limit minus a margin (daemon/loop/protection.py).
    max_temperature: float | None = default("joint.max_temperature")
    on_overheat: str = default("joint.on_overheat")
    stall_after: float | None = default("joint.stall_after")

    @property
    def protected(self) -> bool:
        """Whether the daemon guards this joint's load and temperature."""
        return self.max_load is not None or self.max_temperature is not None or self.stall_after is not None

    @property
    def wheel(self) -> bool:
        return self.mode == "wheel"

    def follower_caps(self) -> tuple[float | None, float | None]:
        """The caps on the rate of change of what the follower commands, and on that
        rate's own rate: (max_velocity, max_acceleration), or for a wheel, whose command is
        a velocity, (max_acceleration, None)."""
        if self.wheel:
            return self.max_acceleration, None
        return self.max_velocity, self.max_acceleration


@dataclass(frozen=True, kw_only=True)
class LeaderConfig:
    """``[[leader]]``: a hand-moved servo on a leader bus whose angle is ``joint``'s target.

    ``offset`` and ``invert`` mean what a joint's do, for the leader servo. ``range``
    (lo, hi): the leader angle ``lo`` maps onto the joint's ``min``, ``hi`` onto its
    ``max``, linearly, and beyond them stays at the end (a gripper trigger); None: the
    leader's angle is the joint's target as it is. ``smoothing``: the time constant (s) of
    the low-pass prefilter on the readings, 0 for none.
    """

    joint: str
    bus: str
    id: int
    model: str | None = default("leader.model")
    offset: float = default("leader.offset")
    invert: bool = default("leader.invert")
    range: tuple[float, float] | None = default("leader.range")
    smoothing: float = default("leader.smoothing")

    @property
    def name(self) -> str:
        """What names the entry (in reload diffs, status): the joint it drives, one leader
        per joint."""
        return self.joint


def default_approach_velocity(units: str) -> float:
    """The approach speed of a joint that sets no ``approach_velocity``, in ``units``/s
    (before its max_velocity caps it)."""
    return DEFAULT_APPROACH_DEG_S if units == "deg" else math.radians(DEFAULT_APPROACH_DEG_S)


@dataclass(frozen=True, kw_only=True)
class GroupConfig:
    """``[[group]]``: joints driven together by an orientation (quaternion) target.

    ``euler`` names the intrinsic rotation axes in order ("zyx" = yaw, then pitch about the
    new y, then roll); ``joints[i]`` takes the i-th angle. With two joints (pan/tilt) the
    third angle is dropped.
    """

    name: str
    joints: tuple[str, ...]
    euler: str
    f: float
    zeta: float
    r: float
    method: str = default("group.method")


@dataclass(frozen=True, kw_only=True)
class InputConfig:
    """``[[input]]``: one target source.

    ``bind`` is ``host:port`` (udp, tcp, osc; ``[v6addr]:port`` for IPv6, port 0 lets the OS
    choose), a socket path (unix) or a serial port / pyserial URL (serial). A key only some
    transports take holds its ``unset`` value on the others (``baudrate`` None on udp).
    """

    type: str
    bind: str
    name: str = default("input.name")  # the loader fills "<type> <bind>" when absent
    allow_remote: bool = default("input.allow_remote")
    max_message_bytes: int = default("input.max_message_bytes")
    max_connections: int = default("input.max_connections")
    idle_timeout: float = default("input.idle_timeout")
    max_rate_hz: float = default("input.max_rate_hz")
    baudrate: int | None = default("input.baudrate")
    prefix: str | None = default("input.prefix")

    @property
    def host(self) -> str | None:
        return parse_bind(self.type, self.bind).host

    @property
    def port(self) -> int | None:
        return parse_bind(self.type, self.bind).port

    @property
    def path(self) -> str | None:
        return parse_bind(self.type, self.bind).path


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    """``[[output]]``: the joint state pushed to ``to`` (``host:port``) ``rate_hz`` times a
    second, as JSON datagrams (udp) or OSC bundles (osc)."""

    type: str
    to: str
    rate_hz: float = default("output.rate_hz")
    name: str = default("output.name")  # the loader fills "<type> <to>" when absent
    allow_remote: bool = default("output.allow_remote")

    @property
    def host(self) -> str:
        host = parse_bind(self.type, self.to).host
        assert host is not None
        return host

    @property
    def port(self) -> int:
        port = parse_bind(self.type, self.to).port
        assert port is not None
        return port


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """``[safety]``: what the robot does on stop, on a stale stream and when servos suffer.

    on_stop: "hold" (torque stays on), "release" (torque off) or "park" (move through the
    follower to each joint's ``park`` pose, then release). on_stale: "hold" the last target,
    or "park" once the stream has been stale for ``park_after`` seconds (then hold there).
    ``park_timeout`` bounds a park move before release (SIGTERM must finish in 2 s).
    """

    on_stop: str = default("safety.on_stop")
    on_stale: str = default("safety.on_stale")
    park_after: float = default("safety.park_after")
    park_timeout: float = default("safety.park_timeout")
    temperature: TemperatureLimits = field(default_factory=TemperatureLimits)
    voltage: VoltageLimits = field(default_factory=VoltageLimits)


@dataclass(frozen=True, kw_only=True)
class ZenohConfig:
    """``[zenoh]``: this robot on a Zenoh network (present only when the table is).

    ``robot`` is the key prefix ``servoflow/<robot>/...``; the loader fills in the robot
    file's stem when the table does not name one. Endpoints are Zenoh's
    (``tcp/127.0.0.1:7447``); a client never listens, so its ``listen`` is empty.
    """

    robot: str
    mode: str = default("zenoh.mode")
    listen: tuple[str, ...] = default("zenoh.listen")
    connect: tuple[str, ...] = default("zenoh.connect")
    scouting: bool = default("zenoh.scouting")
    state_hz: float = default("zenoh.state_hz")
    allow_remote: bool = default("zenoh.allow_remote")
    ros2_joint_states: bool = default("zenoh.ros2_joint_states")
    allow_control: bool = default("zenoh.allow_control")
    max_message_bytes: int = default("zenoh.max_message_bytes")
    max_rate_hz: float = default("zenoh.max_rate_hz")

    def key(self, leaf: str) -> str:
        """``servoflow/<robot>/<leaf>``: the key of one of this robot's endpoints."""
        return f"servoflow/{self.robot}/{leaf}"


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """One robot: everything the daemon needs, validated."""

    daemon: DaemonConfig
    buses: tuple[BusConfig, ...]
    joints: tuple[JointConfig, ...]
    groups: tuple[GroupConfig, ...] = ()
    inputs: tuple[InputConfig, ...] = ()
    outputs: tuple[OutputConfig, ...] = ()
    leaders: tuple[LeaderConfig, ...] = ()
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    zenoh: ZenohConfig | None = None  # None: no [zenoh] table, nothing Zenoh starts
    source: Path | None = None
    digest: str | None = None  # sha256 of the file text, to detect edits since loading

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def joint(self, name: str) -> JointConfig:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"no joint {name!r} (joints: {', '.join(self.joint_names)})")

    def bus(self, name: str) -> BusConfig:
        for b in self.buses:
            if b.name == name:
                return b
        raise KeyError(f"no bus {name!r} (buses: {', '.join(b.name for b in self.buses)})")

    def group(self, name: str) -> GroupConfig:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(f"no group {name!r} (groups: {', '.join(g.name for g in self.groups)})")

    def joints_on(self, bus: str) -> tuple[JointConfig, ...]:
        return tuple(j for j in self.joints if j.bus == bus)

    def leaders_on(self, bus: str) -> tuple[LeaderConfig, ...]:
        return tuple(ld for ld in self.leaders if ld.bus == bus)

    def in_use(self, bus: str) -> bool:
        """Whether the daemon opens ``bus``: it carries joints or leader servos."""
        return bool(self.joints_on(bus) or self.leaders_on(bus))


@dataclass(frozen=True)
class Bind:
    """A parsed ``bind``: host and port for network inputs, path for unix and serial."""

    host: str | None = None
    port: int | None = None
    path: str | None = None


def parse_bind(kind: str, bind: str) -> Bind:
    """Split ``bind`` for an input of type ``kind``; ValueError says what is wrong."""
    if not bind.strip():
        raise ValueError("must not be empty")
    transport = INPUT_TRANSPORTS.get(kind)
    if transport is None:
        raise ValueError(f"unknown input type {kind!r}")
    if transport.bind != "address":
        return Bind(path=bind)
    return parse_address(bind)


def parse_address(bind: str) -> Bind:
    """``host:port`` or ``[v6addr]:port`` as host and port; ValueError says what is wrong."""
    if bind.startswith("["):
        host, sep, rest = bind[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ValueError(f"expected '[address]:port', got {bind!r}")
        port_text = rest[1:]
    else:
        host, sep, port_text = bind.rpartition(":")
        if not sep:
            raise ValueError(f"expected 'host:port', got {bind!r}")
        if ":" in host:
            raise ValueError(f"an IPv6 address needs brackets: '[{host}]:{port_text}'")
    if not host:
        raise ValueError(f"missing host in {bind!r} (use 127.0.0.1 for this machine only)")
    if not _is_ip(host) and not _HOSTNAME.fullmatch(host):
        raise ValueError(f"{host!r} is neither an IP address nor a host name")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"port must be an integer 0..65535, got {port_text!r}")
    return Bind(host=host, port=int(port_text))


def is_loopback(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1, "localhost")."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # any other host name may resolve to a public address


# pyserial's URL schemes (serial.serial_for_url) by where they lead: the ones naming a
# host and port, and the ones that stay on this machine (a device, a regexp over local
# ports, an in-memory loop, a USB HID bridge). spy:// wraps another port and is unwrapped.
REMOTE_URL_SCHEMES: tuple[str, ...] = ("socket", "rfc2217")
LOCAL_URL_SCHEMES: tuple[str, ...] = ("loop", "hwgrep", "alt", "cp2110")


def port_host(port: str) -> str | None:
    """The host a serial port or pyserial URL connects to, None for one on this machine.

    Nothing is resolved: the caller decides with :func:`is_loopback`, so any host name but
    ``localhost`` counts as another machine. ValueError names what is wrong with a URL
    (unknown scheme, no host or port).
    """
    scheme, sep, rest = port.partition("://")
    if not sep:
        return None  # a device path
    scheme = scheme.lower()
    if scheme == "spy":
        inner = urllib.parse.urlsplit(port)
        return port_host(inner.netloc + inner.path)  # what pyserial opens under the spy
    if scheme in LOCAL_URL_SCHEMES:
        return None
    if scheme not in REMOTE_URL_SCHEMES:
        known = ", ".join(f"{k}://" for k in ("spy", *REMOTE_URL_SCHEMES, *LOCAL_URL_SCHEMES))
        raise ValueError(f"unknown pyserial URL scheme {scheme + '://'!r} (known: {known})")
    parts = urllib.parse.urlsplit(port)
    try:
        number = parts.port
    except ValueError:
        number = None
    if not parts.hostname or number is None:
        raise ValueError(f"expected '{scheme}://host:port', got {port!r}")
    return parts.hostname


def endpoint_host(endpoint: str) -> str | None:
    """The host a Zenoh endpoint (``tcp/10.0.0.5:7447``, ``unixsock-stream//run/z.sock``)
    listens on or connects to; None for one that stays on this machine by its protocol.

    Zenoh appends options after ``?`` and ``#``; they do not change the host. Nothing is
    resolved: the caller decides with :func:`is_loopback`. ValueError names what is wrong.
    """
    protocol, sep, rest = endpoint.partition("/")
    if not sep or not protocol:
        raise ValueError(f"expected '<protocol>/<address>' like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if protocol in ZENOH_LOCAL_PROTOCOLS:
        if not address:
            raise ValueError(f"{protocol} needs a socket path, got {endpoint!r}")
        return None
    if protocol not in ZENOH_HOST_PROTOCOLS:
        known = ", ".join((*ZENOH_HOST_PROTOCOLS, *ZENOH_LOCAL_PROTOCOLS))
        raise ValueError(f"unknown Zenoh protocol {protocol!r} (known: {known})")
    host = parse_address(address).host
    assert host is not None
    return host


def remote_endpoints(endpoints: tuple[str, ...]) -> tuple[tuple[int, str, str], ...]:
    """(index, endpoint, host) of each endpoint that reaches beyond this machine."""
    return tuple((i, e, host) for i, e in enumerate(endpoints)
                 if (host := endpoint_host(e)) is not None and not is_loopback(host))


_HOSTNAME = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*")


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True
