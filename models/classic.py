"""The classic linear viscoelastic models of the paper's Appendix A: Kelvin–Voigt, Maxwell and
the standard linear solid (SI units: m, s, N).

    Kelvin–Voigt (Eq. kvmodel)   F = k u + c u̇
    Maxwell      (Eqs. m4, m5)   Ḟ + (k/c) F = k u̇,          F(t) = ∫ k u̇(α) e^{k(α−t)/c} dα
    SLS          (Eqs. st1–st7)  F = k_s u + F_M,  F_M the Maxwell force of (k_m, c_m)

Conventions shared by the three functions:

* The displacement is the piecewise-linear interpolant of the samples; before ``t[0]`` it is
  ``u[0]`` held since forever, so the first sample is the relaxed state: the Maxwell force is
  0 there and the SLS force is ``k_s u[0]``. (The paper's integral forms start at α = 0 with
  F(0) = 0; they are the same thing for a trace that starts from u = 0 at rest.)
* The velocity u̇ at a sample is the slope of the segment *ending* there (causal, backward):
  ``(u[n] − u[n−1]) / (t[n] − t[n−1])``, and 0 at the first sample. Only the Kelvin–Voigt
  force reads u̇ at the samples; the Maxwell and SLS forces are continuous in time and need no
  such convention.
* The Maxwell and SLS forces are exact (to round-off) for the interpolant on any strictly
  increasing grid: on a segment of length h and slope v the Maxwell ODE has the closed-form step
  F_n = F_{n−1} e^{−x} + c v (1 − e^{−x}),  x = k h / c,
  evaluated with ``expm1`` (and as k·Δu·(1 − e^{−x})/x for small x), which is stable for every
  x from 0 to ∞: stiff springs (k/c ≫ 1/h) give F → c v, huge viscosities give F → k·Δu per
  step. Limits: c = 0 (a free dashpot) or k = 0 (no spring) transmit no force, F_M ≡ 0.
* No contact clipping: these are the paper's *linear* models and they do predict tensile
  (negative) forces on unloading — that is the shortcoming the SDVES model addresses.

Errors (same as :func:`models.sdves_force`): NaN or inf samples, non-increasing ``t``, length
mismatch, empty, 0-d or multi-dimensional arrays raise ``ValueError`` naming the first offending
index; a negative or non-finite parameter raises ``ValueError`` naming the parameter.

The loops (:func:`kv_loop`, :func:`maxwell_loop`) are compiled kernels of
:mod:`models._kernels` (ahead of time, or by numba on the first call), so importing this module
stays cheap.
"""
from __future__ import annotations

import math
import numbers

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import BAD_VALUE, NOT_INCREASING, OK
from ._inputs import as_arrays, value_error
from ._kernels import kernel

__all__ = ["kv_force", "maxwell_force", "sls_force"]

def kv_loop(t: FloatArray, u: FloatArray, k: float, c: float, out: FloatArray
            ) -> tuple[int, int]:
    """F = k u + c·(backward slope) into ``out`` (N; t in s, u in m, shapes (n,)); validates
    while it goes. Returns (code, index). Compiled by :mod:`models._kernels`."""
    n = t.shape[0]
    prev_t = -math.inf
    prev_u = 0.0
    for i in range(n):
        ti = t[i]
        ui = u[i]
        if not (math.isfinite(ti) and math.isfinite(ui)):
            return BAD_VALUE, i
        if not ti > prev_t:
            return NOT_INCREASING, i
        f = k * ui
        if i > 0 and c != 0.0:
            f += c * ((ui - prev_u) / (ti - prev_t))
        out[i] = f
        prev_t = ti
        prev_u = ui
    return OK, n


def maxwell_loop(t: FloatArray, u: FloatArray, k: float, c: float, k_par: float,
                 out: FloatArray) -> tuple[int, int]:
    """F = k_par u + F_M with the exact exponential step of the Maxwell ODE per segment, into
    ``out`` (N; t in s, u in m, shapes (n,)).

    Validates while it goes. Returns (code, index). Compiled by :mod:`models._kernels`.
    """
    n = t.shape[0]
    active = k > 0.0 and c > 0.0          # otherwise the Maxwell arm carries no force
    rate = k / c if active else 0.0       # 1/τ_M; may be +inf for c ≪ k (then x = inf)
    fm = 0.0
    prev_t = -math.inf
    prev_u = 0.0
    for i in range(n):
        ti = t[i]
        ui = u[i]
        if not (math.isfinite(ti) and math.isfinite(ui)):
            return BAD_VALUE, i
        if not ti > prev_t:
            return NOT_INCREASING, i
        if i > 0 and active:
            h = ti - prev_t
            du = ui - prev_u
            x = h * rate
            em = math.expm1(-x)           # e^{−x} − 1, in [−1, 0]
            if x < 1.0:
                # k Δu (1 − e^{−x})/x: exact as c → ∞ (x → 0), no 0·∞ at x = 0
                gain = k * du * (-em / x) if x > 0.0 else k * du
            else:
                # c v (1 − e^{−x}): exact as c → 0 (x → ∞)
                gain = c * (du / h) * (-em)
            fm = fm * (em + 1.0) + gain
        out[i] = k_par * ui + fm
        prev_t = ti
        prev_u = ui
    return OK, n


