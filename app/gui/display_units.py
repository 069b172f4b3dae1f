"""The unit the window shows each quantity in — one per quantity across every panel, chosen
by the user (View ▸ Units) and kept in the window's settings.

Force (N or mN) and pressure (Pa, kPa or mbar) are shown in the chosen unit in the rig
panel's readings, the live plots' axes and readouts, the protocol preview and its
prediction, the model panel's RMS, History's peak column and the run summary; the time axes
in s, min or h, or chosen by the span shown ("auto"). Strain is always in %. Values stay SI
everywhere else (data, files, the engine): only their display changes.
"""
from __future__ import annotations

from dataclasses import dataclass

from PyQt6 import QtCore

from core.units import display_scale, fmt_value

__all__ = ["DisplayUnits", "CHOICES"]

#: quantity → the units offered (the first is the default)
CHOICES: dict[str, tuple[str, ...]] = {"force": ("mN", "N"), "pressure": ("kPa", "Pa", "mbar"),
                                       "time": ("auto", "s", "min", "h")}
#: SI unit → the quantity whose chosen unit shows it
_QUANTITY_OF = {"N": "force", "Pa": "pressure"}
_SETTINGS_KEY = "units/{}"


@dataclass(frozen=True)
class DisplayUnits:
    """The chosen units (see the module docstring); ValueError for a unit not offered."""

    force: str = CHOICES["force"][0]
    pressure: str = CHOICES["pressure"][0]
    time: str = CHOICES["time"][0]

    def __post_init__(self) -> None:
        for quantity, offered in CHOICES.items():
            if getattr(self, quantity) not in offered:
                raise ValueError(f"{quantity} unit must be one of {', '.join(offered)}, got "
                                 f"{getattr(self, quantity)!r}")

    def shown(self, si_unit: str) -> str:
        """The unit an SI unit's values are shown in ("N" → the chosen force unit); any
        other unit as it is."""
        quantity = _QUANTITY_OF.get(si_unit)
        return getattr(self, quantity) if quantity else si_unit

    def factor(self, si_unit: str) -> float:
        """SI value × factor = the value in :meth:`shown` (1.0 for units not chosen)."""
        return display_scale(self.shown(si_unit)) if si_unit in _QUANTITY_OF else 1.0

    def format(self, value: float | None, si_unit: str, digits: int = 4) -> str:
        """An SI value of ``si_unit`` in its shown unit ("12.3 mN"); "—" for None/NaN."""
        return fmt_value(value, self.shown(si_unit), digits)

    def time_factor(self) -> tuple[str, float] | None:
        """(unit, seconds per unit) of a fixed time unit; None for "auto"."""
        return None if self.time == "auto" else (self.time, 1.0 / display_scale(self.time))

    @classmethod
    def load(cls, settings: QtCore.QSettings) -> DisplayUnits:
        """The units kept in ``settings``; a unit not offered (an edited or older file)
        falls back to the default."""
        chosen = {}
        for quantity, offered in CHOICES.items():
            value = settings.value(_SETTINGS_KEY.format(quantity), offered[0])
            chosen[quantity] = value if value in offered else offered[0]
        return cls(**chosen)

    def save(self, settings: QtCore.QSettings) -> None:
        """Keep the units in ``settings``."""
        for quantity in CHOICES:
            settings.setValue(_SETTINGS_KEY.format(quantity), getattr(self, quantity))
