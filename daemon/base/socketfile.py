"""Unix socket files a server created, and removing only those.

A server that stops must not delete the socket a successor bound at the same path after
this one's file was removed (by an admin, a cleanup job, or the successor replacing what it
took for a stale file): the file is remembered by device and inode at bind time and
removed at stop only if the path still names that file.
"""
from __future__ import annotations

import os

FileIdentity = tuple[int, int]  # (st_dev, st_ino)


def identity(path: str | os.PathLike[str]) -> FileIdentity:
    st = os.lstat(path)
    return st.st_dev, st.st_ino


def remove_if_ours(path: str | os.PathLike[str], ours: FileIdentity | None) -> bool:
    """Unlink ``path`` if it is still the file ``ours`` identifies. True if removed."""
    if ours is None:
        return False
    try:
        if identity(path) != ours:
            return False
        os.unlink(path)
    except FileNotFoundError:
        return False
    return True
