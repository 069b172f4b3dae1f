"""Powers u^p of the SDVES force laws (numba, cached). Private: used by the model kernels.

The exponents a and b of the paper are multiples of 1/2 (Table II: 2, 2.5, 3, 4), for which
repeated multiplication and one square root are exact to an ulp or two and far cheaper than
``exp(p·log u)``. The caller passes the exponent's form as ``p_int``, ``p_half``
(p = p_int + p_half/2; ``p_int`` −1 for any other p, see ``models.sdves._power_form``).

:func:`fast_pow` is one power; :func:`powers_into` the powers of a chunk of samples, with the
form dispatched once per chunk, so that the loop for each common form is compiled with its
exponent as a constant (it vectorises; the same arithmetic as :func:`fast_pow`, to the bit).
"""
from __future__ import annotations

import math

import numba as nb

#: unsigned array indices (every index here is >= 0): numba omits the negative-index wrap
U64 = nb.uint64


@nb.njit(cache=True, error_model="numpy", inline="always")
def _small_power(x, n):
    """x**n for n = 0 … 4, multiplied in the order :func:`fast_pow` multiplies."""
    if n == 0:
        return 1.0
    if n == 1:
        return x
    if n == 2:
        return x * x
    if n == 3:
        return x * (x * x)
    x2 = x * x
    return x2 * x2


@nb.njit(cache=True, error_model="numpy")
def fast_pow(x, p, p_int, p_half):
    """x**p for x > 0; repeated multiplication (and one sqrt) when p = p_int + p_half/2."""
    if p_int >= 0:
        if p_int <= 4:
            r = _small_power(x, p_int)
            return r * math.sqrt(x) if p_half else r
        r = 1.0
        base = x
        n = p_int
        while n > 0:
            if n & 1:
                r *= base
            base *= base
            n >>= 1
        if p_half:
            r *= math.sqrt(x)
        return r
    return math.exp(p * math.log(x))


@nb.njit(cache=True, error_model="numpy", inline="always")
def _small_powers_into(x, lo, hi, scale, n, half, dst):
    """dst[i − lo] = (scale·x[i])**(n + half/2) for lo <= i < hi; n, half constants where
    this is inlined, so the loop carries no branch."""
    for i in range(lo, hi):
        y = x[U64(i)] * scale
        r = _small_power(y, n)
        dst[U64(i - lo)] = r * math.sqrt(y) if half else r


@nb.njit(cache=True, error_model="numpy")
def powers_into(x, lo, hi, scale, p, p_int, p_half, dst):
    """dst[i − lo] = (scale·x[i])**p for lo <= i < hi, equal to the bit to
    ``fast_pow(scale·x[i], p, p_int, p_half)`` where scale·x[i] > 0 (elsewhere any value:
    the caller discards it). x: shape (>= hi,); dst: shape (>= hi − lo,)."""
    if p_int == 0:
        if p_half:
            _small_powers_into(x, lo, hi, scale, 0, True, dst)
        else:
            _small_powers_into(x, lo, hi, scale, 0, False, dst)
    elif p_int == 1:
        if p_half:
            _small_powers_into(x, lo, hi, scale, 1, True, dst)
        else:
            _small_powers_into(x, lo, hi, scale, 1, False, dst)
    elif p_int == 2:
        if p_half:
            _small_powers_into(x, lo, hi, scale, 2, True, dst)
        else:
            _small_powers_into(x, lo, hi, scale, 2, False, dst)
    elif p_int == 3:
        if p_half:
            _small_powers_into(x, lo, hi, scale, 3, True, dst)
        else:
            _small_powers_into(x, lo, hi, scale, 3, False, dst)
    elif p_int == 4:
        if p_half:
            _small_powers_into(x, lo, hi, scale, 4, True, dst)
        else:
            _small_powers_into(x, lo, hi, scale, 4, False, dst)
    else:
        for i in range(lo, hi):
            y = x[U64(i)] * scale
            dst[U64(i - lo)] = fast_pow(y, p, p_int, p_half) if y > 0.0 else 0.0
