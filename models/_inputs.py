"""Validation of sampled traces shared by every model function."""
from __future__ import annotations

from typing import TypeGuard

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

#: Range of τ (s) the SDVES kernel accepts: 2c/τ² and τ² must stay finite and non-zero.
TAU_RANGE = (1e-150, 1e150)

#: Largest |w| the SDVES kernel accepts: its internal weights reach e^{2|w|}, and e^{2·300}
#: is still far from the float64 overflow at e^709.
W_MAX = 300.0


def as_arrays(t: npt.ArrayLike, x: npt.ArrayLike, *, names: tuple[str, str] = ("t", "u")
              ) -> tuple[FloatArray, FloatArray]:
    """Shape checks and conversion of a sampled trace to contiguous float64 arrays, shape (n,)
    each; ``names`` name the two in the errors.

    Raises ValueError for 0-d or empty arrays, more than one dimension, length mismatch.
    (Values are checked by :func:`check_values` or inside the compiled kernels.)
    """
    if _is_vector(t) and _is_vector(x) and t.shape == x.shape and t.shape[0]:
        return t, x   # already what the kernels take (a stream's blocks nearly always are)
    tn, xn = names
    for name, arr in ((tn, t), (xn, x)):
        if np.ndim(arr) == 0:
            raise ValueError(f"{name} must be a 1-d array, got a 0-d value {arr!r}")
    t = np.ascontiguousarray(t, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    for name, arr in ((tn, t), (xn, x)):
        if arr.ndim != 1:
            raise ValueError(f"{name} must be a 1-d array, got shape {arr.shape}")
        if arr.shape[0] == 0:
            raise ValueError(f"{name} is empty")
    if t.shape != x.shape:
        raise ValueError(f"length mismatch: {tn} has {t.shape[0]} samples, {xn} has "
                         f"{x.shape[0]}")
    return t, x


def _is_vector(arr: object) -> TypeGuard[FloatArray]:
    """True for a 1-d C-contiguous float64 ndarray (which as_arrays returns as it is)."""
    return (type(arr) is np.ndarray and arr.dtype == np.float64 and arr.ndim == 1
            and arr.flags.c_contiguous)


def value_error(kind: str, index: int, t: FloatArray, x: FloatArray,
                names: tuple[str, str] = ("t", "u"), t_prev: float | None = None) -> ValueError:
    """The ValueError for a bad sample found at ``index`` (kind 'value' or 'order')."""
    tn, xn = names
    if kind == "value":
        name, arr = (tn, t) if not np.isfinite(t[index]) else (xn, x)
        return ValueError(f"{name}[{index}] is {float(arr[index])!r}: all samples must be "
                          "finite")
    if index == 0:
        return ValueError(f"{tn}[0] = {float(t[0])!r} is not after the previous block's last time "
                          f"{t_prev!r}: times must be strictly increasing")
    return ValueError(f"{tn} is not strictly increasing at index {index} "
                      f"({tn}[{index - 1}] = {float(t[index - 1])!r}, {tn}[{index}] = "
                      f"{float(t[index])!r})")


def check_values(t: FloatArray, x: FloatArray, names: tuple[str, str] = ("t", "u")) -> None:
    """NumPy version of the kernels' checks: finite samples, strictly increasing t."""
    for arr, kind in ((t, "value"), (x, "value")):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise value_error(kind, int(np.argmax(bad)), t, x, names)
    if t.shape[0] > 1:
        bad = ~(np.diff(t) > 0)
        if bad.any():
            raise value_error("order", int(np.argmax(bad)) + 1, t, x, names)


def finite_scalar(value: float, name: str) -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is finite."""
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def matrix(value: object, name: str) -> FloatArray:
    """A 2-D float array from a JSON value (a list of equal-length lists of numbers), as a
    fit file stores a covariance. Raises ValueError naming ``name`` and what is wrong (a
    ragged row, a non-number) instead of numpy's own text."""
    if not isinstance(value, (list, tuple, np.ndarray)) or any(
            not isinstance(row, (list, tuple, np.ndarray)) for row in value):
        raise ValueError(f"{name} must be a list of rows (a matrix), got {value!r:.80}")
    lengths = sorted({len(row) for row in value})
    if len(lengths) > 1:
        raise ValueError(f"{name} has rows of different lengths {lengths}: not a matrix")
    try:
        return np.asarray(value, dtype=float).reshape(len(value), lengths[0] if lengths else 0)
    except (TypeError, ValueError):
        raise ValueError(f"{name} holds entries that are not numbers") from None
