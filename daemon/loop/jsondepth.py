"""Refusing deeply nested JSON before a decoder sees it.

Python's ``json`` decoder recurses once per nesting level, so a line of a few thousand ``[``
runs it into the interpreter's recursion limit; what it raises then depends on the Python
version (``RecursionError``, or another error once the C stack allows more levels). Every
document servoflow reads (target messages, control requests) is a few levels deep, so the
nesting is bounded here, at ``MAX_DEPTH``, before decoding.

The check must be cheap (inputs may run it on the control loop thread for every message):
counting ``[`` and ``{`` bounds the depth from above and settles nearly every document;
only one with more brackets than the limit has its string literals removed (escapes, then
quoted runs) and its running bracket depth summed, all at C speed.
"""
from __future__ import annotations

import re

import numpy as np

from ..base.errors import MessageError

MAX_DEPTH = 32  # levels of arrays/objects; real messages use 4 at most

# With escaped quotes gone a string is a quote, anything but a quote, then a quote or the end of
# the text (an unterminated string: the decoder stops there, so nothing after it counts).
_STRING = re.compile(rb'"[^"]*(?:"|\Z)')
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
_STEP = bytes.maketrans(b"[{]}", b"\x01\x01\xff\xff")  # +1 / -1 as int8


class TooDeep(MessageError):
    """A JSON document nested deeper than the limit."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"nested too deeply (more than {limit} levels of arrays and objects)")
        self.limit = limit


def check_depth(data: bytes, limit: int = MAX_DEPTH) -> None:
    """Raise TooDeep if the UTF-8 (or ASCII) JSON text ``data`` nests deeper than ``limit``.

    Brackets inside string literals do not count. Malformed text may be refused here where
    a decoder would have named another error; it is refused either way.
    """
    if data.count(b"[") + data.count(b"{") <= limit:
        return
    if b'"' in data:
        if b"\\" in data:
            # Escaped backslashes go first (one left-to-right pass pairs a run of them as a
            # decoder does), then escaped quotes; other escapes hide no quote or bracket.
            # Outside a string a backslash is a syntax error at that point, which a decoder
            # reaches before anything removed after it could matter.
            data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
        data = _STRING.sub(b"", data)
    brackets = data.translate(None, _NOT_BRACKET)
    if brackets.count(b"[") + brackets.count(b"{") <= limit:
        return
    steps = np.frombuffer(brackets.translate(_STEP), dtype=np.int8)
    if int(np.cumsum(steps, dtype=np.int64).max()) > limit:
        raise TooDeep(limit)
