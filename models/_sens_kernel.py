"""Compiled SDVES force with its exact parameter sensitivities, and the inverse (displacement
from an imposed force) with the exact sensitivities of its displacement (numba, cached).
Private: use :mod:`models.sensitivities`.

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
the derivatives are exact for the interpolant up to round-off.

Inverse (mode INVERSE). K is affine in the newest displacement, K = K_h + β_K (u_n − r), so
each step solves the scalar equation G(u_n; θ) = k u_n^a + c p(u_n) e^w K = F_n,
p(u) = 2/τ² (u/u_c)^b, with the force kernel's branch rule (``solve_displacement``). The
displacement's sensitivity v_n = du_n/dθ follows from the implicit function theorem applied to
this discrete equation, with the history u_1..u_{n−1} itself depending on θ:

    0 = dF_n/dθ = ∂F_n/∂θ|_u + G'(u_n) v_n + c p(u_n) J_h[v],
    v_n = −(∂F_n/∂θ|_u + c p(u_n) J_h[v]) / G'(u_n),

where ∂F_n/∂θ|_u are the forward sensitivities above at u_n, G' = ∂G/∂u_n (history fixed,
the solver's derivative) and J_h[v] the memory integral of the trace of v (J is linear in the
trace) with its newest value set to 0 — the memory's sensitivity. v before the first sample is
0 (u_before does not depend on θ). Each of the 7 traces v_p is carried by the same block
scheme with three rows of its own (V, SIV, QV: its values, segment integrals and cumulative
sums; the weights SK, E are the displacement's). Where u_n = 0 (no contact, detached) the
solution is pinned at 0 and v_n = 0; where G' is infinite (a < 1 at u → 0) v_n = 0; at a fold
of the branch (G' = 0, the root vanishes) the derivative does not exist and v_n is NaN.

State: f has rows T, U, SI, SK, E, Q, SM, SN, R (SENS_ROWS of :mod:`models._codes`), and for
the inverse 3 more per parameter (SENS_ROWS_INVERSE); ist as in the force kernel.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._blocks import check_block, drop_knots
from ._codes import (
    BAD_VALUE,
    FORWARD,
    INVERSE,
    NEED_ROOM,
    NOT_INCREASING,
    OK,
    SENS_ROWS,
    SENS_ROWS_INVERSE,
)
from ._phi import chi, phi12_psi
from ._powers import fast_pow
from ._sdves_kernel import solve_displacement

#: Order of the sensitivity columns (SDVESParams' fields).
PARAMS = ("a", "k", "c", "tau", "w", "b", "u_c")

__all__ = ["SENS_ROWS", "SENS_ROWS_INVERSE", "PARAMS", "FORWARD", "INVERSE", "OK", "BAD_VALUE",
           "NOT_INCREASING", "NEED_ROOM", "make_state", "run"]


@nb.njit(cache=True)
def make_state(cap, rows):
    """Fresh state: knot arrays (rows, cap) (SENS_ROWS forward, SENS_ROWS_INVERSE inverse)
    and the integer state ist."""
    return np.empty((rows, cap)), np.zeros(5, dtype=np.int64)


@nb.njit(cache=True, error_model="numpy")
def run(f, ist, t, x, out, sens, cov, sd, pf, pi):
    """Validate a block, then advance.

    mode FORWARD (pi[4]): x is the displacement (m); out ← force (N), sens[i, :] ← ∂F/∂θ in
    the order of PARAMS (N per SI unit of each parameter).
    mode INVERSE: x is the imposed force (N); out ← displacement (m), sens[i, :] ← du/dθ
    (m per SI unit of each parameter); ``u_start`` is where the branch continues from
    before the very first sample; f must have SENS_ROWS_INVERSE rows.
    When sd is as long as out, sd ← √(sᵀ·cov·s) (N or m), the linearly propagated standard
    deviation of the output (cov: 7×7 in the order of PARAMS).

    pf = [a, k, c, tau, w, b, u_c, u_before, u_start],
    pi = [a_int, a_half, b_int, b_half, mode, start].
    Returns (code, index) like the force kernel's ``run``.
    """
    a, k, c, tau, w, b, u_c, u_before, u_start = (pf[0], pf[1], pf[2], pf[3], pf[4], pf[5],
                                                  pf[6], pf[7], pf[8])
    a_int, a_half, b_int, b_half, start = pi[0], pi[1] != 0, pi[2], pi[3] != 0, pi[5]
    inverse = pi[4] == INVERSE
    n = t.shape[0]
    rows = f.shape[0]
    T, U, SI, SK, E, Q, SM, SN, R = f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]
    if start == 0:
        code, index = check_block(t, x, T[ist[0] - 1] if ist[4] == 2 else -math.inf)
        if code != OK:
            return code, index
    lam = w / tau
    ew = math.exp(w)
    w1, w2, ws = phi12_psi(-w)
    tphi1 = tau * w1            # ∫₀^τ e^{−λs} ds
    t2psi = tau * tau * ws      # ∫₀^τ s e^{−λs} ds
    t3chi = tau * tau * tau * chi(-w)
    inv_uc = 1.0 / u_c
    cv = 2.0 * c / (tau * tau) * fast_pow(inv_uc, b, b_int, b_half)  # the solver's c p(u)/u^b
    want_sd = sd.shape[0] == out.shape[0]
    cap = f.shape[1]
    sF = np.empty(7)            # ∂F/∂θ|_u at the current sample
    jh = np.empty(7)            # inverse: J_h[v_p], the memory of each v_p at v_n = 0
    dv = np.empty(7)            # inverse: re-anchoring of each v_p when a block closes
    if ist[4] == 0 and n > 0:
        # before t0 the displacement is u_before since forever: knots (t0−τ, ub), (t0, ub)
        T[0], U[0], SI[0], SK[0], E[0], Q[0], SM[0], SN[0], R[0] = (t[0] - tau, u_before, 0.0,
                                                                     0.0, 1.0, 0.0, 0.0, 0.0,
                                                                     0.0)
        T[1], U[1], SI[1], SK[1], E[1], Q[1] = t[0], u_before, 0.0, tau * w1, ew, 0.0
        SM[1], SN[1], R[1] = 0.0, tau * tau * ws, 0.0
        for row in range(SENS_ROWS, rows):   # v = 0 before the first sample
            f[row, 0] = 0.0
            f[row, 1] = 0.0
        ist[0], ist[1], ist[2], ist[3], ist[4] = 2, 0, 0, 1, 1
    nk, p0, c0, j, started = ist[0], ist[1], ist[2], ist[3], ist[4] == 2
    for i in range(start, n):
        if nk + 2 > cap:
            nk, c0, j, p0 = drop_knots(f, rows, p0, nk), c0 - p0, j - p0, 0
            if 2 * (nk + 2) > cap:
                ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
                ist[4] = 2 if started else ist[4]   # the resumed call goes on from U[last]
                return NEED_ROOM, i
        last = nk - 1
        ti = t[i]
        s = ti - tau
        h = ti - T[last]
        # ---- the history: K = Kh + bK (u_n − r), and J_h of every v trace
        case_a = s >= T[last]
        if case_a:
            # the whole window lies inside the newest segment: D(s) = Δ·s/h
            # (h == 0: τ below the time resolution at t0, a step from u_before)
            bK = t2psi / h if h > 0.0 else tphi1
            Kh = 0.0
            r = U[last]
            frac = (s - T[last]) / h if h > 0.0 else 0.0
            en = p1 = p2 = ps = cx = hp = qs = q2 = qx = 0.0
            A = g0 = up = si_p = sm_p = hist = 0.0
            if inverse:
                for p in range(7):
                    jh[p] = -ew * bK * f[SENS_ROWS + 3 * p, last]
        else:
            if s >= T[c0]:
                # close the current block; it becomes the previous one, anchored at T[last]
                A2 = T[last]
                dr = U[last] - U[c0]
                e_last = E[last]
                E[last] = 1.0
                Q[last] = 0.0
                R[last] = 0.0
                if inverse:
                    for p in range(7):
                        base = SENS_ROWS + 3 * p
                        dv[p] = f[base, last] - f[base, c0]
                        f[base + 2, last] = 0.0
                for m in range(last - 1, c0 - 1, -1):
                    si = SI[m + 1] - dr * SK[m + 1]
                    sm = SM[m + 1] - dr * SN[m + 1]
                    Q[m] = Q[m + 1] + si * E[m + 1]
                    R[m] = R[m + 1] + ((A2 - T[m + 1]) * si + sm) * E[m + 1]
                    if inverse:
                        for p in range(7):
                            base = SENS_ROWS + 3 * p
                            f[base + 2, m] = (f[base + 2, m + 1]
                                              + (f[base + 1, m + 1] - dv[p] * SK[m + 1])
                                              * E[m + 1])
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
            while T[j] <= s:
                j += 1
            hp = T[j] - s
            frac = hp / (T[j] - T[j - 1])
            up = U[j] - (U[j] - U[j - 1]) * frac
            _, q2, qs = phi12_psi(-lam * hp)
            qx = chi(-lam * hp)
            gp0 = up - r
            gp1 = U[j] - r
            si_p = hp * (gp0 * qs + gp1 * q2)
            sm_p = hp * hp * (gp0 * qx + gp1 * (qs - qx))
            hist = si_p * E[j] + Q[j] + Q[last]
            bK = tphi1 - h * p2
            Kh = -hist / en - h * g0 * ps
            if inverse:
                for p in range(7):
                    base = SENS_ROWS + 3 * p
                    rv = f[base, c0]
                    vp = f[base, j] - (f[base, j] - f[base, j - 1]) * frac
                    histv = (hp * ((vp - rv) * qs + (f[base, j] - rv) * q2) * E[j]
                             + f[base + 2, j] + f[base + 2, last])
                    jh[p] = ew * (-histv / en - h * (f[base, last] - rv) * ps - bK * rv)
        # ---- the newest displacement
        if inverse:
            ui = solve_displacement(x[i], U[last] if started else u_start, ew * (Kh - bK * r),
                                    ew * bK, k, a, cv, b, a_int, a_half, b_int, b_half)
        else:
            ui = x[i]
        # ---- K, M, D(τ) and the new knot(s)
        if case_a:
            du = ui - U[last]
            K = bK * du
            if h > 0.0:
                M = du / h * t3chi
                Dt = du * tau / h
            else:
                M = du * t2psi
                Dt = du
            us = U[last] + (ui - U[last]) * frac if h > 0.0 else U[last]
            v = nk
            T[v], U[v], SI[v], SK[v], E[v], Q[v], SM[v], SN[v], R[v] = (s, us, 0.0, 0.0, 1.0,
                                                                         0.0, 0.0, 0.0, 0.0)
            p0 = c0 = j = v
            nn = v + 1
            T[nn] = ti
            U[nn] = ui
            SI[nn] = tau * w2 * (ui - us)
            SK[nn] = tau * w1
            SM[nn] = tau * tau * (ws - chi(-w)) * (ui - us)
            SN[nn] = tau * tau * ws
            E[nn] = ew
            Q[nn] = SI[nn] * ew
            R[nn] = ew * (SM[nn] - tau * SI[nn])
            nk = nn + 1
        else:
            gn = ui - r
            si_new = h * (g0 * ps + gn * p2)
            sm_new = h * h * (g0 * cx + gn * (ps - cx))
            S0 = hist + en * si_new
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
        # ---- force and its derivatives at fixed u
        dg = 0.0
        if ui > 0.0:
            ua = fast_pow(ui, a, a_int, a_half)
            pv = (2.0 / (tau * tau)) * fast_pow(ui * inv_uc, b, b_int, b_half)
            J = ew * K
            fe = k * ua
            fv = c * pv * J
            out[i] = fe + fv
            sF[0] = fe * math.log(ui)
            sF[1] = ua
            sF[2] = pv * J
            sF[3] = c * pv * (Dt + ew * (w / (tau * tau)) * M) - 2.0 * fv / tau
            sF[4] = c * pv * (J - ew * M / tau)
            sF[5] = fv * math.log(ui * inv_uc) if fv != 0.0 else 0.0
            sF[6] = -b * fv * inv_uc
            dg = (a * fe + b * fv) / ui + c * pv * ew * bK    # ∂G/∂u_n, history fixed
        else:
            out[i] = 0.0
            pv = 0.0
            for q in range(7):
                sF[q] = 0.0
        if not inverse:
            for q in range(7):
                sens[i, q] = sF[q]
        else:
            out[i] = ui
            # ---- the displacement's sensitivities (implicit function theorem), new knots
            for p in range(7):
                if ui <= 0.0 or dg == math.inf:
                    vn = 0.0
                elif dg > 0.0:
                    vn = -(sF[p] + c * pv * jh[p]) / dg
                else:
                    vn = math.nan   # a fold: the root vanishes, no derivative
                sens[i, p] = vn
                base = SENS_ROWS + 3 * p
                if case_a:
                    vl = f[base, last]
                    vs = vl + (vn - vl) * frac if h > 0.0 else vl
                    f[base, nk - 2], f[base + 1, nk - 2], f[base + 2, nk - 2] = vs, 0.0, 0.0
                    f[base, nk - 1] = vn
                    f[base + 1, nk - 1] = tau * w2 * (vn - vs)
                    f[base + 2, nk - 1] = f[base + 1, nk - 1] * ew
                else:
                    rv = f[base, c0]
                    siv = h * ((f[base, last] - rv) * ps + (vn - rv) * p2)
                    f[base, nk - 1] = vn
                    f[base + 1, nk - 1] = siv
                    f[base + 2, nk - 1] = f[base + 2, last] + siv * en
        if want_sd:
            var = 0.0
            for p in range(7):
                sp = sens[i, p]
                if sp != 0.0:
                    acc = 0.0
                    for q in range(7):
                        acc += cov[p, q] * sens[i, q]
                    var += sp * acc
            if var > 0.0:
                sd[i] = math.sqrt(var)
            else:
                sd[i] = 0.0 if var <= 0.0 else math.nan   # NaN from a fold stays NaN
    ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
    if started:
        ist[4] = 2
    return OK, n
