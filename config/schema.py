"""The robot config as values: frozen dataclasses with the documented defaults.

A robot is one TOML file; ``servoflow.config.loader`` turns it into a :class:`RobotConfig`
after validating everything. The dataclasses can also be built directly (tests, `servoflow
init`), so every optional field carries its default here and nowhere else.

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

from servoflow.drivers.control_table import FAMILIES as PROTOCOLS

UNITS: tuple[str, ...] = ("deg", "rad")
INPUT_TYPES: tuple[str, ...] = ("udp", "tcp", "unix", "osc", "serial")
NETWORK_INPUTS: tuple[str, ...] = ("udp", "tcp", "osc")
STREAM_INPUTS: tuple[str, ...] = ("tcp", "unix")  # connection-oriented: max_connections applies
TARGET_MODES: tuple[str, ...] = ("extrapolate", "interpolate")
LOG_LEVELS: tuple[str, ...] = ("debug", "info", "warning", "error")
BUS_WORKERS: tuple[str, ...] = ("auto", "process", "thread")
# From this loop rate up, "auto" bus workers run as processes: below it a worker thread's
# share of the interpreter lock costs the loop little (bench/README.md, "Control loop").
PROCESS_WORKER_HZ = 400.0
INPUT_SERVICES: tuple[str, ...] = ("auto", "loop", "thread")
# From this loop rate up, "auto" socket inputs are served by the control loop thread between
# ticks: below it a selector thread taking the interpreter lock when a message arrives costs
# the loop little.
LOOP_INPUTS_HZ = 400.0
STOP_ACTIONS: tuple[str, ...] = ("hold", "release", "park")
STALE_ACTIONS: tuple[str, ...] = ("hold", "park")
LIMIT_ACTIONS: tuple[str, ...] = ("hold", "release")
QUATERNION_METHODS: tuple[str, ...] = ("geodesic", "linear")

# Matches the systemd unit's RuntimeDirectory=servoflow, so `servoflow tune` run from a
# shell finds a daemon started by systemd without being told where.
DEFAULT_CONTROL_SOCKET = "/run/servoflow/control.sock"
DEFAULT_RATE_LIMITS = (1.0, 2000.0)  # rate_hz range we accept; beyond 2 kHz no bus keeps up
DEFAULT_MAX_MESSAGE_BYTES = 4096
DEFAULT_IDLE_TIMEOUT = 60.0  # seconds a tcp/unix client may send nothing before it is dropped
DEFAULT_SERIAL_INPUT_BAUD = 115_200
DEFAULT_OSC_PREFIX = "/servoflow"
# How fast a joint found outside its limits (at start, when its bus comes back, after a reload
# narrowed them) is brought inside, when its ``approach_velocity`` is not set: slow enough to
# watch and to stop by hand, and never faster than the joint's max_velocity.
DEFAULT_APPROACH_DEG_S = 20.0


@dataclass(frozen=True, kw_only=True)
class DaemonConfig:
    """``[daemon]``: the control loop and how it treats the target stream."""

    rate_hz: float
    units: str = "deg"
    control_socket: str = DEFAULT_CONTROL_SOCKET
    stale_after: float = 0.5
    # How a target stream slower than the loop feeds the follower (servoflow.daemon.motion.shaper):
    # "extrapolate" adds no latency, "interpolate" trades one input period for smoothness.
    target_mode: str = "extrapolate"
    # One vectorised follower serves the whole robot, so the integrator is robot-wide.
    integrator: str = "exact"
    log_level: str = "info"
    # False: zero the servos' own profile velocity/acceleration at start so the motion is
    # the follower's alone. True: leave whatever the servos have configured.
    servo_profile: bool = False
    # SCHED_FIFO priority (1-99) for the loop thread (bus workers one below) where the
    # process is permitted it (root, or LimitRTPRIO / CAP_SYS_NICE in the unit); 0 = off.
    # Opt-in: a real-time thread that misbehaves can starve a small robot computer.
    realtime_priority: int = 0
    # Who serves the socket inputs (udp, osc, tcp, unix): "thread", a selector thread of
    # their own; "loop", the control loop thread in one bounded pass a tick, so a message
    # never takes the interpreter lock from the loop at a moment it cannot choose; "auto":
    # "loop" from LOOP_INPUTS_HZ up. Serial inputs always have a reader thread.
    input_service: str = "auto"


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """``[[bus]]``: one serial bus (one port, one protocol family)."""

    name: str
    protocol: str
    port: str
    baudrate: int
    feedback_hz: float = 50.0
    # "process": the bus's worker runs in a forked process of its own (no interpreter lock
    # shared with the control loop, about 12 MB more memory); "thread": in the daemon's process; "auto":
    # a process from PROCESS_WORKER_HZ up (daemon/workers/process.py, docs/design/threads-and-processes.md).
    worker: str = "auto"
    # A port URL that reaches another machine (socket://, rfc2217://) must say so explicitly.
    allow_remote: bool = False


@dataclass(frozen=True, kw_only=True)
class TemperatureLimits:
    """Servo temperature thresholds (degrees Celsius); None disables that level."""

    warn: float | None = 55.0
    limit: float | None = 65.0
    action: str = "hold"


@dataclass(frozen=True, kw_only=True)
class VoltageLimits:
    """Servo supply voltage thresholds (volts); off unless configured (supplies differ)."""

    warn_below: float | None = None
    limit_below: float | None = None
    warn_above: float | None = None
    limit_above: float | None = None
    action: str = "hold"


@dataclass(frozen=True, kw_only=True)
class JointConfig:
    """``[[joint]]``: one servo and the personality of its follower.

    ``temperature`` and ``voltage`` are the effective thresholds: the robot-wide
    ``[safety.temperature]`` / ``[safety.voltage]`` with this joint's own overrides on top.
    """

    name: str
    bus: str
    id: int
    model: str | None = None  # None: detected by ping at start
    min: float
    max: float
    offset: float = 0.0
    invert: bool = False
    f: float
    zeta: float
    r: float
    max_velocity: float | None = None
    max_acceleration: float | None = None
    # Speed (units/s) at which a joint outside its limits is brought inside; None:
    # DEFAULT_APPROACH_DEG_S in the robot's units, or max_velocity when that is lower.
    approach_velocity: float | None = None
    period: float | None = None  # continuous rotation: wrap targets modulo period
    park: float | None = None  # pose for the park policies
    temperature: TemperatureLimits = field(default_factory=TemperatureLimits)
    voltage: VoltageLimits = field(default_factory=VoltageLimits)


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
    method: str = "geodesic"


@dataclass(frozen=True, kw_only=True)
class InputConfig:
    """``[[input]]``: one target source.

    ``bind`` is ``host:port`` (udp, tcp, osc; ``[v6addr]:port`` for IPv6, port 0 lets the OS
    choose), a socket path (unix) or a serial port / pyserial URL (serial).
    """

    type: str
    bind: str
    name: str = ""  # for status and logs; the loader fills "<type> <bind>" when absent
    allow_remote: bool = False  # a non-loopback network bind must say so explicitly
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    max_connections: int = 8  # tcp and unix
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT  # tcp and unix: drop a client silent this long (s)
    max_rate_hz: float = 1000.0  # messages per second per source; excess is dropped, counted
    baudrate: int | None = None  # serial only (default 115200)
    prefix: str | None = None  # osc only: address prefix (default "/servoflow")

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
class SafetyConfig:
    """``[safety]``: what the robot does on stop, on a stale stream and when servos suffer.

    on_stop: "hold" (torque stays on), "release" (torque off) or "park" (move through the
    follower to each joint's ``park`` pose, then release). on_stale: "hold" the last target,
    or "park" once the stream has been stale for ``park_after`` seconds (then hold there).
    ``park_timeout`` bounds a park move before release (SIGTERM must finish in 2 s).
    """

    on_stop: str = "hold"
    on_stale: str = "hold"
    park_after: float = 10.0
    park_timeout: float = 1.5
    temperature: TemperatureLimits = field(default_factory=TemperatureLimits)
    voltage: VoltageLimits = field(default_factory=VoltageLimits)


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """One robot: everything the daemon needs, validated."""

    daemon: DaemonConfig
    buses: tuple[BusConfig, ...]
    joints: tuple[JointConfig, ...]
    groups: tuple[GroupConfig, ...] = ()
    inputs: tuple[InputConfig, ...] = ()
    safety: SafetyConfig = field(default_factory=SafetyConfig)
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
    if kind in ("unix", "serial"):
        return Bind(path=bind)
    if kind not in NETWORK_INPUTS:
        raise ValueError(f"unknown input type {kind!r}")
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


_HOSTNAME = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*")


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True
