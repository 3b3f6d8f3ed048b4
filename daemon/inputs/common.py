"""What every input transport shares: counters, the accept/reject path, line framing, binds."""
from __future__ import annotations

import functools
import ipaddress
import logging
import socket
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass, field
from typing import Any

from servoflow.config.schema import DEFAULT_MAX_MESSAGE_BYTES, InputConfig, parse_bind
from servoflow.daemon.loop.targets import (
    ErrorCode,
    InputError,
    TargetInbox,
    TargetMessage,
    TargetSchema,
    parse_json_message,
)

from ..base.errors import StartError
from ..base.ratelimit import RateLimitedLog, SourceLimiter

log = logging.getLogger("servoflow.inputs")

# Decodes one datagram / line into a message: parse_json_message, parse_osc_packet, ...
Decoder = Callable[[bytes, TargetSchema, float, str], TargetMessage]
TimeFn = Callable[[], float]


class InputStartError(StartError, RuntimeError):
    """An input could not start (bind refused, path in use...); names the input."""


def time_fn(clock: Any) -> TimeFn:
    """Accept a bare monotonic function or a daemon `Clock` (anything with .monotonic())."""
    monotonic = getattr(clock, "monotonic", None)
    return monotonic if callable(monotonic) else clock


def json_decoder(max_bytes: int) -> Decoder:
    return functools.partial(parse_json_message, max_bytes=max_bytes)


def default_burst(rate: float) -> float:
    """Burst allowance of a source's bucket: a tenth of a second's worth, at least 10 messages."""
    return max(10.0, rate / 10.0)


@dataclass
class InputCounters:
    """Per-input counters. Written only by the thread serving the input; read by anyone."""

    accepted: int = 0
    rejected: int = 0  # includes rate_limited
    rate_limited: int = 0
    clamped: int = 0  # joint targets outside [min, max] in accepted messages
    bytes_in: int = 0
    connections: int = 0  # open now (tcp, unix; serial: 1 while the port is open)
    connections_total: int = 0
    connections_refused: int = 0  # over max_connections
    clients_dropped: int = 0  # reply buffer overflow, slow partial line, socket error
    reconnects: int = 0  # serial: port reopened after it vanished
    rejected_by: dict[str, int] = field(default_factory=dict)  # ErrorCode -> count (bounded set)
    last_error: str = ""

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["rejected_by"] = dict(self.rejected_by)
        return d


class Intake:
    """The one path from decoded bytes to the inbox: rate limit, decode, count, log, put.

    Never raises for bad input: returns the InputError so stream transports can reply.
    """

    def __init__(
        self,
        name: str,
        decoder: Decoder,
        schema: TargetSchema,
        inbox: TargetInbox,
        clock: TimeFn,
        *,
        max_rate_hz: float,
        burst: float | None = None,
        counters: InputCounters | None = None,
        logger: logging.Logger = log,
    ) -> None:
        self.name = name
        self.decoder = decoder
        self.schema = schema
        self.inbox = inbox
        self.clock = clock
        self.counters = counters or InputCounters()
        self.limiter = SourceLimiter(max_rate_hz, burst or default_burst(max_rate_hz))
        self.log = RateLimitedLog(logger, clock)

    def submit(self, data: bytes, source_key: Hashable, source: str) -> tuple[InputError | None, TargetMessage | None]:
        now = self.clock()
        self.counters.bytes_in += len(data)
        if not self.limiter.allow(source_key, now):
            err = InputError("message", f"rate limited (more than {self.limiter.rate:g} messages/s "
                                        f"from {source})", ErrorCode.RATE)
            self.counters.rate_limited += 1
            self.reject(err, source)
            return err, None
        try:
            msg = self.decoder(data, self.schema, now, source)
        except InputError as err:
            self.reject(err, source)
            return err, None
        except Exception as exc:  # a decoder bug: refuse this message, keep the server alive
            err = InputError("message", f"could not be decoded ({type(exc).__name__})",
                             ErrorCode.INTERNAL)
            self.log.log(logging.ERROR, "internal", "%s: decoder failed on a message from %s: "
                         "%r", self.name, source, exc)
            self.reject(err, source)
            return err, None
        self.inbox.put(msg)
        self.counters.accepted += 1
        self.counters.clamped += len(msg.clamped)
        return None, msg

    def submit_line(self, item: bytes | object, source_key: Hashable, source: str,
                    max_bytes: int) -> tuple[InputError | None, TargetMessage | None]:
        """`submit` for an item from LineFramer.feed (a line, or LineFramer.OVERSIZED)."""
        if item is LineFramer.OVERSIZED:
            self.counters.bytes_in += max_bytes
            err = InputError("message", f"line longer than {max_bytes} bytes (discarded up to "
                                        "the next newline)", ErrorCode.SIZE)
            self.reject(err, source)
            return err, None
        assert isinstance(item, bytes)
        return self.submit(item, source_key, source)

    def reject(self, err: InputError, source: str) -> None:
        c = self.counters
        c.rejected += 1
        c.rejected_by[err.code] = c.rejected_by.get(err.code, 0) + 1
        c.last_error = str(err)
        self.log.log(logging.WARNING, err.code, "%s: rejected message from %s: %s",
                     self.name, source, err)

    def forget(self, source_key: Hashable) -> None:
        self.limiter.forget(source_key)


