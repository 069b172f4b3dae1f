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
    SI, SK  for the current block: ∫ over segment (i−1, i] of (u − r)·e^{λ(α−T_i)} and of
            e^{λ(α−T_i)}
    E       current block: e^{λ(T_i − A)};  previous block: e^{λ(T_i − A)} (≤ 1 for w > 0)
    Q       current block: ∫_A^{T_i} (u − r) e^{λ(α − A)} dα;  previous block: ∫_{T_i}^A (same)
    TD, TE  uniform path: the table e^{λ·TD[k]} = TE[k] of anchor weights by offset k
with λ = w/τ and r = U at the anchor A. ist = [n_knots, p0, c0, j, initialised, n_table]:
p0..c0 is the previous block, c0..n_knots−1 the current one (c0 = anchor), j the knot just
after the current window start, n_table the table's valid entries (dropped on NEED_ROOM).

J_n is affine in the newest displacement u_n (J = α + β u_n): each step first computes α, β from
the history, then obtains u_n (given, for the forward model; solved from the imposed force, for
the inverse) and appends the knot. Both directions run through the one loop ``_advance``; it
is one function (inlined into ``run``) because numba reference-counts array arguments of every
call, which would cost more than the arithmetic. It is inlined three times with constant
flags, so each copy carries only its own branches: the inverse, the forward model on any
grid, and the forward model on a uniform clock. The forward copies leave J in ``out`` and
turn it into the force every ``FORCE_CHUNK`` samples in a pass of their own
(:func:`_write_forces`), whose power loops are compiled per exponent form; with the powers'
branches in the loop it ran about a fifth slower. What the loop carries from one sample to
the next is kept to a few values (the rest lives in memory), so that it fits the registers.

Uniform-step path. A block whose every step h lies within ``_step_tolerance`` of the first,
h0 (a clock t0 + i·dt as recorded: its steps differ by a few ulps of t), takes the per-step
factors from values computed once per block: the segment factors h·ψ(y), h·φ2(y), h·φ1(y)
(y = −λh) and the window start's partial-segment factors (two cached entries) by a first-order
expansion around h0 — the derivatives are y·ψ + φ2, (y − 1)·φ2 + 1 and e^y — whose remainder
(|y| + y²)·δ², δ = |h − h0|/h0, the tolerance keeps below 2⁻⁵⁶; the anchor weights e^{λ(t−A)}
from a table over the offset in the block (rows TD, TE of the state), reused while the exponent
is within 2⁻²⁶ of the tabulated one, with its second-order correction. On an exactly uniform
grid (every step the same double) nothing is expanded and the result is bit for bit the
general path's; on a recorded clock both differ by the rounding of the general path's own
exponents (λ(t − A) carries |w|·2⁻⁵³), i.e. at the level of its round-off.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._blocks import check_block, drop_knots
from ._codes import FORWARD, NEED_ROOM, OK
from ._phi import exp_inline, phi12_psi
from ._powers import fast_pow, powers_into

#: unsigned array indices: numba then omits the wrap-around of negative indices (every index
#: here is >= 0), a fifth of the loop's time
U64 = nb.uint64


@nb.njit(cache=True)
def make_state(cap):
    """Fresh state: knot arrays and the anchor-weight table (8, cap), and the integer state
    ist (see module docstring)."""
    return np.empty((8, cap)), np.zeros(6, dtype=np.int64)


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


#: samples per chunk whose forces the forward loop writes at once (:func:`_write_forces`)
FORCE_CHUNK = 256


@nb.njit(cache=True, error_model="numpy")
def _write_forces(x, out, out_visc, lo, hi, k, a, a_int, a_half, visc_scale, inv_uc, b,
                  b_int, b_half, ua, ub):
    """Turn the memory terms J (m·s, as the forward loop leaves them in out[lo:hi]) into the
    force k u^a + visc_scale (u/u_c)^b J (N; 0 where u <= 0), and its viscous part into
    out_visc[lo:hi] when out_visc is as long as out. x: the displacement (m); ua, ub: scratch
    of at least hi − lo samples for the two powers. A pass of its own, so the powers' loops
    are compiled per exponent form (:func:`models._powers.powers_into`) and the force is the
    same arithmetic as in the loop, to the bit."""
    powers_into(x, lo, hi, 1.0, a, a_int, a_half, ua)
    powers_into(x, lo, hi, inv_uc, b, b_int, b_half, ub)
    want_visc = out_visc.shape[0] == out.shape[0]
    for i in range(lo, hi):
        m = U64(i - lo)
        contact = x[U64(i)] > 0.0
        fv = visc_scale * ub[m] * out[U64(i)] if contact else 0.0
        fe = k * ua[m] if contact else 0.0
        out[U64(i)] = fe + fv
        if want_visc:
            out_visc[U64(i)] = fv


