"""Every key of a robot file, defined once.

One :class:`Setting` per key: its section, type, default (or that it is required), unit,
allowed values, what a reload does with it, and the words that explain it. The rest of
``servoflow.config`` is loops over this table: the dataclasses in ``schema`` take their
defaults from it, the loader its types, ranges and defaults, ``diff`` what applies live,
``generate`` (``servoflow init``) its defaults and comments, and ``reference`` the tables
of docs/reference/config.md.

Input transports are data too (:data:`INPUT_TRANSPORTS`): what their ``bind`` holds, which
of them clash on an endpoint, how large a message they carry. The keys only some transports
take say so in :attr:`Setting.inputs`, so the loader never compares a transport's name.
"""
from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from servoflow.drivers.control_table import FAMILIES as PROTOCOLS
from servoflow.drivers.feedback import FEEDBACK_FIELDS
from servoflow.drivers.modes import JOINT_MODES
from servoflow.drivers.units import UNITS

# A key's kind picks the loader's getter and the reference page's type column. "table" is
# a sub-table with keys of its own ([joint.temperature]); "names" an array of joint names;
# "choices" an array of distinct values from ``choices``; "endpoints" an array of Zenoh
# endpoints ("tcp/127.0.0.1:7447"); "span" an array of two different numbers (a leader's
# ``range``).
Kind = Literal["number", "integer", "string", "choice", "boolean", "name", "path", "table", "names",
               "choices", "endpoints", "span"]
Reload = Literal["live", "restart"]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()
_AS_DEFAULT: Any = object()


@dataclass(frozen=True)
class Setting:
    """One config key. ``at_least``/``at_most``/``above`` bound numbers and integers;
    ``choices`` lists the strings a "choice" takes; ``check`` returns the reason a value that
    passed its type is still refused (None when it is fine); ``inputs`` names the transports
    that take the key (None: all). ``unset`` is the field's value on a transport that does not
    take the key (by default its ``default``). ``shown_type``/``shown_default`` say on the
    reference page what the kind or the default alone cannot (a default computed from other
    keys); ``bound`` a limit set by another key; ``short`` is the comment ``servoflow init``
    writes beside the key."""

    section: str
    name: str
    kind: Kind
    help: str
    default: Any = REQUIRED
    unit: str = ""
    choices: tuple[str, ...] = ()
    above: float | None = None
    at_least: float | None = None
    at_most: float | None = None
    check: Callable[[Any], str | None] | None = None
    reload: Reload = "restart"
    inputs: tuple[str, ...] | None = None
    unset: Any = _AS_DEFAULT
    shown_type: str = ""
    shown_default: str = ""
    bound: str = ""
    short: str = ""

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}"

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def live(self) -> bool:
        return self.reload == "live"

    @property
    def field_default(self) -> Any:
        """The dataclass field's default: what a config built in code holds when not told."""
        if self.required:
            raise LookupError(f"{self.path} is required: its field has no default")
        return self.default if self.unset is _AS_DEFAULT else self.unset

    def takes(self, transport: str | None) -> bool:
        """Whether an ``[[input]]`` of ``transport`` takes this key (an unknown one: all)."""
        return self.inputs is None or transport is None or transport in self.inputs


@dataclass(frozen=True)
class InputTransport:
    """One ``[[input]]`` type as the config sees it (the daemon maps the name to its server).

    ``bind``: "address" (``host:port``), "socket" (a filesystem path, relative to the robot
    file) or "serial" (a device or pyserial URL). Inputs with the same ``endpoint`` and bind
    clash (osc is UDP underneath). ``at_most`` caps keys below their own range.
    """

    name: str
    bind: Literal["address", "socket", "serial"]
    endpoint: str
    help: str
    at_most: Mapping[str, int] = field(default_factory=dict)


_LARGEST_DATAGRAM = 65507  # the largest UDP payload

