"""Kelvin–Voigt, Maxwell and standard linear solid (paper Appendix A) against closed forms
derived by hand and against quadrature of the paper's integral forms, Eqs. (m5) and (st7).

References here never use the implementation's exponential step: ramp–hold–unload answers are
written out per phase, the integral forms are integrated numerically (mpmath / scipy), the
Kelvin–Voigt velocity of a sampled sine uses the product-to-sum identity.
"""
from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from scipy import integrate

from models import SDVESParams, kv_force, maxwell_force, sdves_force, sls_force

FUNCS = {
    "kv": (kv_force, (2.0e3, 50.0)),
    "maxwell": (maxwell_force, (2.0e3, 50.0)),
    "sls": (sls_force, (1.0e3, 2.0e3, 50.0)),
}


def random_grid(rng, n, t0=0.0, h_mean=1.0, spread=100.0):
    """Strictly increasing grid whose steps vary by the factor ``spread`` (log-uniform)."""
    h = h_mean * spread ** rng.uniform(-0.5, 0.5, n - 1)
    return t0 + np.concatenate([[0.0], np.cumsum(h)])


def grid_through(rng, knots, n_per_phase):
    """Random non-uniform grid (steps varying 100×) containing every time in ``knots``."""
    parts = [np.array([knots[0]])]
    for a, b in zip(knots[:-1], knots[1:]):
        h = 100.0 ** rng.uniform(-0.5, 0.5, n_per_phase)
        inner = a + (b - a) * np.cumsum(h)[:-1] / h.sum()
        parts += [inner, np.array([b])]
    return np.concatenate(parts)


# --------------------------------------------------------------------------- closed forms
def ramp_hold_unload(t, v, t1, t2, t3):
    """u(t): 0 until 0, ramp at v to t1, hold to t2, unload at −v to t3 (u back to its start
    level v(t1 − (t3 − t2))), hold after."""
    u1 = v * t1
    return np.select([t <= 0, t <= t1, t <= t2, t <= t3],
                     [0.0 * t, v * t, u1 + 0 * t, u1 - v * (t - t2)],
                     u1 - v * (t3 - t2) + 0 * t)


def maxwell_ramp_hold_unload(t, k, c, v, t1, t2, t3):
    """Solution of Ḟ + F/τ = k u̇ (τ = c/k, F = 0 at rest) phase by phase.

    Ramp (slope v):  F = c v (1 − e^{−t/τ});  hold: F decays as e^{−(t−t1)/τ};
    unload (slope −v): F = F(t2) e^{−(t−t2)/τ} − c v (1 − e^{−(t−t2)/τ});  hold: decay again.
    """
    tau = c / k
    f1 = c * v * (1 - math.exp(-t1 / tau))
    f2 = f1 * math.exp(-(t2 - t1) / tau)
    f3 = f2 * math.exp(-(t3 - t2) / tau) - c * v * (1 - math.exp(-(t3 - t2) / tau))
    out = np.empty_like(t)
    for i, ti in enumerate(t):
        if ti <= 0:
            out[i] = 0.0
        elif ti <= t1:
            out[i] = c * v * (1 - math.exp(-ti / tau))
        elif ti <= t2:
            out[i] = f1 * math.exp(-(ti - t1) / tau)
        elif ti <= t3:
            e = math.exp(-(ti - t2) / tau)
            out[i] = f2 * e - c * v * (1 - e)
        else:
            out[i] = f3 * math.exp(-(ti - t3) / tau)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_maxwell_ramp_hold_unload_closed_form(seed):
    rng = np.random.default_rng(seed)
    k, c = 3.0e4, 6.0e4                      # τ = 2 s
    v, t1, t2, t3 = 1e-3, 5.0, 9.0, 13.0
    t = grid_through(rng, [0.0, t1, t2, t3, 20.0], 60)
    u = ramp_hold_unload(t, v, t1, t2, t3)
    F = maxwell_force(t, u, k, c)
    ref = maxwell_ramp_hold_unload(t, k, c, v, t1, t2, t3)
    scale = np.max(np.abs(ref))
    assert np.max(np.abs(F - ref)) <= 1e-13 * scale
    # the paper's point: the Maxwell model pulls (tensile force) on unloading
    assert F[np.searchsorted(t, t3)] < -0.5 * c * v * (1 - math.exp(-2.0))


