"""The φ-functions of exponential integrators, φ1(y) = (e^y − 1)/y and φ2(y) = (e^y − 1 − y)/y²,
plus ψ(y) = φ1(y) − φ2(y) = ∫₀¹ s e^{ys} ds, evaluated to round-off for every real y, and
φ0(y) = e^y itself inlined (:func:`exp_inline`: no call into the C library, whose calling
convention makes the kernels save and reload every live floating-point value around it).

Closed forms cancel at small |y|; there a Taylor series is used (two tiers so the common tiny
arguments cost few terms). Compiled with numba (``cache=True``) and inlined into the kernels;
importing this module imports numba, so Python code calls ``phi12_psi`` through
:func:`models._kernels.kernel` (ahead-of-time compiled when available).
"""
from __future__ import annotations

import math
from decimal import Decimal, localcontext

import numba as nb
import numpy as np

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


# e^y = 2^m · 2^(i/128) · e^r with y = (128 m + i)·ln2/128 + r, |r| <= ln2/256 (Tang's table
# method): 2^(i/128) as a pair hi + lo (106 bits), e^r − 1 by its Taylor series to r^5
# (truncation < 6e-19 relative), 2^m from a table of the normal powers of two.
_EXP_N = 128


def _exp_tables() -> tuple[np.ndarray, np.ndarray, float, float]:
    """(2^(i/128) high parts, low parts, ln2/128 split into a 36-bit head and its tail)."""
    with localcontext() as ctx:
        ctx.prec = 50
        exact = [Decimal(2) ** (Decimal(i) / _EXP_N) for i in range(_EXP_N)]
        hi = np.array([float(v) for v in exact])
        lo = np.array([float(v - Decimal(h)) for v, h in zip(exact, hi)])
        step = Decimal(2).ln() / _EXP_N
    head = math.ldexp(math.floor(math.ldexp(float(step), 42)), -42)   # 36 significant bits
    return hi, lo, head, float(step - Decimal(head))


_EXP_HI, _EXP_LO, _EXP_STEP_HI, _EXP_STEP_LO = _exp_tables()
_EXP_INV_STEP = _EXP_N / math.log(2.0)
#: 2^m for m = −1022 … 1023 (index m + 1022)
_POW2 = np.array([math.ldexp(1.0, m) for m in range(-1022, 1024)])
_ROUNDER = 1.5 * 2.0 ** 52
#: beyond this |y| the C library's exp handles overflow, subnormal results and underflow
_EXP_INLINE_MAX = 700.0


@nb.njit(cache=True, inline="always", error_model="numpy")
def exp_inline(y):
    """e^y for a real y, to < 0.51 ulp (the C library's exp beyond |y| = 700 and for NaN)."""
    if not abs(y) <= _EXP_INLINE_MAX:
        return math.exp(y)
    # round to the nearest integer by adding and removing 1.5·2^52 (no call to floor(),
    # which the ahead-of-time build's generic x86-64 target has no instruction for)
    kf = (y * _EXP_INV_STEP + _ROUNDER) - _ROUNDER
    r = (y - kf * _EXP_STEP_HI) - kf * _EXP_STEP_LO       # kf·head is exact: |kf| < 2^17
    q = r + r * r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0))))
    k = np.int64(kf)
    i = k & (_EXP_N - 1)
    m = (k - i) // _EXP_N
    hi = _EXP_HI[i]
    return (hi + (_EXP_LO[i] + hi * q)) * _POW2[m + 1022]
