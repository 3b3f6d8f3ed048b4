"""`servoflow demo`: emulator + daemon + an animated target stream, with a live status view.

Everything a real installation has, in one process and with no hardware: the emulator
serves each bus of ``config/examples/demo.toml`` on a pseudo-terminal linked at the bus's ``port``
path, the daemon opens those paths through the vendor SDKs like any USB adapter, and a
built-in animation sends JSON targets over the config's UDP input at 30 Hz -- slower than
the loop, as real streams are. ``servoflow status --config config/examples/demo.toml`` works from
another terminal while it runs; so does sending your own targets to the UDP port.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from ..base.errors import StartError
from .errors import fail
from ..motion.orientation import euler_to_quat

from .common_args import add_config

log = logging.getLogger("servoflow.demo")

STREAM_HZ = 30.0
VIEW_HZ = 5.0
PLAIN_VIEW_INTERVAL = 2.0   # seconds between status blocks when stdout is not a terminal


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="run the emulator, the daemon and an animated target stream, with a live view",
        description="Start emulated servos for the demo robot, the daemon driving them and a "
        "looping animation sent over UDP, and show the live status until Ctrl-C.",
    )
    add_config(p, "robot TOML file (default: the packaged config/examples/demo.toml)")
    p.add_argument("--seconds", type=float, metavar="N", help="stop after N seconds")
    p.add_argument("--no-animation", action="store_true",
                   help="send no targets: drive the robot yourself over the UDP/TCP inputs")
    p.add_argument("--plain", action="store_true", help="no ANSI live view, even on a terminal")
    p.set_defaults(func=main)


def demo_config_path() -> Path:
    from servoflow.config.examples import example_config

    return example_config("demo")


# -- the animation ------------------------------------------------------------------------

class Animation:
    """A looping multi-joint performance: smooth waves, then poses held long enough for each
    joint's personality (overshoot, anticipation) to show, then a head that looks around."""

    CYCLE = 18.0

    def __init__(self, config: Any) -> None:
        self.config = config
        self.units_scale = 1.0 if config.daemon.units == "deg" else math.pi / 180.0
        grouped = {j for g in config.groups for j in g.joints}
        self.free = [j for j in config.joints if j.name not in grouped]
        self.groups = list(config.groups)
        self.poses = [
            {j.name: _lerp(j.min, j.max, f) for j in self.free}
            for f in (0.5, 0.8, 0.25, 0.65, 0.4)
        ]

    def frame(self, t: float) -> dict[str, Any]:
        """The targets at animation time ``t`` seconds (degrees scaled to the config units)."""
        phase = t % self.CYCLE
        targets: dict[str, Any] = {}
        s = self.units_scale
        for k, j in enumerate(self.free):
            mid, amp = 0.5 * (j.min + j.max), 0.35 * (j.max - j.min)
            if phase < 8.0:           # waves, each joint its own rhythm
                value = mid + amp * math.sin(2 * math.pi * (0.25 + 0.1 * k) * t + k)
            else:                     # poses: steps every 2 s
                value = self.poses[int((phase - 8.0) // 2.0) % len(self.poses)][j.name]
            targets[j.name] = value
        for g in self.groups:
            yaw = math.radians(50.0) * math.sin(2 * math.pi * 0.13 * t)
            pitch = math.radians(15.0) * math.sin(2 * math.pi * 0.31 * t + 1.0)
            roll = math.radians(8.0) * math.sin(2 * math.pi * 0.21 * t + 2.0)
            angles = {"z": yaw, "y": pitch, "x": roll}
            q = euler_to_quat(g.euler, [angles[a] for a in g.euler.lower()])
            targets[g.name] = {"quat": [round(c, 6) for c in q]}
        for name, value in list(targets.items()):
            if isinstance(value, float):
                targets[name] = round(value * s, 4)
        return {"targets": targets}


def _lerp(a: float, b: float, f: float) -> float:
    return a + (b - a) * f


class Streamer(threading.Thread):
    """Sends the animation to a UDP input at STREAM_HZ on absolute deadlines."""

    def __init__(self, animation: Animation, address: tuple[str, int], rate: float = STREAM_HZ) -> None:
        super().__init__(name="servoflow-demo-stream", daemon=True)
        self.animation = animation
        self.address = address
        self.period = 1.0 / rate
        self.stop_event = threading.Event()
        self.sent = 0

    def run(self) -> None:
        family = socket.AF_INET6 if ":" in self.address[0] else socket.AF_INET
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            t0 = time.monotonic()
            k = 0
            while not self.stop_event.is_set():
                now = time.monotonic()
                payload = json.dumps(self.animation.frame(now - t0)).encode()
                with contextlib.suppress(OSError):
                    sock.sendto(payload, self.address)
                    self.sent += 1
                k += 1
                self.stop_event.wait(max(0.0, t0 + k * self.period - time.monotonic()))


def serve_emulator(config: Any, ready: Any, stop: Any, failed: Any) -> None:
    """Run the emulator for ``config`` in this (child) process until ``stop`` is set.

    The emulator lives in its own process, as real servos live outside the daemon: its
    threads would otherwise compete with the daemon's for the interpreter lock and make the
    figures in the status view look worse than on a robot."""
    import signal

    from servoflow.drivers.sim.emulator import EmulatedRobot
    from servoflow.drivers.sim.emulator.hand import HandServer

    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the parent decides when to stop
    hands: list[HandServer] = []
    try:
        robot = EmulatedRobot(config).start()
    except Exception as exc:
        failed.put(f"{type(exc).__name__}: {exc}")
        return
    try:
        # Hands on the servos, as on a real robot: `servoflow sim move PORT ID DEG`.
        hands = [HandServer(bus).start() for bus in robot.buses.values()]
    except Exception as exc:
        log.warning("no hand-move sockets: %s", exc)
    ready.set()
    try:
        stop.wait()
    finally:
        for h in hands:
            h.stop()
        robot.stop()


class EmulatorStartError(StartError, RuntimeError):
    """The emulator child process did not come up (another demo holds the port paths...)."""


class EmulatorProcess:
    """:func:`serve_emulator` in a child process, as a context manager."""

    def __init__(self, config: Any, timeout: float = 30.0) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")   # no fork of a threaded parent
        self._ready, self._stop, self._failed = ctx.Event(), ctx.Event(), ctx.Queue()
        self._proc = ctx.Process(target=serve_emulator, name="servoflow-emulator",
                                 args=(config, self._ready, self._stop, self._failed), daemon=True)
        self.timeout = timeout

    def __enter__(self) -> EmulatorProcess:
        self._proc.start()
        deadline = time.monotonic() + self.timeout
        while not self._ready.wait(0.1):
            if not self._failed.empty():
                self.__exit__()
                raise EmulatorStartError(self._failed.get())
            if not self._proc.is_alive() or time.monotonic() > deadline:
                self.__exit__()
                raise EmulatorStartError("the emulator process did not come up")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc.pid is not None and not self._proc.is_alive():
            # Ended already (a SIGTERM to the whole process group, as `timeout` or a service
            # stop sends): setting the event would wait for ever for the waiter that died.
            return
        self._stop.set()
        if self._proc.pid is None:
            return
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)


def udp_target(daemon: Any) -> tuple[str, int] | None:
    """Where the running daemon's first UDP input listens (port 0 in a config resolves to
    the port the OS chose)."""
    if daemon.inputs is None:
        return None
    for inp in daemon.inputs.inputs:
        if inp.kind == "udp" and inp.address is not None:
            host, port = inp.address[0], int(inp.address[1])
            if host in ("0.0.0.0", "::"):
                host = "127.0.0.1"
            return host, port
    return None


# -- the live view -------------------------------------------------------------------------

class LiveView(threading.Thread):
    """Redraws the status tables in place (rich Live) a few times a second; on a
    non-terminal it prints a plain block every PLAIN_VIEW_INTERVAL seconds instead."""

    def __init__(self, status: Callable[[], dict[str, Any]], out: TextIO, *, ansi: bool,
                 footer: str = "") -> None:
        super().__init__(name="servoflow-demo-view", daemon=True)
        self.status = status
        self.out = out
        self.ansi = ansi
        self.footer = footer
        self.stop_event = threading.Event()

    def frame(self) -> Any | None:
        """The view of the daemon's status now, None when it cannot be had."""
        from rich.console import Group
        from rich.text import Text

        from .status_cmd import status_view

        try:
            status = self.status()
        except Exception as exc:  # the view must never take the demo down
            log.debug("status failed: %s", exc)
            return None
        parts: list[Any] = [status_view(status, bars=self.ansi)]
        if self.footer:
            parts += [Text(""), Text(self.footer)]
        return Group(*parts)

    def run(self) -> None:
        from rich.live import Live

        from .console import console_for

        console = console_for(self.out)
        if not self.ansi:
            while not self.stop_event.wait(PLAIN_VIEW_INTERVAL):
                view = self.frame()
                if view is not None:
                    console.print(view)
                    console.print()
            return
        # Live knows how many rows the last frame took (wrapped lines included) and
        # redraws exactly those; a frame taller than the terminal is cropped, not scrolled.
        with Live(console=console, auto_refresh=False, vertical_overflow="crop",
                  redirect_stdout=False, redirect_stderr=False) as live:
            while not self.stop_event.wait(1.0 / VIEW_HZ):
                view = self.frame()
                if view is not None:
                    live.update(view, refresh=True)


# -- the command ---------------------------------------------------------------------------

def main(args: argparse.Namespace) -> int:
    from servoflow.config.loader import ConfigError, load_config

    path = Path(args.config) if args.config else demo_config_path()
    try:
        config = load_config(path)
    except ConfigError as exc:
        return fail("demo", exc)
    for bus in config.buses:
        Path(bus.port).parent.mkdir(parents=True, exist_ok=True)
    ansi = sys.stdout.isatty() and not args.plain and os.environ.get("TERM") != "dumb"
    if ansi and not args.verbose:
        # log lines would tear the live view; warnings still show below it when it ends
        logging.getLogger().setLevel(logging.ERROR)
    try:
        with EmulatorProcess(config):
            return _perform(args, config, path, ansi)
    except EmulatorStartError as exc:
        return fail("demo", exc, context="cannot start the emulator: ", hint=" (is another demo running?)")


def _perform(args: argparse.Namespace, config: Any, path: Path, ansi: bool) -> int:
    """The daemon, the animation and the live view, on an emulator that is already up."""
    from ..service.control_socket import SocketInUse
    from ..service.runtime import Daemon

    # The emulator answers on pseudo-terminals: the drivers allow for its scheduling there
    # (PTY_SCHEDULING_S in drivers/protocols/transport.py).
    daemon = Daemon(config)
    animation = None if args.no_animation else Animation(config)
    streamer: Streamer | None = None
    view = LiveView(daemon.status, sys.stdout, ansi=ansi)
    started = threading.Event()

    def on_tick() -> None:
        nonlocal streamer
        if started.is_set():
            return
        started.set()
        target = udp_target(daemon)
        if animation is not None and target is not None:
            streamer = Streamer(animation, target)
            streamer.start()
        how = (f"animation at {STREAM_HZ:g} Hz over udp {target[0]}:{target[1]}" if streamer
               else f"no animation; send targets to udp {target[0]}:{target[1]}" if target
               else "no animation (no UDP input)")
        first = config.joints[0] if config.joints else None
        push = (f"\nPush a servo by hand (torque on: it resists): servoflow sim move "
                f"{config.bus(first.bus).port} {first.id} 30" if first is not None else "")
        view.footer = (f"demo: {len(config.joints)} emulated servos on {len(config.buses)} "
                       f"buses; {how}. Ctrl-C to stop.\nElsewhere: servoflow status --config {path}{push}")
        view.start()

    try:
        reason = daemon.run(seconds=args.seconds, on_tick=on_tick)
    except SocketInUse as exc:
        return fail("demo", exc, hint=" (another demo or daemon is running)")
    except Exception as exc:
        print(f"servoflow demo: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if streamer is not None:
            streamer.stop_event.set()
            if streamer.is_alive():
                streamer.join(1.0)
        view.stop_event.set()
        if view.is_alive():
            view.join(1.0)
    last = daemon.status()
    loop = last.get("loop") or {}
    late = loop.get("lateness_ms") or {}
    print(f"servoflow demo: stopped ({reason}); {loop.get('ticks', 0)} ticks, "
          f"{loop.get('overruns', 0)} overruns, lateness p99 {late.get('p99', 0):.3f} ms, "
          f"{streamer.sent if streamer else 0} target messages sent")
    return 0
