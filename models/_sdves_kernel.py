"""Compiled core of the SDVES memory integral (numba, cached). Private: use models.sdves.

The viscous term needs, at every sample time t_n, the window integral

    J_n = ∫_{t_n−τ}^{t_n} (u(t_n) − u(α)) e^{w(α − t_n + τ)/τ} dα

of the piecewise-linear interpolant u. Each segment's integral against an exponential has a
closed form in φ-functions, so J_n is exact up to round-off. To get O(1) work per sample
without the unstable "add the new sample, subtract the one leaving the window" recursion, time
is cut into blocks no longer than about τ and every window is split at the block boundary A:

  * the part inside the current block [A, t_n] is a forward running sum anchored at A,
  * the part in the previous block [t_n − τ, A] is a suffix sum of that block, computed once by
    a backward pass when the block closes, plus the partial segment at the window's start.

Nothing is ever subtracted from a running sum, all exponents stay within ±2|w|, and each sum
is taken relative to the displacement at its block's anchor, so round-off is relative to the
variation of u over about 2τ. A segment longer than τ is cut at t_n − τ by a virtual knot
(the interpolant is unchanged), which also covers τ far below the sample step.

State (all arrays of one capacity ``cap``): per knot i
    T, U    time (s) and displacement (m)
    SI, SK  for the current block: ∫ over segment (i−1, i] of (u − r)·e^{λ(α−T_i)} and of e^{λ(α−T_i)}
    E       current block: e^{λ(T_i − A)};  previous block: e^{λ(T_i − A)} (≤ 1 for w > 0)
    Q       current block: ∫_A^{T_i} (u − r) e^{λ(α − A)} dα;  previous block: ∫_{T_i}^A (same)
with λ = w/τ and r = U at the anchor A. ist = [n_knots, p0, c0, j, initialised]:
p0..c0 is the previous block, c0..n_knots−1 the current one (c0 = anchor), j the knot just
after the current window start.

J_n is affine in the newest displacement u_n (J = α + β u_n): each step first computes α, β from
the history, then obtains u_n (given, for the forward model; solved from the imposed force, for
the inverse) and appends the knot. Both directions run through the one loop in ``run``; it is
written as a single function because numba reference-counts array arguments of every call,
which would cost more than the arithmetic.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._codes import BAD_VALUE, FORWARD, NEED_ROOM, NOT_INCREASING, OK
from ._phi import phi12_psi


@nb.njit(cache=True)
def make_state(cap):
    """Fresh state: knot arrays (6, cap) and the integer state ist (see module docstring)."""
    return np.empty((6, cap)), np.zeros(5, dtype=np.int64)


@nb.njit(cache=True, error_model="numpy")
def fast_pow(x, p, p_int, p_half):
    """x**p for x > 0; repeated multiplication (and one sqrt) when p = p_int + p_half/2."""
    if p_int >= 0:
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


@nb.njit(cache=True, error_model="numpy")
def _residual(u, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half):
    """(G(u) − target, dG/du) for u > 0 with G = k u^a + cv u^b (alpha + beta u)."""
    ua = fast_pow(u, a, a_int, a_half)
    ub = fast_pow(u, b, b_int, b_half)
    j = alpha + beta * u
    g = k * ua + cv * ub * j - target
    dg = (k * a * ua + cv * b * ub * j) / u + cv * ub * beta
    return g, dg


@nb.njit(cache=True, error_model="numpy")
def _refine(lo, glo, hi, ghi, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half):
    """Root of G(u) = target inside the bracket [lo, hi] (glo, ghi of opposite signs) by Newton
    steps kept inside the bracket, falling back to bisection."""
    u = 0.5 * (lo + hi)
    for _ in range(200):
        g, dg = _residual(u, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half)
        if g == 0.0:
            return u
        if (g < 0.0) == (glo < 0.0):
            lo, glo = u, g
        else:
            hi, ghi = u, g
        if hi - lo <= 4e-16 * hi:
            break
        nxt = u - g / dg if dg != 0.0 else 0.5 * (lo + hi)
        if not (lo < nxt < hi) or not math.isfinite(nxt):
            nxt = 0.5 * (lo + hi)
        u = nxt
    return lo if abs(glo) < abs(ghi) else hi


@nb.njit(cache=True, error_model="numpy")
def solve_displacement(target, u_prev, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half):
    """Displacement u >= 0 with SDVES force ``target`` given the affine memory term.

    Rule: follow the root continuous with ``u_prev`` — search from u_prev in the direction the
    residual points, take the first sign change, refine it. From no contact (u_prev <= 0) the
    first positive root is taken. If the search down reaches u = 0 without a sign change the
    packing has detached (only possible for target <= 0, or target below the viscous force at
    first contact when b = 0): return 0.
    """
    if u_prev <= 0.0:
        if target <= 0.0:
            return 0.0
        u = 1e-12
        while True:
            g, dg = _residual(u, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int,
                              b_half)
            if g >= 0.0 or u > 1e6:
                break
            u *= 2.0
        if g < 0.0:
            return u
        lo = 0.5 * u if u > 1e-12 else 0.0
        glo = -target if b > 0.0 else cv * alpha - target
        if lo > 0.0:
            glo, dg = _residual(lo, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int,
                                b_half)
        if glo >= 0.0:
            return 0.0 if lo == 0.0 else lo
        return _refine(lo, glo, u, g, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int,
                       b_half)
    g0, dg0 = _residual(u_prev, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half)
    if g0 == 0.0:
        return u_prev
    step = 1e-6 * u_prev
    if g0 < 0.0:
        lo, glo = u_prev, g0
        for _ in range(400):
            hi = lo + step
            ghi, dg = _residual(hi, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int,
                                b_half)
            if ghi >= 0.0:
                return _refine(lo, glo, hi, ghi, target, alpha, beta, k, a, cv, b, a_int,
                               a_half, b_int, b_half)
            lo, glo = hi, ghi
            step *= 2.0
        return lo
    hi, ghi = u_prev, g0
    for _ in range(400):
        lo = hi - step
        if lo <= 0.0:
            break
        glo, dg = _residual(lo, target, alpha, beta, k, a, cv, b, a_int, a_half, b_int, b_half)
        if glo <= 0.0:
            return _refine(lo, glo, hi, ghi, target, alpha, beta, k, a, cv, b, a_int, a_half,
                           b_int, b_half)
        hi, ghi = lo, glo
        step *= 2.0
    g_zero = -target if b > 0.0 else cv * alpha - target
    if g_zero < 0.0:
        return _refine(0.0, g_zero, hi, ghi, target, alpha, beta, k, a, cv, b, a_int, a_half,
                       b_int, b_half)
    return 0.0


@nb.njit(cache=True, error_model="numpy")
def run(f, ist, t, x, out, out_visc, pf, pi):
    """Validate a block, then advance the model over it.

    pf = [a, k, c, tau, w, b, u_c, u_before, u_start] (floats),
    pi = [a_int, a_half, b_int, b_half, mode, start] (ints; see ``fast_pow`` for the powers).
    mode FORWARD: x is displacement (m), out receives the force (N).
    mode INVERSE: x is the imposed force (N), out receives the displacement (m); ``u_start``
    is the displacement the branch continues from before the very first sample.
    out_visc (if as long as out) receives the viscous part of the force.
    Returns (code, index): BAD_VALUE / NOT_INCREASING with the first offending index (nothing
    processed), NEED_ROOM (enlarge the state, call again with start = index), or OK.
    """
    a, k, c, tau, w, b, u_c, u_before, u_start = (pf[0], pf[1], pf[2], pf[3], pf[4], pf[5],
                                                  pf[6], pf[7], pf[8])
    a_int, a_half, b_int, b_half, mode, start = pi[0], pi[1] != 0, pi[2], pi[3] != 0, pi[4], pi[5]
    n = t.shape[0]
    T, U, SI, SK, E, Q = f[0], f[1], f[2], f[3], f[4], f[5]
    if start == 0:
        prev = T[ist[0] - 1] if ist[4] == 2 else -math.inf
        for i in range(n):
            if not (math.isfinite(t[i]) and math.isfinite(x[i])):
                return BAD_VALUE, i
            if not t[i] > prev:
                return NOT_INCREASING, i
            prev = t[i]
    lam = w / tau
    ew = math.exp(w)
    q1, q2, qs = phi12_psi(w)
    tphi1w = tau * q1
    t2phi2w = tau * tau * q2
    visc_scale = 2.0 * c / (tau * tau)
    inv_uc = 1.0 / u_c
    cv = visc_scale * fast_pow(inv_uc, b, b_int, b_half)
    want_visc = out_visc.shape[0] == out.shape[0]
    cap = f.shape[1]
    if ist[4] == 0 and n > 0:
        # before t0 the displacement is u_before since forever: knots (t0−τ, ub), (t0, ub)
        p1, p2, ps = phi12_psi(-w)
        T[0], U[0], SI[0], SK[0], E[0], Q[0] = t[0] - tau, u_before, 0.0, 0.0, 1.0, 0.0
        T[1], U[1], SI[1], SK[1], E[1], Q[1] = t[0], u_before, 0.0, tau * p1, ew, 0.0
        ist[0], ist[1], ist[2], ist[3], ist[4] = 2, 0, 0, 1, 1
    nk, p0, c0, j, started = ist[0], ist[1], ist[2], ist[3], ist[4] == 2
    for i in range(start, n):
        # ---- room for up to two more knots: drop what lies before the previous block
        if nk + 2 > cap:
            for row in range(6):
                for m in range(nk - p0):
                    f[row, m] = f[row, m + p0]
            nk -= p0
            c0 -= p0
            j -= p0
            p0 = 0
            if 2 * (nk + 2) > cap:  # more than half full after compaction: grow
                ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
                return NEED_ROOM, i
        last = nk - 1
        ti = t[i]
        s = ti - tau
        h = ti - T[last]
        # ---- affine memory term J = alpha0 + beta * (u_i − uref)
        if s >= T[last]:
            case_a = True      # the whole window lies inside the newest segment
            # h == 0 only at the first sample when τ is below the time resolution at t0:
            # then the window holds u_before only, a step at t0
            beta = t2phi2w / h if h > 0.0 else tphi1w
            alpha0 = 0.0
            uref = U[last]
            p1 = c1 = c2 = en = 0.0
        else:
            case_a = False
            if s >= T[c0]:
                # close the current block; it becomes the previous one, anchored at T[last]
                dr = U[last] - U[c0]
                e_last = E[last]
                E[last] = 1.0
                Q[last] = 0.0
                for m in range(last - 1, c0 - 1, -1):
                    Q[m] = Q[m + 1] + (SI[m + 1] - dr * SK[m + 1]) * E[m + 1]
                    E[m] = E[m] / e_last
                p0 = c0
                j = c0 + 1
                c0 = last
            r = U[c0]
            p1, p2, ps = phi12_psi(-lam * h)
            c1 = h * ps
            c2 = h * p2
            en = math.exp(lam * (ti - T[c0]))
            while T[j] <= s:
                j += 1
            hp = T[j] - s
            up = U[j] - (U[j] - U[j - 1]) * (hp / (T[j] - T[j - 1]))
            g1, g2, gs = phi12_psi(-lam * hp)
            part = hp * ((up - r) * gs + (U[j] - r) * g2) * E[j] + Q[j]
            hist = Q[last] + part + c1 * (U[last] - r) * en
            beta = tphi1w - ew * c2
            alpha0 = -(ew / en) * hist
            uref = r
        # ---- the newest displacement
        if mode == FORWARD:
            ui = x[i]
        else:
            ui = solve_displacement(x[i], U[last] if started else u_start,
                                    alpha0 - beta * uref, beta, k, a, cv, b, a_int, a_half,
                                    b_int, b_half)
        started = True
        # ---- append the knot
        if case_a:
            v = nk
            us = U[last] + (ui - U[last]) * ((s - T[last]) / h) if h > 0.0 else U[last]
            T[v], U[v], SI[v], SK[v], E[v], Q[v] = s, us, 0.0, 0.0, 1.0, 0.0
            p0 = c0 = j = v
            h2 = ti - s
            g1, g2, gs = phi12_psi(-lam * h2)
            nn = v + 1
            T[nn] = ti
            U[nn] = ui
            SI[nn] = h2 * g2 * (ui - us)
            SK[nn] = h2 * g1
            E[nn] = math.exp(lam * h2)
            Q[nn] = SI[nn] * E[nn]
            nk = nn + 1
        else:
            r = U[c0]
            T[nk] = ti
            U[nk] = ui
            SI[nk] = c1 * (U[last] - r) + c2 * (ui - r)
            SK[nk] = h * p1
            E[nk] = en
            Q[nk] = Q[last] + SI[nk] * en
            nk += 1
        # ---- outputs
        if ui > 0.0:
            # J = alpha0 + beta (u − uref): the difference first keeps round-off relative to
            # the variation of u, not to u itself
            fv = visc_scale * fast_pow(ui * inv_uc, b, b_int, b_half) * (alpha0 + beta * (ui - uref))
            fe = k * fast_pow(ui, a, a_int, a_half)
        else:
            fv = 0.0
            fe = 0.0
        out[i] = fe + fv if mode == FORWARD else ui
        if want_visc:
            out_visc[i] = fv
    ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
    if started:
        ist[4] = 2
    return OK, n
