"""The daemon assembled: buses, inputs, control loop and control socket for one robot.

``servoflow run`` and ``servoflow demo`` both build a :class:`Daemon`. Start-up order is
chosen so that everything that can fail for reasons outside the robot (another daemon on the
control socket, an input port in use, a bus that does not open) fails *before* a servo is
touched; torque goes on last, at the present positions.

Signals: the handlers only record the signal; the control loop looks at the record once per
tick (gunicorn's arbiter pattern), so no lock or I/O ever runs inside a handler.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from servoflow.config.schema import RobotConfig
from servoflow.drivers.protocols.portlock import PortClaim

from ..workers.process import BusSpec, worker_fork_server
from ..base.clock import Clock, RealClock, realtime_inherited, service_priority
from ..base.control_path import Place, Who, listen_place, prepare_folder
from .control_socket import ControlError, ControlServer, Handler
from ..inputs.manager import InputManager
from ..inputs.outputs import OutputManager
from ..loop.state import StateFeed
from ..loop.loop import ControlLoop, inputs_in_loop
from ..workers.factory import uses_process
from .layer import ServiceLayer
from ..loop.targets import TargetInbox, TargetSchema
from .tuning import TuningService

if TYPE_CHECKING:
    from .zenoh_link import ZenohLink

log = logging.getLogger(__name__)


def require_running(state: str, loop: ControlLoop | None) -> ControlLoop:
    """The one guard of every control command that needs the loop: the loop while the daemon
    runs, else a ControlError saying what the daemon is doing instead."""
    if loop is None or state != "running":
        raise ControlError(f"daemon is {state}, not running yet")
    return loop


class Daemon:
    """One robot's daemon. ``buses`` (name -> open Bus) replaces opening the configured ports
    (tests, the demo); ``control_socket`` overrides the socket's path
    (:mod:`~servoflow.daemon.base.control_path` otherwise)."""

    def __init__(
        self,
        config: RobotConfig,
        *,
        clock: Clock | None = None,
        buses: Mapping[str, Any] | None = None,
        control_socket: str | os.PathLike[str] | None = None,
        bus_options: Mapping[str, Any] | None = None,
        input_options: Mapping[str, dict[str, Any]] | None = None,
    ) -> None:
        self.config = config
        self.clock: Clock = clock if clock is not None else RealClock(
            realtime_priority=config.daemon.realtime_priority or None)
        self._given_buses = dict(buses) if buses is not None else None
        self.buses: dict[str, Any] = {}
        self._bus_options = dict(bus_options or {})
        # The socket by the one rule every command follows, unless the caller names one.
        self.control_place = (Place(os.fspath(control_socket), "--socket") if control_socket
                              else listen_place(config, Who.current()))
        self.control_path = self.control_place.path
        self._input_options = dict(input_options or {})
        self.schema = TargetSchema.from_config(config)
        self.inbox = TargetInbox(self.schema)
        self.inputs: InputManager | None = None
        self.loop: ControlLoop | None = None
        # The joint state for subscribers, outputs and other publishers (docs/guides/state.md):
        # ``self.state_feed.subscribe(sink, rate_hz)``, ``self.state_feed.latest_state_json()``.
        # Encoded on the loop thread when it serves the inputs (docs/design/threads-and-processes.md).
        # There, below the bus workers' priority: the state never delays a goal write.
        self.state_feed = StateFeed(clock=self.clock.monotonic, threaded=not inputs_in_loop(config.daemon),
                                    below_workers=getattr(self.clock, "below_workers", contextlib.nullcontext))
        self.outputs = OutputManager(config.outputs)
        self.zenoh: ZenohLink | None = None     # with a [zenoh] table, once started
        self.control = ControlServer(self.control_path)
        # Forks the bus worker processes (daemon/workers/forkserver.py); started only if a bus has one.
        self.forkserver = worker_fork_server()
        self.state = "created"
        self.started_at = math.nan
        self._signals: deque[int] = deque()
        self._stop_signals = 0          # SIGINT/SIGTERM received and handled
        self._stop_reason = ""
        self.tuning = TuningService(config, self.inbox.put, self.running_loop)
        # systemd notification, watchdog, safety policy, reloads (docs/guides/service.md): called at start,
        # on signals, around the stop and for status
        self.service = ServiceLayer(self)
        for commands in (self._commands(), self.tuning.commands(), self.service.commands()):
            for name, handler in commands.items():
                self.control.register(name, handler)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Bring everything up; on failure, undo what was done and re-raise."""
        self.state = "starting"
        # The interpreter lock is handed to a waiting thread only after the switch interval
        # (5 ms by default): a loop thread waking from its sleep while a bus worker runs SDK
        # code would be that late. A tenth of a period keeps the hand-over within budget.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, 0.1 / self.config.daemon.rate_hz))
        # The daemon's other Python threads run two real-time priorities below the loop where
        # it has one (docs/design/threads-and-processes.md): one of them kept off the CPU by
        # real-time threads while it holds the interpreter lock would keep the loop waiting,
        # and a target would wait behind normal processes on its way in.
        threads = service_priority(self.clock)
        try:
            if self._uses_processes():
                self._start_forkserver()
            prepare_folder(self.control_place, os.geteuid())
            with realtime_inherited(threads):
                self.control.start()
                self.inputs = InputManager(self.config.inputs, self.schema, self.inbox, self.clock,
                                           state=self.state_feed, options=self._input_options)
                self.inputs.open()
                self.outputs.start(self.state_feed)
                self.zenoh = self._open_zenoh()
            self.buses = self._open_buses()
            self.loop = ControlLoop(self.config, self.buses, self.inbox, clock=self.clock,
                                    bus_specs=self._bus_specs(), forkserver=self.forkserver)
            self.loop.start()
            in_loop = inputs_in_loop(self.config.daemon)
            with realtime_inherited(threads):
                self.state_feed.attach(self.loop)
                self.tuning.attach(self.loop)
                self.inputs.start(thread=not in_loop)
                if self.zenoh is not None:
                    self.zenoh.start()
            if in_loop:
                self.loop.input_pass = self.inputs.serve_pass
        except BaseException:
            self.state = "failed"
            self.shutdown()
            raise
        self.started_at = self.clock.monotonic()
        self.state = "running"
        self.service.started()

    def _start_forkserver(self) -> None:
        """First of all, while ``servoflow run`` or ``demo`` has a single thread: the server
        is then forked (daemon/workers/forkserver.py). The drivers are imported before, so the server
        and its workers share them with this process."""
        from servoflow.drivers.bus import bus_class

        for b in self.config.buses:
            with contextlib.suppress(ValueError):   # an unknown protocol fails when it opens
                bus_class(b.protocol)
        self.forkserver.start()

    def _open_zenoh(self) -> ZenohLink | None:
        """The robot's Zenoh session, for a config with a [zenoh] table; without one
        nothing of Zenoh is imported."""
        if self.config.zenoh is None:
            return None
        from .zenoh_link import ZenohLink

        link = ZenohLink(self.config.zenoh, schema=self.schema, inbox=self.inbox,
                         clock=self.clock.monotonic, control_path=self.control_path,
                         config=lambda: self.config, state_source=self._state_source)
        link.open()
        return link

    def _state_source(self) -> StateFeed | None:
        """What the Zenoh link publishes as the state: the state feed, once the loop runs."""
        return self.state_feed if self.loop is not None else None

    def _uses_processes(self) -> bool:
        cfg = self.config
        return self._given_buses is None and any(
            uses_process(b, cfg.daemon.rate_hz) for b in cfg.buses if cfg.in_use(b.name))

    def _bus_specs(self) -> dict[str, BusSpec]:
        """How worker processes reopen the buses this daemon opened (none for buses handed
        in as objects: those stay with threads in this process)."""
        if self._given_buses is not None:
            return {}
        # This process keeps the ports' locks; a worker process accepts them as its own.
        claim = PortClaim(role="daemon", owner_pid=os.getpid())
        return {b.name: BusSpec(b.protocol, b.port, b.baudrate,
                                options={"port_claim": claim, **self._bus_options})
                for b in self.config.buses if b.name in self.buses}

    def _open_buses(self) -> dict[str, Any]:
        if self._given_buses is not None:
            return dict(self._given_buses)
        from servoflow.drivers.bus import open_bus

        opened: dict[str, Any] = {}
        try:
            for bus in self.config.buses:
                if not self.config.in_use(bus.name):
                    what = "leader servos" if bus.is_leader else "joints"
                    log.warning("bus %s has no %s; not opening %s", bus.name, what, bus.port)
                    continue
                servos = self.config.leaders_on(bus.name) or self.config.joints_on(bus.name)
                models = {j.id: j.model for j in servos if j.model}
                # The lock is held here for the daemon's life. TIOCEXCL is left to a bus
                # worker process (a follower's or a leader's), which opens its own
                # connection after this one.
                process = uses_process(bus, self.config.daemon.rate_hz)
                claim = PortClaim(role="daemon", tty_exclusive=not process)
                opened[bus.name] = open_bus(bus.protocol, bus.port, bus.baudrate, models=models,
                                            **{"port_claim": claim, **self._bus_options})
                log.info("bus %s: %s on %s at %d bit/s", bus.name, bus.protocol, bus.port, bus.baudrate)
        except BaseException:
            for b in opened.values():
                with contextlib.suppress(Exception):
                    b.close()
            raise
        return opened

    def run(self, *, seconds: float | None = None, on_tick: Callable[[], None] | None = None) -> str:
        """Start, tick until a stop signal (or ``seconds``), shut down; returns why it stopped."""
        self.install_signal_handlers()
        try:
            self.start()
        except BaseException:
            self.restore_signal_handlers()
            raise
        assert self.loop is not None
        end = math.inf if seconds is None else self.clock.monotonic() + seconds
        loop = self.loop
        try:
            while True:
                if self._signals:
                    self._handle_signals()
                if self._stop_reason:
                    break
                if loop.scheduler is not None and loop.scheduler.now >= end:
                    self._stop_reason = f"ran for {seconds:g} s"
                    break
                loop.tick()
                if on_tick is not None:
                    on_tick()
        finally:
            try:
                # loop thread, loop still running (park)
                self.service.stop_policy(self._stop_reason, stop_inputs=self._stop_inputs,
                                         interrupted=self.stop_signalled_again)
            except Exception:
                log.exception("stop policy failed")
            self.shutdown()
            self.restore_signal_handlers()
        return self._stop_reason

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason

    def _stop_inputs(self) -> None:
        if self.zenoh is not None:
            self.zenoh.stop_targets()
        if self.inputs is not None:
            self.inputs.stop()

    def shutdown(self) -> None:
        """Stop inputs, the loop and the socket, apply the stop policy's torque action
        (hold, release), close buses."""
        if self.state == "stopped":
            return
        self.state = "stopping"
        if self.zenoh is not None:
            self.zenoh.close()      # first: controllers see the robot go at once
        if self.inputs is not None:
            self.inputs.stop()
        self.outputs.stop()
        self.state_feed.stop()
        if self.loop is not None:
            self.loop.stop()
            try:
                self.service.after_loop_stop()   # workers stopped, buses still open: release
            except Exception:
                log.exception("stop policy (after the loop) failed")
        self.forkserver.close()     # after the workers: it would kill them
        self.control.stop()
        if self._given_buses is None:
            for name, bus in self.buses.items():
                try:
                    bus.close()
                except Exception as exc:  # closing must not hide why we stopped
                    log.warning("bus %s: close failed: %s", name, exc)
        self.service.close()
        if getattr(self, "_switch_interval", None) is not None:
            sys.setswitchinterval(self._switch_interval)
        self.state = "stopped"
        log.info("stopped%s", f" ({self._stop_reason})" if self._stop_reason else "")

    # -- signals -----------------------------------------------------------------------------
    _HANDLED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        self._previous = {s: signal.signal(s, self._on_signal) for s in self._HANDLED}

    def restore_signal_handlers(self) -> None:
        for sig, handler in getattr(self, "_previous", {}).items():
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(sig, handler)
        self._previous = {}

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._signals.append(signum)   # deque.append is atomic; nothing else happens here

    def _handle_signals(self) -> None:
        while self._signals:
            signum = self._signals.popleft()
            name = signal.Signals(signum).name
            if self.service.on_signal(signum):     # SIGHUP: reload
                continue
            if signum in (signal.SIGINT, signal.SIGTERM):
                self._stop_signals += 1
                if self._stop_signals == 1:
                    log.info("%s: stopping", name)
                    self._stop_reason = name

    def stop_signalled_again(self) -> bool:
        """A second SIGINT/SIGTERM (a second Ctrl-C, systemd's final TERM): cut the park short.
        Counts signals that came together with the first one too, and ones not handled yet
        (the park runs the loop's ticks, not this thread's signal handling)."""
        pending = sum(1 for s in self._signals if s in (signal.SIGINT, signal.SIGTERM))
        other_first = 1 if self._stop_signals == 0 and self._stop_reason else 0   # e.g. "ran for 60 s"
        return self._stop_signals + pending + other_first > 1

    # -- control commands -------------------------------------------------------------------
    def _commands(self) -> dict[str, Handler]:
        return {"status": lambda req: {"status": self.status()}}

    def running_loop(self) -> ControlLoop:
        """The loop, for a command that needs it running; see :func:`require_running`."""
        return require_running(self.state, self.loop)

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "state": self.state,
            "pid": os.getpid(),
            "config": str(self.config.source) if self.config.source is not None else None,
            "uptime_s": (self.clock.monotonic() - self.started_at) if self.started_at == self.started_at else 0.0,
            "units": self.config.daemon.units,
        }
        if self.loop is not None and self.loop.scheduler is not None:
            out.update(self.loop.status())
        out["inputs"] = [
            {"name": name, **stats} for name, stats in (self.inputs.stats() if self.inputs else {}).items()
        ]
        out["joint_state"] = {**self.state_feed.stats(), "outputs": self.outputs.stats()}
        if self.zenoh is not None:
            out["inputs"] += self.zenoh.target_stats()
            out["zenoh"] = self.zenoh.stats()
        out["control"] = {"requests": self.control.requests, "errors": self.control.errors}
        self.service.decorate(out)
        out["time"] = time.time()
        return out
