"""The control socket: a Unix stream socket speaking JSON lines, one reply per request.

Requests are objects with a ``cmd`` key; replies are objects with ``ok`` (and ``error``
naming the problem when false)::

    {"cmd": "status"}                      -> {"ok": true, "status": {...}}
    {"cmd": "commands"}                    -> {"ok": true, "commands": ["commands", "get", ...]}
    {"cmd": "tune", "name": "elbow", "f": 3.0, "zeta": 0.4}
                                           -> {"ok": true, "old": {...}, "new": {...}, ...}

Handlers are registered by name (:meth:`ControlServer.register`), so later commands (live
tuning, recording, reboot) are added without touching the transport. The server runs in
its own thread with a selector; it never touches control-loop state directly: handlers
that change anything submit their change to the loop, which applies it between ticks.

The socket file is created with mode 0660 (owner and group only), replacing a stale file
left by a crashed daemon but refusing to steal the socket of a daemon that still answers;
at stop it is removed only if it is still the file this server created.

Clients are local but not trusted to behave: whatever one sends, it gets one reply per
line and costs only its own connection.
* a request is at most ``MAX_REQUEST_BYTES``, nested at most ``jsondepth.MAX_DEPTH``
  levels (checked before decoding); any failure while serving it becomes an error reply;
* at most ``_RECV_BYTES`` are read from a client per turn, and nothing more until the
  requests read are served, ``_REQUESTS_PER_TURN`` per turn, round robin;
* a client whose unread replies would exceed ``max_unread_bytes`` (one reply of any size
  may wait alone) is dropped;
* a client that has sent nothing and has nothing waiting for ``idle_timeout`` seconds is
  dropped, so silent connections cannot hold the ``MAX_CLIENTS`` slots (our own commands
  connect once per request).
"""
from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import selectors
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ..base import socketfile
from ..base.errors import RequestError, StartError
from ..inputs.common import LineFramer
from ..base.ratelimit import RateLimitedLog
from ..loop.jsondepth import check_depth

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 64 * 1024
MAX_CLIENTS = 16
# Replies a client has not read yet, beyond the kernel's socket buffer. A trace reply can
# be a few MB on its own; one reply may wait alone whatever its size.
MAX_UNREAD_REPLY_BYTES = 256 * 1024
IDLE_TIMEOUT = 30.0
SOCKET_MODE = 0o660
_RECV_BYTES = 4096
_REQUESTS_PER_TURN = 8

Handler = Callable[[Mapping[str, Any]], Mapping[str, Any]]


class ControlError(RequestError):
    """A request that cannot be served; the message goes back to the client verbatim."""


class SocketInUse(StartError, OSError):
    """Another daemon answers on the control socket path."""


class _Client:
    __slots__ = ("sock", "framer", "pending", "out", "last_seen")

    def __init__(self, sock: socket.socket, now: float) -> None:
        self.sock = sock
        self.last_seen = now  # last time it sent a byte or took one of its replies
        self.framer = LineFramer(MAX_REQUEST_BYTES)
        self.pending: deque[bytes | object] = deque()  # request lines read, not served yet
        self.out = bytearray()


