"""Validation of back-end settings from rig files (shared by the real drivers).

Each helper returns the converted value or raises ValueError naming the device and setting.
"""
from __future__ import annotations

import math

import numpy as np


def finite(value, what: str, name: str) -> float:
    """A finite float."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: {what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: {what} must be finite, got {value!r}")
    return v


def positive(value, what: str, name: str) -> float:
    """A finite float > 0."""
    v = finite(value, what, name)
    if v <= 0:
        raise ValueError(f"{name}: {what} must be > 0, got {value!r}")
    return v


def integer(value, what: str, name: str, minimum: int = 1) -> int:
    """An integer >= ``minimum`` (a float with an integer value is accepted, a bool is not)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ValueError(f"{name}: {what} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: {what} must be >= {minimum}, got {value}")
    return int(value)
