"""A small line plotter for the terminal: Braille dots (2 x 4 per character), axes with tick
labels, a legend, ANSI colours on request, and a plain-ASCII fallback for terminals that cannot
show Braille. No dependency beyond the standard library.

    text = plot([Series("y", t, y, color="cyan")], width=72, height=16, color=True)

Rendering is a pure function of its arguments (no terminal queries inside), so it is
deterministic and testable; :func:`wants_color` and :func:`can_encode` decide the options for
a real stream.
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final, Literal, TextIO, TypeAlias

Style: TypeAlias = Literal["line", "steps", "dotted", "points"]

# ANSI SGR foreground codes; "dim" for reference lines that should recede.
COLORS: Final[dict[str, str]] = {
    "default": "39",
    "red": "31",
    "green": "32",
    "yellow": "33",
    "blue": "34",
    "magenta": "35",
    "cyan": "36",
    "white": "37",
    "grey": "90",
    "bright-yellow": "93",
    "bright-cyan": "96",
    "dim": "2",
}

_BRAILLE_BASE: Final = 0x2800
# Dot (column, row) inside a Braille cell -> bit of the code point offset.
_BRAILLE_BITS: Final = ((0x01, 0x02, 0x04, 0x40), (0x08, 0x10, 0x20, 0x80))
_BOX: Final = {"v": "│", "h": "─", "corner": "└", "ytick": "┤", "xtick": "┬"}
_ASCII_BOX: Final = {"v": "|", "h": "-", "corner": "+", "ytick": "+", "xtick": "+"}


@dataclass(frozen=True)
class Series:
    """One curve. ``steps`` holds each value until the next x (a sampled signal as a servo
    sees it); ``dotted`` draws every other dot (reference lines); ``points`` only the samples.
    ``marker`` is the character used in ASCII mode."""

    label: str
    x: Sequence[float]
    y: Sequence[float]
    color: str = "default"
    style: Style = "line"
    marker: str = "*"
    legend: bool = True
    _pts: tuple[tuple[float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.x) != len(self.y):
            raise ValueError(f"series {self.label!r}: x has {len(self.x)} values, y {len(self.y)}")
        if self.color not in COLORS:
            raise ValueError(f"series {self.label!r}: unknown colour {self.color!r}")
        pts = tuple((float(a), float(b)) for a, b in zip(self.x, self.y))
        object.__setattr__(self, "_pts", tuple(p for p in pts if math.isfinite(p[0]) and math.isfinite(p[1])))


def wants_color(stream: TextIO) -> bool:
    """ANSI colours for a terminal, never for a pipe or file; honours NO_COLOR and TERM=dumb."""
    if os.environ.get("NO_COLOR") or os.environ.get("TERM") == "dumb":
        return False
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


def can_encode(stream: TextIO, text: str = "⣿│└") -> bool:
    """Whether the stream's encoding can carry Braille and box-drawing characters."""
    encoding = getattr(stream, "encoding", None) or "ascii"
    try:
        text.encode(encoding)
    except (UnicodeEncodeError, LookupError):
        return False
    return True


