"""Independent high-precision references for the model tests.

The SDVES memory integral

    J(t_n) = ∫_{t_n−τ}^{t_n} (u(t_n) − u(α)) e^{w(α − t_n + τ)/τ} dα

is evaluated by mpmath quadrature directly on the piecewise-linear interpolant of the samples
(u_before held before t[0]), with the interval split at every knot and at the window start.
Nothing here uses the implementation's closed forms (φ-functions, block sums): the integrand
is evaluated pointwise, exactly as written in Eq. (N3).

Two quadrature rules are available:

* ``method="gauss"`` (default): Gauss–Legendre on every piece with the node count chosen from
  the rule's error bound for (linear)·exp on that piece, pieces longer than 2/|λ| subdivided
  (λ = w/τ). The node count keeps the rule's error bound below 10^-(dps+2) of the piece's
  scale h·max|u(t_n) − u|·max e^{λ(α−t_n+τ)}; this is the fast reference. (The exponential
  is still evaluated at every node, factored as e^{λ(mid−lo)}·e^{λ·half·x}.)
* ``method="quad"``: mpmath's adaptive ``mp.quad`` (tanh–sinh) on every piece; slow, used to
  cross-check the Gauss rule in the tests.

All inputs are converted exactly from float64 (no rounding of t − τ etc.).
"""
from __future__ import annotations

import hashlib
import math

import mpmath as mp
import numpy as np

_NODES: dict[tuple[int, int], tuple[list, list]] = {}
_CACHE: dict[tuple, object] = {}   # J per (trace digest, τ, w, u_before, dps, method, n)
_NMAX = 24


def _legendre(n: int, x):
    """(P_n(x), P_n'(x)) by the three-term recurrence."""
    p0, p1 = mp.mpf(1), x
    for k in range(2, n + 1):
        p0, p1 = p1, ((2 * k - 1) * x * p1 - (k - 1) * p0) / k
    return p1, n * (x * p1 - p0) / (x * x - 1)


def _gauss_legendre(n: int, dps: int):
    """Nodes and weights of the n-point Gauss–Legendre rule on [−1, 1] at ``dps`` digits
    (Newton on P_n from NumPy's float64 nodes)."""
    key = (n, dps)
    if key not in _NODES:
        xs, ws = [], []
        with mp.workdps(dps + 10):
            eps = mp.mpf(10) ** (-(dps + 8))
            for x0 in np.polynomial.legendre.leggauss(n)[0]:
                x = mp.mpf(float(x0))
                for _ in range(100):
                    p, dp = _legendre(n, x)
                    dx = p / dp
                    x -= dx
                    if abs(dx) < eps:
                        break
                p, dp = _legendre(n, x)
                xs.append(x)
                ws.append(2 / ((1 - x * x) * dp * dp))
        _NODES[key] = (xs, ws)
    return _NODES[key]


def _error_constant(n: int) -> float:
    """Gauss–Legendre error constant: ∫ f − Q_n f = C_n h^{2n+1} f^{(2n)}(ξ)."""
    return math.factorial(n) ** 4 / ((2 * n + 1) * math.factorial(2 * n) ** 3)


def _nodes_for(z: float, dps: int) -> int:
    """Smallest n whose error bound for (A + Bx)e^{λx} on a piece with |λ|h = z ≤ 2 is below
    10^-(dps+2) relative to h·max|A + Bx|·e^{z} (the 4n·z^{2n−1} term covers the slope)."""
    target = 10.0 ** (-(dps + 2))
    for n in range(1, _NMAX + 1):
        c = _error_constant(n)
        bound = c * (z ** (2 * n) + 4 * n * z ** (2 * n - 1)) * math.exp(z) if z > 0 else 0.0
        if bound < target:
            return n
    return _NMAX


