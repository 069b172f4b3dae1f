"""What the rig's twin says about a run before it starts: the limit trips and sensor
saturations the SDVES preview and the dry run on the simulated twin predict. No Qt here.

Start uses these: with any predicted problem it asks for an explicit override on a simulated
rig (recorded in the run's metadata, :func:`override_record`) and refuses on a real rig.
Units SI (N, strain as a fraction).
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

from drivers.limits import SafetyLimits

__all__ = ["predicted_problems", "override_record"]

#: the measured quantity of each control mode → (its device role, its unit, its scale)
_QUANTITY = {"force": ("force", "N", 1.0), "strain": ("strain", "%", 100.0)}


def predicted_problems(prediction: Mapping[str, Any] | None, dry_run: Any,
                       limits: SafetyLimits,
                       measurable: Mapping[str, tuple[float, float]]) -> list[str]:
    """Every trip or saturation the twin predicts, one sentence each (empty: none).

    Args:
        prediction: the preview's SDVES prediction (``quantity`` "force"/"strain",
            ``peak``, ``minimum``; :func:`app.services.modeling.predict`), or None.
        dry_run: the dry run's :class:`protocols.engine.result.DryRunResult`, or None.
        limits: the rig's safety limits (``max_force`` N, ``max_strain``).
        measurable: role → (low, high) the sensor can measure, as the devices reported
            (``measurable_range``; a role missing is not checked).
    """
    out: list[str] = []
    if prediction is not None:
        quantity = str(prediction["quantity"])
        role, unit, scale = _QUANTITY[quantity]
        peak, low = float(prediction["peak"]), float(prediction["minimum"])
        limit = limits.max_force if quantity == "force" else limits.max_strain
        if limit is not None and peak > float(limit):
            out.append(f"the SDVES preview predicts a peak {quantity} of {scale * peak:.4g} "
                       f"{unit}, beyond the rig's max_{quantity} {scale * float(limit):.4g} "
                       f"{unit}: the run would trip")
        span = measurable.get(role)
        if span is not None:
            lo, hi = (float(v) for v in span)
            if peak > hi or low < lo:
                worst = peak if peak > hi else low
                out.append(f"the SDVES preview predicts a {quantity} of {scale * worst:.4g} "
                           f"{unit}, outside what the {role} sensor can measure "
                           f"({scale * lo:.4g} … {scale * hi:.4g} {unit}): the readings "
                           f"would saturate")
    if dry_run is not None and getattr(dry_run, "would_trip", False):
        out.append(f"the dry run on the simulated twin trips: {dry_run.reason}")
    return out


def override_record(problems: list[str], operator: str = "",
                    wall: float | None = None) -> dict[str, Any]:
    """The ``metadata["override"]`` of a run started against the twin's prediction:
    what was predicted, that a user chose to start anyway (and who, when typed), and when
    (UTC, ISO 8601)."""
    t = time.time() if wall is None else wall
    return {"predicted": list(problems), "by": "user", "operator": operator,
            "t": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))}
