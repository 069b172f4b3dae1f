"""Independent high-precision references for the model tests: mpmath quadrature on the
piecewise-linear interpolant, with the interval split at every knot (no closed forms shared
with the implementation)."""
from __future__ import annotations

import mpmath as mp
import numpy as np


def interpolant(t, u, u_before):
    """u(α) as mpmath function: linear between samples, u_before before t[0]."""
    T = [mp.mpf(float(x)) for x in t]
    U = [mp.mpf(float(x)) for x in u]
    ub = mp.mpf(float(u_before))

    def f(alpha):
        if alpha < T[0]:
            return ub
        i = int(np.searchsorted(t, float(alpha), side="right")) - 1
        i = min(max(i, 0), len(T) - 2)
        return U[i] + (U[i + 1] - U[i]) * (alpha - T[i]) / (T[i + 1] - T[i])

    return T, U, f


def sdves_reference(t, u, params, indices, u_before=None, dps=30):
    """SDVES force at ``indices`` by adaptive mpmath quadrature (split at knots)."""
    mp.mp.dps = dps
    ub = u[0] if u_before is None else u_before
    T, U, f = interpolant(t, u, ub)
    a, k, c, tau, w, b, uc = (mp.mpf(x) for x in (params.a, params.k, params.c, params.tau,
                                                  params.w, params.b, params.u_c))
    out = []
    for n in indices:
        tn, un = T[n], U[n]
        if un <= 0:
            out.append(0.0)
            continue
        lo = tn - tau
        knots = [lo] + [x for x in T[:n] if x > lo] + [tn]
        if T[0] > lo:
            knots = sorted(set(knots + [T[0]]))
        integrand = lambda al: (un - f(al)) * mp.exp(w * (al - tn + tau) / tau)
        J = mp.mpf(0)
        for p, q in zip(knots[:-1], knots[1:]):
            if q > p:
                J += mp.quad(integrand, [p, q])
        F = k * un ** a + 2 * c / tau ** 2 * (un / uc) ** b * J
        out.append(float(F))
    return np.array(out)
