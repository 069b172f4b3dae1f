"""Compiled core of the PLM model (numba, cached). Private: use :mod:`models.plm`.

State shared with the caller: ``m`` (modes' memories, m), ``last`` = [t_prev, u_prev,
started], ``pf`` = [a, k, b, u_c]. Every function first checks the whole block (finite values,
strictly increasing times, also against ``last``) and returns (code, index) without touching
the state when a sample is bad, so a stream's state survives a rejected block.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._blocks import check_block
from ._codes import OK


@njit(cache=True)
def _check(t, x, last):
    return check_block(t, x, last[0] if last[2] != 0.0 else -math.inf)


@njit(cache=True)
def _prefactor(u, b, u_c):
    if b == 0.0:
        return 1.0
    return (u / u_c) ** b


@njit(cache=True)
def _step_weights(h, theta, d, q):
    """d_i = 1 − e^{−h/θ_i} (the fraction a mode forgets in the step, from expm1: a slow mode's
    d is tiny and must not be taken as the difference of e^{−h/θ} from 1, which would add a
    systematic error of one ulp every step) and q_i = d_i θ_i / h (h = 0: d = 0, q = 1)."""
    for i in range(theta.shape[0]):
        if h == 0.0:
            d[i] = 0.0
            q[i] = 1.0
        else:
            y = h / theta[i]
            d[i] = -math.expm1(-y)
            q[i] = d[i] / y


@njit(cache=True)
def _affine_memory(g, m, d, q):
    """(A, B) of the memory term A + B (u − u_prev) at the new sample (module docstring)."""
    A = 0.0
    B = 0.0
    for i in range(m.shape[0]):
        A += g[i] * (m[i] - d[i] * m[i])
        B += g[i] * q[i]
    return A, B


@njit(cache=True)
def _advance_memory(m, d, q, du):
    """Each mode's memory after a step of ``du`` (m): m ← m − d m + du q."""
    for i in range(m.shape[0]):
        m[i] += du * q[i] - d[i] * m[i]


@njit(cache=True, inline="always")
def _weights_to(tn, last, theta, d, q, h_done):
    """The step weights d, q (:func:`_step_weights`) of the step from ``last[0]`` to ``tn``
    (s; a zero step for the first sample), kept when the step is ``h_done``'s again (uniform
    sampling); returns the step they are for."""
    h = tn - last[0] if last[2] != 0.0 else 0.0
    if h != h_done:
        _step_weights(h, theta, d, q)
    return h


@njit(cache=True, inline="always")
def _take_step(m, d, q, last, tn, un):
    """Advance the modes' memories ``m`` over the step to (``tn`` s, ``un`` m) with its
    weights d, q, and make it the ``last`` sample."""
    _advance_memory(m, d, q, un - last[1])
    last[0] = tn
    last[1] = un
    last[2] = 1.0


@njit(cache=True)
def forward(t, u, out, m, g, theta, last, pf, contact):
    """Force at every sample of the block (N); updates m and last.

    ``contact`` = 0: the memory follows u as given (force 0 where u <= 0). ``contact`` = 1:
    u is the plate's displacement and the packing cannot pull on it: where the force at the
    plate would be negative — or the plate is at or above the contact point (u <= 0) while
    the packing is still deformed — the packing separates and recovers freely at zero
    force, its deformation the zero-force root continuing the branch (0 once no positive
    root is left), until the plate reaches it again. ``last[1]`` holds the packing's own
    deformation.
    """
    code, index = _check(t, u, last)
    if code != OK:
        return code, index
    a, k, b, u_c = pf[0], pf[1], pf[2], pf[3]
    d, q = np.empty(theta.shape[0]), np.empty(theta.shape[0])
    h_done = -1.0
    for n in range(t.shape[0]):
        if last[2] == 0.0:
            # the first sample's memory was set by the caller
            last[1] = max(u[n], 0.0) if contact != 0 else u[n]
        h_done = _weights_to(t[n], last, theta, d, q, h_done)
        A, B = _affine_memory(g, m, d, q)
        u_prev = last[1]
        un = u[n]
        force = 0.0
        if contact != 0:
            un = max(un, 0.0)
        if un > 0.0:
            force = k * un ** a + _prefactor(un, b, u_c) * (A + B * (un - u_prev))
        if contact != 0 and (force < 0.0 or (un <= 0.0 and u_prev > 0.0)):
            # the plate does not hold the packing: free recovery along the zero-force root
            un = max(_solve(0.0, A, B, u_prev, a, k, b, u_c), un)
            force = 0.0
        _take_step(m, d, q, last, t[n], un)
        out[n] = force
    return OK, 0


@njit(cache=True)
def _residual(u, F, A, B, u_prev, a, k, b, u_c):
    """G(u) = k u^a + (u/u_c)^b (A + B (u − u_prev)) − F and dG/du, for u >= 0."""
    if u <= 0.0:
        pre0 = 1.0 if b == 0.0 else 0.0
        return pre0 * (A - B * u_prev) - F, math.inf
    pre = _prefactor(u, b, u_c)
    mem = A + B * (u - u_prev)
    g = k * u ** a + pre * mem - F
    dg = k * a * u ** (a - 1.0) + pre * B + (b / u) * pre * mem
    return g, dg


