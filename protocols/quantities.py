"""Protocol values read with their key: the readers of :mod:`core.units` (the one unit table)
and :func:`core.validate.count` (the one rule for whole numbers), raising
:class:`~protocols.plan.ProtocolError` that names where the value came from — a protocol
file's key (``"segment[2].rate"``), a standard protocol's parameter (``"p2.rate"``) or a
``--set`` option — so that the file reader can add the line.

``parse_quantity("2e-3 /s", "rate", key="ramp.rate")`` → 0.002 (SI); the units each
dimension takes are listed in :mod:`core.units`. A number without a unit is in the
dimension's SI unit (``rate = 2e-3`` is 2e-3 /s), as in every other input softrig reads.
"""
from __future__ import annotations

import re
from typing import Any

from core import units
from core.validate import ValidationError, count, finite

from .plan import ProtocolError

__all__ = ["parse_quantity", "as_si", "parse_count", "parse_override"]


def _protocol_error(err: ValidationError, key: str | None) -> ProtocolError:
    param = key.rsplit(".", 1)[-1] if key else None
    return ProtocolError(err.reason, key=key, param=param)


def parse_quantity(raw: Any, dimension: str, *, key: str | None = None) -> float:
    """Read ``raw`` (``"2e-3 /s"``, ``"1/600 Hz"``, ``"4 %"``; a bare number in the SI unit)
    as ``dimension`` (a key of :data:`core.units.UNITS`). Returns the SI value (range checks
    are the caller's). Raises ProtocolError naming ``key`` and the reason."""
    try:
        return units.parse_quantity(raw, dimension, name=key or "", bare_si=True)
    except ValidationError as err:
        raise _protocol_error(err, key) from err


def as_si(value: Any, dimension: str, *, key: str | None = None) -> float:
    """``value`` in SI: a number as already SI (checked finite), a string read with its unit
    as ``dimension`` — for scripts whose ``protocol()`` receives CLI strings or Python
    numbers. Raises ProtocolError naming ``key``."""
    try:
        return units.as_si(value, dimension, name=key or "")
    except ValidationError as err:
        raise _protocol_error(err, key) from err


def parse_count(raw: Any, *, key: str | None = None, minimum: int = 0) -> int:
    """A whole number >= ``minimum`` (``3`` or ``3.0``, :func:`core.validate.count`).
    Raises ProtocolError naming ``key``."""
    try:
        return count(raw, key or "", minimum)
    except ValidationError as err:
        raise _protocol_error(err, key) from err


def parse_override(key: str, text: str) -> Any:
    """A ``--set key=value`` value from the command line, before the protocol's parameter
    dimensions are known: ``"5"`` → 5 (int), ``"0.09"`` → 0.09 (a bare number is SI),
    ``"true"``/``"false"`` → bool; anything else (``"2e-3 /s"``, ``"4 %"``, a comma list) is
    returned as the stripped string, to be read with its unit by the protocol
    (``standard()``, a ``base =`` file, or a script's ``protocol()``). Raises ProtocolError
    for an empty or non-finite value."""
    text = str(text).strip()
    if not text:
        raise ProtocolError("empty value", key=key, param=key)
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        value = float(text)
    except ValueError:
        return text
    try:
        return finite(value, key)
    except ValidationError as err:
        raise _protocol_error(err, key) from err
