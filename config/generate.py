"""Write a commented robot config from a bus scan (``servoflow init``).

The result is a starting point a user edits, so it explains itself: every section says
what it is for, every joint where its numbers came from. One ``[[bus]]``, one ``[[joint]]``
per servo (named ``j<ID>`` until renamed, model filled in, ``min``/``max`` from the servo's
own Min/Max Position Limit registers converted to joint units), a UDP input on loopback and
gentle default dynamics (critically damped, no anticipation). The text is validated with
the real loader before it is returned, so ``servoflow init`` never writes a file that
``servoflow run`` would reject.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import tomlkit

from servoflow.config.loader import parse_config
from servoflow.config.schema import DEFAULT_CONTROL_SOCKET
from servoflow.drivers.control_table import Model
from servoflow.drivers.units import JointUnits
from servoflow.drivers.wire.codec import goal_write_bytes as goal_write_bytes_on_wire

#: Follower defaults for a robot nobody has tuned yet: calm, no overshoot, no lead.
DEFAULT_F = 1.5
DEFAULT_ZETA = 1.0
DEFAULT_R = 0.0
DEFAULT_UDP_BIND = "127.0.0.1:9120"
DEFAULT_BUS_NAME = "bus"
#: Loop rates offered, highest first; the first whose goal write fits the budget is used.
RATES_HZ = (250, 200, 100, 50, 25, 10)
#: Share of the wire the goal sync write may take per tick (feedback reads need the rest).
WIRE_BUDGET = 0.5
_COMMENT_COLUMN = 34


@dataclass(frozen=True)
class ScannedServo:
    """One servo as the scan saw it. ``limits``: its (min, max) position limit ticks as
    read from the servo, None when the model has no such registers or they were unread."""

    id: int
    model: Model | None
    model_number: int
    firmware: int | None = None
    limits: tuple[int, int] | None = None


def goal_write_bytes(protocol: str, servos: int) -> int:
    """Bytes of one goal sync write: 14 + 5N on P2.0, else 8 + 3N (docs/design/wire-protocols.md, section 6)."""
    return goal_write_bytes_on_wire(protocol, servos)


def suggest_rate(protocol: str, baudrate: int, servos: int) -> int:
    """A loop rate the bus keeps up with: the goal write uses at most half the wire."""
    wire_s = goal_write_bytes(protocol, max(servos, 1)) * 10.0 / baudrate
    for rate in RATES_HZ:
        if wire_s * rate <= WIRE_BUDGET:
            return rate
    return RATES_HZ[-1]


def joint_limits(model: Model, limits: tuple[int, int] | None, units: str) -> tuple[float, float, str]:
    """(min, max, where it came from) in joint units with offset 0, rounded inwards."""
    convert = JointUnits(model, 0.0, False, units)
    digits = 2 if units == "deg" else 4
    if limits is None:
        lo_t, hi_t, note = 0, model.max_tick, "full range (the model has no limit registers)"
    else:
        lo_t, hi_t = (min(max(t, 0), model.max_tick) for t in limits)
        note = f"from the servo's position limit registers ({limits[0]}..{limits[1]})"
        if hi_t <= lo_t:
            lo_t, hi_t = 0, model.max_tick
            note = (f"full range: the servo's limit registers ({limits[0]}..{limits[1]}) set no "
                    "range (wheel mode?)")
    scale = 10 ** digits
    lo = math.ceil(round(convert.from_ticks(lo_t) * scale, 6)) / scale
    hi = math.floor(round(convert.from_ticks(hi_t) * scale, 6)) / scale
    return lo, hi, note


def stable_port(port: str, by_id: Path = Path("/dev/serial/by-id")) -> str:
    """The ``/dev/serial/by-id`` name of ``port`` if it has one (it survives replugging and
    does not change with the order adapters are found in), else ``port`` itself."""
    if "://" in port or port.startswith(str(by_id)):
        return port
    try:
        target = os.path.realpath(port)
        for link in sorted(by_id.iterdir()):
            if os.path.realpath(link) == target:
                return str(link)
    except OSError:
        pass
    return port


def _line(statement: str, comment: str = "") -> str:
    if not comment:
        return statement + "\n"
    pad = max(1, _COMMENT_COLUMN - len(statement))
    return f"{statement}{' ' * pad}# {comment}\n"


def _s(value: str) -> str:
    return tomlkit.item(value).as_string()


def _f(value: float) -> str:
    return repr(float(value))


def generate_config(
    protocol: str,
    port: str,
    baudrate: int,
    servos: Sequence[ScannedServo],
    *,
    units: str = "deg",
    bus_name: str = DEFAULT_BUS_NAME,
    udp_bind: str = DEFAULT_UDP_BIND,
    control_socket: str = DEFAULT_CONTROL_SOCKET,
    out_name: str = "robot.toml",
    scanned_port: str | None = None,
    now: _dt.datetime | None = None,
) -> str:
    """The config text for ``servos`` on one bus; raises ConfigError if it would not load
    (a bug, never the user's fault) and ValueError if no servo has a known model."""
    known = [s for s in sorted(servos, key=lambda s: s.id) if s.model is not None]
    unknown = [s for s in sorted(servos, key=lambda s: s.id) if s.model is None]
    if not known:
        raise ValueError("none of the servos found has a known model")
    stamp = (now or _dt.datetime.now(_dt.timezone.utc)).strftime("%Y-%m-%d %H:%M UTC")
    seen_at = scanned_port or port
    rate = suggest_rate(protocol, baudrate, len(known))
    wire_ms = goal_write_bytes(protocol, len(known)) * 10.0 / baudrate * 1e3
    first = known[0].id
    out: list[str] = []
    add = out.append
    add(f"# Robot config written by `servoflow init` on {stamp} from a scan of {seen_at}\n")
    add(f"# ({protocol} @ {baudrate} bps): {len(known)} servo(s), ids "
        f"{', '.join(str(s.id) for s in known)}.\n")
    add("#\n# Next steps:\n")
    add("#   1. rename the joints (j1, j2...) after what they move, e.g. name = \"elbow\"\n")
    add(f"#   2. servoflow calibrate --config {out_name}    # centres (offset) and ranges (min/max)\n")
    add(f"#   3. servoflow run --config {out_name}          # then stream targets to the input below\n")
    add("#\n# Angles are in `units`. A joint's angle 0 is the servo's centre tick plus `offset`;\n")
    add("# `invert = true` turns the direction round. min/max are the joint's soft limits: the\n")
    add("# daemon never sends a servo beyond them.\n\n")

    add("[daemon]\n")
    add(_line(f"rate_hz = {rate}", f"goal write {wire_ms:.2f} ms per tick at {baudrate} bps"))
    add(_line(f"units = {_s(units)}", "deg or rad"))
    add(_line(f"control_socket = {_s(control_socket)}", "`servoflow status` talks to the daemon here"))
    add(_line("stale_after = 0.5", "seconds without new targets before on_stale applies"))
    add("\n[safety]\n")
    add(_line('on_stop = "hold"', "hold | release | park (park needs `park` on every joint)"))
    add(_line('on_stale = "hold"', "hold | park"))

    add("\n[[bus]]\n")
    add(_line(f"name = {_s(bus_name)}"))
    add(_line(f"protocol = {_s(protocol)}"))
    port_note = f"{seen_at} when scanned; this name survives replugging" if port != seen_at else ""
    add(_line(f"port = {_s(port)}", port_note))
    add(_line(f"baudrate = {baudrate}"))
    add(_line("feedback_hz = 50", "present positions read back this often"))

    for s in known:
        assert s.model is not None
        lo, hi, note = joint_limits(s.model, s.limits, units)
        fw = f", firmware {s.firmware}" if s.firmware is not None else ""
        add(f"\n# id {s.id}: {s.model.name} (model number {s.model_number}{fw})\n")
        add("[[joint]]\n")
        add(_line(f"name = {_s(f'j{s.id}')}", "rename me" if s.id == first else ""))
        add(_line(f"bus = {_s(bus_name)}"))
        add(_line(f"id = {s.id}"))
        add(_line(f"model = {_s(s.model.name)}"))
        add(_line(f"min = {_f(lo)}", note if s.id == first or "full range" in note else ""))
        add(_line(f"max = {_f(hi)}"))
        add(_line("offset = 0.0", "`servoflow calibrate` measures this" if s.id == first else ""))
        add(_line("invert = false"))
        add(_line(f"f = {_f(DEFAULT_F)}", "Hz: how quickly the joint follows" if s.id == first else ""))
        add(_line(f"zeta = {_f(DEFAULT_ZETA)}", "damping: 1 = no overshoot, < 1 springy" if s.id == first else ""))
        add(_line(f"r = {_f(DEFAULT_R)}", "response: > 0 leads the target, < 0 winds up" if s.id == first else ""))

    for s in unknown:
        add(f"\n# id {s.id} answered with model number {s.model_number}, which servoflow has no\n")
        add("# control table for; it is left out. Add a [[joint]] for it by hand once its model\n")
        add("# is supported.\n")

    add("\n# Targets as JSON, e.g.\n")
    add(f"#   echo '{{\"targets\": {{\"j{first}\": 10}}}}' | nc -u -w0 {udp_bind.rsplit(':', 1)[0]} "
        f"{udp_bind.rsplit(':', 1)[1]}\n")
    add("[[input]]\n")
    add(_line('type = "udp"'))
    add(_line(f"bind = {_s(udp_bind)}", "loopback only: other machines cannot send targets"))
    text = "".join(out)
    parse_config(text, out_name)  # the loader's verdict, before anything is written
    return text