INPUT_TRANSPORTS: Mapping[str, InputTransport] = {t.name: t for t in (
    InputTransport("udp", "address", "udp", "one JSON message per datagram",
                   {"max_message_bytes": _LARGEST_DATAGRAM}),
    InputTransport("tcp", "address", "tcp", "one JSON message per line, many clients"),
    InputTransport("unix", "socket", "unix", "one JSON message per line, many clients"),
    InputTransport("osc", "address", "udp", "OSC messages `<prefix>/<joint> <float>` over UDP",
                   {"max_message_bytes": _LARGEST_DATAGRAM}),
    InputTransport("serial", "serial", "serial", "one JSON message per line from a serial port"),
)}

BIND_FORMS: Mapping[str, str] = {
    "address": "`host:port` (`[::1]:port` for IPv6; port 0 = any free port)",
    "socket": "a socket path, relative to the robot file",
    "serial": "a serial device or pyserial URL",
}

# -- the allowed values ---------------------------------------------------------------------

INPUT_TYPES: tuple[str, ...] = tuple(INPUT_TRANSPORTS)
TARGET_MODES: tuple[str, ...] = ("extrapolate", "interpolate")
# The follower's integrators (servoflow.daemon.motion.follower.SecondOrderFollower.INTEGRATORS),
# listed here so that loading a config never imports the daemon; tests/test_config.py
# checks the two lists agree.
INTEGRATORS: tuple[str, ...] = ("exact", "pole-matching", "semi-implicit", "backward-euler")
LOG_LEVELS: tuple[str, ...] = ("debug", "info", "warning", "error")
BUS_WORKERS: tuple[str, ...] = ("auto", "process", "thread")
INPUT_SERVICES: tuple[str, ...] = ("auto", "loop", "thread")
STOP_ACTIONS: tuple[str, ...] = ("hold", "release", "park")
STALE_ACTIONS: tuple[str, ...] = ("hold", "park")
LIMIT_ACTIONS: tuple[str, ...] = ("hold", "release")
OVERHEAT_ACTIONS: tuple[str, ...] = ("derate", "hold", "release")
QUATERNION_METHODS: tuple[str, ...] = ("geodesic", "linear")
OUTPUT_TYPES: tuple[str, ...] = ("udp", "osc")
ZENOH_MODES: tuple[str, ...] = ("peer", "client")
# Zenoh link protocols by what their endpoint's address is: a host and port, or a path on
# this machine (zenoh.io, "Deployment" and "Configuration"). Others are refused: servoflow
# could not tell whether they leave the machine.
ZENOH_HOST_PROTOCOLS: tuple[str, ...] = ("tcp", "udp", "tls", "quic", "ws")
ZENOH_LOCAL_PROTOCOLS: tuple[str, ...] = ("unixsock-stream",)
# A follower bus carries joints the loop commands; a leader bus carries hand-moved servos
# that are only read (docs/guides/leader-arm.md).
BUS_ROLES: tuple[str, ...] = ("follower", "leader")
# The leader prefilter's default time constant (s): chosen by an offline run of the teleop
# bench's trajectory (docs/guides/leader-arm.md, "Detent steps and `smoothing`").
LEADER_SMOOTHING_S = 0.025

# From this loop rate up, "auto" bus workers run as processes: below it a worker thread's
# share of the interpreter lock costs the loop little (bench/README.md, "Control loop").
PROCESS_WORKER_HZ = 400.0
# From this loop rate up, "auto" socket inputs are served by the control loop thread between
# ticks: below it a selector thread taking the interpreter lock when a message arrives costs
# the loop little.
LOOP_INPUTS_HZ = 400.0
# How fast a joint found outside its limits (at start, when its bus comes back, after a reload
# narrowed them) is brought inside, when its ``approach_velocity`` is not set: slow enough to
# watch and to stop by hand, and never faster than the joint's max_velocity.
DEFAULT_APPROACH_DEG_S = 20.0


