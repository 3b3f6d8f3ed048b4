"""Personalities as values: f/zeta/r triples, their validation, and the named presets.

The CLI and the daemon check tuning values with the same function (:func:`checked`), which
runs the follower's own rules (``response.check_params`` through ``step_metrics``), so a bad
value reads the same wherever it is caught: ``elbow: f must be finite and > 0 (got -1.0)``.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from ..base.errors import RequestError
from .response import StepMetrics, step_metrics, step_response

KNOBS: tuple[str, ...] = ("f", "zeta", "r")


class TuningError(RequestError, ValueError):
    """A tuning value or request that cannot be applied; the message names field and value."""


@dataclass(frozen=True)
class Params:
    f: float
    zeta: float
    r: float

    def replace(self, **changes: float | None) -> Params:
        return replace(self, **{k: float(v) for k, v in changes.items() if v is not None})

    def as_dict(self) -> dict[str, float]:
        return {"f": self.f, "zeta": self.zeta, "r": self.r}

    @classmethod
    def of(cls, values: Mapping[str, Any]) -> Params:
        return cls(float(values["f"]), float(values["zeta"]), float(values["r"]))

    def describe(self) -> str:
        return f"f = {self.f:g} Hz, zeta = {self.zeta:g}, r = {self.r:g}"


def number(field: str, value: object) -> float:
    """A JSON/CLI value as a float, or TuningError naming the field (no bools, no strings)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TuningError(f"{field}: expected a number, got {value!r}")
    return float(value)


def checked(name: str, params: Params) -> StepMetrics:
    """Validate ``params`` for joint/group ``name`` with the follower's rules; returns the
    step-response figures (computing them is the validation)."""
    try:
        return step_metrics(params.f, params.zeta, params.r)
    except ValueError as exc:
        raise TuningError(f"{name}: {exc}") from None


@dataclass(frozen=True)
class Preset:
    name: str
    params: Params
    summary: str


# Chosen so each shows a different thing in its step response at about the same speed:
# the names are what an animator would call the motion, not control-theory terms.
PRESETS: tuple[Preset, ...] = (
    Preset("critical", Params(2.0, 1.0, 0.0), "critically damped: fastest with no overshoot, starts gently"),
    Preset("smooth", Params(1.0, 1.0, 0.0), "slow, soft start and stop; hides a jerky stream"),
    Preset("snappy", Params(4.0, 0.8, 1.0), "quick and crisp, moves with the target at once, a hint of overshoot"),
    Preset("springy", Params(2.5, 0.35, 0.0), "overshoots and rings a few times, like a spring"),
    Preset("wobbly", Params(3.0, 0.15, 1.0), "a loose, jelly-like wobble that takes a while to settle"),
    Preset("anticipating", Params(2.0, 0.7, -1.5), "winds up the wrong way before moving (animation anticipation)"),
    Preset("eager", Params(2.0, 0.9, 2.5), "leads the target: starts fast and overshoots it"),
    Preset("lazy", Params(0.6, 1.3, 0.0), "heavy and sluggish, never overshoots"),
)


def preset(name: str) -> Preset:
    for p in PRESETS:
        if p.name == name.lower():
            return p
    raise TuningError(f"--preset: unknown preset {name!r} (presets: {', '.join(p.name for p in PRESETS)})")


# -- the tiny preview ---------------------------------------------------------------------------

PREVIEW_SECONDS = 2.0


def preview_curve(params: Params, samples: int, seconds: float = PREVIEW_SECONDS) -> list[float]:
    """The unit-step response on a fixed time axis, so presets compare at a glance."""
    t = [seconds * k / (samples - 1) for k in range(samples)]
    return [float(v) for v in step_response(params.f, params.zeta, params.r, t)]
