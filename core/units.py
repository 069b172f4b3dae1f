"""The one unit table of softrig and its parser/formatter.

``parse_quantity("2e-3 /s", "rate")`` → 0.002 (SI). The expected *dimension* comes from the
caller (the key being read), so a unit of the wrong kind is an error that says what was
expected. Dimensions and their units (SI unit first):

    strain (1):            % or a bare fraction (0.04, "0.04")
    length (m):            m cm mm um µm nm
    time (s):              s ms min h
    rate (1/s):            /s 1/s s^-1 /min /h %/s %/min %/h
    pressure (Pa):         Pa hPa kPa MPa mbar bar
    pressure_rate (Pa/s):  Pa/s kPa/s mbar/s Pa/min kPa/min mbar/min
    frequency (Hz):        Hz mHz kHz /s 1/s /min
    force (N):             N mN kN
    velocity (m/s):        m/s mm/s um/s µm/s
    acceleration (m/s^2):  m/s^2 mm/s^2
    area (m^2):            m^2 cm^2 mm^2
    stiffness (N/m):       N/m N/mm kN/m
    voltage (V):           V mV
    sensitivity (N/V):     N/V mN/V
    bridge (V/V):          V/V mV/V
    number (1):            a plain number (no unit)
    prefixed (1):          a number, optionally with an SI prefix k M G T ("2.73G")

The number may be a fraction (``"1/600 Hz"``) and is separated from the unit by optional
spaces. Units are case-sensitive (mHz ≠ MHz). Sub-units are applied by exact division
(``"3.5 %"`` → 3.5 / 100), so decimal values read back to the nearest double.
"""
from __future__ import annotations

import math
import re
from fractions import Fraction
from numbers import Real
from typing import Any

from .validate import ValidationError

__all__ = ["UNITS", "DIMENSIONS", "UnitError", "parse_quantity", "as_si", "quantity_text",
           "WRITTEN_UNIT", "format_quantity", "unit_factor", "display_scale", "SCALE",
           "fmt_value", "fmt_duration"]


class UnitError(ValidationError):
    """A quantity that cannot be read: no number, unknown unit, unit of the wrong kind."""


_MICRO = ("um", "µm", "μm")

#: dimension → unit → factor to SI (exact fractions). The ONE unit table of the project.
UNITS: dict[str, dict[str, Fraction]] = {
    "strain": {"": Fraction(1), "1": Fraction(1), "%": Fraction(1, 100)},
    "length": {"m": Fraction(1), "cm": Fraction(1, 100), "mm": Fraction(1, 1000),
               **{u: Fraction(1, 10**6) for u in _MICRO}, "nm": Fraction(1, 10**9)},
    "time": {"s": Fraction(1), "sec": Fraction(1), "ms": Fraction(1, 1000),
             "min": Fraction(60), "h": Fraction(3600), "hour": Fraction(3600)},
    "rate": {"/s": Fraction(1), "1/s": Fraction(1), "s^-1": Fraction(1), "s-1": Fraction(1),
             "/min": Fraction(1, 60), "1/min": Fraction(1, 60), "/h": Fraction(1, 3600),
             "1/h": Fraction(1, 3600), "%/s": Fraction(1, 100), "%/min": Fraction(1, 6000),
             "%/h": Fraction(1, 360000)},
    "pressure": {"Pa": Fraction(1), "hPa": Fraction(100), "kPa": Fraction(1000),
                 "MPa": Fraction(10**6), "mbar": Fraction(100), "bar": Fraction(10**5)},
    "pressure_rate": {"Pa/s": Fraction(1), "kPa/s": Fraction(1000), "mbar/s": Fraction(100),
                      "Pa/min": Fraction(1, 60), "kPa/min": Fraction(50, 3),
                      "mbar/min": Fraction(5, 3)},
    "frequency": {"Hz": Fraction(1), "mHz": Fraction(1, 1000), "kHz": Fraction(1000),
                  "/s": Fraction(1), "1/s": Fraction(1), "/min": Fraction(1, 60)},
    "force": {"N": Fraction(1), "mN": Fraction(1, 1000), "kN": Fraction(1000)},
    "mass": {"kg": Fraction(1), "g": Fraction(1, 1000), "mg": Fraction(1, 10**6)},
    "velocity": {"m/s": Fraction(1), "mm/s": Fraction(1, 1000),
                 **{f"{u}/s": Fraction(1, 10**6) for u in _MICRO}},
    "acceleration": {"m/s^2": Fraction(1), "mm/s^2": Fraction(1, 1000)},
    "area": {"m^2": Fraction(1), "cm^2": Fraction(1, 10**4), "mm^2": Fraction(1, 10**6)},
    "stiffness": {"N/m": Fraction(1), "N/mm": Fraction(1000), "kN/m": Fraction(1000)},
    "voltage": {"V": Fraction(1), "mV": Fraction(1, 1000)},
    "sensitivity": {"N/V": Fraction(1), "mN/V": Fraction(1, 1000)},
    "bridge": {"V/V": Fraction(1), "mV/V": Fraction(1, 1000)},
    "number": {"": Fraction(1)},
    "prefixed": {"": Fraction(1), "k": Fraction(10**3), "M": Fraction(10**6),
                 "G": Fraction(10**9), "T": Fraction(10**12)},
}