def _euler(order: str) -> str | None:
    if (len(order) == 3 and set(order) <= set("xyz") and order[0] != order[1]
            and order[1] != order[2]):
        return None
    return ("must be three axes from x, y, z with no axis twice in a row (e.g. 'zyx' "
            f"yaw-pitch-roll, 'zxz'), got {order!r}")


def _osc_address(prefix: str) -> str | None:
    if re.fullmatch(r"(/[A-Za-z0-9_.-]+)+", prefix):
        return None
    return f"must be an OSC address like '/servoflow' (no trailing '/'), got {prefix!r}"


def _has_position(fields: tuple[str, ...]) -> str | None:
    if "position" in fields:
        return None
    return f'must include "position" (the loop starts and restarts joints from it), got {list(fields)!r}'


_THREADS = "see [threads and processes](../design/threads-and-processes.md)"
_STREAMS = ("tcp", "unix")  # connection-oriented: one slot per client

# -- the table ------------------------------------------------------------------------------
# Within a section, in the order the loader reads (and reports problems in).

SETTINGS: tuple[Setting, ...] = (
    # [daemon]
    Setting("daemon", "rate_hz", "number", "control loop rate", unit="Hz",
            at_least=1.0, at_most=2000.0),  # beyond 2 kHz no bus keeps up
    Setting("daemon", "units", "choice", "unit of targets, limits, offsets", "deg", choices=UNITS),
    # Unset, the daemon and every command find the socket by one rule
    # (servoflow.daemon.base.control_path), so none of them needs to be told where.
    Setting("daemon", "control_socket", "path",
            "socket the daemon listens on and `status`/`tune`/`record`/`reboot`/`calibrate` "
            "talk to; relative paths are relative to the config file. Unset: `<name>.sock` "
            "for `<name>.toml`, in `/run/servoflow/` under systemd or as root, else in "
            "`$XDG_RUNTIME_DIR/servoflow/` (`/tmp/servoflow-<uid>/` without it); see "
            "[the control socket](control-socket.md#where-it-is)", None,
            shown_default="by rule, see meaning",
            short="`servoflow status` talks to the daemon here"),
    Setting("daemon", "stale_after", "number",
            "no new target for this long: the stream is stale (hold, or park, see `[safety]`)",
            0.5, unit="s", above=0.0, reload="live",
            short="seconds without new targets before on_stale applies"),
    Setting("daemon", "target_mode", "choice",
            "how a stream slower than the loop feeds the follower: no added latency, or one "
            "input period of latency for smoother velocity", "extrapolate", choices=TARGET_MODES),
    Setting("daemon", "integrator", "choice", "follower discretisation, robot-wide", "exact",
            choices=INTEGRATORS),
    Setting("daemon", "log_level", "choice", "daemon log level", "info", choices=LOG_LEVELS,
            reload="live"),
    Setting("daemon", "servo_profile", "boolean",
            "`false`: the servos' own profile velocity/acceleration are set to 0 (unlimited) at "
            "start, so the motion you see is the follower's alone; `true`: leave them as "
            "configured in the servo", False),
    Setting("daemon", "realtime_priority", "integer",
            "SCHED_FIFO priority of the control-loop thread (bus workers one lower, the daemon's "
            "other threads, Zenoh's included, two lower) where the "
            "process is permitted it (root, or `LimitRTPRIO=`/`CAP_SYS_NICE` in the unit); `0` "
            "keeps normal scheduling. Opt-in, because a misbehaving real-time thread can starve "
            "a small robot computer", 0, at_least=0, at_most=99),
    Setting("daemon", "set_modes", "boolean",
            "at start and at every reconnect each servo's Operating Mode is read; one that differs "
            "from its joint's `mode` is set (torque off, the EEPROM write, torque back on holding "
            "where it is) when `true`, else the start is refused naming the joint and both modes",
            True),
    Setting("daemon", "leader_priority", "boolean",
            "`true`: while a joint's `[[leader]]` servo answers, targets for that joint from "
            "every other input are ignored; `false`: the most recent target wins, whoever "
            "sent it", False),
    Setting("daemon", "input_service", "choice",
            "who serves the socket inputs (udp, osc, tcp, unix): a selector thread, or the "
            "control loop thread in one bounded pass a tick; `auto` takes the loop from "
            f"`rate_hz` {LOOP_INPUTS_HZ:g} up ({_THREADS}). Serial inputs always have a reader "
            "thread", "auto", choices=INPUT_SERVICES),
    # [[bus]]
    Setting("bus", "name", "name", "referenced by joints (letters, digits, `_`, `-`)"),
    Setting("bus", "protocol", "choice", "protocol family of every servo on the bus",
            choices=PROTOCOLS),
    Setting("bus", "port", "string",
            "device path or pyserial URL; one bus per port. Prefer `/dev/serial/by-id/...`"),
    Setting("bus", "baudrate", "integer",
            "must be a rate the bus's servo models support", unit="bit/s", at_least=1),
    Setting("bus", "feedback_hz", "number", "present-position read rate", 50.0, unit="Hz",
            above=0.0, bound="at most `rate_hz`", shown_default="`50.0` (or `rate_hz` if lower)",
            short="present positions read back this often"),
    Setting("bus", "feedback", "choices",
            "what each feedback read carries: where the control table allows, one contiguous read "
            "per servo holds them all (and temperature and voltage where they follow); drop "
            "`velocity`/`load` to trade them for bus time", FEEDBACK_FIELDS, choices=FEEDBACK_FIELDS,
            check=_has_position, shown_type="array of `\"position\"`, `\"velocity\"`, `\"load\"`",
            shown_default='`["position", "velocity", "load"]`'),
    Setting("bus", "worker", "choice",
            "where this bus's transactions (a leader bus's reads) run: a thread of the daemon, or a forked process of "
            "its own (no interpreter lock shared with the control loop, about 12 MB more "
            f"memory); `auto` takes a process from `rate_hz` {PROCESS_WORKER_HZ:g} up, and always for a "
            f"leader bus, whose reads are timed to the loop's deadlines ({_THREADS})",
            "auto", choices=BUS_WORKERS),
    Setting("bus", "allow_remote", "boolean",
            "a `port` URL that reaches another machine (`socket://`, `rfc2217://` to anything "
            "but `localhost`, `127.0.0.0/8`, `::1`; host names are not resolved, so any other "
            "name counts as remote) is refused unless this is `true`, and then logged as a "
            "warning at start", False),
    Setting("bus", "role", "choice",
            "`\"leader\"`: a bus of hand-moved servos named by `[[leader]]` entries, read once "
            "a loop period (or as fast as the wire allows), torque off, never written a goal; "
            "no `[[joint]]` may be on it", "follower", choices=BUS_ROLES),
    # [[joint]]
    Setting("joint", "name", "name", "the name targets use; unique, also against group names"),
    Setting("joint", "bus", "string", "the `[[bus]]` the servo is on", shown_type="bus name"),
    Setting("joint", "id", "integer",
            "servo id: 0..252 (Dynamixel 2.0), 0..253 (others); unique on its bus",
            at_least=0, at_most=253),
    Setting("joint", "model", "string",
            "e.g. `\"XL430-W250\"`, `\"STS3215\"`; case-insensitive; must be of the bus's "
            "family. With a model the limits are checked against the servo's reach", None,
            shown_default="detected by ping"),
    Setting("joint", "mode", "choice",
            "`position`: one turn; `multi-turn`: targets and limits over many turns (Dynamixel "
            "extended position, +-256 turns); `wheel`: targets are velocities (units/s), "
            "`min`/`max` bound them and `max_acceleration` caps their change; see "
            "[joint modes](../guides/joint-modes.md)", "position", choices=JOINT_MODES,
            short="position, multi-turn or wheel"),
    Setting("joint", "min", "number",
            "lower joint limit; targets and the follower's output are clamped into [min, max] "
            "(a wheel: the lowest velocity, units/s)",
            unit="units", reload="live"),
    Setting("joint", "max", "number", "upper joint limit", unit="units", bound="above `min`",
            reload="live"),
    Setting("joint", "offset", "number",
            "joint angle 0 is the servo's centre tick moved by this much (`servoflow calibrate` "
            "measures it)", 0.0, unit="units", short="`servoflow calibrate` measures this"),
    Setting("joint", "invert", "boolean", "positive angles turn the servo the other way", False),
    Setting("joint", "f", "number", "follower natural frequency", unit="Hz", above=0.0,
            reload="live", short="Hz: how quickly the joint follows"),
    Setting("joint", "zeta", "number",
            "damping: < 1 overshoots, 1 is critical, > 1 is sluggish", at_least=0.0,
            reload="live", short="damping: 1 = no overshoot, < 1 springy"),
    Setting("joint", "r", "number",
            "initial response: 0 eases in, 1 follows immediately, > 1 anticipates, < 0 winds up",
            reload="live", short="response: > 0 leads the target, < 0 winds up"),
    Setting("joint", "max_velocity", "number",
            "velocity cap after the follower; the follower state follows what was commanded, so "
            "nothing winds up", None, unit="units/s", above=0.0, reload="live"),
    Setting("joint", "max_acceleration", "number",
            "acceleration cap after the follower; the joint also brakes in time to stop on its "
            "limits within it", None, unit="units/s²", above=0.0, reload="live"),
    Setting("joint", "approach_velocity", "number",
            "speed at which a joint found outside its limits (at start, when its bus comes back, "
            "after a reload narrowed them) is brought inside, within `max_acceleration`", None,
            unit="units/s", above=0.0, bound="at most `max_velocity`", reload="live",
            shown_default=f"{DEFAULT_APPROACH_DEG_S:g} deg/s "
            f"({math.radians(DEFAULT_APPROACH_DEG_S):.3g} rad/s), or `max_velocity` if lower"),
    Setting("joint", "period", "number",
            "continuous rotation: targets wrap with this period (e.g. 360) and the joint takes "
            "the short way round; no reach check", None, unit="units", above=0.0),
    Setting("joint", "park", "number",
            "park pose; required on every joint when `on_stop` or `on_stale` is `\"park\"`", None,
            unit="units", bound="within [`min`, `max`]", reload="live"),
    Setting("joint", "temperature", "table",
            "this joint's temperature thresholds, key by key over `[safety.temperature]`",
            None, shown_default="`[safety.temperature]`", reload="live"),
    Setting("joint", "voltage", "table",
            "this joint's voltage thresholds, key by key over `[safety.voltage]`",
            None, shown_default="`[safety.voltage]`", reload="live"),
    # [[leader]]
    Setting("leader", "joint", "string", "the `[[joint]]` this leader servo drives; one leader "
            "per joint", shown_type="joint name"),
    Setting("leader", "bus", "string", "the `[[bus]]` the leader servo is on; its `role` must be "
            "`\"leader\"`", shown_type="bus name"),
    Setting("leader", "id", "integer", "servo id, as a joint's; unique on its bus", at_least=0,
            at_most=253),
    Setting("leader", "model", "string", "as a joint's: must be of the bus's family", None,
            shown_default="detected by ping"),
    Setting("leader", "offset", "number",
            "the leader servo's own calibration, as a joint's `offset` (`servoflow calibrate` "
            "measures it)", 0.0, unit="units", short="`servoflow calibrate` measures this"),
    Setting("leader", "invert", "boolean", "positive angles turn the leader the other way", False),
    Setting("leader", "range", "span",
            "this span of the leader's angle maps linearly onto the joint's [`min`, `max`] "
            "(a gripper trigger; `[80, -10]` maps the other way round); unset, the joint takes "
            "the leader's angle as it is (`servoflow calibrate --range JOINT` measures it)", None, unit="units",
            shown_type="array of 2 different numbers", shown_default="none (1:1)"),
    Setting("leader", "smoothing", "number",
            "time constant of a low-pass prefilter on this leader's readings (critically damped, "
            "second order), after `range` and the joint's limits: the leader's detent steps reach "
            "the follower with a continuous acceleration, for about twice this much extra lag; "
            "0 passes the readings as they are ([leader arms](../guides/leader-arm.md))",
            LEADER_SMOOTHING_S, unit="s", at_least=0.0, at_most=1.0,
            short="s: smooths the leader's detent steps; 0 = off"),
    # load and heat protection (docs/guides/protecting-servos.md)
    Setting("joint", "max_load", "number",
            "grip force limit: when the present load passes it, the command is pulled back towards "
            "the present position just enough to hold the load here (also written to the servo "
            "where it has a torque limit); unset: no load limit", None, unit="%", above=0.0,
            at_most=100.0, short="percent of the servo's maximum load"),
    Setting("joint", "max_temperature", "number",
            "the load limit is lowered from 10 °C below this and `on_overheat` applies at it; "
            "applies to joints with `max_load`, `max_temperature` or `stall_after`", None,
            unit="°C", above=0.0, bound="at most the model's Temperature Limit",
            shown_default="the model's Temperature Limit minus 10 °C"),
    Setting("joint", "on_overheat", "choice",
            "at `max_temperature`: keep lowering the load limit to a holding minimum, hold the "
            "present position at that minimum, or torque off (announced first)", "derate",
            choices=OVERHEAT_ACTIONS),
    Setting("joint", "stall_after", "number",
            "a joint held off its command at the load limit this long is marked `stalled` and backs "
            "off to where it is until its target changes; unset: no stall detection", None,
            unit="s", above=0.0),
    # [[group]]
    Setting("group", "name", "name", "target name; not also a joint name"),
    Setting("group", "joints", "names",
            "`joints[i]` takes the i-th Euler angle; with 2 (pan/tilt) the third is dropped; a "
            "joint is in at most one group", shown_type="array of 2 or 3 joint names"),
    Setting("group", "euler", "string",
            "intrinsic rotation order: `\"zyx\"` = yaw, then pitch about the new y, then roll. "
            "Tait-Bryan (`\"xyz\"`...) or proper Euler (`\"zxz\"`...)", check=_euler,
            shown_type="3 axes, e.g. `\"zyx\"`"),
    Setting("group", "f", "number", "the orientation follower's natural frequency", unit="Hz",
            above=0.0, reload="live"),
    Setting("group", "zeta", "number", "its damping, as a joint's", at_least=0.0, reload="live"),
    Setting("group", "r", "number", "its initial response, as a joint's", reload="live"),
    Setting("group", "method", "choice",
            "smoothing on the rotation group, or normalised component-wise", "geodesic",
            choices=QUATERNION_METHODS),
    # [[input]]
    Setting("input", "type", "choice", "transport (see the input types below)",
            choices=INPUT_TYPES),
    Setting("input", "bind", "string", "where it listens or reads; its form depends on the type"),
    Setting("input", "name", "name", "shown in `servoflow status` and logs", "",
            shown_default="`\"<type> <bind>\"`"),
    Setting("input", "allow_remote", "boolean",
            "a network bind to anything but loopback (`127.0.0.0/8`, `::1`, `localhost`), or a "
            "serial `bind` URL connecting to another host (`socket://`, `rfc2217://`, also under "
            "`spy://`), is refused unless this is `true`: anyone who can reach it can move the "
            "robot. Host names are not resolved: any name but `localhost` counts as remote", False),
    Setting("input", "max_message_bytes", "integer",
            "larger datagrams/lines are rejected and counted; at most the type's largest message",
            4096, unit="bytes", at_least=64, at_most=1 << 20),
    Setting("input", "max_rate_hz", "number",
            "messages per second per source; excess is dropped and counted", 1000.0, unit="Hz",
            above=0.0),
    Setting("input", "max_connections", "integer", "concurrent clients", 8, at_least=1,
            at_most=1024, inputs=_STREAMS),
    Setting("input", "idle_timeout", "number",
            "a client that sends nothing for this long (a blank keep-alive line counts) is "
            "dropped, freeing its slot", 60.0, unit="s", above=0.0, inputs=_STREAMS),
    Setting("input", "baudrate", "integer", "the serial port's rate", 115_200, unit="bit/s",
            at_least=1, inputs=("serial",), unset=None),
    Setting("input", "prefix", "string", "messages are `<prefix>/<joint> <float>`",
            "/servoflow", check=_osc_address, inputs=("osc",), unset=None,
            shown_type="OSC address"),
    # [[output]]
    Setting("output", "type", "choice",
            "`udp`: one JSON state message per datagram; `osc`: one OSC bundle per state "
            "(`/servoflow/<joint>/present`, `/commanded`, `/target` floats)", choices=OUTPUT_TYPES),
    Setting("output", "to", "string", "destination `host:port` (`[::1]:port` for IPv6)"),
    Setting("output", "rate_hz", "number", "states sent per second", 50.0, unit="Hz",
            at_least=1.0, bound="at most `rate_hz`"),
    Setting("output", "name", "name", "shown in `servoflow status` and logs", "",
            shown_default="`\"<type> <to>\"`"),
    Setting("output", "allow_remote", "boolean",
            "a destination other than loopback (`127.0.0.0/8`, `::1`, `localhost`) is refused "
            "unless this is `true`, and then logged as a warning at start: the joint state goes "
            "to the network", False),
    # [safety]
    Setting("safety", "on_stop", "choice",
            "on SIGTERM/SIGINT: keep torque on, torque off, or move through the follower to each "
            "joint's `park` and then release", "hold", choices=STOP_ACTIONS, reload="live",
            short="park needs `park` on every joint"),
    Setting("safety", "on_stale", "choice",
            "stale stream: hold the last target, or park once it has been stale for `park_after`",
            "hold", choices=STALE_ACTIONS, reload="live"),
    Setting("safety", "park_after", "number", "how long a stale stream waits before it parks",
            10.0, unit="s", above=0.0, bound="above `stale_after` when `on_stale = \"park\"`",
            reload="live"),
    Setting("safety", "park_timeout", "number",
            "longest park move before release (a stop must finish within 2 s)", 1.5, unit="s",
            above=0.0, reload="live"),
    Setting("safety", "temperature", "table", "servo temperature thresholds (below)",
            None, shown_default="see below", reload="live"),
    Setting("safety", "voltage", "table", "servo supply voltage thresholds (below)",
            None, shown_default="see below", reload="live"),
    # [safety.temperature] (and each [joint.temperature])
    Setting("safety.temperature", "warn", "number", "logged and flagged in status", 55.0,
            unit="°C", reload="live"),
    Setting("safety.temperature", "limit", "number",
            "`action` is taken and the joint is marked faulted", 65.0, unit="°C",
            bound="above `warn`", reload="live"),
    Setting("safety.temperature", "action", "choice",
            "at the limit: stop commanding and hold (torque on), or torque off", "hold",
            choices=LIMIT_ACTIONS, reload="live"),
    # [safety.voltage] (and each [joint.voltage]); supplies differ, so none is on by default
    Setting("safety.voltage", "limit_below", "number", "`action` below this supply voltage",
            None, unit="V", above=0.0, shown_default="off", reload="live"),
    Setting("safety.voltage", "warn_below", "number", "warning below this", None, unit="V",
            above=0.0, bound="above `limit_below`", shown_default="off", reload="live"),
    Setting("safety.voltage", "warn_above", "number", "warning above this", None, unit="V",
            above=0.0, bound="above `warn_below`", shown_default="off", reload="live"),
    Setting("safety.voltage", "limit_above", "number", "`action` above this", None, unit="V",
            above=0.0, bound="above `warn_above`", shown_default="off", reload="live"),
    Setting("safety.voltage", "action", "choice", "at a limit, as for temperature", "hold",
            choices=LIMIT_ACTIONS, reload="live"),
    # [zenoh]: only read when the table is present (servoflow[zenoh])
    Setting("zenoh", "robot", "name",
            "key prefix `servoflow/<robot>/...` this daemon serves; unique on the Zenoh network",
            shown_default="the robot file's name without `.toml`"),
    Setting("zenoh", "mode", "choice",
            "`peer`: links directly with the endpoints below; `client`: through a Zenoh router "
            "named in `connect`", "peer", choices=ZENOH_MODES),
    Setting("zenoh", "listen", "endpoints",
            "endpoints this daemon accepts Zenoh links on (peer mode only; port 0 picks a free "
            "port)", ("tcp/127.0.0.1:7447",), shown_type="array of endpoints",
            short="loopback only unless allow_remote"),
    Setting("zenoh", "connect", "endpoints",
            "endpoints this daemon links to: a router or another peer; a client needs at least one",
            (), shown_type="array of endpoints"),
    Setting("zenoh", "scouting", "boolean",
            "`false`: links only to the endpoints listed (multicast and gossip discovery off); "
            "`true` discovers peers on the network, and so needs `allow_remote`", False),
    Setting("zenoh", "state_hz", "number", "publication rate of `servoflow/<robot>/state`", 50.0,
            unit="Hz", above=0.0, bound="at most `rate_hz`"),
    Setting("zenoh", "allow_remote", "boolean",
            "any `listen`/`connect` endpoint that is not loopback (`127.0.0.0/8`, `::1`, "
            "`localhost`), and `scouting`, are refused unless this is `true`, then logged as a "
            "warning: whoever reaches the key space can move the robot. Host names are not "
            "resolved", False),
    Setting("zenoh", "ros2_joint_states", "boolean",
            "also publish the state as a ROS 2 `sensor_msgs/msg/JointState` (CDR, positions in rad "
            "and velocities in rad/s whatever `daemon.units` says) on "
            "`servoflow/<robot>/joint_states`, at `state_hz`, for `zenoh-bridge-ros2dds`; see "
            "[many machines](../guides/many-machines.md#ros-2)", False),
    Setting("zenoh", "allow_control", "boolean",
            "also answer `servoflow/<robot>/control` (the control socket's `get`, `tune` and "
            "`step`)", False),
    Setting("zenoh", "max_message_bytes", "integer",
            "larger target messages are rejected and counted", 4096, unit="bytes", at_least=64,
            at_most=1 << 20),
    Setting("zenoh", "max_rate_hz", "number",
            "target messages per second per source (a Zenoh session that says who it is; all "
            "others share one budget); excess is dropped and counted", 1000.0, unit="Hz",
            above=0.0),
)

SECTIONS: tuple[str, ...] = tuple(dict.fromkeys(s.section for s in SETTINGS))


def section(name: str) -> tuple[Setting, ...]:
    """The keys of section ``name`` ("daemon", "joint", "safety.temperature"), in order."""
    if name not in SECTIONS:
        raise LookupError(f"no config section {name!r} (sections: {', '.join(SECTIONS)})")
    return tuple(s for s in SETTINGS if s.section == name)


def setting(path: str) -> Setting:
    """The key at ``path``: "daemon.units", "safety.temperature.warn"."""
    found = next((s for s in SETTINGS if s.path == path), None)
    if found is None:
        raise LookupError(f"no config key {path!r}")
    return found


def default(path: str) -> Any:
    """The default of the key at ``path``, for the field of a config dataclass."""
    return setting(path).field_default


def live_keys(name: str) -> frozenset[str]:
    """The keys of section ``name`` a running daemon takes on a reload without a restart."""
    return frozenset(s.name for s in section(name) if s.live)
