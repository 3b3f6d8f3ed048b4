"""One owner per serial port: an advisory lock per device, with who holds it.

:class:`~servoflow.drivers.protocols.transport.Transport` takes the lock before it opens a local port
(every bus opens its port there, so no command can forget it) and keeps it until the bus is
closed for good -- across an unplug and the reopens after it, so a second program cannot
slip in while the daemon waits for the adapter to come back.

* Keys: the device's resolved path (``os.path.realpath``), so ``/dev/ttyUSB0`` and its
  ``/dev/serial/by-id/...`` name are one port; and, for a link, the link's own path too, which
  stays locked while the adapter is away and comes back as another device.
* File: ``servoflow-<name>-<hash of the key>.lock`` in the lock directory:
  ``$SERVOFLOW_LOCK_DIR`` when set, else ``/run/lock`` when this user may create files
  there (the system's place for device locks, shared by all users, emptied at boot), else
  the system's temporary directory.
* Lock: ``flock(LOCK_EX | LOCK_NB)`` on the open file. The kernel drops it when the holder's
  last descriptor closes, at any exit, SIGKILL included: a file left behind is never a
  stale lock, the next program simply takes it.
* Holder: once it has the lock, the holder writes one JSON line (pid, command line, role,
  device) into the file, so a refused program can say who has the port.
* Only the holder removes the file, while it still holds the lock; whoever takes a lock
  checks afterwards that the file it locked is still the one at the path (it may have been
  removed in between) and starts again if not.

A daemon's bus worker process opens its own connection to a port its daemon already holds:
:class:`PortClaim` ``owner_pid`` says so, and :func:`claim` then accepts a lock held by that
process instead of refusing it.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import shlex
import sys
import tempfile
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from servoflow.drivers.errors import PortError, PortInUse

log = logging.getLogger(__name__)

LOCK_DIR_ENV = "SERVOFLOW_LOCK_DIR"
SYSTEM_LOCK_DIR = "/run/lock"
#: How often to start over when the locked file was removed by its previous holder in the
#: moment between our open and our flock (each round means another process released it).
ATTEMPTS = 5
#: The holder line is small; a larger file is not ours and is not read whole.
MAX_HOLDER_BYTES = 4096


@dataclass(frozen=True)
class PortClaim:
    """How a transport claims its port.

    ``role``: what the holder is, shown to a refused program (``"daemon"`` makes the
    bring-up commands point at the daemon's own commands). ``owner_pid``: a process that
    holds the lock on this one's behalf (a daemon for its bus worker processes); a lock held
    by it is accepted. ``tty_exclusive``: also set TIOCEXCL on a serial tty, so programs that
    do not look at the lock (vendor tools, terminal programs) cannot open it either; a daemon
    turns it off on its own connection to a port whose bus worker process opens another one
    after it (the worker sets it instead).
    """

    role: str = ""
    owner_pid: int | None = None
    tty_exclusive: bool = True


@dataclass(frozen=True)
class Holder:
    """Who holds a port's lock, as it wrote it into the lock file."""

    pid: int
    command: str
    role: str = ""


def lock_dir(env: Mapping[str, str] | None = None) -> Path:
    """The directory of the lock files (the rule in the module docstring)."""
    environ = os.environ if env is None else env
    chosen = environ.get(LOCK_DIR_ENV)
    if chosen:
        return Path(chosen)
    if os.path.isdir(SYSTEM_LOCK_DIR) and os.access(SYSTEM_LOCK_DIR, os.W_OK | os.X_OK):
        return Path(SYSTEM_LOCK_DIR)
    return Path(tempfile.gettempdir())


def lock_keys(device: str) -> tuple[str, ...]:
    """The keys a port is locked under: the device the path resolves to now, and the path as
    given (absolute) when that is a link. The name's lock stays put when a replugged adapter
    comes back as another device (ttyUSB0 -> ttyUSB1 behind the same by-id link)."""
    name = os.path.abspath(device)
    real = os.path.realpath(device)
    return (real,) if name == real else (real, name)


def lock_path(key: str, directory: Path | None = None) -> Path:
    """The lock file of one key (see :func:`lock_keys`)."""
    digest = hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()[:16]
    name = os.path.basename(key)[:64] or "port"
    return (directory if directory is not None else lock_dir()) / f"servoflow-{name}-{digest}.lock"


def command_line() -> str:
    """This process's command line, as a user would type it."""
    try:
        raw = Path(f"/proc/{os.getpid()}/cmdline").read_bytes()
        argv = [a.decode("utf-8", "replace") for a in raw.split(b"\0") if a]
    except OSError:
        argv = list(sys.argv)
    if len(argv) > 1 and os.path.basename(argv[0]).startswith("python") and not argv[1].startswith("-"):
        argv = argv[1:]      # an entry point's `python /usr/bin/servoflow run`: the script
    if argv:
        argv[0] = os.path.basename(argv[0])
    return shlex.join(argv)


def read_holder(path: Path) -> Holder | None:
    """What the holder wrote into ``path`` (None: no file, or nothing readable in it)."""
    try:
        with open(path, "rb") as f:
            data = json.loads(f.read(MAX_HOLDER_BYTES) or b"null")
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    pid = data.get("pid")
    if not isinstance(pid, int) or pid <= 0 or not _alive(pid):
        return None     # a line left by an earlier holder (the lock is someone else's now)
    return Holder(pid, str(data.get("command", "")), str(data.get("role", "")))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:     # another user's process
        return True
    return True


class PortLock:
    """The lock of one key held by this process; :meth:`release` gives it back."""

    def __init__(self, key: str, path: Path, fd: int | None) -> None:
        self.key = key
        self.path = path
        self._fd = fd               # None: held by the claim's owner process, not by us
        self._pid = os.getpid()

    def __del__(self) -> None:
        # A bus dropped without close(): its port's descriptor goes with the object (pyserial
        # closes on collection), so the lock must as well, or this process would refuse itself.
        fd, self._fd = self._fd, None
        if fd is not None and os.getpid() == self._pid:
            with contextlib.suppress(OSError):
                os.close(fd)

    @property
    def owned(self) -> bool:
        """True if this process holds the flock itself (not its owner process)."""
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file (while still holding it) and close it. Only the process that
        took the lock does anything: a forked copy of this object must not drop the lock
        its parent holds."""
        fd, self._fd = self._fd, None
        if fd is None or os.getpid() != self._pid:
            return
        with contextlib.suppress(OSError):
            if _same_file(fd, self.path):
                os.unlink(self.path)
        os.close(fd)


def claim(key: str, how: PortClaim | None = None, *, port: str | None = None,
          directory: Path | None = None) -> PortLock:
    """Take the lock of ``key`` (see :func:`lock_keys`) for this process; raises
    :class:`PortInUse` naming the holder when another process has it, :class:`PortError`
    when no lock file can be made. ``port`` is the name errors give (default ``key``)."""
    how = how or PortClaim()
    port = port or key
    path = lock_path(key, directory if directory is not None else lock_dir())
    for _ in range(ATTEMPTS):
        fd = _open(port, path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise PortError(port, f"cannot lock {path}: {exc.strerror}") from exc
            holder = read_holder(path)
            if how.owner_pid is not None and holder is not None and holder.pid == how.owner_pid:
                return PortLock(key, path, None)
            if holder is None:
                raise PortInUse(port, None) from None
            raise PortInUse(port, holder.pid, holder.command, holder.role) from None
        if not _same_file(fd, path):     # its previous holder removed it: lock the new one
            os.close(fd)
            continue
        _write_holder(fd, key, how.role)
        log.debug("%s: port lock %s taken", port, path)
        return PortLock(key, path, fd)
    raise PortError(port, f"cannot lock {path}: it keeps being replaced")


def claim_all(keys: Sequence[str], how: PortClaim | None = None, *, port: str,
              held: Collection[str] = ()) -> list[PortLock]:
    """:func:`claim` every key not in ``held``; all or none (what was taken is given back
    when one is refused)."""
    taken: list[PortLock] = []
    try:
        for key in keys:
            if key not in held:
                taken.append(claim(key, how, port=port))
    except BaseException:
        for lock in taken:
            lock.release()
        raise
    return taken


def _open(device: str, path: Path) -> int:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
    except PermissionError:
        try:   # another user's file in a shared directory: flock needs no write access
            return os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError as exc:
            raise PortError(device, f"cannot open the port lock {path}: {exc.strerror}",
                            f"set {LOCK_DIR_ENV} to a directory every user of the port may write") from exc
    except OSError as exc:
        raise PortError(device, f"cannot create the port lock {path}: {exc.strerror}",
                        f"set {LOCK_DIR_ENV} to a directory every user of the port may write") from exc
    # Writable by the next holder whoever that is (the creator's umask would keep others out
    # and leave them showing our stale line as theirs).
    with contextlib.suppress(OSError):
        os.fchmod(fd, 0o666)
    return fd


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path, follow_symlinks=False)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _write_holder(fd: int, device: str, role: str) -> None:
    line = json.dumps({"pid": os.getpid(), "command": command_line(), "role": role, "device": device})
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (line + "\n").encode(), 0)
    except OSError as exc:   # opened read-only (another user's file): the lock still holds
        log.debug("%s: cannot write the holder into the port lock: %s", device, exc)
