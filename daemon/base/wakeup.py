"""A wake-up signal between two threads that costs one C call on either side.

``threading.Event`` is built on a ``Condition``: every ``wait`` allocates a lock, queues it
and re-takes the condition's lock in Python, and every ``set`` walks the waiters. A bus
worker woken by the loop 200-1000 times a second pays that on both threads, per robot. A
single lock held while the signal is clear does the same job: ``set`` releases it, ``wait``
acquires it (and so clears the signal again), both inside the interpreter's C code.
"""
from __future__ import annotations

import threading


class Wakeup:
    """Set from any thread, consumed by the one thread that waits.

    ``wait`` returns True when the signal was set (and clears it), False on timeout. Any
    number of ``set`` calls before a ``wait`` wake it once, as a latest-wins hand-over wants.
    """

    def __init__(self) -> None:
        self._signal = threading.Lock()
        self._signal.acquire()          # held = clear
        self._setting = threading.Lock()

    def set(self) -> None:
        # Only setters release, one at a time: a second release of a lock already released
        # (signal already set) would raise.
        with self._setting:
            if self._signal.locked():
                self._signal.release()

    def wait(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` seconds (None: for ever, 0: not at all) for the signal."""
        if timeout is None:
            return self._signal.acquire()
        if timeout <= 0.0:
            return self._signal.acquire(blocking=False)
        return self._signal.acquire(timeout=timeout)

    def is_set(self) -> bool:
        return not self._signal.locked()
