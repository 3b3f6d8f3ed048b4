"""How the commands write times, numbers and step-response figures, so that ``preview``,
``tune`` and its interactive screen say them the same way."""
from __future__ import annotations

import math

from ..motion.response import StepMetrics


def fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "never"
    ms = seconds * 1e3
    if ms < 1.0:
        return f"{ms:.3f} ms"
    if seconds < 1.0:
        return f"{ms:.0f} ms" if ms >= 100.0 else f"{ms:.1f} ms"
    return f"{seconds:.2f} s"


def fmt_num(value: float) -> str:
    return f"{value:g}"


def fmt_duration(v: float) -> str:
    return "-" if v != v else fmt_time(v)


def metrics_line(m: StepMetrics) -> str:
    parts = [f"overshoot {m.overshoot * 100:.1f} %"]
    if m.undershoot > 0:
        parts.append(f"wind-up {m.undershoot * 100:.0f} %")
    parts += [f"rise {fmt_time(m.rise_time)}", f"settles {fmt_time(m.settling_time)}"]
    return ", ".join(parts)
