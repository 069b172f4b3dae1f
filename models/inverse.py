"""Inverse SDVES for stress control: the displacement that carries an imposed force.

With the exact piecewise-linear memory integral, the viscous integral at t_n is affine in the
newest displacement u_n, so each step is one scalar equation

    k u^a + 2c/τ² (u/u_c)^b (α_n + β_n u) = F_n,      u > 0,

solved by a bracketed, safeguarded Newton iteration (bisection fallback).

Branch rule (the equation can have several roots when unloading, up to three when a < b):
  * take the root continuous with the previous displacement: search from u_{n−1} in the
    direction the residual points and take the first sign change;
  * from no contact (u_{n−1} <= 0) and F_n > 0, take the first positive root;
  * when F_n <= 0 and no positive root continues the branch (the search down reaches u = 0),
    the packing has detached: u_n = 0 (no contact) until the force is positive again.
u = 0 always satisfies F = 0 (no contact carries no force).
"""
from __future__ import annotations

from typing import Literal, overload

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import INVERSE
from ._inputs import as_arrays, finite_scalar
from .params import SDVESParams
from .sdves import KernelRun, initial_capacity


@overload
def displacement_from_force(t: npt.ArrayLike, F: npt.ArrayLike, params: SDVESParams, *,
                            u0: float = ..., u_before: float | None = ...,
                            return_viscous: Literal[False] = ...) -> FloatArray: ...
@overload
def displacement_from_force(t: npt.ArrayLike, F: npt.ArrayLike, params: SDVESParams, *,
                            u0: float = ..., u_before: float | None = ...,
                            return_viscous: Literal[True]) -> tuple[FloatArray, FloatArray]: ...
@overload
def displacement_from_force(t: npt.ArrayLike, F: npt.ArrayLike, params: SDVESParams, *,
                            u0: float = ..., u_before: float | None = ...,
                            return_viscous: bool
                            ) -> FloatArray | tuple[FloatArray, FloatArray]: ...
def displacement_from_force(t: npt.ArrayLike, F: npt.ArrayLike, params: SDVESParams, *,
                            u0: float = 0.0, u_before: float | None = None,
                            return_viscous: bool = False
                            ) -> FloatArray | tuple[FloatArray, FloatArray]:
    """Displacement at every sample under an imposed force trace.

    Args:
        t: sample times in s, shape (n,), strictly increasing.
        F: imposed force in N, shape (n,).
        params: SDVES parameters.
        u0: displacement in m just before t[0], where the branch continues from (default 0:
            no contact).
        u_before: displacement held since forever before t[0] (memory); default ``u0``.
        return_viscous: also return the viscous part of the model force.
    Returns:
        u in m, shape (n,) (>= 0); with ``return_viscous`` the tuple (u, F_viscous).
    Raises:
        ValueError for NaN/inf, non-increasing t, length mismatch, empty or 0-d input.
    """
    t, F = as_arrays(t, F, names=("t", "F"))
    u0 = finite_scalar(u0, "u0")
    ub = u0 if u_before is None else finite_scalar(u_before, "u_before")
    run = KernelRun(params, u_before=ub, u_start=u0, cap=initial_capacity(t, params.tau))
    out = np.empty_like(t)
    visc = np.empty_like(t) if return_viscous else np.empty(0)
    run.advance(INVERSE, t, F, out, visc, ("t", "F"))
    return (out, visc) if return_viscous else out


class DisplacementStream:
    """Streaming inverse SDVES: push blocks of (t, F), get the displacement of each block.

    Equal to :func:`displacement_from_force` on the concatenated data; O(1) cost per sample.

    Args:
        params: SDVES parameters.
        u0: displacement before the first sample (default 0: no contact).
    """

    def __init__(self, params: SDVESParams, *, u0: float = 0.0):
        u0 = finite_scalar(u0, "u0")
        self.params = params
        self._run = KernelRun(params, u_before=u0, u_start=u0)
        self._empty = np.empty(0)

    @property
    def samples_held(self) -> int:
        return self._run.knots_held

    @overload
    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike, *,
             return_viscous: Literal[False] = ...) -> FloatArray: ...
    @overload
    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike, *,
             return_viscous: Literal[True]) -> tuple[FloatArray, FloatArray]: ...
    @overload
    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike, *,
             return_viscous: bool) -> FloatArray | tuple[FloatArray, FloatArray]: ...
    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike, *,
             return_viscous: bool = False) -> FloatArray | tuple[FloatArray, FloatArray]:
        """Displacement in m for the next block; ValueError (state unchanged) for bad input."""
        t, F = as_arrays(t_block, F_block, names=("t_block", "F_block"))
        out = np.empty_like(t)
        visc = np.empty_like(t) if return_viscous else self._empty
        self._run.advance(INVERSE, t, F, out, visc, ("t_block", "F_block"))
        return (out, visc) if return_viscous else out
