"""A single-threaded process that forks the daemon's bus worker processes.

A fork copies the whole address space but only the calling thread: a lock another thread
held at that moment (a module import in progress, a stream's buffer, a library's own) is held
for ever in the child. A running daemon has threads (control socket, inputs, job threads),
so it never forks a worker itself. A *fork server* does, on request: a process that keeps to
one thread and imports what a worker needs, so each worker shares its pages copy-on-write and
starts in milliseconds.

How the server comes to be depends on the daemon at that moment:

* the daemon still has a single thread (``servoflow run`` and ``demo``: the server is the
  first thing the daemon starts, and the command line keeps numpy's BLAS pool away): the
  server is *forked* and shares everything the daemon had imported;
* it has threads already (a daemon embedded in a larger program, the tests): the server is
  *exec'd* fresh (nothing of the daemon's memory, locks included, survives an exec) and
  imports on its own, at the price of its own copy of the interpreter's heap and numpy
  (about 7 MB PSS more than a forked server, bench/loop.py).

Over one SOCK_SEQPACKET socketpair, pickled tuples (the daemon is the only peer):

* daemon -> server: ``("fork", setup)`` with the worker's channel ends attached (up to three)
  (SCM_RIGHTS), ``("kill", pid)``; ``setup["entry"]`` names the function the worker runs
  (``"module:function"``, called with the descriptors and ``setup``) and ``setup["prepare"]``
  what the server runs before the fork (its imports then shared), so this module knows
  nothing of what a worker does;
* server -> daemon: ``("ready",)`` once its imports are done, ``("forked", pid)`` or
  ``("failed", reason)`` per fork, in order, and ``("exit", pid, code)`` when it reaps a
  worker.

A worker is the server's child, not the daemon's: the server reaps it and reports its exit
code, and kills it on request (only while it has not reaped it, so a reused pid is never
hit). The workers' lifetime is still bound to the daemon's by their control channels, whose
other ends only the daemon holds. When the daemon's end of the server socket closes (a stop,
or the daemon died) the server gives its workers a moment to see their own channels close,
kills what is left, and exits. Like the workers it ignores the stop signals a terminal or a
service manager sends to every process of the service.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import gc
import importlib
import logging
import os
import pickle
import select
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

from ..base.errors import StartError

log = logging.getLogger(__name__)

START_TIMEOUT = 20.0      # seconds for the server to start (imports) and answer a fork
STOP_TIMEOUT = 5.0        # seconds the daemon waits for the server to end after its close
EXIT_GRACE = 2.0          # seconds orphaned workers get to end on their own before a kill
MAX_MESSAGE = 1 << 16     # bytes of one message (a worker's set-up is a few hundred)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# A BLAS pool would make the server multi-threaded from its first import; the workers'
# vectors are a few servos long and gain nothing from one either.
SINGLE_THREADED_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_BOOT = ("import sys; from servoflow.daemon.workers.forkserver import serve; "
         "sys.exit(serve(int(sys.argv[1]), int(sys.argv[2]), preload=sys.argv[3:]))")


class ForkServerError(StartError, RuntimeError):
    """The fork server could not start, is gone, or refused to fork a worker."""


def thread_count() -> int:
    """Threads of this process as the kernel counts them (a C library's included)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def without_blas_threads() -> None:
    """Keep numpy's BLAS pool from starting, unless the environment asks for one: to be
    called before numpy's first import (a daemon's vectors are a few servos long)."""
    for name, value in SINGLE_THREADED_ENV.items():
        os.environ.setdefault(name, value)


def close_inherited(keep: Sequence[int]) -> None:
    """Close every descriptor but the standard streams and ``keep``: an inherited port,
    input socket or pseudo-terminal held open here would outlive its owner's close (an
    emulator's unplug, a restart binding the same address)."""
    lo = 3
    for fd in sorted(keep):
        os.closerange(lo, fd)
        lo = fd + 1
    os.closerange(lo, os.sysconf("SC_OPEN_MAX") if hasattr(os, "sysconf") else 65536)


class ChildProcess:
    """A child of this process by pid: poll / wait / kill, reaped exactly once."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.005)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self.wait(STOP_TIMEOUT)


def _send(sock: socket.socket, msg: tuple[Any, ...], fds: Sequence[int] = ()) -> None:
    data = pickle.dumps(msg)
    if len(data) > MAX_MESSAGE:
        raise ForkServerError(f"fork server message of {len(data)} bytes exceeds {MAX_MESSAGE}")
    socket.send_fds(sock, [data], list(fds))


# -- the daemon's side ---------------------------------------------------------------------
class WorkerProcess:
    """A worker forked by the server, by pid: poll / wait / kill (the server reaps it)."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self.server = server
        self.pid = pid

    @property
    def returncode(self) -> int | None:
        return self.server.exit_code(self.pid)

    def poll(self) -> int | None:
        return self.server.exit_code(self.pid)

    def wait(self, timeout: float) -> int | None:
        return self.server.wait(self.pid, timeout)

    def kill(self) -> None:
        if self.poll() is None:
            self.server.kill(self.pid)
            self.wait(STOP_TIMEOUT)


class ForkServer:
    """The daemon's handle on its fork server: started once (:meth:`start`, or by the first
    :meth:`fork_worker`), closed after the last worker stopped. ``preload`` names the modules
    the server imports before it reports ready, so that every worker shares them."""

    def __init__(self, *, log_level: int | None = None, preload: Sequence[str] = ()) -> None:
        self.log_level = logging.getLogger("servoflow").getEffectiveLevel() if log_level is None else log_level
        self.preload = tuple(preload)
        self._proc: ChildProcess | None = None
        self.forked = False       # how the server was made (see the module docstring)
        self._sock: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._start_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._changed = threading.Condition()
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._forks: deque[concurrent.futures.Future[int]] = deque()   # awaiting the server's answer
        self._exits: dict[int, int] = {}
        self._gone = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self, timeout: float = START_TIMEOUT) -> None:
        """Exec the server and wait until it has done its imports (idempotent). Waiting keeps
        that burst of CPU off the daemon's start-up transactions, whose replies have
        deadlines of a few milliseconds."""
        with self._start_lock:
            if self._proc is None:
                self._spawn()
        try:
            self._ready.result(timeout)
        except concurrent.futures.TimeoutError:
            raise ForkServerError(f"the fork server did not start within {timeout:g} s") from None

    def _spawn(self) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.forked = thread_count() == 1
            pid = self._fork(theirs.fileno()) if self.forked else self._exec(theirs.fileno())
        except OSError as exc:
            ours.close()
            raise ForkServerError(f"cannot start the fork server: {exc}") from exc
        finally:
            theirs.close()
        self._proc = ChildProcess(pid)
        self._sock = ours
        self._reader = threading.Thread(target=self._receive, name="servoflow-forkserver-rx", daemon=True)
        self._reader.start()

    def _fork(self, fd: int) -> int:
        # Blocked across the fork, the stop signals stay blocked in the server until it
        # ignores them: a Ctrl-C at that moment cannot kill it.
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            pid = os.fork()
            if pid == 0:      # the server: never returns
                code = 1
                try:
                    code = serve(fd, self.log_level, preload=self.preload, forked=True)
                finally:
                    os._exit(code)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        return pid

    def _exec(self, fd: int) -> int:
        os.set_inheritable(fd, True)
        return os.posix_spawn(
            sys.executable, [sys.executable, "-P", "-c", _BOOT, str(fd), str(self.log_level), *self.preload],
            {**os.environ, **SINGLE_THREADED_ENV},
            file_actions=[(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0)],
            setsigmask=STOP_SIGNALS)     # blocked until the server ignores them (see _fork)

    def fork_worker(self, setup: Mapping[str, Any], fds: Sequence[int],
                    timeout: float = START_TIMEOUT) -> WorkerProcess:
        """Have the server fork a worker running ``setup["entry"]`` with ``fds`` and ``setup``;
        ``fds`` are sent along (the caller closes its copies afterwards)."""
        self.start()
        assert self._sock is not None
        fut: concurrent.futures.Future[int] = concurrent.futures.Future()
        with self._send_lock:
            if self._gone:
                raise ForkServerError("the fork server is gone")
            self._forks.append(fut)
            try:
                _send(self._sock, ("fork", dict(setup)), fds)
            except (OSError, pickle.PicklingError, TypeError, ForkServerError) as exc:
                self._forks.remove(fut)
                raise ForkServerError(f"cannot reach the fork server: {exc}") from exc
        try:
            return WorkerProcess(self, fut.result(timeout))
        except concurrent.futures.TimeoutError:
            raise ForkServerError(f"the fork server did not answer within {timeout:g} s") from None

    def exit_code(self, pid: int) -> int | None:
        """The worker's exit code once the server reaped it; -1 when the server is gone
        without telling (its workers are then beyond the daemon's reach)."""
        code = self._exits.get(pid)
        if code is None and self._gone:
            return -1
        return code

    def wait(self, pid: int, timeout: float) -> int | None:
        with self._changed:
            self._changed.wait_for(lambda: self.exit_code(pid) is not None, timeout)
        return self.exit_code(pid)

    def kill(self, pid: int) -> None:
        with self._send_lock:
            if self._sock is None or self._gone:
                return
            with contextlib.suppress(OSError):
                _send(self._sock, ("kill", pid))

    def close(self, timeout: float = STOP_TIMEOUT) -> None:
        """End the server (its remaining workers with it, see the module docstring)."""
        with self._start_lock:
            sock, proc = self._sock, self._proc
            if sock is None or proc is None:
                return
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)     # the server sees the end; the reader wakes
            if self._reader is not None:
                self._reader.join(timeout)
            if proc.wait(timeout + EXIT_GRACE) is None:
                log.warning("fork server %d still running %.1f s after its close; killing it",
                            proc.pid, timeout + EXIT_GRACE)
                proc.kill()
            sock.close()

    def _receive(self) -> None:
        sock = self._sock
        assert sock is not None
        try:
            while True:
                try:
                    data, _fds, _flags, _addr = socket.recv_fds(sock, MAX_MESSAGE, 1)
                except OSError:
                    break
                if not data:
                    break
                try:
                    self._apply(pickle.loads(data))
                except Exception:   # a malformed answer must not end the channel
                    log.exception("fork server: bad message")
        finally:
            with self._send_lock:
                self._gone = True
                forks, self._forks = list(self._forks), deque()
            for fut in [self._ready, *forks]:
                if not fut.done():
                    fut.set_exception(ForkServerError("the fork server ended"))
            with self._changed:
                self._changed.notify_all()

    def _apply(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            if not self._ready.done():
                self._ready.set_result(None)
        elif kind == "exit":
            _, pid, code = msg
            with self._changed:
                self._exits[int(pid)] = int(code)
                self._changed.notify_all()
        elif kind in ("forked", "failed"):
            with self._send_lock:
                fut = self._forks.popleft() if self._forks else None
            if fut is None or fut.done():
                return
            if kind == "forked":
                fut.set_result(int(msg[1]))
            else:
                fut.set_exception(ForkServerError(str(msg[1])))


# -- the server's side ---------------------------------------------------------------------
def serve(fd: int, log_level: int, *, preload: Sequence[str] = (), forked: bool = False) -> int:
    """The server's life on the socket ``fd``; returns its exit code."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    if forked:
        gc.freeze()      # the daemon's heap: never collected here, its pages stay shared
        close_inherited((fd,))
    else:
        logging.basicConfig(level=log_level, stream=sys.stderr,
                            format="%(levelname)s servoflow fork server: %(message)s")
    # What every worker runs, imported once here and shared by all of them.
    for name in preload:
        importlib.import_module(name)
    return _Server(socket.socket(fileno=fd)).run()


class _Server:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.children: set[int] = set()
        # SIGCHLD wakes the select through this pipe (the handler itself does nothing).
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)
        signal.set_wakeup_fd(self.wake_w, warn_on_full_buffer=False)
        signal.signal(signal.SIGCHLD, lambda _sig, _frame: None)

    def run(self) -> int:
        gc.collect()
        gc.freeze()      # the imports are never garbage: no collection touches their pages
        self.send(("ready",))
        while True:
            ready, _, _ = select.select((self.sock, self.wake_r), (), ())
            if self.wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self.wake_r, 512)
                self.reap()
            if self.sock in ready:
                try:
                    data, fds, _flags, _addr = socket.recv_fds(self.sock, MAX_MESSAGE, 3)
                except OSError:
                    data, fds = b"", []
                if not data:
                    break
                self.handle(pickle.loads(data), fds)
        self.end_children()
        return 0

    def send(self, msg: tuple[Any, ...]) -> None:
        with contextlib.suppress(OSError):   # the daemon is gone: the next recv ends the loop
            _send(self.sock, msg)

    def handle(self, msg: tuple[Any, ...], fds: list[int]) -> None:
        kind = msg[0] if isinstance(msg, tuple) and msg else None
        try:
            if kind == "fork":
                self.fork(msg[1], fds)
            elif kind == "kill" and int(msg[1]) in self.children:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(int(msg[1]), signal.SIGKILL)
        except Exception as exc:   # the server outlives a bad request; a fork gets its answer
            log.exception("bad request")
            if kind == "fork":
                self.send(("failed", f"fork server: {type(exc).__name__}: {exc}"))
        finally:
            for fd in fds:
                os.close(fd)

    def fork(self, setup: Mapping[str, Any], fds: list[int]) -> None:
        if not 1 <= len(fds) <= 3:
            self.send(("failed", f"a worker needs 1 to 3 channel descriptors, got {len(fds)}"))
            return
        try:
            entry = _entry_point(str(setup.get("entry", "")))
        except (ImportError, AttributeError, ValueError) as exc:
            self.send(("failed", f"no worker entry point {setup.get('entry')!r}: {exc}"))
            return
        if setup.get("prepare"):
            # The worker's own imports (a bus driver and its SDK) done here once, not in
            # every worker; a failure is left to the worker, which reports it like any other.
            with contextlib.suppress(Exception):
                _entry_point(str(setup["prepare"]))(setup)
        gc.freeze()
        threads = thread_count()
        if threads != 1:
            self.send(("failed", f"the fork server runs {threads} threads; a fork would copy "
                       "their locks' state into the worker"))
            return
        pid = os.fork()
        if pid == 0:      # the worker: never returns
            code = 1
            try:
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                code = entry(tuple(fds), setup)
            finally:
                os._exit(code)
        self.children.add(pid)
        self.send(("forked", pid))

    def reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                self.children.clear()
                return
            if pid == 0:
                return
            self.children.discard(pid)
            self.send(("exit", pid, os.waitstatus_to_exitcode(status)))

    def end_children(self) -> None:
        """The daemon closed the server: workers whose channels closed end on their own;
        the rest (stuck in a driver call, stopped) are killed after EXIT_GRACE."""
        deadline = time.monotonic() + EXIT_GRACE
        while self.children and time.monotonic() < deadline:
            select.select((self.wake_r,), (), (), 0.05)
            with contextlib.suppress(BlockingIOError):
                os.read(self.wake_r, 512)
            self.reap()
        for pid in self.children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for pid in self.children:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        self.children.clear()


def _entry_point(spec: str) -> Any:
    """``"package.module:function"`` -> the function (imported in the server, before a fork)."""
    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError("expected 'module:function'")
    return getattr(importlib.import_module(module), name)
