"""Display formatting of the GUI: the shared display units of :mod:`core.units` (mm, kPa, %,
N) plus the device status rows' live readings."""
from __future__ import annotations

from core.units import fmt_duration, fmt_value

from .display_units import DisplayUnits

__all__ = ["fmt_value", "fmt_duration", "fmt_reading", "READING_QUANTITY"]

#: role → (quantity shown in the rig panel, its unit: SI "N"/"Pa" are shown in the unit
#: chosen for them, the others as given)
READING_QUANTITY = {"stage": ("position", "mm"), "force": ("force", "N"),
                    "pressure": ("pressure", "Pa"), "strain": ("strain", "%")}
#: the units of a reading shown without a choice (the window's defaults)
_DEFAULT_UNITS = DisplayUnits()


def fmt_reading(role: str, value: float | None, units: DisplayUnits | None = None) -> str:
    """A device's live reading (SI) as shown in its status row: stage position in mm,
    strain in %, force and pressure in the units chosen (``units``; default mN, kPa)."""
    quantity, unit = READING_QUANTITY[role]
    digits = 6 if role == "stage" else 4
    return f"{quantity} {(units or _DEFAULT_UNITS).format(value, unit, digits)}"