@pytest.mark.parametrize("seed", [0, 1])
def test_sls_ramp_hold_unload_closed_form(seed):
    rng = np.random.default_rng(seed)
    k_s, k_m, c_m = 1.0e4, 3.0e4, 6.0e4
    v, t1, t2, t3 = 1e-3, 5.0, 30.0, 35.0
    t = grid_through(rng, [0.0, t1, t2, t3, 40.0], 50)
    u = ramp_hold_unload(t, v, t1, t2, t3)
    F = sls_force(t, u, k_s, k_m, c_m)
    # Eq. st7 integrated by hand on the ramp: (k_m k_s v/c)(τ t − τ²(1 − e^{−t/τ}))
    # + (k_m + k_s) v τ (1 − e^{−t/τ}) = k_s u + c v (1 − e^{−t/τ}); the other phases follow
    # the same way: SLS = parallel spring + Maxwell element.
    ref = k_s * u + maxwell_ramp_hold_unload(t, k_m, c_m, v, t1, t2, t3)
    scale = np.max(np.abs(ref))
    assert np.max(np.abs(F - ref)) <= 1e-13 * scale
    # after a long hold the SLS force settles on the parallel spring
    i_hold_end = np.searchsorted(t, t2)
    assert F[i_hold_end] == pytest.approx(k_s * v * t1, rel=1e-4)
    # and the unloaded packing is pulled on
    assert F[np.searchsorted(t, t3)] < 0


def test_sls_ramp_closed_form_from_eq_st7_directly():
    """The ramp phase of Eq. (st7) evaluated term by term as integrated by hand."""
    k_s, k_m, c_m, v = 2.0e4, 5.0e4, 1.0e5, 2e-3
    tau = c_m / k_m
    t = np.linspace(0.0, 6.0, 301)
    u = v * t
    e = np.exp(-t / tau)
    ref = (k_m * k_s * v / c_m) * (tau * t - tau ** 2 * (1 - e)) + (k_m + k_s) * v * tau * (1 - e)
    F = sls_force(t, u, k_s, k_m, c_m)
    assert np.max(np.abs(F - ref)) <= 1e-13 * np.max(np.abs(ref))


def test_kv_on_sampled_sine_exact_interpolant_slope():
    rng = np.random.default_rng(5)
    k, c, A, om = 5.0e3, 80.0, 2e-3, 3.0
    t = random_grid(rng, 2000, h_mean=0.01)
    u = A * np.sin(om * t)
    F = kv_force(t, u, k, c)
    # slope of the chord ending at t_n: sin a − sin b = 2 cos((a+b)/2) sin((a−b)/2)
    h = np.diff(t)
    mid = 0.5 * (t[1:] + t[:-1])
    slope = A * om * np.cos(om * mid) * np.sinc(om * h / (2 * np.pi))  # np.sinc(x)=sin(πx)/(πx)
    ref = k * u + c * np.concatenate([[0.0], slope])
    assert np.max(np.abs(F - ref)) <= 1e-12 * np.max(np.abs(ref))
    # first sample: u̇ = 0 (u held at u[0] before t[0])
    assert F[0] == k * u[0]


def test_kv_converges_to_continuous_model_at_first_order():
    """Backward slope: F_n − (k u + c u̇)(t_n) = O(h) with u̇ the true derivative."""
    k, c, A, om = 5.0e3, 80.0, 2e-3, 3.0
    errs = []
    for n in (1000, 2000, 4000):
        t = np.linspace(0.0, 4.0, n + 1)
        u = A * np.sin(om * t)
        F = kv_force(t, u, k, c)
        exact = k * u + c * A * om * np.cos(om * t)
        errs.append(np.max(np.abs(F - exact)[1:]))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 1.0) < 0.05)


