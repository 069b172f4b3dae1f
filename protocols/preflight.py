"""Pre-flight of a run against the rig's explicit safety limits (``rig.limits``).

:func:`preflight` runs once when a run starts, before anything moves: the limits a rig with
real hardware must set are present, they lie within what connected hardware reports (stage
travel, pressure channel range), and the plan stays inside them. :func:`plan_travel_problem`
repeats the travel part once the contact point is known (after a contact search).
Only device interfaces and the rig's limits are used.
"""
from __future__ import annotations

from typing import Any, Callable

from .plan import Protocol

__all__ = ["PreflightError", "preflight", "plan_travel_problem"]


class PreflightError(ValueError):
    """The run cannot start: a limit is missing, beyond the hardware, or the plan leaves it.

    Attributes: problems: every problem found (the message lists them)."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__(problems[0] if len(problems) == 1 else
                         f"{len(problems)} problems:\n  " + "\n  ".join(problems))


def _mm(x: float) -> str:
    return f"{x * 1e3:.4g} mm"


def _outside(limits: Any, keys: tuple[str, ...], lo: float, hi: float, what: str,
             fmt: Callable[[float], str], unit: str) -> list[str]:
    """One problem per set limit among ``keys`` that lies outside the device's [lo, hi]
    (``what`` names that range; ``fmt`` writes a value, ``unit`` follows the value and the
    range)."""
    return [f"[limits] {key} = {fmt(value)}{unit} lies outside {what} [{fmt(lo)}, "
            f"{fmt(hi)}]{unit}"
            for key in keys
            if (value := getattr(limits, key)) is not None and not lo <= value <= hi]


def plan_travel_problem(limits: Any, protocol: Protocol, contact: float | None) -> str | None:
    """Why the strain plan on a packing touching at ``contact`` (m, stage coordinate) would
    leave the travel window of ``limits`` (a :class:`drivers.limits.SafetyLimits`), or None."""
    if protocol.control != "strain" or contact is None or not protocol.height:
        return None
    lo, hi = limits.travel_min, limits.travel_max
    for i, step in enumerate(protocol.steps):
        for position in (contact + step.high * protocol.height,
                         contact + step.low * protocol.height):
            if (lo is not None and position < lo) or (hi is not None and position > hi):
                return (f"step[{i}] '{step.name}' moves the plate to {_mm(position)}, outside "
                        f"the travel window [{_mm(lo) if lo is not None else '-inf'}, "
                        f"{_mm(hi) if hi is not None else 'inf'}] of [limits] (contact at "
                        f"{_mm(contact)})")
    return None


def preflight(rig: Any, protocol: Protocol, *, contact_position: float | None = None,
              start_position: float | None = None) -> None:
    """Check ``rig.limits`` for a run of ``protocol``.

    Args:
        rig: a built rig (``limits``, ``devices``, ``simulated``, ``source``).
        protocol: the plan.
        contact_position, start_position: m, stage coordinate, when known before the run.
    Raises: PreflightError listing every problem and what to add or change in the rig file.
    """
    limits = rig.limits
    devices = rig.devices
    problems: list[str] = []
    if not rig.simulated:
        missing = limits.missing(devices)
        if missing:
            problems.append(f"rig {rig.source} has real hardware but no explicit safety "
                            f"limit for it: add to its [limits] table: {'; '.join(missing)}")
    stage = devices.get("stage")
    if stage is not None and stage.connected:
        smin, smax = stage.travel_limits
        problems += _outside(limits, ("travel_min", "travel_max"), smin, smax,
                             "the stage's travel", _mm, "")
    if stage is not None and start_position is not None:
        why = limits.travel_problem(start_position)
        if why:
            problems.append(f"start position: {why}")
    pressure = devices.get("pressure")
    if pressure is not None and pressure.connected:
        plo, phi = pressure.pressure_range
        problems += _outside(limits, ("min_pressure", "max_pressure"), plo, phi,
                             "the pressure channel's range", lambda v: f"{v:g}", " Pa")
    if protocol.control == "stress":
        for i, step in enumerate(protocol.steps):
            if limits.max_pressure is not None and step.high > limits.max_pressure:
                problems.append(f"step[{i}] '{step.name}': pressure {step.high:g} Pa above "
                                f"[limits] max_pressure = {limits.max_pressure:g} Pa")
                break
            if limits.min_pressure is not None and step.low < limits.min_pressure:
                problems.append(f"step[{i}] '{step.name}': pressure {step.low:g} Pa below "
                                f"[limits] min_pressure = {limits.min_pressure:g} Pa")
                break
    why = plan_travel_problem(limits, protocol, contact_position)
    if why:
        problems.append(why)
    if problems:
        raise PreflightError(problems)
