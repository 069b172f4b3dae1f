"""Display formatting of the GUI: the shared display units of :mod:`core.units` (mm, kPa, %,
N) plus the device status rows' live readings."""
from __future__ import annotations

from core.units import fmt_duration, fmt_value

__all__ = ["fmt_value", "fmt_duration", "fmt_reading", "READING_QUANTITY"]

#: role → (quantity shown in the rig panel, unit)
READING_QUANTITY = {"stage": ("position", "mm"), "force": ("force", "N"),
                    "pressure": ("pressure", "kPa"), "strain": ("strain", "%")}


def fmt_reading(role: str, value: float | None) -> str:
    """A device's live reading as shown in its status row (stage position in mm, force in
    N, pressure in kPa, strain in %)."""
    quantity, unit = READING_QUANTITY[role]
    digits = 6 if role == "stage" else 4
    return f"{quantity} {fmt_value(value, unit, digits)}"