# ------------------------------------------------------------- quadrature of Eqs. m5, st7
def _pieces(t, n, rate):
    """Integration pieces for the force at t[n]: every segment up to n, split at
    t_n − j/rate (j = 1, 2, 4, …, 512) so steep kernels are resolved, and dropping whatever
    lies more than 800 relaxation times back (weight < e^{-800})."""
    tn = t[n]
    cuts = [tn - j / rate for j in (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)] if rate > 0 else []
    out = []
    for i in range(1, n + 1):
        lo, hi = t[i - 1], t[i]
        if rate > 0 and (tn - hi) * rate > 800:
            continue
        pts = [lo] + sorted(x for x in cuts if lo < x < hi) + [hi]
        out.append((i, pts))
    return out


def maxwell_m5_mpmath(t, u, k, c, indices, dps=25):
    """F_M(t_n) = ∫_{t0}^{t_n} k u̇(α) exp[k(α − t_n)/c] dα (Eq. m5), mpmath quadrature on
    each segment of the interpolant (u̇ constant there)."""
    mp.mp.dps = dps
    k_, c_ = mp.mpf(k), mp.mpf(c)
    rate = k / c
    out = []
    for n in indices:
        tn = mp.mpf(t[n])
        total = mp.mpf(0)
        for i, pts in _pieces(t, n, rate):
            v = (mp.mpf(u[i]) - mp.mpf(u[i - 1])) / (mp.mpf(t[i]) - mp.mpf(t[i - 1]))
            def f(a, v=v, tn=tn):
                return k_ * v * mp.exp(k_ * (a - tn) / c_)
            total += mp.quad(f, [mp.mpf(p) for p in pts])
        out.append(float(total))
    return np.array(out)


def sls_st7_scipy(t, u, k_s, k_m, c_m, indices):
    """Eq. (st7): F(t_n) = (1/c) ∫_{t0}^{t_n} e^{k_m(α − t_n)/c} {k_m k_s u(α)
    + c (k_m + k_s) u̇(α)} dα for a trace starting from u(t0) = 0, by scipy's adaptive quad
    on every piece of the interpolant."""
    rate = k_m / c_m
    out = []
    for n in indices:
        tn = t[n]
        total = 0.0
        for i, pts in _pieces(t, n, rate):
            t0, t1, u0, u1 = t[i - 1], t[i], u[i - 1], u[i]
            v = (u1 - u0) / (t1 - t0)

            def f(a):
                ua = u0 + v * (a - t0)
                return math.exp(rate * (a - tn)) * (k_m * k_s * ua + c_m * (k_m + k_s) * v) / c_m

            for p, q in zip(pts[:-1], pts[1:]):
                val, _ = integrate.quad(f, p, q, epsabs=0.0, epsrel=1e-13, limit=200)
                total += val
        out.append(total)
    return np.array(out)


def random_trace(rng, n, spread=100.0):
    t = random_grid(rng, n, t0=rng.uniform(-5, 5), h_mean=0.05, spread=spread)
    u = np.cumsum(rng.standard_normal(n)) * 1e-4
    u -= u[0]                                  # starts from rest at u = 0 (as Eq. st7 assumes)
    return t, u


@pytest.mark.parametrize("seed,k,c", [(0, 2.0e3, 1.0e3), (1, 2.0e3, 1.0e5), (2, 1.0e4, 10.0)])
def test_maxwell_matches_mpmath_quadrature_of_eq_m5(seed, k, c):
    rng = np.random.default_rng(seed)
    t, u = random_trace(rng, 160)
    u += 3e-4                                   # Eq. m5 reads only u̇: the offset must not matter
    F = maxwell_force(t, u, k, c)
    idx = [1, 7, 40, 81, 120, 159, int(np.argmax(np.abs(F)))]
    ref = maxwell_m5_mpmath(t, u, k, c, idx)
    assert np.max(np.abs(F[idx] - ref)) <= 1e-12 * np.max(np.abs(F))


