"""Explicit safety limits of a rig (the rig file's ``[limits]`` table), in SI units.

``None`` means "not set". What a rig must set depends on its devices (:meth:`SafetyLimits.missing`):
a stage with a force sensor needs ``max_force``, a stage needs the travel window
``travel_min``/``travel_max`` (stage coordinate, m), a pressure controller ``max_pressure``.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace

__all__ = ["SafetyLimits", "LIMIT_UNITS", "DEFAULT_FOLLOWING_ERROR"]

#: limit → SI unit (for messages)
LIMIT_UNITS = {"max_force": "N", "travel_min": "m", "travel_max": "m", "min_pressure": "Pa",
               "max_pressure": "Pa", "max_strain": "1", "max_following_error": "m",
               "bad_samples": "1"}
#: the following error allowed when the rig file sets none, m
DEFAULT_FOLLOWING_ERROR = 1e-4


@dataclass(frozen=True)
class SafetyLimits:
    """Safety limits. Attributes (all SI, None = not set):

    max_force: force trip, N (within what the load cell can measure).
    travel_min, travel_max: stage positions the plate never leaves, m (stage coordinate).
    min_pressure, max_pressure: pressure window, Pa (within the channel's range).
    max_strain: strain trip (1; within what the strain sensor can measure).
    max_following_error: largest distance, m, between the measured stage position and the
        commanded path (None: :data:`DEFAULT_FOLLOWING_ERROR`).
    bad_samples: isolated NaN/infinite readings tolerated per quantity and run (None: 0).
    """

    max_force: float | None = None
    travel_min: float | None = None
    travel_max: float | None = None
    min_pressure: float | None = None
    max_pressure: float | None = None
    max_strain: float | None = None
    max_following_error: float | None = None
    bad_samples: int | None = None

    def as_dict(self) -> dict[str, float | None]:
        return asdict(self)

    def merged(self, override: SafetyLimits | None) -> SafetyLimits:
        """These limits with every limit ``override`` sets in their place."""
        if override is None:
            return self
        return replace(self, **{k: v for k, v in asdict(override).items() if v is not None})

    @property
    def following_error(self) -> float:
        """The following error allowed, m."""
        return (DEFAULT_FOLLOWING_ERROR if self.max_following_error is None
                else float(self.max_following_error))

    @property
    def tolerated_bad_samples(self) -> int:
        """Isolated bad readings tolerated per quantity and run."""
        return 0 if self.bad_samples is None else int(self.bad_samples)

    def missing(self, roles: Iterable[str]) -> list[str]:
        """The limits a rig with devices ``roles`` needs but does not set, as rig-file lines
        to add (``"max_force = <N>"``), in a stable order."""
        have = set(roles)
        need: list[str] = []
        if {"stage", "force"} <= have:
            need.append("max_force")
        if "stage" in have:
            need += ["travel_min", "travel_max"]
        if "pressure" in have:
            need.append("max_pressure")
        return [f"{k} = <{LIMIT_UNITS[k]}>" for k in need if getattr(self, k) is None]

    def travel_window(self, stage_travel: tuple[float, float]) -> tuple[float, float]:
        """The positions (m) the plate may take: the stage's own ``stage_travel`` (min, max),
        narrowed by ``travel_min``/``travel_max``."""
        lo, hi = stage_travel
        if self.travel_min is not None:
            lo = max(lo, self.travel_min)
        if self.travel_max is not None:
            hi = min(hi, self.travel_max)
        return float(lo), float(hi)

    def travel_problem(self, position: float) -> str | None:
        """Why moving to ``position`` (m, stage coordinate) leaves the travel window, or None
        when it stays inside (or no window is set)."""
        lo, hi = self.travel_min, self.travel_max
        if (lo is not None and position < lo) or (hi is not None and position > hi):
            return (f"target position {position * 1e3:.4g} mm outside the travel window "
                    f"[{_mm(lo)}, {_mm(hi)}] mm of [limits]")
        return None


def _mm(value: float | None) -> str:
    return "-inf" if value is None else f"{value * 1e3:.4g}"
