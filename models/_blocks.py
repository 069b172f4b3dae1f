"""Compiled helpers the model kernels share (numba, cached; inlined where they are called).
Private: used by :mod:`models._sdves_kernel`, :mod:`models._sens_kernel` and
:mod:`models._plm_kernel`."""
from __future__ import annotations

import math

import numba as nb

from ._codes import BAD_VALUE, NOT_INCREASING, OK


@nb.njit(cache=True, inline="always")
def check_block(t, x, prev):
    """(code, index) of the first bad sample of a block — BAD_VALUE for a NaN or infinite
    t[i] or x[i], NOT_INCREASING for a t[i] not after the one before it (``prev`` s before
    t[0]: the stream's previous sample, −inf for none) — or (OK, 0). t, x: shape (n,)."""
    for i in range(t.shape[0]):
        ti = t[i]
        if not (math.isfinite(ti) and math.isfinite(x[i])):
            return BAD_VALUE, i
        if not ti > prev:
            return NOT_INCREASING, i
        prev = ti
    return OK, 0


@nb.njit(cache=True, inline="always")
def drop_knots(f, rows, p0, nk):
    """Move knots p0 .. nk−1 of rows 0 .. rows−1 of the knot state ``f`` (rows, cap) to the
    front (what lies before knot p0 is no longer needed); the number of knots left."""
    for row in range(rows):
        for m in range(nk - p0):
            f[row, m] = f[row, m + p0]
    return nk - p0