@pytest.mark.parametrize("seed,k_s,k_m,c_m", [(3, 1.0e3, 2.0e3, 1.0e3), (4, 5e2, 3e3, 3e5),
                                              (5, 1e4, 1e4, 1.0)])
def test_sls_matches_scipy_quadrature_of_eq_st7(seed, k_s, k_m, c_m):
    rng = np.random.default_rng(seed)
    t, u = random_trace(rng, 200)
    F = sls_force(t, u, k_s, k_m, c_m)
    idx = [0, 1, 2, 50, 99, 150, 199, int(np.argmax(np.abs(F)))]
    ref = sls_st7_scipy(t, u, k_s, k_m, c_m, idx)
    assert np.max(np.abs(F[idx] - ref)) <= 1e-11 * np.max(np.abs(F))


def test_maxwell_stiff_spring_quadrature():
    """k/c·h up to ~1e6: the force follows c·(slope of the current segment) within a few τ."""
    rng = np.random.default_rng(9)
    t, u = random_trace(rng, 120)
    k, c = 1.0e9, 1.0e3                         # τ_M = 1e-6 s, steps 5e-3 s on average
    F = maxwell_force(t, u, k, c)
    idx = [3, 30, 60, 119]
    ref = maxwell_m5_mpmath(t, u, k, c, idx)
    assert np.max(np.abs(F[idx] - ref)) <= 1e-12 * np.max(np.abs(F))
    slope = np.diff(u) / np.diff(t)
    assert np.allclose(F[1:], c * slope, rtol=1e-12, atol=0)


# ----------------------------------------------------------------------- limits and edges
def test_maxwell_limits_c_zero_k_zero_and_rigid_dashpot():
    rng = np.random.default_rng(11)
    t, u = random_trace(rng, 300)
    assert np.all(maxwell_force(t, u, 0.0, 10.0) == 0.0)
    assert np.all(maxwell_force(t, u, 10.0, 0.0) == 0.0)
    assert np.all(maxwell_force(t, u, 0.0, 0.0) == 0.0)
    tiny = maxwell_force(t, u, 1e3, 1e-300)     # free dashpot: F = c·u̇ → 0, no NaN
    assert np.all(np.isfinite(tiny)) and np.max(np.abs(tiny)) < 1e-290
    # rigid dashpot (c → ∞): the Maxwell element is its spring, F = k (u − u0)
    k = 7.0e3
    rigid = maxwell_force(t, u + 1e-3, k, 1e300)
    assert np.allclose(rigid, k * (u - u[0]), rtol=0, atol=1e-13 * np.max(np.abs(k * u)))
    # SLS with a free dashpot is the parallel spring alone
    assert np.array_equal(sls_force(t, u, 4.0e3, 1e3, 0.0), 4.0e3 * u)
    # KV without dashpot is the spring
    assert np.array_equal(kv_force(t, u, 3.0, 0.0), 3.0 * u)


def test_relaxed_start_and_single_sample():
    t = np.array([2.0, 3.0, 5.0, 9.0])
    u = np.full(4, 1.5e-3)
    assert np.array_equal(maxwell_force(t, u, 1e3, 1e2), np.zeros(4))
    assert np.allclose(sls_force(t, u, 2e3, 1e3, 1e2), 2e3 * 1.5e-3, rtol=1e-15)
    assert np.allclose(kv_force(t, u, 2e3, 1e2), 2e3 * 1.5e-3, rtol=1e-15)
    assert kv_force([1.0], [2e-3], 10.0, 5.0)[0] == pytest.approx(2e-2)
    assert maxwell_force([1.0], [2e-3], 10.0, 5.0)[0] == 0.0
    assert sls_force([1.0], [2e-3], 3.0, 10.0, 5.0)[0] == pytest.approx(6e-3)


