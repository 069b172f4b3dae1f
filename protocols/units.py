"""Quantities with their units spelled out, for protocol files and ``--set key=value``.

``parse_quantity("2e-3 /s", "rate")`` → 0.002 (SI). The expected *dimension* comes from the
key being read, so a unit of the wrong kind is an error that says what was expected::

    rate = "2e-3 /s"     rate (1/s):   /s 1/s s^-1 /min /h %/s %/min %/h
    hold = "1000 s"      time (s):     s ms min h
    to = "4 %"           strain (1):   % or a bare fraction (0.04, "0.04")
    height = "88.15 mm"  length (m):   m cm mm um µm
    to = "10 kPa"        pressure (Pa): Pa hPa kPa MPa mbar bar
    rate = "1 kPa/s"     pressure rate (Pa/s): Pa/s kPa/s mbar/s Pa/min kPa/min mbar/min
    frequency = "1/600 Hz"  frequency (Hz): Hz mHz kHz /s 1/s /min
    threshold = "50 mN"  force (N):    N mN kN
    velocity             velocity (m/s): m/s mm/s um/s µm/s

The number may be a fraction (``"1/600 Hz"``) and is separated from the unit by optional
spaces. Units are case-sensitive (mHz ≠ MHz). Only strains may be written without a unit.
Sub-units are applied by exact division (``"3.5 %"`` → 3.5 / 100), so decimal values read
back to the nearest double.
"""
from __future__ import annotations

import math
import re
from fractions import Fraction
from numbers import Real
from typing import Any

from .plan import ProtocolError

__all__ = ["UNITS", "DIMENSIONS", "parse_quantity", "format_quantity", "parse_count",
           "as_si", "parse_override", "UnitError"]


class UnitError(ProtocolError):
    """A quantity that cannot be read: no number, unknown unit, unit of the wrong kind."""


_MICRO = ("um", "µm", "μm")

#: dimension → unit → factor to SI (exact fractions).
UNITS: dict[str, dict[str, Fraction]] = {
    "strain": {"": Fraction(1), "1": Fraction(1), "%": Fraction(1, 100)},
    "length": {"m": Fraction(1), "cm": Fraction(1, 100), "mm": Fraction(1, 1000),
               **{u: Fraction(1, 10**6) for u in _MICRO}},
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
    "velocity": {"m/s": Fraction(1), "mm/s": Fraction(1, 1000),
                 **{f"{u}/s": Fraction(1, 10**6) for u in _MICRO}},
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
    "velocity": ("m/s", "a velocity (e.g. '0.2 mm/s')"),
}

#: preferred unit when writing a value back to a file.
_DISPLAY = {"strain": "%", "length": "mm", "time": "s", "rate": "/s", "pressure": "kPa",
            "pressure_rate": "kPa/s", "frequency": "Hz", "force": "N", "velocity": "mm/s"}

_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf(?:inity)?)"
_QUANTITY = re.compile(rf"^\s*(?P<num>{_NUM})(?:\s*/\s*(?P<den>{_NUM}))?\s*(?P<unit>.*?)\s*$",
                       re.IGNORECASE)


def _apply(value: float, factor: Fraction) -> float:
    if factor.denominator == 1:
        return value * factor.numerator
    if factor.numerator == 1:
        return value / factor.denominator
    return value * factor.numerator / factor.denominator


def _normalise_unit(unit: str) -> str:
    return re.sub(r"\s+", "", unit)


def _finite(value: float, raw: Any, key: str | None) -> float:
    if math.isnan(value):
        raise UnitError(f"is NaN ({raw!r})", key=key, param=_param(key))
    if math.isinf(value):
        raise UnitError(f"is infinite ({raw!r})", key=key, param=_param(key))
    return value


def _param(key: str | None) -> str | None:
    return key.rsplit(".", 1)[-1] if key else None