class _Trace:
    """Piecewise-linear interpolant of (t, u) with u_before before t[0], evaluated in mpmath.

    Samples are converted (exactly) to mpf on demand, so long traces cost only what the
    windows asked for touch."""

    def __init__(self, t, u, u_before):
        self.t = np.ascontiguousarray(t, dtype=float)
        self.u = np.ascontiguousarray(u, dtype=float)
        self.ub = mp.mpf(float(u_before))
        self._T: dict[int, object] = {}
        self._U: dict[int, object] = {}

    def T(self, i):
        v = self._T.get(i)
        if v is None:
            v = self._T[i] = mp.mpf(float(self.t[i]))
        return v

    def U(self, i):
        v = self._U.get(i)
        if v is None:
            v = self._U[i] = mp.mpf(float(self.u[i]))
        return v

    def segment(self, alpha):
        """i with T(i) <= alpha < T(i+1) (clamped to 0 .. n−2), exact comparisons."""
        n = len(self.t)
        i = int(np.searchsorted(self.t, float(alpha), side="right")) - 1
        i = min(max(i, 0), n - 2)
        while i > 0 and alpha < self.T(i):
            i -= 1
        while i < n - 2 and alpha >= self.T(i + 1):
            i += 1
        return i

    def __call__(self, alpha):
        """u(α): u_before for α < t[0], linear between samples, u[-1] after the last one."""
        if alpha < self.T(0):
            return self.ub
        if len(self.t) == 1 or alpha >= self.T(len(self.t) - 1):
            return self.U(len(self.t) - 1)
        i = self.segment(alpha)
        T0, T1, U0, U1 = self.T(i), self.T(i + 1), self.U(i), self.U(i + 1)
        return U0 + (U1 - U0) * (alpha - T0) / (T1 - T0)

    def window_knots(self, n, lo):
        """(knots, values): lo, every sample time in (lo, t[n]), t[n] — the pieces on which
        u is linear — and u at each knot (u(lo) interpolated, the samples' own values at
        the sample times: exactly what __call__ gives there)."""
        first = 0 if lo < self.T(0) else self.segment(lo)
        inner = [i for i in range(first, n) if self.T(i) > lo]
        knots = [lo] + [self.T(i) for i in inner] + [self.T(n)]
        values = [self(lo)] + [self.U(i) for i in inner] + [self.U(n)]
        return knots, values


def interpolant(t, u, u_before):
    """(T, U, f): the samples as mpf lists and u(α) as an mpmath function (see _Trace)."""
    f = _Trace(t, u, u_before)
    n = len(f.t)
    return [f.T(i) for i in range(n)], [f.U(i) for i in range(n)], f


def _piece(p, q, up, uq, un, lam, lo, lam_f: float, dps: int):
    """∫_p^q (un − u(α)) e^{λ(α − lo)} dα for u linear on [p, q] from up to uq (mpmath),
    Gauss–Legendre on sub-pieces with |λ|·length <= 2 (node count from the error bound)."""
    z = lam_f * float(q - p)
    m = max(1, int(math.ceil(z / 2.0)))
    out = mp.mpf(0)
    for s in range(m):
        a_ = p + (q - p) * s / m
        b_ = p + (q - p) * (s + 1) / m
        ua = up + (uq - up) * (a_ - p) / (q - p)
        ubb = up + (uq - up) * (b_ - p) / (q - p)
        xs, ws = _gauss_legendre(_nodes_for(z / m, dps), dps)
        half = (b_ - a_) / 2
        mid = (a_ + b_) / 2
        # integrand at al = mid + half·x: (A + B x) e^{λ(mid − lo)} e^{λ half x}
        A = un - (ua + ubb) / 2
        B = -(ubb - ua) / 2
        cx = lam * half
        acc = mp.mpf(0)
        for x, wt in zip(xs, ws):
            acc += wt * (A + B * x) * mp.exp(cx * x)
        out += half * mp.exp(lam * (mid - lo)) * acc
    return out


def memory_integrals(t, u, tau, w, indices, u_before=None, dps=30, method="gauss"):
    """J(t_n) of Eq. (N3) at ``indices`` as mpmath numbers (see module docstring)."""
    ub = float(u[0]) if u_before is None else float(u_before)
    t = np.ascontiguousarray(t, dtype=float)
    u = np.ascontiguousarray(u, dtype=float)
    # τ and w may be mpmath numbers (high-precision finite differences in τ, w)
    tau_k = tau if isinstance(tau, mp.mpf) else float(tau)
    w_k = w if isinstance(w, mp.mpf) else float(w)
    key_base = (hashlib.sha1(t.tobytes() + b"|" + u.tobytes()).hexdigest(), len(t),
                tau_k, w_k, ub, dps, method)
    todo = [int(n) for n in indices if key_base + (int(n),) not in _CACHE]
    if todo:
        with mp.workdps(dps):
            f = _Trace(t, u, ub)
            tau_m, w_m = mp.mpf(tau_k), mp.mpf(w_k)
            lam = w_m / tau_m
            lam_f = abs(float(w) / float(tau))
            for n in todo:
                tn, un = f.T(n), f.U(n)
                lo = tn - tau_m
                knots, values = f.window_knots(n, lo)
                J = mp.mpf(0)
                for p, q, up, uq in zip(knots[:-1], knots[1:], values[:-1], values[1:]):
                    if not q > p:
                        continue
                    if method == "quad":
                        J += mp.quad(lambda al: (un - f(al)) * mp.exp(lam * (al - lo)), [p, q])
                        continue
                    # the piece [p, q] lies inside one segment (or before t[0]): u is linear
                    # on it; before t[0] it is u_before (the left limit at t[0] included)
                    if q <= f.T(0):
                        up = uq = f.ub
                    J += _piece(p, q, up, uq, un, lam, lo, lam_f, dps)
                _CACHE[key_base + (n,)] = J
    return [_CACHE[key_base + (int(n),)] for n in indices]


