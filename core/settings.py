"""The vocabulary of settings files: what one key is (:class:`Setting`) and how its value is
read (``quantity("force")``, ``positive("time")``, ``whole(1)``, ``choice("DIFF", "RSE")``,
...). Every reader returns the value converted to SI or raises
:class:`core.validate.ValidationError` with the reason (the caller adds the file, line and
key). The rig-file schema (:mod:`rigs.schema`) and every device back-end (the ``SETTINGS``
beside its builder) speak it. A quantity is a number in SI units or a string with its unit
(``"20 N"``, ``"45 mm"``, :mod:`core.units`); a whole number may be written ``3`` or ``3.0``
(:func:`core.validate.count`, the one rule for counts).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .units import DIMENSIONS, parse_quantity
from .validate import ValidationError, closest, count, finite

__all__ = ["Setting", "quantity", "positive", "non_negative", "whole", "speed", "boolean",
           "text", "choice", "window", "step_indices"]


@dataclass(frozen=True)
class Setting:
    """One key: how its value is read, and what it means.

    Attributes:
        read: value → converted value; raises ValidationError (reason) for a bad one.
        doc: what the key is, with its unit (shown in messages and ``rig check``).
        required: the table must have it.
        to_device: handed to the back-end builder (False: read by the rig layer itself).
    """

    read: Callable[[Any], Any]
    doc: str
    required: bool = False
    to_device: bool = True


def quantity(dimension: str, *, lo: float = -math.inf, lo_open: bool = False
              ) -> Callable[[Any], float]:
    si = DIMENSIONS[dimension][0]
    unit = "" if si == "1" else f" {si}"

    def read(value: Any) -> float:
        if isinstance(value, str):
            v = parse_quantity(value, dimension)
        else:
            v = finite(value, "", unit=si if unit else "")
        if (v <= lo) if lo_open else (v < lo):
            raise ValidationError("", f"must be {'>' if lo_open else '>='} {lo:g}{unit}, "
                                      f"got {v:g}{unit}")
        return v
    return read


def positive(dimension: str) -> Callable[[Any], float]:
    return quantity(dimension, lo=0.0, lo_open=True)


def non_negative(dimension: str) -> Callable[[Any], float]:
    return quantity(dimension, lo=0.0)


def whole(minimum: int = 0, maximum: int | None = None) -> Callable[[Any], int]:
    """A whole number from ``minimum`` to ``maximum`` (``3`` or ``3.0``; not ``2.5``)."""
    def read(value: Any) -> int:
        n = count(value, "", minimum)
        if maximum is not None and n > maximum:
            raise ValidationError("", f"must be <= {maximum}, got {n}")
        return n
    return read


def speed(value: Any) -> float:
    """A virtual clock's speed: > 0, ``inf`` allowed (as fast as possible)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value == math.inf:
        return math.inf
    return positive("number")(value)


def boolean(value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValidationError("", f"must be true or false, got {value!r}")
    return value


def text(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValidationError("", f"must be a non-empty string, got {value!r}")
    return value


def choice(*options: Any) -> Callable[[Any], Any]:
    def read(value: Any) -> Any:
        if isinstance(value, bool) or value not in options:
            hint = closest(str(value), [str(o) for o in options]) if isinstance(value, str) \
                else None
            extra = f" (did you mean `{hint}`?)" if hint else ""
            raise ValidationError("", f"must be one of {', '.join(repr(o) for o in options)}, "
                                      f"got {value!r}{extra}")
        return value
    return read


def window(dimension: str) -> Callable[[Any], list[float]]:
    one = quantity(dimension)

    def read(value: Any) -> list[float]:
        if not isinstance(value, list) or len(value) != 2:
            raise ValidationError("", f"must be a pair [low, high], got {value!r}")
        lo, hi = one(value[0]), one(value[1])
        if not lo < hi:
            raise ValidationError("", f"low {lo:g} must be below high {hi:g}")
        return [lo, hi]
    return read


def step_indices(value: Any) -> list[int]:
    """A list of protocol step indices (0, 1, …)."""
    if not isinstance(value, list):
        raise ValidationError("", f"must be a list of step indices like [0, 2], got {value!r}")
    return [whole(0)(v) for v in value]
