"""Display formatting of the GUI: SI values in, text in the units a scientist reads at the
bench out (mm, kPa, %, N). The only place besides the CLI where non-SI units appear."""
from __future__ import annotations

import math

__all__ = ["fmt_value", "fmt_duration", "fmt_reading", "READING_QUANTITY"]

#: role → (quantity shown in the rig panel, unit)
READING_QUANTITY = {"stage": ("position", "mm"), "force": ("force", "N"),
                    "pressure": ("pressure", "kPa"), "strain": ("strain", "%")}

_SCALE = {"mm": 1e3, "N": 1.0, "kPa": 1e-3, "%": 100.0, "s": 1.0, "m": 1.0, "Pa": 1.0,
          "um": 1e6, "mN": 1e3}


def fmt_value(value: float | None, unit: str, digits: int = 5) -> str:
    """``value`` (SI) in ``unit`` ("mm", "kPa", "%", "N", ...) with ``digits`` significant
    digits; "—" for None or NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if not math.isfinite(value):
        return f"{value} {unit}"
    return f"{value * _SCALE.get(unit, 1.0):.{digits}g} {unit}"


def fmt_reading(role: str, value: float | None) -> str:
    """A device's live reading as shown in its status row (stage position in mm, force in
    N, pressure in kPa, strain in %)."""
    quantity, unit = READING_QUANTITY[role]
    digits = 6 if role == "stage" else 4
    return f"{quantity} {fmt_value(value, unit, digits)}"


def fmt_duration(seconds: float | None) -> str:
    """A duration as ``1 h 02 min``, ``3 min 20 s`` or ``12.3 s``; "—" when unknown."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "—"
    if seconds >= 3600:
        h, rest = divmod(int(round(seconds)), 3600)
        return f"{h} h {rest // 60:02d} min"
    if seconds >= 60:
        m, s = divmod(int(round(seconds)), 60)
        return f"{m} min {s:02d} s"
    return f"{seconds:.1f} s"