def _prepare_path(path: Path) -> None:
    """Make room for the socket: create the directory, remove a stale socket file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise FileExistsError(errno.EEXIST, f"{path} exists and is not a socket; not replacing it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(str(path))
    except OSError:
        path.unlink()            # nobody listening: a crashed daemon's leftover
        return
    finally:
        probe.close()
    raise SocketInUse(errno.EADDRINUSE, f"another servoflow daemon is listening on {path}")


class ControlServer:
    """Serves JSON-line requests on a Unix socket in a background thread."""

    def __init__(self, path: str | os.PathLike[str], *,
                 max_unread_bytes: int = MAX_UNREAD_REPLY_BYTES,
                 idle_timeout: float = IDLE_TIMEOUT,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.max_unread_bytes = max_unread_bytes
        self.idle_timeout = idle_timeout
        self._clock = clock
        self._handlers: dict[str, Handler] = {}
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = -1, -1
        self._identity: socketfile.FileIdentity | None = None
        self._busy: set[_Client] = set()  # clients with requests read but not yet served
        self._log = RateLimitedLog(log, time.monotonic)
        self.requests = 0
        self.errors = 0
        self.clients_dropped = 0  # unread replies over the cap, idle, or a failure serving them
        self.register("commands", lambda req: {"commands": sorted(self._handlers)})

    # -- handlers -------------------------------------------------------------------
    def register(self, cmd: str, handler: Handler) -> None:
        self._handlers[cmd] = handler

    def handle(self, request: object) -> dict[str, Any]:
        """Serve one decoded request (also used directly by tests)."""
        self.requests += 1
        if not isinstance(request, dict):
            self.errors += 1
            return {"ok": False, "error": "request must be a JSON object with a \"cmd\" key"}
        cmd = request.get("cmd")
        handler = self._handlers.get(cmd) if isinstance(cmd, str) else None
        if handler is None:
            self.errors += 1
            known = ", ".join(sorted(self._handlers))
            return {"ok": False, "error": f"cmd: unknown command {cmd!r} (known: {known})"}
        try:
            reply = dict(handler(request))
        except ControlError as exc:
            self.errors += 1
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # a handler bug must not take the socket down
            self.errors += 1
            log.exception("control command %r failed", cmd)
            return {"ok": False, "error": f"{cmd}: internal error: {exc}"}
        reply.setdefault("ok", True)
        return reply

    def handle_line(self, line: bytes) -> bytes:
        """One reply line for one request line, whatever the line holds."""
        try:
            request = _decode(line)
        except ValueError as exc:  # invalid UTF-8 or JSON, too deep
            return self._refuse(f"request is not valid JSON: {exc}")
        except Exception as exc:  # the decoder failing some other way is still one reply
            log.exception("decoding a control request failed")
            return self._refuse(f"request could not be decoded ({type(exc).__name__})")
        reply = self.handle(request)
        try:
            return json.dumps(reply, allow_nan=False, default=_json_default).encode() + b"\n"
        except Exception as exc:  # e.g. NaN in a status value: say so instead of dying
            self.errors += 1
            cmd = request.get("cmd") if isinstance(request, dict) else None
            log.exception("control command %r: reply is not JSON", cmd)
            return _error_line(f"{cmd}: internal error: the reply cannot be sent as JSON "
                               f"({type(exc).__name__}: {exc})")

    def _refuse(self, error: str) -> bytes:
        self.requests += 1
        self.errors += 1
        return _error_line(error)

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        try:
            _prepare_path(self.path)
        except PermissionError as exc:
            raise PermissionError(
                exc.errno, f"cannot create the control socket {self.path}: {exc.strerror} (run "
                "under systemd, which creates /run/servoflow, or set daemon.control_socket / "
                "--socket to a writable path)") from None
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(self.path))
            self._identity = socketfile.identity(self.path)
            os.chmod(self.path, SOCKET_MODE)
            listener.listen(MAX_CLIENTS)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            socketfile.remove_if_ours(self.path, self._identity)
            self._identity = None
            if isinstance(exc, PermissionError):
                raise PermissionError(exc.errno, f"cannot create the control socket {self.path}: "
                                      f"{exc.strerror}") from None
            raise
        self._listener = listener
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="servoflow-control", daemon=True)
        self._thread.start()
        log.info("control socket listening on %s", self.path)

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        self._thread = None
        assert self._sel is not None
        for key in list(self._sel.get_map().values()):
            if isinstance(key.fileobj, socket.socket):
                key.fileobj.close()
        self._sel.close()
        self._busy.clear()
        os.close(self._wake_r)
        os.close(self._wake_w)
        # A successor may have bound this path after our file was removed: leave its file.
        socketfile.remove_if_ours(self.path, self._identity)
        self._identity = None

    def __enter__(self) -> ControlServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the serving thread -----------------------------------------------------------
    def _serve(self) -> None:
        assert self._sel is not None and self._listener is not None
        sel = self._sel
        while not self._stop.is_set():
            served: set[_Client] = set()
            for key, events in sel.select(timeout=0.0 if self._busy else 1.0):
                if key.data == "wake":
                    with contextlib.suppress(OSError):
                        os.read(self._wake_r, 64)
                elif key.data is None:
                    self._accept()
                else:
                    self._turn(key.data, events)
                    served.add(key.data)
            for client in list(self._busy - served):  # requests waiting, no socket event
                self._turn(client, 0)
            self._drop_idle()

    def _drop_idle(self) -> None:
        assert self._sel is not None
        now = self._clock()
        for key in list(self._sel.get_map().values()):
            client = key.data
            if (isinstance(client, _Client) and not client.pending and not client.out
                    and now - client.last_seen > self.idle_timeout):
                self._drop(client, f"idle for more than {self.idle_timeout:g} s")

    def _accept(self) -> None:
        assert self._sel is not None and self._listener is not None
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        if len(self._sel.get_map()) - 2 >= MAX_CLIENTS:
            with contextlib.suppress(OSError):
                sock.sendall(b'{"ok": false, "error": "too many control clients"}\n')
            sock.close()
            return
        sock.setblocking(False)
        self._sel.register(sock, selectors.EVENT_READ, _Client(sock, self._clock()))

    def _drop(self, client: _Client, reason: str | None = None) -> None:
        assert self._sel is not None
        self._busy.discard(client)
        if reason is not None:  # counted before the close a client (or test) may be waiting on
            self.clients_dropped += 1
            self._log.log(logging.WARNING, "dropped", "control socket: dropped a client: %s",
                          reason)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(client.sock)
        client.sock.close()

    def _turn(self, client: _Client, events: int) -> None:
        """One client's turn; nothing it sends can end the serving thread."""
        try:
            self._service(client, events)
        except Exception:
            self.errors += 1
            log.exception("control socket: serving a client failed")
            self._drop(client, "serving it failed (logged)")

    def _service(self, client: _Client, events: int) -> None:
        if events & selectors.EVENT_WRITE and not self._flush(client):
            return
        if events & selectors.EVENT_READ and not client.pending:
            try:
                data = client.sock.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                data = None
            except OSError:
                self._drop(client)
                return
            if data == b"":
                self._drop(client)
                return
            if data:
                client.last_seen = self._clock()
                client.pending.extend(client.framer.feed(data))
        for _ in range(min(len(client.pending), _REQUESTS_PER_TURN)):
            line = client.pending.popleft()
            if line is LineFramer.OVERSIZED:
                reply = self._refuse(f"request longer than {MAX_REQUEST_BYTES} bytes")
            else:
                assert isinstance(line, bytes)
                reply = self.handle_line(line)
            if client.out and len(client.out) + len(reply) > self.max_unread_bytes:
                self._drop(client, f"not reading its replies (more than {self.max_unread_bytes} "
                                   "bytes waiting)")
                return
            client.out += reply
        if client.pending:
            self._busy.add(client)
        else:
            self._busy.discard(client)
        self._flush(client)

    def _flush(self, client: _Client) -> bool:
        """Send what the socket takes now; watch for writability if more waits. False if dropped."""
        assert self._sel is not None
        if client.out:
            try:
                sent = client.sock.send(client.out)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(client)
                return False
            del client.out[:sent]
            if sent:
                client.last_seen = self._clock()
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.out else 0)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.modify(client.sock, want, client)
        return True


