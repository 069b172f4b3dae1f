"""The φ-functions of exponential integrators, φ1(y) = (e^y − 1)/y and φ2(y) = (e^y − 1 − y)/y²,
plus ψ(y) = φ1(y) − φ2(y) = ∫₀¹ s e^{ys} ds, evaluated to round-off for every real y.

Closed forms cancel at small |y|; there a Taylor series is used (two tiers so the common tiny
arguments cost few terms). Compiled with numba (``cache=True``) and inlined into the kernels;
importing this module imports numba, so Python code calls ``phi12_psi`` through
:func:`models._kernels.kernel` (ahead-of-time compiled when available).
"""
from __future__ import annotations

import math

import numba as nb

# φ2(y) = Σ_k y^k / (k+2)!  — coefficients for k = 0..11
_C = tuple(1.0 / math.factorial(k + 2) for k in range(12))


@nb.njit(cache=True, inline="always", error_model="numpy")
def phi12_psi(y):
    """Return (φ1(y), φ2(y), ψ(y)) for a real y (|y| up to ~700 before e^y overflows)."""
    ay = abs(y)
    if ay < 0.02:
        # 7 terms: truncation < 4e-18 relative
        p2 = _C[0] + y * (_C[1] + y * (_C[2] + y * (_C[3] + y * (_C[4] + y * (_C[5]
             + y * _C[6])))))
    elif ay < 0.2:
        # 12 terms: truncation < 4e-18 relative
        p2 = _C[0] + y * (_C[1] + y * (_C[2] + y * (_C[3] + y * (_C[4] + y * (_C[5]
             + y * (_C[6] + y * (_C[7] + y * (_C[8] + y * (_C[9] + y * (_C[10]
             + y * _C[11]))))))))))
    else:
        em = math.expm1(y)
        ey = em + 1.0
        p1 = em / y
        p2 = (em - y) / (y * y)
        ps = (1.0 + ey * (y - 1.0)) / (y * y)
        return p1, p2, ps
    p1 = 1.0 + y * p2
    ps = 1.0 + (y - 1.0) * p2
    return p1, p2, ps


# χ(y) = Σ_k y^k / (k! (k+3))  — coefficients for k = 0..27
_X = tuple(1.0 / (math.factorial(k) * (k + 3)) for k in range(28))


@nb.njit(cache=True, inline="always", error_model="numpy")
def chi(y):
    """χ(y) = ∫₀¹ s² e^{ys} ds = (e^y (y² − 2y + 2) − 2)/y³ (1/3 at y = 0), to round-off.

    The closed form cancels for |y| < 2; there the Taylor series is summed (11 terms below
    |y| = 0.1, 28 terms below 2: truncation < 1e-17 relative)."""
    ay = abs(y)
    if ay < 0.1:
        r = _X[10]
        for k in range(9, -1, -1):
            r = _X[k] + y * r
        return r
    if ay < 2.0:
        r = _X[27]
        for k in range(26, -1, -1):
            r = _X[k] + y * r
        return r
    return (math.exp(y) * (y * y - 2.0 * y + 2.0) - 2.0) / (y * y * y)
