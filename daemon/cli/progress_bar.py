"""A one-line progress bar on a terminal stream (the scans of ``scan``, ``init`` and ``setup``)."""
from __future__ import annotations

from typing import TextIO


class ProgressBar:
    """A one-line progress bar on ``stream``; silent unless ``enabled`` (a TTY by default)."""

    def __init__(self, stream: TextIO, enabled: bool | None = None, width: int = 30) -> None:
        self.stream = stream
        self.enabled = stream.isatty() if enabled is None else enabled
        self.width = width
        self.label = ""
        self.found = 0
        self._shown = False
        self._last = (0, 0)

    def update(self, done: int, total: int) -> None:
        self._last = (done, total)
        if not self.enabled or total <= 0:
            return
        filled = self.width * done // total
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {100 * done // total:3d}% {self.label}  found {self.found} ")
        self.stream.flush()
        self._shown = True

    def refresh(self) -> None:
        self.update(*self._last)

    def finish(self) -> None:
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