def _decode(line: bytes) -> object:
    text = line.decode("utf-8")  # JSON on the wire is UTF-8; the depth check relies on it
    check_depth(line)
    return json.loads(text)


def _error_line(error: str) -> bytes:
    return json.dumps({"ok": False, "error": error}).encode() + b"\n"


def _json_default(value: object) -> object:
    """numpy scalars/arrays and tuples-of-things in status snapshots become plain JSON."""
    tolist = getattr(value, "tolist", None)
    if tolist is not None:
        return tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def request(path: str | os.PathLike[str], req: Mapping[str, Any], *, timeout: float = 2.0) -> dict[str, Any]:
    """Client side: send one request, return the decoded reply.

    Raises :class:`DaemonNotRunning` when nothing listens at ``path``.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        try:
            sock.connect(os.fspath(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise DaemonNotRunning(
                f"no servoflow daemon is listening on {os.fspath(path)} ({exc.strerror})"
            ) from None
        except PermissionError as exc:
            raise DaemonNotRunning(
                f"not allowed to open {os.fspath(path)} ({exc.strerror}); the control socket is "
                "mode 0660: run as the daemon's user or a member of its group"
            ) from None
        sock.sendall(json.dumps(dict(req)).encode() + b"\n")
        buf = bytearray()
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError(f"{os.fspath(path)}: daemon closed the connection without a reply")
            buf += chunk
        return json.loads(buf[: buf.index(b"\n")])
    finally:
        sock.close()


class DaemonNotRunning(RequestError, ConnectionError):
    """Nothing answers on the control socket."""