#: dimension → (SI unit, description with an example) for messages.
DIMENSIONS: dict[str, tuple[str, str]] = {
    "strain": ("1", "a strain (e.g. '4 %' or 0.04)"),
    "length": ("m", "a length (e.g. '88.15 mm')"),
    "time": ("s", "a duration (e.g. '1000 s', '5 min', '1 h')"),
    "rate": ("/s", "a strain rate (e.g. '2e-3 /s')"),
    "pressure": ("Pa", "a pressure (e.g. '10 kPa')"),
    "pressure_rate": ("Pa/s", "a pressure rate (e.g. '1 kPa/s')"),
    "frequency": ("Hz", "a frequency (e.g. '1/600 Hz' or '1.667 mHz')"),
    "force": ("N", "a force (e.g. '50 mN')"),
    "mass": ("kg", "a mass (e.g. '500 g')"),
    "velocity": ("m/s", "a velocity (e.g. '0.2 mm/s')"),
    "acceleration": ("m/s^2", "an acceleration (e.g. '50 mm/s^2')"),
    "area": ("m^2", "an area (e.g. '12 mm^2')"),
    "stiffness": ("N/m", "a stiffness (e.g. '50 N/m')"),
    "voltage": ("V", "a voltage (e.g. '5 V')"),
    "sensitivity": ("N/V", "a sensitivity (e.g. '0.2 N/V')"),
    "bridge": ("V/V", "a bridge output (e.g. '2 mV/V')"),
    "number": ("1", "a plain number (e.g. 0.5)"),
    "prefixed": ("1", "a number, optionally with an SI prefix (e.g. '2.73G')"),
}

#: dimensions whose values may be written without a unit.
_BARE = ("strain", "number", "prefixed")

_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf(?:inity)?)"
_QUANTITY = re.compile(rf"^\s*(?P<num>{_NUM})(?:\s*/\s*(?P<den>{_NUM}))?\s*(?P<unit>.*?)\s*$",
                       re.IGNORECASE)


def _apply(value: float, factor: Fraction) -> float:
    if factor.denominator == 1:
        return value * factor.numerator
    if factor.numerator == 1:
        return value / factor.denominator
    return value * factor.numerator / factor.denominator


def _finite(value: float, raw: Any, name: str) -> float:
    if math.isnan(value):
        raise UnitError(name, f"is NaN ({raw!r})")
    if math.isinf(value):
        raise UnitError(name, f"is infinite ({raw!r})")
    return value


def _kind(desc: str) -> str:
    return desc.split(" (")[0]


def parse_quantity(text: Any, dimension: str, *, name: str = "",
                   bare_si: bool = False) -> float:
    """Read ``text`` (a string with a unit; a bare number for strains and plain numbers) as
    ``dimension``.

    Args:
        text: e.g. ``"2e-3 /s"``, ``"1/600 Hz"``, ``"4 %"``, ``0.04`` (strain only).
        dimension: a key of :data:`UNITS`.
        name: what is being read, for error messages.
        bare_si: accept a number without a unit as already SI (CLI parameter values).
    Returns: the value in SI units (float; may be negative or zero: range checks are the
        caller's).
    Raises: UnitError (a ValidationError) naming ``name`` and the reason; ValueError for an
        unknown ``dimension`` (a programming error).
    """
    if dimension not in UNITS:
        raise ValueError(f"unknown dimension {dimension!r}; known: {', '.join(UNITS)}")
    desc = DIMENSIONS[dimension][1]
    bare_ok = bare_si or dimension in _BARE
    if isinstance(text, bool):
        raise UnitError(name, f"expected {desc}, got {text!r}")
    if isinstance(text, Real):
        value = _finite(float(text), text, name)
        if not bare_ok:
            raise UnitError(name, f"{text!r} has no unit; write {desc}")
        return value
    if not isinstance(text, str):
        raise UnitError(name, f"expected {desc}, got {text!r}")
    m = _QUANTITY.match(text)
    if m is None:
        raise UnitError(name, f"cannot read a number in {text!r}; expected {desc}")
    value = float(m["num"])
    if m["den"] is not None:
        den = float(m["den"])
        if den == 0:
            raise UnitError(name, f"division by zero in {text!r}")
        value = value / den
    value = _finite(value, text, name)
    unit = re.sub(r"\s+", "", m["unit"])
    table = UNITS[dimension]
    if unit in table:
        return _finite(_apply(value, table[unit]), text, name)
    if unit == "":
        if bare_ok:
            return value
        raise UnitError(name, f"{text!r} has no unit; write {desc}")
    other = [d for d, units in UNITS.items() if unit in units and d != dimension]
    if other:
        what = _kind(DIMENSIONS[other[0]][1])
        raise UnitError(name, f"unit {unit!r} in {text!r} is {what}, but {_kind(desc)} is "
                              f"expected {desc[desc.index('('):]}")
    known = " ".join(u for u in table if u)
    raise UnitError(name, f"unknown unit {unit!r} in {text!r}; {_kind(desc)} takes: {known}")