def parse_quantity(raw: Any, dimension: str, *, key: str | None = None) -> float:
    """Read ``raw`` (a string with a unit, or a bare number for strains) as ``dimension``.

    Args:
        raw: e.g. ``"2e-3 /s"``, ``"1/600 Hz"``, ``"4 %"``, ``0.04`` (strain only).
        dimension: a key of :data:`UNITS`.
        key: where the value comes from, for error messages.
    Returns: the value in SI units (float; may be negative or zero: range checks are the
        caller's). Raises: UnitError (a ProtocolError) naming ``key`` and the reason.
    """
    if dimension not in UNITS:
        raise ValueError(f"unknown dimension {dimension!r}")
    si, desc = DIMENSIONS[dimension]
    if isinstance(raw, bool):
        raise UnitError(f"expected {desc}, got {raw!r}", key=key, param=_param(key))
    if isinstance(raw, Real):
        value = _finite(float(raw), raw, key)
        if dimension != "strain":
            raise UnitError(f"{raw!r} has no unit; write {desc}", key=key, param=_param(key))
        return value
    if not isinstance(raw, str):
        raise UnitError(f"expected {desc}, got {raw!r}", key=key, param=_param(key))
    m = _QUANTITY.match(raw)
    if m is None:
        raise UnitError(f"cannot read a number in {raw!r}; expected {desc}", key=key,
                        param=_param(key))
    value = float(m["num"])
    if m["den"] is not None:
        den = float(m["den"])
        if den == 0:
            raise UnitError(f"division by zero in {raw!r}", key=key, param=_param(key))
        value = value / den
    value = _finite(value, raw, key)
    unit = _normalise_unit(m["unit"])
    table = UNITS[dimension]
    if unit in table:
        return _apply(value, table[unit])
    if unit == "":
        raise UnitError(f"{raw!r} has no unit; write {desc}", key=key, param=_param(key))
    other = [d for d, units in UNITS.items() if unit in units and d != dimension]
    if other:
        what = DIMENSIONS[other[0]][1].split(" (")[0]
        raise UnitError(f"unit {unit!r} in {raw!r} is {what}, but {desc.split(' (')[0]} is "
                        f"expected {desc[desc.index('('):]}", key=key, param=_param(key))
    known = " ".join(u for u in table if u)
    raise UnitError(f"unknown unit {unit!r} in {raw!r}; {desc.split(' (')[0]} takes: {known}",
                    key=key, param=_param(key))


def as_si(value: Any, dimension: str, *, key: str | None = None) -> float:
    """``value`` in SI: a number is taken as already SI (checked finite), a string is parsed
    with its unit as ``dimension``. Handy in scripts whose ``protocol()`` receives CLI values.
    """
    if isinstance(value, Real) and not isinstance(value, bool):
        return _finite(float(value), value, key)
    return parse_quantity(value, dimension, key=key)


def parse_override(key: str, text: str) -> Any:
    """A ``--set key=value`` value from the command line, before the protocol's parameter
    dimensions are known: ``"5"`` → 5 (int), ``"0.09"`` → 0.09 (a bare number is SI),
    ``"true"``/``"false"`` → bool; anything else (``"2e-3 /s"``, ``"4 %"``, a comma list) is
    returned as the stripped string, to be read with its unit by the protocol
    (``standard()``, a ``base =`` file, or a script's ``protocol()``)."""
    text = str(text).strip()
    if not text:
        raise UnitError("empty value", key=key, param=key)
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        value = float(text)
    except ValueError:
        return text
    return _finite(value, text, key)


def parse_count(raw: Any, *, key: str | None = None, minimum: int = 0) -> int:
    """A whole number >= ``minimum`` (TOML integer; a float like 3.0 is accepted)."""
    if isinstance(raw, bool) or not (isinstance(raw, int) or
                                     (isinstance(raw, float) and raw.is_integer())):
        raise UnitError(f"must be a whole number >= {minimum}, got {raw!r}", key=key,
                        param=_param(key))
    if raw < minimum:
        raise UnitError(f"must be >= {minimum}, got {raw!r}", key=key, param=_param(key))
    return int(raw)


def format_quantity(value: float, dimension: str, unit: str | None = None) -> str:
    """Write an SI ``value`` with a unit such that ``parse_quantity`` reads back exactly the
    same float (falls back to the SI unit when the preferred one would round)."""
    unit = _DISPLAY[dimension] if unit is None else unit
    factor = UNITS[dimension][unit]
    scaled = float(Fraction(value) / factor) if value != 0 else 0.0
    text = f"{scaled:.6g} {unit}".strip()
    if parse_quantity(text, dimension) == value:
        return text
    if dimension == "frequency" and unit == "Hz" and value > 0:
        period = round(1.0 / value)
        if period > 1 and 1.0 / period == value:
            return f"1/{period} Hz"
    for digits in (12, 15, 17):
        text = f"{scaled:.{digits}g} {unit}".strip()
        if parse_quantity(text, dimension) == value:
            return text
    si = DIMENSIONS[dimension][0]
    return f"{value!r} {'' if si == '1' else si}".strip()