def _param(value: float, name: str) -> float:
    """A finite, non-negative model parameter as float, else ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return v


def _finish(code: int, index: int, t: FloatArray, u: FloatArray) -> None:
    if code == BAD_VALUE:
        raise value_error("value", index, t, u)
    if code == NOT_INCREASING:
        raise value_error("order", index, t, u)


def kv_force(t: npt.ArrayLike, u: npt.ArrayLike, k: float, c: float) -> FloatArray:
    """Kelvin–Voigt force F = k u + c u̇ (paper Eq. kvmodel) at every sample.

    u̇ at a sample is the slope of the segment ending there (causal), 0 at the first sample.

    Args:
        t: sample times in s, shape (n,), strictly increasing, any spacing.
        u: displacement in m, shape (n,).
        k: spring stiffness in N/m (>= 0).
        c: dashpot viscosity in N·s/m (>= 0).
    Returns:
        F in N, shape (n,), float64. Negative (tensile) values are returned as they are.
    Raises:
        ValueError: NaN/inf samples, non-increasing t, length mismatch, empty or 0-d input
        (naming the first offending index), or k, c negative or non-finite (naming it).
    """
    k = _param(k, "k")
    c = _param(c, "c")
    t, u = as_arrays(t, u)
    out = np.empty_like(t)
    code, index = kernel("kv_loop")(t, u, k, c, out)
    _finish(code, index, t, u)
    return out


def maxwell_force(t: npt.ArrayLike, u: npt.ArrayLike, k: float, c: float) -> FloatArray:
    """Maxwell force (paper Eqs. m4–m5: spring k in series with dashpot c) at every sample.

    Exact for the piecewise-linear interpolant of the samples; relaxed (F = 0) at t[0] with u
    held at u[0] before. c = 0 or k = 0 gives F ≡ 0.

    Args:
        t: sample times in s, shape (n,), strictly increasing, any spacing.
        u: displacement in m, shape (n,).
        k: spring stiffness k_M in N/m (>= 0).
        c: dashpot viscosity c_M in N·s/m (>= 0); τ_M = c/k.
    Returns:
        F in N, shape (n,), float64 (tensile values not clipped).
    Raises:
        ValueError: as :func:`kv_force`.
    """
    k = _param(k, "k")
    c = _param(c, "c")
    t, u = as_arrays(t, u)
    out = np.empty_like(t)
    code, index = kernel("maxwell_loop")(t, u, k, c, 0.0, out)
    _finish(code, index, t, u)
    return out


def sls_force(t: npt.ArrayLike, u: npt.ArrayLike, k_s: float, k_m: float, c_m: float
              ) -> FloatArray:
    """Standard linear solid force (paper Eqs. st1–st7) at every sample.

    A spring k_s in parallel with a Maxwell element (k_m, c_m): F = k_s u + F_M. Exact for
    the piecewise-linear interpolant; relaxed at t[0] (F = k_s u[0]) with u held before.

    Args:
        t: sample times in s, shape (n,), strictly increasing, any spacing.
        u: displacement in m, shape (n,).
        k_s: stiffness of the parallel spring in N/m (>= 0).
        k_m: stiffness of the Maxwell spring in N/m (>= 0).
        c_m: viscosity of the Maxwell dashpot in N·s/m (>= 0).
    Returns:
        F in N, shape (n,), float64 (tensile values not clipped).
    Raises:
        ValueError: as :func:`kv_force` (parameters named k_s, k_m, c_m).
    """
    k_s = _param(k_s, "k_s")
    k_m = _param(k_m, "k_m")
    c_m = _param(c_m, "c_m")
    t, u = as_arrays(t, u)
    out = np.empty_like(t)
    code, index = kernel("maxwell_loop")(t, u, k_m, c_m, k_s, out)
    _finish(code, index, t, u)
    return out