def as_si(value: Any, dimension: str, *, name: str = "") -> float:
    """``value`` in SI: a number is taken as already SI (checked finite), a string is read
    with its unit as ``dimension`` (:func:`parse_quantity`). Raises UnitError naming
    ``name``."""
    if isinstance(value, Real) and not isinstance(value, bool):
        return _finite(float(value), value, name)
    return parse_quantity(value, dimension, name=name)


#: the unit a quantity of each dimension is written back in (:func:`quantity_text`)
WRITTEN_UNIT = {"strain": "%", "length": "mm", "time": "s", "rate": "/s", "pressure": "kPa",
                "pressure_rate": "kPa/s", "frequency": "Hz", "force": "N",
                "velocity": "mm/s"}


def quantity_text(value: float, dimension: str, unit: str | None = None) -> str:
    """An SI ``value`` written with a unit (``unit``, else :data:`WRITTEN_UNIT`) such that
    :func:`parse_quantity` reads back exactly the same float — what protocol files are
    written with (falls back to more digits, a period for a frequency, or the SI unit)."""
    unit = WRITTEN_UNIT[dimension] if unit is None else unit
    factor = UNITS[dimension][unit]
    scaled = float(Fraction(value) / factor) if value != 0 else 0.0
    for digits in (6, 12, 15, 17):
        text = f"{scaled:.{digits}g} {unit}".strip()
        if parse_quantity(text, dimension) == value:
            return text
        if digits == 6 and dimension == "frequency" and unit == "Hz" and value > 0:
            period = round(1.0 / value)
            if period > 1 and 1.0 / period == value:
                return f"1/{period} Hz"
    si = DIMENSIONS[dimension][0]
    return f"{value!r} {'' if si == '1' else si}".strip()


def unit_factor(unit: str, dimension: str | None = None) -> Fraction:
    """SI value of one ``unit`` (``unit_factor("mm")`` → 1/1000), looked up in ``dimension``
    or, when None, in the first dimension that has it. Raises KeyError for an unknown unit."""
    if dimension is not None:
        return UNITS[dimension][unit]
    for table in UNITS.values():
        if unit in table and unit:
            return table[unit]
    raise KeyError(f"unknown unit {unit!r}")


def display_scale(unit: str) -> float:
    """Factor from SI to ``unit`` (``display_scale("mm")`` → 1000.0); 1.0 for an unknown or
    empty unit (the value is shown as SI)."""
    try:
        return float(1 / unit_factor(unit))
    except KeyError:
        return 1.0


def format_quantity(value: float, unit: str, digits: int = 4) -> str:
    """An SI ``value`` written in ``unit`` with ``digits`` significant digits:
    ``format_quantity(0.0021, "mm")`` → ``"2.1 mm"``. Non-finite values are written as
    ``nan``/``inf`` with the unit; an unknown unit shows the SI value."""
    v = float(value)
    if math.isfinite(v):
        try:
            factor = unit_factor(unit)
        except KeyError:
            factor = Fraction(1)
        v = v / float(factor) if factor.numerator != 1 else v * factor.denominator
    return f"{v:.{digits}g} {unit}".rstrip()


# ------------------------------------------------------------------ display (CLI and GUI)
#: display unit → factor from SI, for the units the CLI and GUI show (derived from core)
SCALE = {u: display_scale(u) for u in ("mm", "N", "kPa", "%", "s", "m", "Pa", "um", "mN")}


def fmt_value(value: float | None, unit: str, digits: int = 5,
              missing: str | None = "—") -> str:
    """``value`` (SI) in ``unit`` ("mm", "kPa", "%", "N", ...) with ``digits`` significant
    digits; ``missing`` for None or NaN (``missing=None``: printed as is, like ±inf)."""
    if value is None or not math.isfinite(value):
        if missing is not None and (value is None or math.isnan(value)):
            return missing
        return f"{value} {unit}"
    return format_quantity(value, unit, digits)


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
