"""Compiled SDVES force with its exact parameter sensitivities (numba, cached). Private: use
:mod:`models.sensitivities`.

With D(s) = u(t) − u(t − s), λ = w/τ and the piecewise-linear interpolant u, the memory term
of :mod:`models._sdves_kernel` is J = e^w K with

    K = ∫₀^τ D(s) e^{−λs} ds,        M = ∫₀^τ D(s) s e^{−λs} ds,

and, differentiating under the integral (the window end moves with τ):

    ∂J/∂w = J − e^w M/τ,      ∂J/∂τ = D(τ) + e^w (w/τ²) M.

So the exact derivatives of the force need one more running quantity, the first moment M,
besides the K the force already needs. It is carried with the same block scheme as the force
kernel (blocks of about τ, a forward sum anchored at the current block's start A, suffix sums
of the previous block, the partial segment at the window start in closed form), with a second
set of sums weighted by (A − α):

    per knot i, segment (i−1, i] with weights relative to its end T_i (y = λh):
        SI = ∫ g e^{λ(α−T_i)} = h [g₀ ψ(−y) + g₁ φ₂(−y)],   SK = ∫ e^{λ(α−T_i)} = h φ₁(−y)
        SM = ∫ g (T_i−α) e^{λ(α−T_i)} = h² [g₀ χ(−y) + g₁ (ψ(−y) − χ(−y))],  SN = h² ψ(−y)
    with g = u − r (r = U at the anchor); cumulative, relative to the anchor A:
        Q = ∫ g e^{λ(α−A)},      R = ∫ g (A − α) e^{λ(α−A)}
    (current block: from A to T_i; previous block: from T_i to A).

Every segment integral is a closed form in φ₁, φ₂, ψ, χ of :mod:`models._phi`, so K, M and
the derivatives are exact for the interpolant up to round-off. Forward direction only.

State: f has rows T, U, SI, SK, E, Q, SM, SN, R; ist as in the force kernel.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._codes import BAD_VALUE, NEED_ROOM, NOT_INCREASING, OK
from ._phi import chi, phi12_psi
from ._sdves_kernel import fast_pow

ROWS = 9
#: Order of the sensitivity columns (SDVESParams' fields).
PARAMS = ("a", "k", "c", "tau", "w", "b", "u_c")


@nb.njit(cache=True)
def make_state(cap):
    """Fresh state: knot arrays (ROWS, cap) and the integer state ist."""
    return np.empty((9, cap)), np.zeros(5, dtype=np.int64)


@nb.njit(cache=True, error_model="numpy")
def run(f, ist, t, x, out, sens, cov, sd, pf, pi):
    """Validate a block of (t, u), then advance: out ← force (N), sens[i, :] ← dF/dθ in the
    order of PARAMS (SI units of F per unit of each parameter), and, when sd is as long as
    out, sd ← √(sᵀ·cov·s) (N), the linearly propagated standard deviation of the force
    (cov: 7×7 in the order of PARAMS).

    pf = [a, k, c, tau, w, b, u_c, u_before], pi = [a_int, a_half, b_int, b_half, 0, start].
    Returns (code, index) like the force kernel's ``run``.
    """
    a, k, c, tau, w, b, u_c, u_before = (pf[0], pf[1], pf[2], pf[3], pf[4], pf[5], pf[6],
                                         pf[7])
    a_int, a_half, b_int, b_half, start = pi[0], pi[1] != 0, pi[2], pi[3] != 0, pi[5]
    n = t.shape[0]
    T, U, SI, SK, E, Q, SM, SN, R = f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]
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
    w1, w2, ws = phi12_psi(-w)
    tphi1 = tau * w1            # ∫₀^τ e^{−λs} ds
    t2psi = tau * tau * ws      # ∫₀^τ s e^{−λs} ds
    t3chi = tau * tau * tau * chi(-w)
    visc_scale = 2.0 * c / (tau * tau)
    inv_uc = 1.0 / u_c
    want_sd = sd.shape[0] == out.shape[0]
    cap = f.shape[1]
    if ist[4] == 0 and n > 0:
        # before t0 the displacement is u_before since forever: knots (t0−τ, ub), (t0, ub)
        T[0], U[0], SI[0], SK[0], E[0], Q[0], SM[0], SN[0], R[0] = (t[0] - tau, u_before, 0.0,
                                                                     0.0, 1.0, 0.0, 0.0, 0.0,
                                                                     0.0)
        T[1], U[1], SI[1], SK[1], E[1], Q[1] = t[0], u_before, 0.0, tau * w1, ew, 0.0
        SM[1], SN[1], R[1] = 0.0, tau * tau * ws, 0.0
        ist[0], ist[1], ist[2], ist[3], ist[4] = 2, 0, 0, 1, 1
    nk, p0, c0, j, started = ist[0], ist[1], ist[2], ist[3], ist[4] == 2
    for i in range(start, n):
        if nk + 2 > cap:
            for row in range(9):
                for m in range(nk - p0):
                    f[row, m] = f[row, m + p0]
            nk -= p0
            c0 -= p0
            j -= p0
            p0 = 0
            if 2 * (nk + 2) > cap:
                ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
                return NEED_ROOM, i
        last = nk - 1
        ti = t[i]
        ui = x[i]
        s = ti - tau
        h = ti - T[last]
        if s >= T[last]:
            # the whole window lies inside the newest segment: D(s) = Δ·s/h
            du = ui - U[last]
            if h > 0.0:
                K = du / h * t2psi
                M = du / h * t3chi
                Dt = du * tau / h
            else:  # τ below the time resolution at t0: a step from u_before
                K = du * tphi1
                M = du * t2psi
                Dt = du
            us = U[last] + (ui - U[last]) * ((s - T[last]) / h) if h > 0.0 else U[last]
            v = nk
            T[v], U[v], SI[v], SK[v], E[v], Q[v], SM[v], SN[v], R[v] = (s, us, 0.0, 0.0, 1.0,
                                                                         0.0, 0.0, 0.0, 0.0)
            p0 = c0 = j = v
            g1, g2, gs = phi12_psi(-w)
            nn = v + 1
            T[nn] = ti
            U[nn] = ui
            SI[nn] = tau * g2 * (ui - us)
            SK[nn] = tau * g1
            SM[nn] = tau * tau * (gs - chi(-w)) * (ui - us)
            SN[nn] = tau * tau * gs
            E[nn] = ew
            Q[nn] = SI[nn] * ew
            R[nn] = ew * (SM[nn] - tau * SI[nn])
            nk = nn + 1
        else:
            if s >= T[c0]:
                # close the current block; it becomes the previous one, anchored at T[last]
                A2 = T[last]
                dr = U[last] - U[c0]
                e_last = E[last]
                E[last] = 1.0
                Q[last] = 0.0
                R[last] = 0.0
                for m in range(last - 1, c0 - 1, -1):
                    si = SI[m + 1] - dr * SK[m + 1]
                    sm = SM[m + 1] - dr * SN[m + 1]
                    Q[m] = Q[m + 1] + si * E[m + 1]
                    R[m] = R[m + 1] + ((A2 - T[m + 1]) * si + sm) * E[m + 1]
                    E[m] = E[m] / e_last
                p0 = c0
                j = c0 + 1
                c0 = last
            A = T[c0]
            r = U[c0]
            y = lam * h
            p1, p2, ps = phi12_psi(-y)
            cx = chi(-y)
            en = math.exp(lam * (ti - A))
            g0 = U[last] - r
            gn = ui - r
            si_new = h * (g0 * ps + gn * p2)
            sm_new = h * h * (g0 * cx + gn * (ps - cx))
            while T[j] <= s:
                j += 1
            hp = T[j] - s
            up = U[j] - (U[j] - U[j - 1]) * (hp / (T[j] - T[j - 1]))
            yp = lam * hp
            q1, q2, qs = phi12_psi(-yp)
            qx = chi(-yp)
            gp0 = up - r
            gp1 = U[j] - r
            si_p = hp * (gp0 * qs + gp1 * q2)
            sm_p = hp * hp * (gp0 * qx + gp1 * (qs - qx))
            S0 = si_p * E[j] + Q[j] + Q[last] + en * si_new
            S1 = (E[j] * ((A - T[j]) * si_p + sm_p) + R[j] + R[last]
                  + en * ((A - ti) * si_new + sm_new))
            K = gn * tphi1 - S0 / en
            M = gn * t2psi - ((ti - A) * S0 + S1) / en
            Dt = ui - up
            T[nk] = ti
            U[nk] = ui
            SI[nk] = si_new
            SK[nk] = h * p1
            SM[nk] = sm_new
            SN[nk] = h * h * ps
            E[nk] = en
            Q[nk] = Q[last] + si_new * en
            R[nk] = R[last] + ((A - ti) * si_new + sm_new) * en
            nk += 1
        started = True
        # ---- force and its derivatives
        if ui > 0.0:
            ua = fast_pow(ui, a, a_int, a_half)
            pv = (2.0 / (tau * tau)) * fast_pow(ui * inv_uc, b, b_int, b_half)
            J = ew * K
            fe = k * ua
            fv = c * pv * J
            out[i] = fe + fv
            sens[i, 0] = fe * math.log(ui)
            sens[i, 1] = ua
            sens[i, 2] = pv * J
            sens[i, 3] = c * pv * (Dt + ew * (w / (tau * tau)) * M) - 2.0 * fv / tau
            sens[i, 4] = c * pv * (J - ew * M / tau)
            sens[i, 5] = fv * math.log(ui * inv_uc) if fv != 0.0 else 0.0
            sens[i, 6] = -b * fv * inv_uc
        else:
            out[i] = 0.0
            for q in range(7):
                sens[i, q] = 0.0
        if want_sd:
            var = 0.0
            for p in range(7):
                sp = sens[i, p]
                if sp != 0.0:
                    acc = 0.0
                    for q in range(7):
                        acc += cov[p, q] * sens[i, q]
                    var += sp * acc
            sd[i] = math.sqrt(var) if var > 0.0 else 0.0
    ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
    if started:
        ist[4] = 2
    return OK, n
