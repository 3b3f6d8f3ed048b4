"""Datagram inputs: one JSON object (udp) or one OSC packet (osc) per datagram. No replies."""
from __future__ import annotations

import logging
import selectors
import socket
from typing import Any

from servoflow.config.schema import InputConfig
from servoflow.daemon.loop.targets import (
    ErrorCode,
    InputError,
    TargetInbox,
    TargetSchema,
)

from .common import (
    Decoder,
    InputStartError,
    InputTransport,
    TimeFn,
    log,
    network_bind,
)

# Datagrams read per readiness event before yielding to the other sockets: a flood on one
# input cannot starve the rest, and the kernel's receive buffer absorbs (then drops) excess.
_BATCH = 16


class DatagramInput(InputTransport):
    """A non-blocking UDP socket served by the InputManager's selector thread."""

    def __init__(
        self,
        spec: InputConfig,
        schema: TargetSchema,
        inbox: TargetInbox,
        clock: TimeFn,
        *,
        decoder: Decoder | None = None,
        logger: logging.Logger = log,
    ) -> None:
        self._init_intake(spec, schema, inbox, clock, decoder, logger)
        self.batch = _BATCH         # datagrams per readiness event (InputManager.serve_from_loop: 1)
        self._sock: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self.address: Any = None  # (host, port) actually bound; port 0 resolves here

    def open(self, selector: selectors.BaseSelector) -> None:
        bind = network_bind(self.spec, self._logger)
        sock = socket.socket(bind.family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((bind.host, bind.port))
        except OSError as exc:
            sock.close()
            raise InputStartError(f"{self.name}: cannot bind {self.spec.bind}: {exc}") from None
        self._sock = sock
        self.address = sock.getsockname()[:2]
        self._selector = selector
        selector.register(sock, selectors.EVENT_READ, self._on_readable)
        self._logger.info("%s: listening on %s", self.name, self.describe_address())

    def describe_address(self) -> str:
        host, port = self.address
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def _on_readable(self, mask: int) -> None:
        sock = self._sock
        assert sock is not None
        intake = self.intake
        for _ in range(self.batch):
            try:
                data, addr = sock.recvfrom(self.max_bytes + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP errors surfacing on the socket: not fatal
                intake.log.log(logging.WARNING, "recv", "%s: receive error: %s", self.name, exc)
                return
            key = addr[:2]
            source = f"{key[0]}:{key[1]}"
            if len(data) > self.max_bytes:
                self.counters.bytes_in += len(data)
                intake.reject(InputError("message", f"datagram larger than {self.max_bytes} "
                                                    "bytes", ErrorCode.SIZE), source)
                continue
            intake.submit(data, key, source)

    def sweep(self, now: float) -> None:
        """Periodic housekeeping (nothing to do for datagrams)."""

    def close(self) -> None:
        if self._sock is not None:
            if self._selector is not None:
                self._selector.unregister(self._sock)
            self._sock.close()
            self._sock = None