#: Uniform-step path: the largest step deviation allowed, relative to the nominal step (a
#: first-order expansion of the step factors then errs by < 2⁻⁵⁶ relative, see _step_tolerance)
STEP_TOL_MAX = 2.0 ** -20
#: ... and the bound on δ²(|y| + y²) (δ the relative step deviation, y = λh) it keeps
STEP_TOL_CURVE = 2.0 ** -28
#: a table weight e^{λD} is reused for an exponent differing by at most this much
TABLE_TOL = 2.0 ** -26


@nb.njit(cache=True, error_model="numpy")
def _step_tolerance(h0, lam):
    """Largest |h − h0| (s) for which the step factors at h follow from those at h0 to
    round-off by a first-order expansion: its remainder is below (|y| + y²)·δ² with
    y = λh0, δ = |h − h0|/h0, kept under 2⁻⁵⁶ (and δ ≤ 2⁻²⁰)."""
    y = abs(lam * h0)
    curve = y + y * y
    rel = STEP_TOL_MAX
    if curve > 0.0:
        rel = min(rel, STEP_TOL_CURVE / math.sqrt(curve))
    return rel * h0


@nb.njit(cache=True, error_model="numpy")
def _nominal_step(t, start, t_prev, lam):
    """The block's nominal step h0 (s) when every step from ``t_prev`` (the previous sample,
    −inf before the first) through t[start:] lies within :func:`_step_tolerance` of it, else
    0.0 (use the general path). A block of fewer than two steps is not uniform."""
    n = t.shape[0]
    if not math.isfinite(t_prev):
        if n - start < 3:
            return 0.0
        t_prev = t[U64(start)]
        start += 1
    if n - start < 2:
        return 0.0
    h0 = t[U64(start)] - t_prev
    tol = _step_tolerance(h0, lam)
    prev = t_prev
    for i in range(start, n):
        ti = t[U64(i)]
        if abs((ti - prev) - h0) > tol:
            return 0.0
        prev = ti
    return h0