@njit(cache=True)
def _bisect_newton(lo, glo, hi, ghi, F, A, B, u_prev, a, k, b, u_c):
    """Root of G in [lo, hi] where G(lo) and G(hi) differ in sign: Newton inside the
    bracket, bisection when Newton leaves it or stalls."""
    x = 0.5 * (lo + hi)
    for _ in range(200):
        gx, dg = _residual(x, F, A, B, u_prev, a, k, b, u_c)
        if gx == 0.0:
            return x
        if (gx < 0.0) == (glo < 0.0):
            lo, glo = x, gx
        else:
            hi = x
        if hi - lo <= 4e-16 * max(abs(hi), abs(lo)):
            break
        xn = x - gx / dg if math.isfinite(dg) and dg != 0.0 else 0.5 * (lo + hi)
        if not (lo < xn < hi):
            xn = 0.5 * (lo + hi)
        x = xn
    return x


@njit(cache=True)
def _solve(F, A, B, u_prev, a, k, b, u_c):
    """Displacement for one sample by the branch rule of :mod:`models.plm`."""
    scale = max(u_prev, u_c * 1e-6)
    if u_prev <= 0.0:
        if F <= 0.0:
            return 0.0
        g0, _ = _residual(0.0, F, A, B, u_prev, a, k, b, u_c)
        if g0 >= 0.0:
            return 0.0
        lo, glo = 0.0, g0
        hi = scale
        for _ in range(2000):
            ghi, _ = _residual(hi, F, A, B, u_prev, a, k, b, u_c)
            if ghi >= 0.0:
                return _bisect_newton(lo, glo, hi, ghi, F, A, B, u_prev, a, k, b, u_c)
            lo, glo = hi, ghi
            hi *= 2.0
        return hi
    r, dr = _residual(u_prev, F, A, B, u_prev, a, k, b, u_c)
    if r == 0.0:
        return u_prev
    step = abs(r / dr) if (math.isfinite(dr) and dr != 0.0) else 1e-3 * u_prev
    step = min(max(step, 1e-12 * u_prev), u_prev)
    if r < 0.0:  # force too small at u_prev: the root lies above
        lo, glo = u_prev, r
        for _ in range(2000):
            hi = lo + step
            ghi, _ = _residual(hi, F, A, B, u_prev, a, k, b, u_c)
            if ghi >= 0.0:
                return _bisect_newton(lo, glo, hi, ghi, F, A, B, u_prev, a, k, b, u_c)
            lo, glo = hi, ghi
            step *= 2.0
        return lo
    hi, ghi = u_prev, r  # force too large at u_prev: search down towards contact loss
    for _ in range(2000):
        lo = hi - step
        if lo <= 0.0:
            g0, _ = _residual(0.0, F, A, B, u_prev, a, k, b, u_c)
            if g0 > 0.0 or (g0 == 0.0 and F <= 0.0):
                return 0.0  # no positive root continues the branch: detached
            return _bisect_newton(0.0, g0, hi, ghi, F, A, B, u_prev, a, k, b, u_c)
        glo, _ = _residual(lo, F, A, B, u_prev, a, k, b, u_c)
        if glo <= 0.0:
            return _bisect_newton(lo, glo, hi, ghi, F, A, B, u_prev, a, k, b, u_c)
        hi, ghi = lo, glo
        step *= 2.0
    return hi


@njit(cache=True)
def inverse(t, F, out, m, g, theta, last, pf):
    """Displacement at every sample of the block (m) under the imposed force F (N)."""
    code, index = _check(t, F, last)
    if code != OK:
        return code, index
    a, k, b, u_c = pf[0], pf[1], pf[2], pf[3]
    d, q = np.empty(theta.shape[0]), np.empty(theta.shape[0])
    h_done = -1.0
    for n in range(t.shape[0]):
        h_done = _weights_to(t[n], last, theta, d, q, h_done)
        A, B = _affine_memory(g, m, d, q)
        un = _solve(F[n], A, B, last[1], a, k, b, u_c)
        _take_step(m, d, q, last, t[n], un)
        out[n] = un
    return OK, 0


@njit(cache=True)
def modes(t, u, out, m, theta, last):
    """The memory of every mode after each sample of the block (``out[n, i]``, m); updates
    m and last. The memory follows u as given (no contact rule), as ``forward`` with
    ``contact`` = 0: the fittable PLM's modes sit on a fixed grid of θ, so their memories do
    not depend on any fitted parameter."""
    code, index = _check(t, u, last)
    if code != OK:
        return code, index
    nm = theta.shape[0]
    d, q = np.empty(nm), np.empty(nm)
    h_done = -1.0
    for n in range(t.shape[0]):
        if last[2] == 0.0:
            last[1] = u[n]
        h_done = _weights_to(t[n], last, theta, d, q, h_done)
        _take_step(m, d, q, last, t[n], u[n])
        for i in range(nm):
            out[n, i] = m[i]
    return OK, 0
