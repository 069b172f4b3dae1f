"""Strain ↔ displacement for the two rigs (the one place these conventions live).

3D rig (strain control): engineering strain ε = u / l of the packing height l, as in Table I
(compression depth = ε · l).
2D rig (stress control): the paper's global strain ε_g = (1/N) Σ −ln(x_i/x_i(0)); for a packing
of length L compressed uniformly by u, every x_i shrinks by the factor (1 − u/L), so
ε_g = −ln(1 − u/L).
"""
from __future__ import annotations

from typing import overload

import numpy as np
import numpy.typing as npt

from .arrays import FloatArray


@overload
def displacement_from_strain_3d(strain: float, height: float) -> float: ...
@overload
def displacement_from_strain_3d(strain: npt.ArrayLike, height: float) -> FloatArray: ...
def displacement_from_strain_3d(strain: npt.ArrayLike, height: float) -> float | FloatArray:
    """u = ε · l (m) for a strain ε (1) and a packing height l (m); a float for a float, else an
    array of the input's shape."""
    return np.asarray(strain, dtype=float) * height


@overload
def strain_from_displacement_3d(u: float, height: float) -> float: ...
@overload
def strain_from_displacement_3d(u: npt.ArrayLike, height: float) -> FloatArray: ...
def strain_from_displacement_3d(u: npt.ArrayLike, height: float) -> float | FloatArray:
    """ε = u / l (1) for a displacement u (m) and a packing height l (m); a float for a float,
    else an array of the input's shape."""
    return np.asarray(u, dtype=float) / height


@overload
def log_strain_from_displacement(u: float, length: float) -> float: ...
@overload
def log_strain_from_displacement(u: npt.ArrayLike, length: float) -> FloatArray: ...
def log_strain_from_displacement(u: npt.ArrayLike, length: float) -> float | FloatArray:
    """ε_g = −ln(1 − u/L) (1) for u < L, a displacement u (m) and a packing length L (m); a
    float for a float, else an array of the input's shape."""
    return -np.log1p(-np.asarray(u, dtype=float) / length)


@overload
def displacement_from_log_strain(strain: float, length: float) -> float: ...
@overload
def displacement_from_log_strain(strain: npt.ArrayLike, length: float) -> FloatArray: ...
def displacement_from_log_strain(strain: npt.ArrayLike, length: float) -> float | FloatArray:
    """u = L (1 − e^{−ε_g}) (m) for a global strain ε_g (1) and a packing length L (m); a float
    for a float, else an array of the input's shape."""
    return -length * np.expm1(-np.asarray(strain, dtype=float))
