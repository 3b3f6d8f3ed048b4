"""An emulated servo bus on a pseudo-terminal, served by one background thread.

The thread sleeps in ``select()`` on the pty master and a wake-up pipe, so an idle bus costs
no CPU. Each instruction packet is parsed with the family's wire codec, the servos' motion
is advanced to the current time, the family's firmware rules produce the status packets,
the fault knobs decide which of them arrive (and how), and with ``wire_timing`` every reply
is held back until it would have finished on a real wire: request bytes and reply bytes at
10 bits per byte at the bus baud, plus each servo's Return Delay Time.

Each servo hears only its own baud, as on a real bus: a packet reaches the servos whose Baud
Rate register matches the speed the client set on its end of the pty, so a scan at another
rate finds nothing and a servo whose baud was changed answers at the new rate only.
"""
from __future__ import annotations

import heapq
import logging
import os
import queue
import random
import select
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import NamedTuple

from servoflow.drivers.sim.emulator.faults import FaultConfig, FaultCounters, apply_faults
from servoflow.drivers.sim.emulator.firmware import Firmware, Reply, firmware_for, servo_index
from servoflow.drivers.sim.emulator.pty_link import PtyLink
from servoflow.drivers.sim.emulator.servo import EmulatedServo
from servoflow.drivers.control_table import Model, get_family, get_model
from servoflow.drivers.families import family
from servoflow.drivers.wire.codec import PacketParser, codec_for
from servoflow.drivers.wire.wire_packets import CorruptPacket, Instruction, ParseResult

log = logging.getLogger(__name__)

BITS_PER_BYTE = 10  # start + 8 data + stop


class TrafficRecord(NamedTuple):
    """One crossing of the pty (a named tuple: one is made for every read and every reply)."""

    time: float        # time.monotonic() when the bytes crossed the pty
    direction: str     # "host" (instruction from the host) or "servo" (status to the host)
    data: bytes


@dataclass
class Traffic:
    """What crossed the wire, for benches and tests."""

    host_bytes: int = 0       # bytes the host sent
    servo_bytes: int = 0      # bytes the servos sent (after faults)
    instructions: int = 0     # instruction packets decoded
    corrupt_instructions: int = 0
    replies: int = 0          # status packets (or fast-read parts) delivered
    by_instruction: Counter[int] = field(default_factory=Counter)
    faults: FaultCounters = field(default_factory=FaultCounters)
    log: deque[TrafficRecord] = field(default_factory=lambda: deque(maxlen=1000))

    def reset(self) -> None:
        self.host_bytes = self.servo_bytes = self.instructions = self.corrupt_instructions = self.replies = 0
        self.by_instruction.clear()
        self.faults = FaultCounters()
        self.log.clear()


ServoSpec = tuple[int, "str | Model"]