@nb.njit(cache=True, error_model="numpy")
def run(f, ist, t, x, out, out_visc, pf, pi):
    """Validate a block, then advance the model over it.

    pf = [a, k, c, tau, w, b, u_c, u_before, u_start] (floats),
    pi = [a_int, a_half, b_int, b_half, mode, start, uniform_path] (ints; see models._powers
    for the powers; ``uniform_path`` 0 keeps uniform blocks on the general path, for tests;
    without it the uniform path is taken where it applies).
    mode FORWARD: x is displacement (m), out receives the force (N).
    mode INVERSE: x is the imposed force (N), out receives the displacement (m); ``u_start``
    is the displacement the branch continues from before the very first sample.
    out_visc (if as long as out) receives the viscous part of the force.
    Returns (code, index): BAD_VALUE / NOT_INCREASING with the first offending index (nothing
    processed), NEED_ROOM (enlarge the state, call again with start = index), or OK.

    The loop is compiled three times (inlined with constant flags): the inverse, the forward
    on any grid, and the forward on a uniform clock (every step of the block within
    :func:`_step_tolerance` of the first, see the module docstring).
    """
    start = pi[5]
    started = ist[4] == 2
    t_prev = f[0, U64(ist[0] - 1)] if started else -math.inf
    if start == 0:
        code, index = check_block(t, x, t_prev)
        if code != OK:
            return code, index
    if pi[4] != FORWARD:
        return _advance(f, ist, t, x, out, out_visc, pf, pi, False, 0.0)
    lam = pf[4] / pf[3]
    h0 = 0.0
    if pi.shape[0] <= 6 or pi[6] != 0:     # pi[6] = 0 turns the uniform-step path off
        h0 = _nominal_step(t, start, t_prev if start == 0 else t[U64(start - 1)], lam)
    if h0 > 0.0:
        return _advance(f, ist, t, x, out, out_visc, pf, pi, True, h0)
    return _advance(f, ist, t, x, out, out_visc, pf, pi, True, 0.0)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _advance(f, ist, t, x, out, out_visc, pf, pi, forward, h0):
    """The loop of :func:`run` over t[start:] (validated). ``forward``: mode FORWARD (else
    INVERSE); ``h0`` > 0: the nominal step of a uniform block (the step factors, the window
    start's partial-segment factors and the anchor weights e^{λ(t − A)} are then taken from
    values computed once, with a first-order correction), 0: the general path."""
    a, k, c, tau, w, b, u_c, u_before, u_start = (pf[0], pf[1], pf[2], pf[3], pf[4], pf[5],
                                                  pf[6], pf[7], pf[8])
    a_int, a_half, b_int, b_half, start = pi[0], pi[1] != 0, pi[2], pi[3] != 0, pi[5]
    uniform = h0 > 0.0
    n = t.shape[0]
    T, U, SI, SK, E, Q = f[0], f[1], f[2], f[3], f[4], f[5]
    TD, TE = f[6], f[7]         # the table of anchor weights: TE[k] = e^{λ TD[k]}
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
    # uniform path: the step factors at h0 and their derivatives in h (module docstring)
    tol = _step_tolerance(h0, lam) if uniform else 0.0
    y0 = -lam * h0
    f1, f2, fs = phi12_psi(y0)
    c1_0, c2_0, sk_0 = h0 * fs, h0 * f2, h0 * f1
    c1_d, c2_d, sk_d = y0 * fs + f2, (y0 - 1.0) * f2 + 1.0, 1.0 + y0 * f1
    # scratch: the forward path's two powers of a chunk (_write_forces), and two entries A, B
    # of the window start's partial-segment factors (pc = [hp, h ψ, h φ2, their derivatives
    # in h] of A, then of B), kept in memory: as ten loop-carried values they would crowd
    # the registers of the whole loop (that cost 15 % of its time)
    scratch = np.empty(2 * FORCE_CHUNK + 10)
    ua, ub, pc = scratch[:FORCE_CHUNK], scratch[FORCE_CHUNK:2 * FORCE_CHUNK], scratch[-10:]
    pc[0] = pc[5] = -math.inf
    n_tab = ist[5]
    if uniform and n_tab == 0:
        TD[0], TE[0], n_tab = 0.0, 1.0, 1     # offset 0: the anchor itself
    if ist[4] == 0 and n > 0:
        # before t0 the displacement is u_before since forever: knots (t0−τ, ub), (t0, ub)
        p1, p2, ps = phi12_psi(-w)
        T[0], U[0], SI[0], SK[0], E[0], Q[0] = t[0] - tau, u_before, 0.0, 0.0, 1.0, 0.0
        T[1], U[1], SI[1], SK[1], E[1], Q[1] = t[0], u_before, 0.0, tau * p1, ew, 0.0
        ist[0], ist[1], ist[2], ist[3], ist[4] = 2, 0, 0, 1, 1
    nk, p0, c0, j, started = ist[0], ist[1], ist[2], ist[3], ist[4] == 2
    # the newest knot's time, displacement and running sum, carried in registers
    t_last = u_last = q_last = 0.0
    if nk > 0:
        t_last, u_last, q_last = T[U64(nk - 1)], U[U64(nk - 1)], Q[U64(nk - 1)]
    # forward: the loop leaves J in out[done:i], turned into forces a chunk at a time
    done = start
    for i in range(start, n):
        if forward and i - done == FORCE_CHUNK:
            _write_forces(x, out, out_visc, done, i, k, a, a_int, a_half, visc_scale, inv_uc,
                          b, b_int, b_half, ua, ub)
            done = i
        # ---- room for up to two more knots: drop what lies before the previous block
        if nk + 2 > cap:
            nk, c0, j, p0 = drop_knots(f, 6, p0, nk), c0 - p0, j - p0, 0
            if 2 * (nk + 2) > cap:  # more than half full after compaction: grow
                ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
                ist[4] = 2 if started else ist[4]   # the resumed call goes on from u_last
                ist[5] = 0          # the caller's regrowth moves the rows: drop the table
                if forward:
                    _write_forces(x, out, out_visc, done, i, k, a, a_int, a_half, visc_scale,
                                  inv_uc, b, b_int, b_half, ua, ub)
                return NEED_ROOM, i
        last = nk - 1
        ti = t[U64(i)]
        s = ti - tau
        h = ti - t_last
        # ---- affine memory term J = alpha0 + beta * (u_i − uref)
        if s >= t_last:
            case_a = True      # the whole window lies inside the newest segment
            # h == 0 only at the first sample when τ is below the time resolution at t0:
            # then the window holds u_before only, a step at t0
            beta = t2phi2w / h if h > 0.0 else tphi1w
            alpha0 = 0.0
            uref = u_last
            sk = c1 = c2 = en = 0.0
        else:
            case_a = False
            if s >= T[U64(c0)]:
                # close the current block; it becomes the previous one, anchored at T[last]
                dr = u_last - U[U64(c0)]
                inv_e = 1.0 / E[U64(last)]
                E[U64(last)] = 1.0
                Q[U64(last)] = 0.0
                q_last = 0.0
                q = 0.0         # the suffix sum in a register: no store-to-load chain
                for m in range(last - 1, c0 - 1, -1):
                    mu = U64(m)
                    m1 = U64(m + 1)
                    q += (SI[m1] - dr * SK[m1]) * E[m1]
                    Q[mu] = q
                    E[mu] = E[mu] * inv_e
                p0 = c0
                j = c0 + 1
                c0 = last
            r = U[U64(c0)]
            d = ti - T[U64(c0)]
            dh = h - h0
            if uniform and abs(dh) <= tol:
                c1 = c1_0 + dh * c1_d
                c2 = c2_0 + dh * c2_d
                sk = sk_0 + dh * sk_d
            else:
                p1, p2, ps = phi12_psi(-lam * h)
                c1 = h * ps
                c2 = h * p2
                sk = h * p1
            # the anchor weight e^{λ(t − A)}: from the table when its exponent is this one's
            kt = nk - c0
            if uniform and kt < n_tab and abs(lam * (d - TD[U64(kt)])) <= TABLE_TOL:
                xe = lam * (d - TD[U64(kt)])
                te = TE[U64(kt)]
                en = te + te * (xe * (1.0 + 0.5 * xe))
            else:
                en = exp_inline(lam * d)
                if uniform and kt <= n_tab and kt < cap:
                    TD[U64(kt)] = d
                    TE[U64(kt)] = en
                    if kt == n_tab:
                        n_tab += 1
            while T[U64(j)] <= s:
                j += 1
            ju = U64(j)
            jm = U64(j - 1)
            hp = T[ju] - s
            up = U[ju] - (U[ju] - U[jm]) * (hp / (T[ju] - T[jm]))
            # partial segment [s, T_j]: hp ψ(−λ hp) and hp φ2(−λ hp)
            if uniform and abs(hp - pc[0]) <= tol:
                wsp = pc[1] + (hp - pc[0]) * pc[3]
                w2p = pc[2] + (hp - pc[0]) * pc[4]
            elif uniform and abs(hp - pc[5]) <= tol:
                wsp = pc[6] + (hp - pc[5]) * pc[8]
                w2p = pc[7] + (hp - pc[5]) * pc[9]
            else:
                yp = -lam * hp
                g1, g2, gs = phi12_psi(yp)
                wsp = hp * gs
                w2p = hp * g2
                if uniform:   # the new entry becomes A, A becomes B
                    for m in range(5):
                        pc[m + 5] = pc[m]
                    pc[0], pc[1], pc[2] = hp, wsp, w2p
                    pc[3], pc[4] = yp * gs + g2, (yp - 1.0) * g2 + 1.0
            part = ((up - r) * wsp + (U[ju] - r) * w2p) * E[ju] + Q[ju]
            hist = q_last + part + c1 * (u_last - r) * en
            beta = tphi1w - ew * c2
            alpha0 = -(ew / en) * hist
            uref = r
        # ---- the newest displacement
        if forward:
            ui = x[U64(i)]
        else:
            ui = solve_displacement(x[U64(i)], u_last if started else u_start,
                                    alpha0 - beta * uref, beta, k, a, cv, b, a_int, a_half,
                                    b_int, b_half)
        started = True
        # ---- append the knot
        if case_a:
            v = nk
            us = u_last + (ui - u_last) * ((s - t_last) / h) if h > 0.0 else u_last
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
            q_last = Q[nn]
            nk = nn + 1
        else:
            r = U[U64(c0)]
            nu = U64(nk)
            si_n = c1 * (u_last - r) + c2 * (ui - r)
            T[nu] = ti
            U[nu] = ui
            SI[nu] = si_n
            SK[nu] = sk
            E[nu] = en
            q_last = q_last + si_n * en
            Q[nu] = q_last
            nk += 1
        # ---- outputs. J = alpha0 + beta (u − uref): the difference first keeps round-off
        # relative to the variation of u, not to u itself
        t_last, u_last = ti, ui
        if forward:
            out[U64(i)] = alpha0 + beta * (ui - uref)     # the force: _write_forces
        else:
            out[U64(i)] = ui
            if want_visc:
                fv = 0.0
                if ui > 0.0:
                    fv = visc_scale * fast_pow(ui * inv_uc, b, b_int, b_half) * \
                        (alpha0 + beta * (ui - uref))
                out_visc[U64(i)] = fv
    if forward:
        _write_forces(x, out, out_visc, done, n, k, a, a_int, a_half, visc_scale, inv_uc, b,
                      b_int, b_half, ua, ub)
    ist[0], ist[1], ist[2], ist[3] = nk, p0, c0, j
    ist[5] = n_tab
    if started:
        ist[4] = 2
    return OK, n