def test_kv_is_the_sdves_short_memory_limit():
    """Eq. (N4) with a = 1, b = 0, w = 0: SDVES with τ ≪ step is Kelvin–Voigt (u > 0)."""
    rng = np.random.default_rng(12)
    t = random_grid(rng, 500, h_mean=0.01)
    u = 2e-3 + 1e-4 * np.cumsum(rng.standard_normal(500))
    k, c = 4.0e3, 60.0
    p = SDVESParams(a=1.0, k=k, c=c, tau=1e-9, w=0.0, b=0.0, u_c=1e-3)
    assert np.allclose(sdves_force(t, u, p), kv_force(t, u, k, c), rtol=1e-12, atol=0)


def test_accepts_lists_and_integer_arrays_and_returns_float64():
    F = sls_force([0, 1, 2, 4], np.array([0, 1, 3, 3]), 1, 2, 3)
    assert F.dtype == np.float64 and F.shape == (4,)
    assert np.all(np.isfinite(F))


def test_huge_and_tiny_steps_stay_finite():
    t = np.array([0.0, 1e-12, 1e-12 + 1e-300 * 1e288, 1e6, 2e6])
    u = np.array([0.0, 1e-3, 2e-3, -1e-3, 0.0])
    for name, (fn, args) in FUNCS.items():
        F = fn(t, u, *args)
        assert np.all(np.isfinite(F)), name


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("name", FUNCS)
def test_bad_samples_name_the_first_offending_index(name):
    fn, args = FUNCS[name]
    t = np.arange(10.0)
    u = np.linspace(0, 1e-3, 10)
    bad = t.copy()
    bad[[3, 6]] = np.nan
    with pytest.raises(ValueError, match=r"t\[3\] is .*nan"):
        fn(bad, u, *args)
    bad = u.copy()
    bad[4] = np.inf
    with pytest.raises(ValueError, match=r"u\[4\] is .*inf"):
        fn(t, bad, *args)
    bad = u.copy()
    bad[0] = -np.inf
    with pytest.raises(ValueError, match=r"u\[0\]"):
        fn(t, bad, *args)
    bad = t.copy()
    bad[5] = bad[4]
    with pytest.raises(ValueError, match=r"not strictly increasing at index 5"):
        fn(bad, u, *args)
    bad = t.copy()
    bad[8] = 0.5
    with pytest.raises(ValueError, match=r"index 8"):
        fn(bad, u, *args)
    # a NaN after an ordering fault: the first offending index wins
    bad = t.copy()
    bad[2], bad[7] = 1.0, np.nan
    with pytest.raises(ValueError, match=r"index 2"):
        fn(bad, u, *args)
    with pytest.raises(ValueError, match="length mismatch"):
        fn(t, u[:-1], *args)
    with pytest.raises(ValueError, match="empty"):
        fn([], [], *args)
    with pytest.raises(ValueError, match="1-d"):
        fn(np.float64(1.0), np.float64(2.0), *args)
    with pytest.raises(ValueError, match="1-d"):
        fn(t.reshape(2, 5), u.reshape(2, 5), *args)


@pytest.mark.parametrize("name,pos,pname", [
    ("kv", 0, "k"), ("kv", 1, "c"), ("maxwell", 0, "k"), ("maxwell", 1, "c"),
    ("sls", 0, "k_s"), ("sls", 1, "k_m"), ("sls", 2, "c_m")])
@pytest.mark.parametrize("value", [-1.0, -1e-300, math.nan, math.inf, True, "3"])
def test_bad_parameters_name_the_parameter(name, pos, pname, value):
    fn, args = FUNCS[name]
    args = list(args)
    args[pos] = value
    with pytest.raises(ValueError, match=rf"^{pname} must"):
        fn(np.arange(3.0), np.zeros(3), *args)
