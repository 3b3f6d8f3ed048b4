"""A pseudo-terminal standing in for a USB serial adapter (U2D2, URT-1).

The slave side is what clients open (pyserial, the vendor SDKs, our drivers); the master
side is served by the emulator. We keep our own descriptor on the slave open so the master
never sees a hangup when a client closes and reopens the port, and we put it in raw mode so
the line discipline passes every byte untouched even before a client configures it.

``unplug()`` closes both our descriptors: the kernel hangs the terminal up, so a client's
reads and writes fail with EIO exactly like a vanished USB device, and the ``link`` symlink
disappears the way /dev/ttyUSB0 does. ``plug()`` makes a fresh pty and points the same link
at it.

The link is made only where nothing is: a path that exists -- a ``/dev/serial/by-id`` name
of a real adapter, another emulator's link, a file -- is refused and left alone. The one
exception is a dangling link into ``/dev/pts`` (an emulator that was killed left it; its pty
is gone). Only the link this object made is removed, checked by its inode and its target.

The emulator takes no port lock (:mod:`servoflow.drivers.protocols.portlock`): it is the adapter, not
a client, and its clients lock the port among themselves.
"""
from __future__ import annotations

import array
import fcntl
import logging
import os
import termios
import tty
from pathlib import Path

from servoflow.drivers.errors import ServoflowError

log = logging.getLogger(__name__)

# struct termios2 (asm-generic/termbits.h): 4 tcflag_t, c_line, c_cc[19], c_ispeed, c_ospeed
# = 44 bytes; TCGETS2 = _IOR('T', 0x2A, struct termios2). pyserial sets non-standard rates
# (76800, 250000, ...) through BOTHER in termios2, which classic tcgetattr cannot show.
_TCGETS2 = 0x802C542A
_TERMIOS2_INTS = 11
_OSPEED_INDEX = 10


class LinkInUse(ServoflowError, FileExistsError):
    """Something exists at the link path; the emulator does not replace it."""


class PtyLink:
    """One pty pair plus an optional stable symlink to its slave."""

    def __init__(self, link: str | os.PathLike[str] | None = None) -> None:
        self.link: Path | None = Path(link) if link is not None else None
        self.master_fd: int | None = None
        self._slave_fd: int | None = None
        self.slave_path: str | None = None
        self._made: tuple[int, int] | None = None   # (st_dev, st_ino) of the link we made

    @property
    def is_open(self) -> bool:
        return self.master_fd is not None

    @property
    def port(self) -> str:
        """The path clients open: the link if one was asked for, else the slave device."""
        if self.link is not None:
            return str(self.link)
        if self.slave_path is None:
            raise RuntimeError("pty not open")
        return self.slave_path

    def open(self) -> None:
        if self.is_open:
            return
        if self.link is not None:
            _clear_dead_link(self.link)
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master_fd, self._slave_fd = master, slave
        self.slave_path = os.ttyname(slave)
        if self.link is not None:
            try:
                self.link.parent.mkdir(parents=True, exist_ok=True)
                os.symlink(self.slave_path, self.link)   # fails if anything is there by now
                st = os.lstat(self.link)
            except FileExistsError:
                self._close_pty()
                raise LinkInUse(_in_use(self.link)) from None
            except OSError:
                self._close_pty()
                raise
            self._made = (st.st_dev, st.st_ino)
        log.debug("pty %s open%s", self.slave_path, f" as {self.link}" if self.link else "")

    def close(self) -> None:
        """Close the pty (clients see a hangup) and remove our link, if it is still ours."""
        self._close_pty()
        made, self._made = self._made, None
        if self.link is None or made is None:
            return
        try:
            st = os.lstat(self.link)
            if (st.st_dev, st.st_ino) == made and os.readlink(self.link) == self.slave_path:
                self.link.unlink()
        except OSError:
            pass

    def _close_pty(self) -> None:
        for fd in (self.master_fd, self._slave_fd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master_fd = self._slave_fd = None

    def requested_baud(self) -> int | None:
        """The output speed the client configured on the slave, None if unreadable."""
        if self._slave_fd is None:
            return None
        buf = array.array("I", [0] * _TERMIOS2_INTS)
        try:
            fcntl.ioctl(self._slave_fd, _TCGETS2, buf)
        except OSError:
            try:
                speed = termios.tcgetattr(self._slave_fd)[5]
            except termios.error:
                return None
            return _BAUD_CONSTANTS.get(speed)
        return int(buf[_OSPEED_INDEX])


def _clear_dead_link(link: Path) -> None:
    """Refuse an existing ``link`` (LinkInUse), except a dangling one into /dev/pts, which is
    removed: a killed emulator's, whose pty no longer exists."""
    if not link.is_symlink():
        if link.exists():
            raise LinkInUse(_in_use(link))
        return
    try:
        target = os.readlink(link)
    except OSError:
        return
    if not target.startswith("/dev/pts/") or os.path.exists(link):
        raise LinkInUse(_in_use(link))
    log.info("%s: removing a dead emulator link (to %s, which is gone)", link, target)
    try:
        link.unlink()
    except FileNotFoundError:
        pass


def _in_use(link: Path) -> str:
    try:
        what = f"a link to {os.readlink(link)}" if link.is_symlink() else "a file"
    except OSError:
        what = "something"
    return (f"{link} exists ({what}); the emulator makes its link only where nothing is and "
            "leaves this one alone: stop whatever made it, or put the emulator's links elsewhere")


# Fallback for kernels without termios2: classic Bxxx constants to rates.
_BAUD_CONSTANTS: dict[int, int] = {
    getattr(termios, f"B{rate}"): rate
    for rate in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                 1000000, 1152000, 1500000, 2000000, 2500000, 3000000, 3500000, 4000000)
    if hasattr(termios, f"B{rate}")
}