def sdves_reference(t, u, params, indices, u_before=None, dps=30, method="gauss",
                    viscous=False):
    """SDVES force (N1)–(N3) at ``indices`` (float array); with ``viscous`` also F_NM.

    Contact: where u(t_n) <= 0 the force is 0; the memory integral runs over u as measured.
    """
    Js = memory_integrals(t, u, params.tau, params.w, indices, u_before, dps, method)
    F, V = [], []
    with mp.workdps(dps):
        a, k, c, tau, b, uc = (mp.mpf(float(x)) for x in (params.a, params.k, params.c,
                                                          params.tau, params.b, params.u_c))
        for n, J in zip(indices, Js):
            un = mp.mpf(float(u[int(n)]))
            if un <= 0:
                F.append(0.0)
                V.append(0.0)
                continue
            fv = 2 * c / tau ** 2 * (un / uc) ** b * J
            F.append(float(k * un ** a + fv))
            V.append(float(fv))
    F = np.array(F)
    return (F, np.array(V)) if viscous else F


def _window_integral(T, U, ub, n, tau, lam, lam_f: float, dps: int):
    """J(t_n) of Eq. (N3) for a trace given as mpmath lists T[0..n], U[0..n] (u_before ``ub``
    held before T[0]), by :func:`_piece` on every piece where u is linear."""
    tn, un = T[n], U[n]
    lo = tn - tau
    J = mp.mpf(0)
    if lo < T[0]:
        J += _piece(lo, T[0], ub, ub, un, lam, lo, lam_f, dps)
    for i in range(1, n + 1):
        p, q = T[i - 1], T[i]
        if q <= lo:
            continue
        up = U[i - 1]
        if p < lo:
            up = U[i - 1] + (U[i] - U[i - 1]) * (lo - p) / (q - p)
            p = lo
        J += _piece(p, q, up, U[i], un, lam, lo, lam_f, dps)
    return J


def inverse_reference(t, F, params: dict, guess, u_before=0.0, dps=30):
    """Inverse SDVES in mpmath: at every sample the u_n > 0 with
    k u^a + 2c/τ² (u/u_c)^b J_n(u) = F_n, J_n by quadrature of the interpolant of the earlier
    (mpmath) solutions — affine in u_n, so taken at u_n = 0 and 1 — solved by Newton from
    ``guess[n]`` (the float solution: it picks the branch).

    ``params`` maps a, k, c, tau, w, b, u_c to numbers (mpmath numbers for finite
    differences); returns the list of u_n as mpmath numbers."""
    with mp.workdps(dps):
        p = {name: mp.mpf(v) for name, v in params.items()}
        T = [mp.mpf(float(x)) for x in t]
        ub = mp.mpf(float(u_before))
        lam = p["w"] / p["tau"]
        lam_f = abs(float(lam))
        eps = mp.mpf(10) ** (-dps + 3)
        U = []
        for n in range(len(T)):
            U.append(mp.mpf(0))
            J0 = _window_integral(T, U, ub, n, p["tau"], lam, lam_f, dps)
            U[n] = mp.mpf(1)
            slope = _window_integral(T, U, ub, n, p["tau"], lam, lam_f, dps) - J0
            target = mp.mpf(float(F[n]))
            x = mp.mpf(float(guess[n]))
            for _ in range(100):
                J = J0 + slope * x
                pv = 2 * p["c"] / p["tau"] ** 2 * (x / p["u_c"]) ** p["b"]
                g = p["k"] * x ** p["a"] + pv * J - target
                dg = p["a"] * p["k"] * x ** (p["a"] - 1) + p["b"] * pv * J / x + pv * slope
                dx = g / dg
                x -= dx
                if abs(dx) <= eps * abs(x):
                    break
            U[n] = x
        return U
