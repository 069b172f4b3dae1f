"""The checks of manual-control values against what a device reported (travel range,
maximum velocity, pressure range and limits): pure functions, no Qt, used by the manual panel
before anything is sent and again where the devices live (:mod:`app.gui.device_jobs`).
Units SI; each returns why a value is refused, or None.
"""
from __future__ import annotations

import math

from core.units import quantity_text

__all__ = ["check_move", "check_velocity", "check_pressure"]


def check_move(target: float, limits: dict) -> str | None:
    """Why the stage must not go to ``target`` (m), or None. ``limits`` is what the stage
    reported (``travel_window``: its travel narrowed by the rig file's limits, else
    ``travel_limits``); unknown travel (not connected) refuses the move."""
    window = limits.get("travel_window")
    travel = window if window is not None else limits.get("travel_limits")
    if travel is None:
        return "the stage has not reported its travel range (connect it first)"
    if limits.get("referenced") is False:
        return "the stage is not referenced (press Reference first)"
    lo, hi = (float(v) for v in travel)
    if not math.isfinite(target):
        return "the position is not a finite number"
    if not lo <= target <= hi:
        what = "travel window" if window is not None else "travel"
        return (f"{quantity_text(target, 'length')} is outside the stage's {what} "
                f"{quantity_text(lo, 'length')} … {quantity_text(hi, 'length')}")
    return None


def check_velocity(v: float, limits: dict) -> str | None:
    """Why the stage must not move at ``v`` (m/s), or None (``max_velocity`` reported)."""
    vmax = limits.get("max_velocity")
    if not (math.isfinite(v) and v > 0):
        return "the velocity must be > 0"
    if vmax is not None and v > float(vmax):
        return (f"{quantity_text(v, 'velocity')} is above the stage's maximum "
                f"{quantity_text(float(vmax), 'velocity')}")
    return None


def check_pressure(p: float, limits: dict) -> str | None:
    """Why the controller must not be set to ``p`` (Pa), or None: within the controller's
    ``pressure_range`` and the safety ``limits`` it reported."""
    if not math.isfinite(p):
        return "the pressure is not a finite number"
    for key, what in (("pressure_range", "range"), ("limits", "safety limits")):
        rng = limits.get(key)
        if rng is None:
            if key == "pressure_range":
                return "the controller has not reported its range (connect it first)"
            continue
        lo, hi = (float(v) for v in rng)
        if not lo <= p <= hi:
            return (f"{quantity_text(p, 'pressure')} is outside the controller's {what} "
                    f"{quantity_text(lo, 'pressure')} … {quantity_text(hi, 'pressure')}")
    return None