def nice_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """About ``target`` round tick values (1, 2, 2.5 or 5 times a power of ten) in [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(target, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw * 0.999)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    k = 0
    while first + k * step <= hi + step * 1e-9:
        ticks.append(round(first + k * step, 12) + 0.0)
        k += 1
    return ticks


def format_tick(value: float, ticks: Sequence[float]) -> str:
    """Tick label with just enough decimals to tell neighbouring ticks apart."""
    step = min((abs(b - a) for a, b in zip(ticks, ticks[1:])), default=1.0) or 1.0
    decimals = next((d for d in range(7) if abs(step * 10**d - round(step * 10**d)) < 1e-6 * 10**d), 6)
    text = f"{value:.{decimals}f}"
    return "0" if float(text) == 0.0 else text


class _Canvas:
    """Dot grid: ``cw x ch`` dots per character cell; per cell a bit set and a colour."""

    def __init__(self, cols: int, rows: int, unicode: bool) -> None:
        self.cols, self.rows = cols, rows
        self.cw, self.ch = (2, 4) if unicode else (1, 1)
        self.unicode = unicode
        self.bits = [[0] * cols for _ in range(rows)]
        self.glyph: list[list[str | None]] = [[None] * cols for _ in range(rows)]
        self.color: list[list[str | None]] = [[None] * cols for _ in range(rows)]

    @property
    def width(self) -> int:
        return self.cols * self.cw

    @property
    def height(self) -> int:
        return self.rows * self.ch

    def dot(self, px: int, py: int, color: str, marker: str) -> None:
        if not (0 <= px < self.width and 0 <= py < self.height):
            return
        col, row = px // self.cw, py // self.ch
        if self.unicode:
            self.bits[row][col] |= _BRAILLE_BITS[px % 2][py % 4]
        else:
            self.glyph[row][col] = marker
        self.color[row][col] = color

    def cell(self, row: int, col: int) -> tuple[str, str | None]:
        if self.unicode:
            bits = self.bits[row][col]
            return (chr(_BRAILLE_BASE + bits) if bits else " "), self.color[row][col]
        return self.glyph[row][col] or " ", self.color[row][col]


def _segment(x0: int, y0: int, x1: int, y1: int) -> Iterable[tuple[int, int]]:
    """Dots of a straight segment (Bresenham), endpoints included."""
    dx, dy = abs(x1 - x0), -abs(y1 - y0)
    sx, sy = (1 if x0 < x1 else -1), (1 if y0 < y1 else -1)
    err = dx + dy
    while True:
        yield x0, y0
        if x0 == x1 and y0 == y1:
            return
        e2 = 2 * err
        if e2 >= dy:
            err += dy
            x0 += sx
        if e2 <= dx:
            err += dx
            y0 += sy


def _paint(canvas: _Canvas, s: Series, xlim: tuple[float, float], ylim: tuple[float, float]) -> None:
    sx = (canvas.width - 1) / (xlim[1] - xlim[0])
    sy = (canvas.height - 1) / (ylim[1] - ylim[0])

    def px(x: float) -> int:
        # clamp far-off points so the integer maths stays small; dot() clips the rest
        return int(round(min(max((x - xlim[0]) * sx, -1e6), 1e6)))

    def py(y: float) -> int:
        return int(round(min(max((ylim[1] - y) * sy, -1e6), 1e6)))

    pts = [(px(x), py(y)) for x, y in s._pts]
    if s.style == "points" or len(pts) == 1:
        for p in pts:
            canvas.dot(*p, s.color, s.marker)
        return
    path: list[tuple[int, int]] = []
    for (a, b), (c, d) in zip(pts, pts[1:]):
        if s.style == "steps":
            path.extend(_segment(a, b, c, b))
            path.extend(_segment(c, b, c, d))
        else:
            path.extend(_segment(a, b, c, d))
    seen: set[tuple[int, int]] = set()
    for k, p in enumerate(dict.fromkeys(path)):
        if s.style == "dotted" and k % 3:
            continue
        if p not in seen:
            seen.add(p)
            canvas.dot(*p, s.color, s.marker)


def _paint_text(text: str, color: str | None, use_color: bool) -> str:
    if not use_color or color is None or not text.strip():
        return text
    return f"\x1b[{COLORS[color]}m{text}\x1b[0m"


def _bounds(series: Sequence[Series], axis: int) -> tuple[float, float]:
    values = [p[axis] for s in series for p in s._pts]
    if not values:
        return 0.0, 1.0
    lo, hi = min(values), max(values)
    if hi == lo:
        lo, hi = lo - 0.5, hi + 0.5
    return lo, hi


def plot(
    series: Sequence[Series],
    *,
    width: int = 72,
    height: int = 16,
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    color: bool = False,
    unicode: bool = True,
) -> str:
    """Render the series into a multi-line string (no trailing newline).

    ``width`` is the whole plot including tick labels; ``height`` the rows of the plotting
    area. Limits default to the data range (y padded by 5 %). Later series draw over earlier
    ones, so list the most important last.
    """
    if width < 20 or height < 3:
        raise ValueError(f"plot needs width >= 20 and height >= 3, got {width} x {height}")
    box = _BOX if unicode else _ASCII_BOX
    xlim, ylim = _limits(series, xlim, ylim)
    yticks = [v for v in nice_ticks(*ylim, target=max(2, height // 4)) if ylim[0] <= v <= ylim[1]]
    ylabels = [format_tick(v, yticks) for v in yticks]
    margin = max((len(s) for s in ylabels), default=1) + 1
    cols = width - margin - 1
    canvas = _Canvas(cols, height, unicode)
    for s in series:
        _paint(canvas, s, xlim, ylim)

    # Row of each y tick (the character row containing the tick's dot).
    ytick_row: dict[int, str] = {}
    for v, label in zip(yticks, ylabels):
        dot = round((ylim[1] - v) * (canvas.height - 1) / (ylim[1] - ylim[0]))
        ytick_row.setdefault(int(dot) // canvas.ch, label)

    lines: list[str] = []
    if title:
        lines.append(title.center(width).rstrip())
    if ylabel:
        lines.append(ylabel)
    for row in range(height):
        label = ytick_row.get(row, "")
        axis = box["ytick"] if label else box["v"]
        lines.append(f"{label:>{margin - 1}} {axis}{_row_text(canvas, row, cols, color)}".rstrip())
    lines.extend(_x_axis(canvas, xlim, cols, margin, box))
    if xlabel:
        lines.append(xlabel.center(width).rstrip())
    legend = _legend(series, margin, color, unicode)
    if legend:
        lines.append(legend)
    return "\n".join(lines)


def _limits(series: Sequence[Series], xlim: tuple[float, float] | None,
            ylim: tuple[float, float] | None) -> tuple[tuple[float, float], tuple[float, float]]:
    """The plot's x and y ranges: as given, else the data's (y padded by 5 %)."""
    if xlim is None:
        xlim = _bounds(series, 0)
    if ylim is None:
        lo, hi = _bounds(series, 1)
        pad = 0.05 * (hi - lo)
        ylim = (lo - pad, hi + pad)
    if not (xlim[1] > xlim[0] and ylim[1] > ylim[0]):
        raise ValueError(f"empty plot range: x {xlim}, y {ylim}")
    return xlim, ylim


def _row_text(canvas: _Canvas, row: int, cols: int, color: bool) -> str:
    """One character row of the canvas, coloured in runs of the same colour."""
    cells = []
    run_color: str | None = None
    run = ""
    for col in range(cols):
        ch, c = canvas.cell(row, col)
        c = c if ch != " " else None
        if c != run_color and run:
            cells.append(_paint_text(run, run_color, color))
            run = ""
        run_color = c
        run += ch
    cells.append(_paint_text(run, run_color, color))
    return "".join(cells)


def _x_axis(canvas: _Canvas, xlim: tuple[float, float], cols: int, margin: int,
            box: Mapping[str, str]) -> list[str]:
    """The x axis line with its ticks, and the line of tick labels under it (labels that
    would touch their neighbour are left out)."""
    xticks = [v for v in nice_ticks(*xlim, target=max(2, cols // 12)) if xlim[0] <= v <= xlim[1]]
    xlabels = [format_tick(v, xticks) for v in xticks]
    axis_line = [box["h"]] * cols
    label_line = [" "] * (cols + margin + 8)
    last_end = -2
    for v, label in zip(xticks, xlabels):
        col = int(round((v - xlim[0]) * (canvas.width - 1) / (xlim[1] - xlim[0]))) // canvas.cw
        axis_line[min(col, cols - 1)] = box["xtick"]
        start = margin + 1 + col - len(label) // 2
        if start > last_end + 1 and start + len(label) <= len(label_line):
            label_line[start:start + len(label)] = label
            last_end = start + len(label)
    return [" " * (margin - 1) + " " + box["corner"] + "".join(axis_line),
            "".join(label_line).rstrip()]


def _legend(series: Sequence[Series], margin: int, color: bool, unicode: bool) -> str:
    """The legend line of the labelled series ("" when none asks for one)."""
    legend = [s for s in series if s.legend and s.label]
    if not legend:
        return ""
    sample = {"line": "━━", "steps": "━━", "dotted": "┄┄", "points": "••"} if unicode else {}
    items = []
    for s in legend:
        mark = sample.get(s.style, s.marker * 2) if unicode else s.marker * 2
        items.append(_paint_text(mark, s.color, color) + " " + s.label)
    return " " * (margin + 1) + "   ".join(items)


_SPARK: Final = "▁▂▃▄▅▆▇█"
_SPARK_ASCII: Final = "_.-=+*#@"


def sparkline(values: Sequence[float], lo: float, hi: float, *, unicode: bool = True) -> str:
    """One line of block characters, one per value, scaled so ``lo`` is the lowest block and
    ``hi`` the highest (values outside are clipped). A shared ``lo``/``hi`` makes several
    sparklines comparable. Non-finite values are blanks."""
    levels = _SPARK if unicode else _SPARK_ASCII
    top = len(levels) - 1
    span = hi - lo if hi > lo else 1.0
    out = []
    for v in values:
        if not math.isfinite(v):
            out.append(" ")
            continue
        k = int(round((min(max(v, lo), hi) - lo) / span * top))
        out.append(levels[k])
    return "".join(out)


def strip(values: Sequence[float], lo: float, hi: float, *, rows: int = 2, guides: Sequence[float] = (),
          unicode: bool = True) -> list[str]:
    """A tiny plot with no axes: ``values`` drawn left to right across ``len(values) / 2``
    Braille columns (one value per dot column) and ``rows`` lines, ``lo`` at the bottom dot
    and ``hi`` at the top; ``guides`` are levels drawn as sparse dots (e.g. the target).
    In ASCII mode one value per column, one level per row."""
    canvas = _Canvas(max(1, (len(values) + 1) // 2) if unicode else max(1, len(values)), rows, unicode)
    scale = (canvas.height - 1) / (hi - lo if hi > lo else 1.0)

    def py(v: float) -> int:
        return int(round((hi - min(max(v, lo), hi)) * scale))

    for level in guides:
        for px in range(0, canvas.width, 4):
            canvas.dot(px, py(level), "dim", ".")
    prev: tuple[int, int] | None = None
    for k, v in enumerate(values):
        if not math.isfinite(v):
            prev = None
            continue
        p = (k, py(v))
        for d in (_segment(*prev, *p) if prev is not None else (p,)):
            canvas.dot(*d, "default", "*")
        prev = p
    return ["".join(canvas.cell(r, c)[0] for c in range(canvas.cols)) for r in range(rows)]