class LineFramer:
    """Splits a byte stream into lines of at most `max_bytes` (newline excluded).

    A longer line is reported once as oversized and then discarded up to its newline, so a
    client that overruns the cap loses that line only. Blank lines are skipped (keep-alives).
    `completed` counts the newlines seen (a line's end, blank or not), so a caller can tell
    whether the incomplete line it holds after a feed began in that feed.
    """

    OVERSIZED = object()  # yielded in place of a line that was too long

    def __init__(self, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._discarding = False
        self.completed = 0

    @property
    def pending(self) -> int:
        """Bytes of an incomplete line held (0 while discarding)."""
        return len(self._buf)

    @property
    def in_line(self) -> bool:
        """True while a line has begun and not ended: bytes held, or an oversized line being
        discarded up to its newline (which holds no bytes but is just as unfinished)."""
        return self._discarding or bool(self._buf)

    def feed(self, data: bytes) -> Iterator[bytes | object]:
        buf = self._buf
        start = 0
        while True:
            end = data.find(b"\n", start)
            if end < 0:
                break
            self.completed += 1
            if self._discarding:
                self._discarding = False
            elif len(buf) + end - start > self.max_bytes:
                buf.clear()
                yield self.OVERSIZED
            else:
                buf += data[start:end]
                line = bytes(buf).strip(b"\r")
                buf.clear()
                if line.strip():
                    yield line
            start = end + 1
        if self._discarding:
            return
        buf += data[start:]
        if len(buf) > self.max_bytes:
            buf.clear()
            self._discarding = True
            yield self.OVERSIZED

    def reset(self) -> None:
        self._buf.clear()
        self._discarding = False


@dataclass(frozen=True)
class NetBind:
    host: str
    port: int
    family: int


def network_bind(spec: InputConfig, logger: logging.Logger = log) -> NetBind:
    """Resolve host:port; a non-loopback address needs allow_remote and is logged as a warning."""
    try:
        parsed = parse_bind(spec.type, spec.bind)
    except ValueError as exc:
        raise InputStartError(f"{spec.name or spec.type}: bind {spec.bind!r}: {exc}") from None
    assert parsed.host is not None and parsed.port is not None
    try:
        infos = socket.getaddrinfo(parsed.host, parsed.port, type=socket.SOCK_DGRAM,
                                   flags=socket.AI_PASSIVE | socket.AI_NUMERICSERV)
    except socket.gaierror as exc:
        raise InputStartError(f"{spec.name or spec.type}: cannot resolve {parsed.host!r}: "
                              f"{exc}") from None
    family, _, _, _, sockaddr = infos[0]
    host = str(sockaddr[0])
    address = ipaddress.ip_address(host.split("%")[0])  # strip an IPv6 zone ("fe80::1%eth0")
    if not address.is_loopback:
        if not spec.allow_remote:
            raise InputStartError(
                f"{spec.name or spec.type}: bind {spec.bind!r} is not a loopback address; set "
                "allow_remote = true to accept targets from the network")
        logger.warning("%s: listening on non-loopback address %s: anyone who can reach it can "
                       "move the robot", spec.name or spec.type, spec.bind)
    return NetBind(host, parsed.port, family)


def input_name(spec: InputConfig) -> str:
    return spec.name or f"{spec.type} {spec.bind}"


class InputTransport:
    """What every transport shares: its name, size cap and the Intake that validates,
    counts and delivers its messages (one accept/reject path for UDP, TCP, Unix and serial)."""

    def _init_intake(self, spec: InputConfig, schema: TargetSchema, inbox: TargetInbox, clock: TimeFn,
                     decoder: Decoder | None, logger: logging.Logger) -> None:
        self.spec = spec
        self.kind = spec.type
        self.name = input_name(spec)
        self.max_bytes = spec.max_message_bytes
        self._logger = logger
        self.intake = Intake(self.name, decoder or json_decoder(self.max_bytes), schema, inbox,
                             clock, max_rate_hz=spec.max_rate_hz, logger=logger)
        self.counters = self.intake.counters