class EmulatedBus:
    """One bus of emulated servos behind a pty that clients open like a USB adapter.

    ``servos``: (id, model name or Model) pairs. ``baudrate``: the rate the servos are
    configured for at start (their Baud Rate register; each servo then listens at whatever
    its register says). ``any_baud``: every servo answers whatever speed the client set, an
    escape hatch for benches that do not care about the rate; by default a servo ignores a
    client whose port speed differs from its own, as garbled bytes would be ignored on a real
    bus, with or without ``wire_timing``. ``clock``: monotonic seconds for the motion model (inject a fake clock
    for deterministic tests; wire timing always uses the real one).
    """

    def __init__(
        self,
        protocol: str,
        servos: Iterable[ServoSpec],
        *,
        baudrate: int = 1_000_000,
        link: str | os.PathLike[str] | None = None,
        wire_timing: bool = False,
        seed: int = 0,
        any_baud: bool = False,
        clock: Callable[[], float] | None = None,
        faults: FaultConfig | None = None,
        feetech_sync_read: bool | None = None,
        name: str | None = None,
    ) -> None:
        family(protocol)  # ValueError naming the known families
        self.protocol = protocol
        self.name = name or protocol
        self.baudrate = int(baudrate)
        self.wire_timing = wire_timing
        self.any_baud = any_baud
        self.seed = seed
        self.faults = faults if faults is not None else FaultConfig()
        self.faults.validate()
        self.traffic = Traffic()
        self._clock = clock or time.monotonic
        self._firmware: Firmware = firmware_for(protocol, feetech_sync_read=feetech_sync_read)
        self._lock = threading.RLock()
        self._servos: list[EmulatedServo] = []
        self._identity_changes = [0]    # shared by the servos (EmulatedServo.identity_changes)
        self._audience_key: tuple[int | None, int, int] | None = None
        self._audience_cache: tuple[list[EmulatedServo], dict[int, list[EmulatedServo]]] = ([], {})
        for servo_id, model in servos:
            self.add_servo(servo_id, model)
        self._link = PtyLink(link)
        self._fault_rng = random.Random(seed)
        self._parser = PacketParser(protocol, "instruction")
        self._codec = codec_for(protocol)
        self._outbox: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._line_free_at = 0.0
        self._commands: queue.SimpleQueue[tuple[Callable[[], None], threading.Lock]] = queue.SimpleQueue()
        self._wake_r = self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._stopping = False

    # --- servos -------------------------------------------------------------------
    def add_servo(self, servo_id: int, model: str | Model) -> EmulatedServo:
        m = get_model(model, self.protocol) if isinstance(model, str) else model
        if m.family != self.protocol:
            raise ValueError(f"servo {servo_id}: model {m.name} is a {m.family} servo, not {self.protocol}")
        if not 0 <= servo_id <= get_family(self.protocol).max_id:
            raise ValueError(f"servo id {servo_id} outside 0..{get_family(self.protocol).max_id}")
        if any(s.id == servo_id for s in self._servos):
            raise ValueError(f"servo id {servo_id} is already on bus {self.name}")
        servo = EmulatedServo(m, servo_id, rng_seed=self.seed * 1009 + servo_id, clock_start=self._clock(),
                              rules=self._firmware.rules)
        if m.has("baud_rate"):
            servo.registers["baud_rate"] = m.baud_code(self.baudrate)
        servo.identity_changes = self._identity_changes
        with self._lock:
            self._servos.append(servo)
            self._audience_key = None
        return servo

    def servo(self, servo_id: int) -> EmulatedServo:
        for s in self._servos:
            if s.id == servo_id:
                return s
        raise KeyError(f"no servo with id {servo_id} on bus {self.name} (ids: {self.ids})")

    def set_hardware_error(self, servo_id: int, bits: int | Iterable[str], *, persistent: bool = False) -> None:
        """Raise hardware error bits on one servo (see EmulatedServo.set_hardware_error)."""
        with self._lock:
            self.servo(servo_id).set_hardware_error(bits, persistent=persistent)

    def clear_hardware_error(self, servo_id: int) -> None:
        with self._lock:
            self.servo(servo_id).clear_hardware_error()

    def set_obstacle(self, servo_id: int, degrees: float | None) -> None:
        """A hard stop in one servo's way, where it reads ``degrees`` from its centre tick
        (None: take it away); see EmulatedServo.set_obstacle. The servo is brought up to
        now first, so the stop is placed against where the horn is."""
        with self._lock:
            servo = self.servo(servo_id)
            servo.advance(self._clock())
            servo.set_obstacle(degrees)

    @property
    def servos(self) -> list[EmulatedServo]:
        return list(self._servos)

    @property
    def ids(self) -> list[int]:
        return sorted(s.id for s in self._servos)

    @property
    def lock(self) -> threading.RLock:
        """Hold to change servo state atomically with respect to the serving thread."""
        return self._lock

    def settle(self) -> None:
        """Return once the serving thread has handled every byte the host wrote before the
        call (and sent the replies that are due). A simulated clock calls this before it
        moves (:attr:`servoflow.daemon.base.clock.SimClock.before_advance`): the servos then
        see each instruction at the time it was sent, not whenever this thread got the CPU,
        which makes a run on the emulator repeat exactly."""
        self._run_in_thread(self._serve_pending)

    def _serve_pending(self) -> None:
        # A read of the master that finds nothing first waits for the kernel's pending
        # hand-over of the slave's bytes (n_tty_read flushes the port's buffer work before
        # it reports EAGAIN), so reading until EAGAIN has seen all that was written so far.
        while self._receive():
            pass
        self._flush_due()

    def advance(self) -> None:
        """Run every servo's motion up to now (before inspecting ``servo(id).motion``)."""
        with self._lock:
            now = self._clock()
            for s in self._servos:
                s.advance(now)

    # --- port ---------------------------------------------------------------------
    @property
    def port(self) -> str:
        """Path to open: the link if one was given, else the pty slave device."""
        return self._link.port

    @property
    def plugged(self) -> bool:
        return self._link.is_open

    def start(self) -> EmulatedBus:
        if self._thread is not None:
            return self
        self._link.open()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._stopping = False
        self._thread = threading.Thread(target=self._serve, name=f"emulated-bus-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stopping = True
            self._wake()
            thread.join(timeout=5.0)
        self._link.close()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> EmulatedBus:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def unplug(self) -> None:
        """The adapter vanishes: clients' I/O fails with EIO, the link disappears."""
        self._run_in_thread(self._do_unplug)

    def replug(self) -> None:
        """A fresh pty at the same ``link`` path (clients must reopen, as after a real replug)."""
        self._run_in_thread(self._link.open)

    def _do_unplug(self) -> None:
        self._link.close()
        self._parser.reset()
        self._outbox.clear()

    def _run_in_thread(self, command: Callable[[], None]) -> None:
        if self._thread is None or threading.current_thread() is self._thread:
            command()
            return
        # A held lock the serving thread releases when done: an Event's set() is Python code
        # (a condition and its waiters) the serving thread would run for every settle().
        done = threading.Lock()
        done.acquire()
        self._commands.put((command, done))
        self._wake()
        if not done.acquire(timeout=5.0):
            raise TimeoutError(f"emulated bus {self.name}: serving thread did not respond")

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\x00")
        except (BlockingIOError, OSError):
            pass

    # --- serving thread -----------------------------------------------------------
    def _serve(self) -> None:
        # select() rather than poll(): its timeout has microsecond resolution, which wire
        # timing needs (a 14-byte status lasts 140 us at 1 Mbps). Two descriptors only.
        try:
            while not self._stopping:
                fds = [self._wake_r]
                master = self._link.master_fd
                if master is not None:
                    fds.append(master)
                timeout = None
                if self._outbox:
                    timeout = max(0.0, self._outbox[0][0] - time.monotonic())
                ready, _, _ = select.select(fds, [], [], timeout)
                # The host's bytes before the commands: a settle() that woke this thread as
                # its packet arrived then finds nothing more to read (one read fewer).
                if master is not None and master in ready:
                    self._receive()
                if self._wake_r in ready:
                    self._drain_wake()
                self._flush_due()
        except Exception:  # keep the failure visible: a dead emulator looks like a dead bus
            log.exception("emulated bus %s: serving thread crashed", self.name)
            raise

    def _drain_wake(self) -> None:
        # A short read emptied the pipe: no second read to hear EAGAIN. A command is queued
        # before its wake-up byte is written, so every byte read stands for a command
        # queued already; this thread alone takes them, so a queue not empty has one.
        try:
            while len(os.read(self._wake_r, 512)) == 512:
                pass
        except BlockingIOError:
            pass
        commands = self._commands
        while not commands.empty():
            command, done = commands.get_nowait()
            try:
                command()
            finally:
                done.release()

    def _receive(self) -> bool:
        """Handle what the host wrote (one read's worth); False when there was nothing."""
        fd = self._link.master_fd
        if fd is None:
            return False
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            log.debug("emulated bus %s: read failed: %s", self.name, exc)
            return False
        if not data:
            return False
        arrived = time.monotonic()
        self.traffic.host_bytes += len(data)
        self.traffic.log.append(TrafficRecord(arrived, "host", data))
        for packet in self._parser.feed(data):
            try:
                self._process(packet, arrived)
            except Exception:  # a firmware bug must not take the whole bus down
                log.exception("emulated bus %s: failed to handle %r", self.name, packet)
        return True

    def _process(self, packet: ParseResult, arrived: float) -> None:
        # The client's port speed (an ioctl) only where it decides something: who hears the
        # packet, or how long the replies take on the wire.
        host_baud = self._link.requested_baud() if self.wire_timing or not self.any_baud else None
        with self._lock:
            now = self._clock()
            for s in self._servos:
                s.advance(now)
            listening, index = self._audience(host_baud)
            if isinstance(packet, CorruptPacket):
                self.traffic.corrupt_instructions += 1
                request_len = len(packet.raw)
            elif not isinstance(packet, Instruction):
                return  # a status packet (e.g. echoed by a half-duplex line): servos ignore it
            else:
                self.traffic.instructions += 1
                self.traffic.by_instruction[packet.instruction] += 1
                # Only wire timing needs the request's length (encoding it again costs as
                # much as a servo's share of the packet).
                request_len = self._request_size(packet) if self.wire_timing else 0
            replies = self._firmware.handle(packet, listening, index)
            if replies:  # a write's none (every tick's goals) leave nothing to schedule
                self._schedule(replies, arrived, request_len, host_baud or self.baudrate)

    def _audience(self, host_baud: int | None) -> tuple[list[EmulatedServo], dict[int, list[EmulatedServo]]]:
        """The servos that hear a packet sent at ``host_baud``, and their index by ID. Kept
        until the port speed, the bus's rate or a servo's ID or Baud Rate changes (or a servo
        is added): working them out reads two registers of every servo."""
        key = (host_baud, self.baudrate, self._identity_changes[0])
        if key != self._audience_key:
            if self.any_baud:
                listening = list(self._servos)
            else:
                listening = [s for s in self._servos if (s.baudrate or self.baudrate) == host_baud]
            self._audience_cache = (listening, servo_index(listening))
            self._audience_key = key
        return self._audience_cache

    def _request_size(self, packet: Instruction) -> int:
        return len(self._codec.encode_instruction(packet.id, packet.instruction, packet.params))

    def _schedule(self, replies: list[Reply], arrived: float, request_len: int, baud: int) -> None:
        byte_time = BITS_PER_BYTE / baud
        faults = self.faults
        line = arrived
        if self.wire_timing:
            line = max(arrived + request_len * byte_time, self._line_free_at)
        for reply in replies:
            data = apply_faults(reply.data, reply.servo.id, faults, self._fault_rng, self.traffic.faults,
                                self._firmware.header_len if not reply.follows else 0)
            if self.wire_timing:
                start = line + (0.0 if reply.follows else reply.servo.return_delay_s)
                line = start + len(reply.data) * byte_time
                self._line_free_at = line
                due = line + faults.delay_s
            else:
                due = arrived + faults.delay_s
            if data is not None:
                self._seq += 1
                heapq.heappush(self._outbox, (due, self._seq, data))

    def _flush_due(self) -> None:
        """Send the replies that are due. Those due by now go out in one write (a sync read's
        six status packets: one syscall, not six), each still counted and logged on its own."""
        if not self._outbox:  # after most packets (every goal write)
            return
        now = time.monotonic()
        fd = self._link.master_fd
        due: list[bytes] = []
        while self._outbox and self._outbox[0][0] <= now:
            due.append(heapq.heappop(self._outbox)[2])
        if fd is None or not due:
            return
        try:
            sent = os.write(fd, due[0] if len(due) == 1 else b"".join(due))
        except (BlockingIOError, OSError) as exc:
            log.debug("emulated bus %s: %d repl%s lost: %s", self.name, len(due), "y" if len(due) == 1 else "ies", exc)
            return
        traffic = self.traffic
        traffic.servo_bytes += sent
        for data in due:
            if sent <= 0:
                break
            traffic.replies += 1
            traffic.log.append(TrafficRecord(now, "servo", data[:sent]))
            sent -= len(data)


def bus_summary(bus: EmulatedBus) -> str:
    """One line per bus for banners: name, port, protocol, baud, ids and models."""
    servos = ", ".join(f"{s.id}:{s.model.name}" for s in sorted(bus.servos, key=lambda s: s.id)) or "no servos"
    timing = ", wire timing" if bus.wire_timing else ""
    return f"{bus.name}: {bus.port} ({bus.protocol} @ {bus.baudrate} bps{timing}) servos {servos}"


class EmulatedRobot:
    """Every bus of a robot config, each at its configured port path.

    ``config``: a ``servoflow.config`` RobotConfig (``.buses`` with name/protocol/port/
    baudrate, ``.joints`` and ``.leaders`` with bus/id/model). Servos without a model get the family's
    default model (its registry entry's ``default_model``).
    """

    def __init__(self, config: object, *, wire_timing: bool = False, seed: int = 0,
                 links: Mapping[str, str] | None = None, clock: Callable[[], float] | None = None) -> None:
        self.buses: dict[str, EmulatedBus] = {}
        overrides = dict(links or {})
        for index, bus_cfg in enumerate(getattr(config, "buses")):
            port = overrides.get(bus_cfg.name, bus_cfg.port)
            if "://" in port:
                raise ValueError(f"bus {bus_cfg.name}: port {port!r} is a URL; the emulator needs a file path")
            servos = [
                (j.id, j.model or family(bus_cfg.protocol).default_model)
                for j in (*getattr(config, "joints"), *getattr(config, "leaders", ()))
                if j.bus == bus_cfg.name
            ]
            self.buses[bus_cfg.name] = EmulatedBus(
                bus_cfg.protocol, servos, baudrate=bus_cfg.baudrate, link=port, wire_timing=wire_timing,
                seed=seed + index, clock=clock, name=bus_cfg.name,
            )

    def start(self) -> EmulatedRobot:
        started: list[EmulatedBus] = []
        try:
            for bus in self.buses.values():
                started.append(bus.start())
        except BaseException:
            for bus in started:
                bus.stop()
            raise
        return self

    def stop(self) -> None:
        for bus in self.buses.values():
            bus.stop()

    def settle(self) -> None:
        """Every bus has handled all the host wrote so far (see EmulatedBus.settle)."""
        for bus in self.buses.values():
            bus.settle()

    def __enter__(self) -> EmulatedRobot:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
