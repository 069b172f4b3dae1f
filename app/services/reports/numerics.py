"""The numerics report of the SDVES model: error against run time, and the stiff/extreme table.

``write_numerics_report(out_dir)`` writes ``numerics.md`` (Markdown), ``numerics.png`` (the
error/run-time plot, matplotlib Agg) and ``numerics.json`` (the same numbers, machine-readable)
into ``out_dir`` and returns the path of the Markdown file.

Part 1 — convergence. The input u(t) = A(1 − cos ωt) for t ≥ 0, at rest (u = 0) before, has a
closed-form SDVES force (derived in :func:`cosine_input_reference`, evaluated with mpmath at 40
digits). Three ways of evaluating Eq. (N3) from the samples are compared over a range of steps:
(a) :func:`models.sdves_force` — exact for the piecewise-linear interpolant, O(1) per sample;
(b) direct quadrature — trapezoid rule over the samples of every window, O(N·M);
(c) FFT convolution — the same trapezoid weights as a kernel, ``scipy.signal.fftconvolve``,
O(N log N), uniform grids only.
All three carry the O(h²) error of replacing the smooth input by its samples; the measured
orders should be 2. (a) is also run on a graded non-uniform grid (steps varying 10×).

Part 2 — stiff and extreme cases, each against an mpmath reference written here: Gauss–Legendre
quadrature (nodes computed at the working precision) of Eq. (N3) evaluated pointwise on the
interpolant, pieces split at every knot and subdivided so that |w/τ|·length ≤ 1/2; or, for
τ far below the sample step, the exact single-segment answer 2 c φ₂(w) u̇ (u/u_c)^b.
Nothing in this module uses the kernel's closed forms or block sums.

Part 1b — error against run time on the hard cases (:func:`hard_cases_study`): τ → 0 against
the step, τ → ∞, w = ±40, b ≫ a, k = 1e14 with a = 1 and 8, u crossing zero, graded and random
grids, each at a range of steps against the exact force of the continuous input (the closed
form above, generalised to u = A(L − cos ωt)), with the measured order in each regime and the
step where it changes (first order for τ ≪ h until h < τ: the Kelvin–Voigt-like limit).

Run time: about 15 s on one core (``quick=True``: about 10 s; part 1b about 1 s of it).
"""
from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from app.services.reports import require
from models import SDVESParams, preset, sdves_force

mp = require("mpmath", extra="report", needed_by="the numerics report")

__all__ = ["write_numerics_report", "cosine_input_reference", "sdves_reference_mp",
           "convergence_study", "extreme_cases", "hard_cases_study", "CONV_PARAMS",
           "COS_AMPLITUDE", "COS_OMEGA", "ROUND_OFF"]

# ----------------------------------------------------------------------------- part 1 set-up
#: Amplitude A (m) and angular frequency ω (rad/s) of the convergence input A(1 − cos ωt).
COS_AMPLITUDE = 1.0e-3
COS_OMEGA = 2.0 * math.pi * 0.75          # period 4/3 s, i.e. 3/4 of a cycle per window
#: Parameters of the convergence study: τ = 1 s, k A^a = 1 N, viscous force of the same order.
CONV_PARAMS = SDVESParams(a=2.5, k=1.0 / COS_AMPLITUDE ** 2.5, c=10.0, tau=1.0, w=4.0, b=2.0,
                          u_c=COS_AMPLITUDE)
_RUN_WINDOWS = 4                          # run length in windows
_CHECKS_PER_WINDOW = 16                   # error measured at t = j τ/16 (on every grid)
_M_FULL = (16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
_M_QUICK = (16, 32, 64, 128, 256)


def cosine_input_reference(times: npt.ArrayLike, params: SDVESParams, amplitude: float,
                           omega: float, dps: int = 40, level: float = 1.0) -> np.ndarray:
    """Exact SDVES force (N) for u(t) = A(L − cos ωt), t ≥ 0, held at u_b = A(L − 1) before
    t = 0 (L = ``level``; the default 1 is u = A(1 − cos ωt) from rest, u = 0 before; L < 1
    makes u cross zero twice a period).

    With λ = w/τ, s = t − τ, p = max(s, 0) and the weight g(α) = e^{λ(α − s)}:

        J(t) = u(t) ∫_s^t g dα − u_b ∫_s^p g dα − A ∫_p^t (L − cos ωα) g dα
             = u(t) (e^{λτ} − 1)/λ − u_b (e^{λ(p−s)} − 1)/λ
               − A [ L (e^{λ(t−s)} − e^{λ(p−s)})/λ
                     − Re( (e^{(λ+iω)t} − e^{(λ+iω)p}) e^{−λs} / (λ+iω) ) ]

    and F = k u^a + 2c/τ² (u/u_c)^b J where u > 0, else 0 (contact; the memory runs over u
    as it is, negative values included, as the model's). Evaluated in mpmath at ``dps``
    digits, so there is no cancellation.

    Args:
        times: evaluation times in s (array-like, shape (m,)).
    Returns:
        F in N, shape (m,), float64.
    """
    out = []
    with mp.workdps(dps):
        A, om = mp.mpf(amplitude), mp.mpf(omega)
        L = mp.mpf(level)
        ub = A * (L - 1)
        a, k, c, tau, w, b, uc = (mp.mpf(v) for v in (params.a, params.k, params.c, params.tau,
                                                     params.w, params.b, params.u_c))
        lam = w / tau
        z = mp.mpc(lam, om)
        for tv in np.asarray(times, dtype=float):
            t = mp.mpf(float(tv))
            ut = A * (L - mp.cos(om * t)) if t > 0 else ub
            if ut <= 0:
                out.append(0.0)
                continue
            s = t - tau
            p = s if s > 0 else mp.mpf(0)
            if lam == 0:
                full = tau
                before = p - s
                g_int = t - p
                c_int = mp.re((mp.exp(1j * om * t) - mp.exp(1j * om * p)) / (1j * om))
            else:
                full = mp.expm1(lam * tau) / lam
                before = mp.expm1(lam * (p - s)) / lam
                g_int = (mp.exp(lam * (t - s)) - mp.exp(lam * (p - s))) / lam
                c_int = mp.re((mp.exp(z * t) - mp.exp(z * p)) * mp.exp(-lam * s) / z)
            J = ut * full - ub * before - A * (L * g_int - c_int)
            F = k * ut ** a + 2 * c / tau ** 2 * (ut / uc) ** b * J
            out.append(float(F))
    return np.array(out)


def _contact_force(u: np.ndarray, J: np.ndarray, p: SDVESParams) -> np.ndarray:
    """F = k u^a + 2c/τ² (u/u_c)^b J where u > 0, else 0 (for the comparison methods)."""
    up = np.maximum(u, 0.0)
    F = p.k * up ** p.a + 2.0 * p.c / p.tau ** 2 * (up / p.u_c) ** p.b * J
    return np.where(u > 0.0, F, 0.0)


def _trapezoid_weights(M: int, h: float, w: float) -> np.ndarray:
    """Trapezoid weights of the window's kernel e^{w(1 − m/M)} at lag m = 0..M (step h)."""
    m = np.arange(M + 1)
    kern = h * np.exp(w * (1.0 - m / M))
    kern[0] *= 0.5
    kern[-1] *= 0.5
    return kern


def direct_quadrature(u: np.ndarray, h: float, M: int, p: SDVESParams) -> np.ndarray:
    """(b) J by the trapezoid rule over the M + 1 samples of every window, O(N·M).

    Uniform grid t_n = n h with τ = M h; u = 0 before the first sample. Returns F (N).
    """
    n = u.shape[0]
    kern = _trapezoid_weights(M, h, p.w)
    padded = np.concatenate([np.zeros(M), u])
    J = np.zeros(n)
    for m in range(1, M + 1):        # lag 0 contributes u_n − u_n = 0
        J += kern[m] * (u - padded[M - m:M - m + n])
    return _contact_force(u, J, p)


def fft_convolution(u: np.ndarray, h: float, M: int, p: SDVESParams) -> np.ndarray:
    """(c) the same trapezoid rule as a convolution, J = u Σ K − K * u, by FFT. Returns F (N)."""
    from scipy.signal import fftconvolve

    kern = _trapezoid_weights(M, h, p.w)
    conv = fftconvolve(u, kern)[:u.shape[0]]
    J = u * kern.sum() - conv
    return _contact_force(u, J, p)


def _graded_grid(n: int, length: float, ratio: float = 10.0) -> np.ndarray:
    """n + 1 times on [0, length] with smoothly varying steps (largest/smallest = ratio)."""
    beta = (ratio - 1.0) / (ratio + 1.0)
    q = 3.0
    s = np.linspace(0.0, 1.0, n + 1)
    return length * (s + beta * np.sin(2 * np.pi * q * s) / (2 * np.pi * q))


_Result = TypeVar("_Result")


def _timed(fn: Callable[[], _Result], min_time: float = 0.05,
           max_reps: int = 50) -> tuple[_Result, float]:
    """(result, best wall time in s) over repeated calls (at least one, up to min_time)."""
    t0 = time.perf_counter()
    out = fn()
    best = total = time.perf_counter() - t0
    reps = 1
    while total < min_time and reps < max_reps:
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        best, total, reps = min(best, dt), total + dt, reps + 1
    return out, best


def _order(hs: Sequence[float], errs: Sequence[float], floor: float = 1e-13) -> float:
    """Least-squares slope of log(err) against log(h) over the finest four steps above floor."""
    pts = [(h, e) for h, e in zip(hs, errs) if e > floor]
    pts = sorted(pts)[:4]
    if len(pts) < 2:
        return float("nan")
    x = np.log([h for h, _ in pts])
    y = np.log([e for _, e in pts])
    return float(np.polyfit(x, y, 1)[0])


def convergence_study(quick: bool = False) -> dict:
    """Part 1: errors (relative to max|F|) and run times of the three methods per step size.

    Returns a dict with ``rows`` (one per samples-per-window M) and ``orders`` per method.
    """

    p = CONV_PARAMS
    A, om, tau = COS_AMPLITUDE, COS_OMEGA, p.tau
    Ms = _M_QUICK if quick else _M_FULL
    length = _RUN_WINDOWS * tau
    n_checks = _RUN_WINDOWS * _CHECKS_PER_WINDOW
    # warm up: compiled kernel, scipy.signal import, first-call costs
    warm_u = A * (1.0 - np.cos(om * np.arange(65) / 16))
    sdves_force(np.arange(65) / 16, warm_u, p)
    direct_quadrature(warm_u, 1 / 16, 16, p)
    fft_convolution(warm_u, 1 / 16, 16, p)
    check_t = np.arange(n_checks + 1) * (tau / _CHECKS_PER_WINDOW)
    ref_cache: dict[float, float] = {}

    def ref_at(times):
        missing = [x for x in times if float(x) not in ref_cache]
        if missing:
            for x, f in zip(missing, cosine_input_reference(missing, p, A, om)):
                ref_cache[float(x)] = f
        return np.array([ref_cache[float(x)] for x in times])

    rows = []
    for M in Ms:
        h = tau / M
        n = _RUN_WINDOWS * M + 1
        t = np.arange(n) * h
        u = A * (1.0 - np.cos(om * t))
        idx = np.arange(n_checks + 1) * (M // _CHECKS_PER_WINDOW)
        ref = ref_at(t[idx])
        scale = np.max(np.abs(ref))
        row = {"M": M, "h": h, "N": n}
        methods = {
            "ours": lambda: sdves_force(t, u, p, u_before=0.0),
            "direct": lambda: direct_quadrature(u, h, M, p),
            "fft": lambda: fft_convolution(u, h, M, p),
        }
        for name, fn in methods.items():
            F, dt = _timed(fn)
            row[f"err_{name}"] = float(np.max(np.abs(F[idx] - ref)) / scale)
            row[f"time_{name}"] = dt
            row[f"finite_{name}"] = bool(np.all(np.isfinite(F)))
        # (a) on a graded non-uniform grid with the same number of samples
        tg = _graded_grid(n - 1, length)
        ug = A * (1.0 - np.cos(om * tg))
        F, dt = _timed(lambda: sdves_force(tg, ug, p, u_before=0.0))
        gi = np.unique(np.searchsorted(tg, check_t).clip(0, n - 1))
        refg = ref_at(tg[gi])
        row["err_graded"] = float(np.max(np.abs(F[gi] - refg)) / np.max(np.abs(refg)))
        row["time_graded"] = dt
        row["h_max_graded"] = float(np.max(np.diff(tg)))
        row["finite_graded"] = bool(np.all(np.isfinite(F)))
        rows.append(row)
    hs = [r["h"] for r in rows]
    orders = {name: _order(hs, [r[f"err_{name}"] for r in rows])
              for name in ("ours", "direct", "fft")}
    orders["graded"] = _order([r["h_max_graded"] for r in rows], [r["err_graded"] for r in rows])
    return {"rows": rows, "orders": orders, "params": p.as_dict(), "amplitude": A,
            "omega": om, "run_windows": _RUN_WINDOWS, "checks": int(n_checks + 1)}


# ------------------------------------------------------ part 1b: the hard cases, converging
#: Error points at or below this (relative to max|F|) are round-off: left out of the orders.
ROUND_OFF = 3e-14
_HARD_RUN = 4.0                 # run length in s (the input's period is 4/3 s)
_HARD_CHECKS = np.arange(8, 65) / 16.0     # check times 0.5 … 4 s: samples of dyadic grids


@dataclass
class _Regime:
    name: str
    params: SDVESParams
    steps: tuple[float, ...]    # sample steps h in s (dyadic: the check times are samples)
    level: float = 1.0          # u = A(level − cos ωt), held at A(level − 1) before t = 0
    grid: str = "uniform"       # or "graded" (steps ×10, smooth), "random" (×100, log-uniform)
    expect: str = "2"
    note: str = ""


def _regimes(quick: bool) -> list[_Regime]:
    """The stiff and extreme regimes of part 1b (base: the convergence study's parameters)."""
    base = CONV_PARAMS
    pw = [2.0 ** -k for k in range(3, 12)]
    if quick:
        pw = pw[1::2]
    tau0 = 1e-3
    fine = [2.0 ** -k for k in range(3, 17)] if not quick else [2.0 ** -k for k in
                                                                 (4, 6, 8, 12, 14)]
    big_tau = 1e4
    return [
        _Regime("benign: τ = 1 s, w = 4 (part 1's case)", base, tuple(pw)),
        _Regime(f"τ → 0: τ = {tau0:g} s against steps {fine[0]:g} … {fine[-1]:.3g} s",
                base.replace(tau=tau0, c=300.0), tuple(fine),
                expect="1 while h ≫ τ, 2 once h < τ",
                note="for τ below the step the window lies inside the newest segment: the "
                     "viscous term is 2cφ₂(w)(u/u_c)^b times the segment's slope, a backward "
                     "difference of u̇ (first order) — the Kelvin–Voigt-like limit, inherent"),
        _Regime(f"τ → ∞: τ = {big_tau:g} s ≫ run ({_HARD_RUN:g} s)",
                base.replace(tau=big_tau, c=5.0 * big_tau ** 2 * math.exp(-base.w)), tuple(pw)),
        _Regime("w = +40 (memory e-folds in τ/40 = 25 ms at the present)",
                base.replace(w=40.0), tuple(fine[:-2] if not quick else fine[:-1])),
        _Regime("w = −40 (memory e-folds in 25 ms at the window start)",
                base.replace(w=-40.0), tuple(fine[:-2] if not quick else fine[:-1])),
        _Regime("b ≫ a: a = 1.5, b = 12", base.replace(a=1.5, k=1.0 / COS_AMPLITUDE ** 1.5,
                                                       b=12.0), tuple(pw)),
        _Regime("k = 1e14, a = 8", base.replace(k=1e14, a=8.0), tuple(pw)),
        _Regime("k = 1e14, a = 1 (the spring dominates by 1e11)", base.replace(k=1e14, a=1.0),
                tuple(pw), expect="round-off",
                note="the force is the elastic term, exact, but for 1e-11 of it: the error "
                     "is round-off but at the coarsest steps, where the viscous part's own "
                     "second-order error still shows"),
        _Regime("u crossing zero: u = A(0.5 − cos ωt), contact lost and regained",
                base, tuple(pw), level=0.5,
                note="where u ≤ 0 the force is 0; the memory runs over u as it is"),
        _Regime("graded grid: steps varying 10× smoothly (against the largest step)", base,
                tuple(pw), grid="graded"),
        _Regime("random grid: steps log-uniform over 100× (against the mean step)", base,
                tuple(pw), grid="random"),
    ]


def _regime_grid(regime: _Regime, h: float, rng: np.random.Generator) -> np.ndarray:
    """The sample times (s) of ``regime``'s run at mean step ``h`` (s)."""
    n = int(round(_HARD_RUN / h))
    if regime.grid == "graded":
        return _graded_grid(n, _HARD_RUN)
    if regime.grid == "random":
        t = _random_grid(rng, n + 1, h)
        return t * (_HARD_RUN / t[-1])
    return np.arange(n + 1) * h


def _local_orders(hs: Sequence[float], errs: Sequence[float]) -> list[float]:
    """Slope of log(err) against log(h) between successive steps (NaN where either error is
    at round-off)."""
    out: list[float] = []
    for (h1, e1), (h2, e2) in zip(zip(hs, errs), zip(hs[1:], errs[1:])):
        ok = e1 > ROUND_OFF and e2 > ROUND_OFF and h1 != h2
        out.append(math.log(e1 / e2) / math.log(h1 / h2) if ok else float("nan"))
    return out


def _order_summary(hs: Sequence[float], errs: Sequence[float]) -> dict[str, float | None]:
    """Orders where they are steady and where they change: the orders over the coarse and
    the fine half of the steps above round-off (least squares), the step where the local
    order crosses between them when they differ by more than 0.4, and the step below which
    the error is round-off."""
    pts = sorted(((h, e) for h, e in zip(hs, errs) if e > ROUND_OFF), reverse=True)
    floor_h = max((h for h, e in zip(hs, errs) if e <= ROUND_OFF), default=None)
    res: dict[str, float | None] = {"coarse": float("nan"), "fine": float("nan"),
                                    "changes_at": None, "round_off_below": floor_h}
    if len(pts) < 2:
        return res
    half = max(2, (len(pts) + 1) // 2)

    def fit(sel: list[tuple[float, float]]) -> float:
        return float(np.polyfit(np.log([h for h, _ in sel]), np.log([e for _, e in sel]),
                                1)[0])

    coarse = fit(pts[:half])
    fine = fit(pts[-half:]) if len(pts) >= 3 else coarse
    res["coarse"], res["fine"] = coarse, fine
    if abs(fine - coarse) > 0.4:
        mid = 0.5 * (fine + coarse)
        ph, pe = zip(*pts)
        loc = _local_orders(list(ph), list(pe))
        for i, o in enumerate(loc):
            if math.isfinite(o) and (o - mid) * (fine - mid) > 0:
                res["changes_at"] = math.sqrt(ph[i] * ph[i + 1])   # between these steps
                break
    return res


def hard_cases_study(quick: bool = False) -> list[dict]:
    """Part 1b: error against the continuous solution, against run time, in every hard regime.

    The input is smooth, u = A(L − cos ωt) (:func:`cosine_input_reference` gives the exact
    force of the continuous input, mpmath at 40 digits); each regime is run at a range of
    steps, the error measured at the samples nearest the check times 0.5, 0.5625, … 4 s
    against the exact force there, relative to its maximum; orders by :func:`_order_summary`.
    Returns one dict per regime (steps, errors, run times, orders)."""
    rng = np.random.default_rng(2026)
    out = []
    for reg in _regimes(quick):
        p = reg.params
        A, om = COS_AMPLITUDE, COS_OMEGA
        cache: dict[float, float] = {}
        rows = []
        for h in reg.steps:
            t = _regime_grid(reg, h, rng)
            u = A * (reg.level - np.cos(om * t))
            ub = A * (reg.level - 1.0)
            F, dt = _timed(lambda: sdves_force(t, u, p, u_before=ub), min_time=0.02,
                           max_reps=20)
            idx = np.unique(np.searchsorted(t, _HARD_CHECKS).clip(0, t.shape[0] - 1))
            want = [float(x) for x in t[idx] if float(x) not in cache]
            for x, f in zip(want, cosine_input_reference(want, p, A, om, level=reg.level)):
                cache[x] = f
            ref = np.array([cache[float(x)] for x in t[idx]])
            gaps = np.diff(t)
            h_eff = float(gaps.max() if reg.grid == "graded" else gaps.mean())
            rows.append({"h": h_eff, "N": int(t.shape[0]), "time_s": dt,
                         "err": float(np.max(np.abs(F[idx] - ref)) / np.max(np.abs(ref))),
                         "finite": bool(np.all(np.isfinite(F)))})
        hs, errs = [r["h"] for r in rows], [r["err"] for r in rows]
        out.append({"regime": reg.name, "params": p.as_dict(), "level": reg.level,
                    "grid": reg.grid, "expected": reg.expect, "note": reg.note, "rows": rows,
                    "local_orders": _local_orders(hs, errs), **_order_summary(hs, errs)})
    return out


# ------------------------------------------------------------------ part 2: mpmath reference
_GL_CACHE: dict[tuple[int, int], tuple[list, list]] = {}


def _gauss_legendre(n: int, dps: int) -> tuple[list[Any], list[Any]]:
    """n-point Gauss–Legendre nodes and weights on [0, 1] at ``dps`` digits (Newton on P_n),
    as mpmath numbers."""
    key = (n, dps)
    if key in _GL_CACHE:
        return _GL_CACHE[key]
    xs, ws = [], []
    with mp.workdps(dps + 10):
        for i in range(1, n + 1):
            x = mp.cos(mp.pi * (i - mp.mpf(1) / 4) / (n + mp.mpf(1) / 2))   # initial guess
            for _ in range(100):
                p0, p1 = mp.mpf(1), x
                for j in range(2, n + 1):
                    p0, p1 = p1, ((2 * j - 1) * x * p1 - (j - 1) * p0) / j
                dp = n * (x * p1 - p0) / (x * x - 1)
                dx = p1 / dp
                x -= dx
                if abs(dx) < mp.mpf(10) ** (-(dps + 5)):
                    break
            xs.append((1 + x) / 2)
            ws.append(1 / ((1 - x * x) * dp * dp))        # 2/((1−x²)P'²) halved for [0, 1]
    _GL_CACHE[key] = (xs, ws)
    return xs, ws


def _gl_error_constant(n: int) -> float:
    """C_n in ∫₀¹ f − Q_n f = C_n f^{(2n)}(ξ) for the n-point Gauss–Legendre rule on [0, 1]."""
    return math.factorial(n) ** 4 / ((2 * n + 1) * math.factorial(2 * n) ** 3)


def _gl_points_for(z: float, dps: int, n_max: int = 16) -> int:
    """Fewest Gauss–Legendre nodes for (A + B x)e^{z x} on [0, 1], |z| <= 1/2, to 10^-(dps+2)
    relative: the 2n-th derivative is at most (|z|^{2n} + 2n |z|^{2n−1})e^{|z|}·max|A + Bx|
    (for a linear factor that may cross zero, |B| <= 2 max|A + Bx|)."""
    target = 10.0 ** (-(dps + 2))
    z = abs(z)
    for n in range(1, n_max + 1):
        bound = (_gl_error_constant(n) * 2 * (z ** (2 * n) + 2 * n * z ** (2 * n - 1))
                 * math.exp(z))
        if bound < target:
            return n
    return n_max


def sdves_reference_mp(t: np.ndarray, u: np.ndarray, params: SDVESParams, indices: np.ndarray,
                       u_before: float | None = None, dps: int = 30) -> np.ndarray:
    """SDVES force (N) at ``indices`` by Gauss–Legendre quadrature of Eq. (N3) in mpmath.

    The interpolant (linear between samples, ``u_before`` — default u[0] — before t[0]) is
    evaluated pointwise; the window [t_n − τ, t_n] is split at every knot (and at t[0]) and each
    piece into sub-pieces with |w/τ|·length <= 1/2, on which the node count is chosen from the
    rule's error bound for (linear)·exponential to stay below 10^-(dps+2). Where u[n] <= 0
    the force is 0 (contact).

    Args:
        t, u: samples (shape (n,)); indices: sample indices to evaluate.
    Returns:
        float64 array of shape (len(indices),).
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    ub = float(u[0]) if u_before is None else float(u_before)
    out = []
    with mp.workdps(dps):
        a, k, c, tau, w, b, uc = (mp.mpf(v) for v in (params.a, params.k, params.c,
                                                     params.tau, params.w, params.b,
                                                     params.u_c))
        lam = w / tau
        T: dict[int, object] = {}
        U: dict[int, object] = {}

        def tm(i):
            if i not in T:
                T[i] = mp.mpf(float(t[i]))
            return T[i]

        def um(i):
            if i not in U:
                U[i] = mp.mpf(float(u[i]))
            return U[i]

        for n in indices:
            n = int(n)
            un = um(n)
            if un <= 0:
                out.append(0.0)
                continue
            tn = tm(n)
            s = tn - tau
            # pieces (lo, hi, u_lo, u_hi) on which u is linear (or constant before t[0])
            first = max(int(np.searchsorted(t, float(s), side="right")) - 1, 0)
            while first > 0 and tm(first) > s:
                first -= 1
            pieces = []
            if s < tm(0):
                pieces.append((s, tm(0), mp.mpf(ub), mp.mpf(ub)))
            for i in range(first, n):
                lo, hi = tm(i), tm(i + 1)
                if hi <= s:
                    continue
                ulo, uhi = um(i), um(i + 1)
                if lo < s:                     # the window starts inside this segment
                    ulo = ulo + (uhi - ulo) * (s - lo) / (hi - lo)
                    lo = s
                pieces.append((lo, hi, ulo, uhi))
            J = mp.mpf(0)
            for lo, hi, ulo, uhi in pieces:
                length = hi - lo
                if length <= 0:
                    continue
                z = abs(float(lam * length))
                m = max(1, int(math.ceil(z / 0.5)))
                sub = length / m
                xs, ws = _gauss_legendre(_gl_points_for(z / m, dps), dps)
                slope = (uhi - ulo) / length
                for j in range(m):
                    a0 = lo + j * sub
                    acc = mp.mpf(0)
                    for x, wt in zip(xs, ws):
                        al = a0 + x * sub
                        acc += wt * (un - (ulo + slope * (al - lo))) * mp.exp(lam * (al - s))
                    J += acc * sub
            F = k * un ** a + 2 * c / tau ** 2 * (un / uc) ** b * J
            out.append(float(F))
    return np.array(out)


def _phi2_mp(w: float, dps: int = 30) -> Any:
    """φ₂(w) = (e^w − 1 − w)/w² (1/2 at w = 0) as an mpmath number at ``dps`` digits."""
    with mp.workdps(dps):
        wm = mp.mpf(w)
        return mp.mpf(1) / 2 if wm == 0 else (mp.expm1(wm) - wm) / wm ** 2


def short_memory_reference(t: np.ndarray, u: np.ndarray, params: SDVESParams,
                           indices: np.ndarray) -> np.ndarray:
    """Exact force (N) when τ is below every sample step: the window lies inside the segment
    ending at t_n, so J = τ² φ₂(w) u̇ and F = k u^a + 2 c φ₂(w) u̇ (u/u_c)^b (u > 0), with u̇ the
    slope of that segment (0 at the first sample, u held before). mpmath, 30 digits."""
    p2 = _phi2_mp(params.w)
    out = []
    with mp.workdps(30):
        for n in indices:
            n = int(n)
            un = mp.mpf(float(u[n]))
            if un <= 0:
                out.append(0.0)
                continue
            v = mp.mpf(0) if n == 0 else ((un - mp.mpf(float(u[n - 1])))
                                          / (mp.mpf(float(t[n])) - mp.mpf(float(t[n - 1]))))
            F = (params.k * un ** mp.mpf(params.a)
                 + 2 * mp.mpf(params.c) * p2 * v * (un / mp.mpf(params.u_c)) ** mp.mpf(params.b))
            out.append(float(F))
    return np.array(out)


# ------------------------------------------------------------------- part 2: the cases
def _random_grid(rng: np.random.Generator, n: int, mean_step: float, spread: float = 100.0,
                 t0: float = 0.0) -> np.ndarray:
    """n strictly increasing times, steps log-uniform over a factor ``spread``, given mean."""
    h = spread ** rng.uniform(-0.5, 0.5, n - 1)
    h *= mean_step / h.mean()
    return t0 + np.concatenate([[0.0], np.cumsum(h)])


def _wiggly(rng, t, u0, amp, period, noise):
    """u0 + amp·(smooth multi-tone signal) + white noise — a positive, measured-looking trace."""
    ph = rng.uniform(0, 2 * np.pi, 3)
    s = (np.sin(2 * np.pi * t / period + ph[0]) + 0.5 * np.sin(2 * np.pi * 2.7 * t / period + ph[1])
         + 0.25 * np.sin(2 * np.pi * 7.1 * t / period + ph[2]))
    return u0 + amp * s + noise * rng.standard_normal(t.shape[0])


def _protocol_trace(rng, height, rate, strain, wait, mean_step, cycles=1, noise=0.0):
    """Ramp (strain·height at rate·height), hold ``wait``, unload to 0; repeated ``cycles``
    times; on a random grid (steps varying 100×). u_before = 0."""
    u_max = strain * height
    v = rate * height
    ramp = u_max / v
    knots_t, knots_u = [0.0], [0.0]
    for _ in range(cycles):
        t_last = knots_t[-1]
        knots_t += [t_last + ramp, t_last + ramp + wait, t_last + 2 * ramp + wait]
        knots_u += [u_max, u_max, 0.0]
    length = knots_t[-1] + 0.1 * ramp
    n = int(length / mean_step)
    t = _random_grid(rng, n, length / (n - 1))
    u = np.interp(t, knots_t, knots_u) + noise * rng.standard_normal(n)
    return t, u


@dataclass
class _Case:
    name: str
    params: SDVESParams
    t: np.ndarray
    u: np.ndarray
    u_before: float | None = None
    reference: str = "gauss"          # or "short" (τ below every step)
    n_ref: int = 12
    tail: bool = False                # reference indices concentrated at the end of the run
    notes: str = ""
    extra: dict = field(default_factory=dict)


def _cases(quick: bool) -> list[_Case]:
    rng = np.random.default_rng(20240611)
    base = preset("2d-6d")                            # a=2.5, k=18e6, c=20e3, τ=50, w=4, b=2.5
    cases: list[_Case] = []

    def trace(n_windows, per_window, params, u0=1.5e-3, amp=0.4e-3, noise=2e-6, spread=100.0):
        n = int(n_windows * per_window) + 1
        t = _random_grid(rng, n, params.tau / per_window, spread=spread, t0=3.0)
        return t, _wiggly(rng, t, u0, amp, 2.3 * params.tau, noise)

    # τ far below the sample step: the window lies inside one segment
    for w in (-50.0, 0.0, 6.0, 50.0):
        t = _random_grid(rng, 2000, 0.05, t0=1.0)
        p = base.replace(tau=1e-6 * float(np.min(np.diff(t))), w=w)
        u = _wiggly(rng, t, 1.5e-3, 0.4e-3, 20.0, 2e-6)
        cases.append(_Case(f"τ ≪ step (τ = 1e-6·min step), w = {w:g}", p, t, u,
                           reference="short", n_ref=400))
    # the same at 1 MHz sampling with u nearly constant between samples (Δu/u ~ 1e-6): the
    # viscous term 2cφ₂(w)u̇(u/u_c)^b has u̇ = Δu/h with h ~ 1e-6 s
    t = _random_grid(rng, 2000, 1e-6, t0=1.0)
    p = base.replace(tau=1e-6 * float(np.min(np.diff(t))), w=6.0)
    u = _wiggly(rng, t, 1.5e-3, 1e-9, 1e-4, 1e-10)
    cases.append(_Case("τ ≪ step at 1 MHz sampling, Δu/u ~ 1e-6, w = 6", p, t, u,
                       reference="short", n_ref=400,
                       notes="a stress case for round-off: the viscous term is formed as "
                       "β·(u_n − u_{n−1}) with the difference taken first (exact), so the error "
                       "stays relative to the variation of u, not to u"))
    # τ far above the run length
    p = base.replace(w=6.0)
    t = _random_grid(rng, 1000, 0.02, t0=0.0)
    p = p.replace(tau=1e3 * (t[-1] - t[0]))
    u = _wiggly(rng, t, 1.5e-3, 0.4e-3, 20.0, 2e-6)
    cases.append(_Case("τ ≫ run (τ = 1e3·run length), w = 6", p, t, u, n_ref=8))
    # weights of the past
    for w in (0.0, -50.0, 50.0):
        p = base.replace(w=w)
        t, u = trace(6, 60, p)
        cases.append(_Case(f"w = {w:g}", p, t, u, n_ref=10))
    # exponents
    for label, ch in (("b = 0", {"b": 0.0}), ("b = 20", {"b": 20.0}), ("a = 0.1", {"a": 0.1}),
                      ("a = 20", {"a": 20.0}), ("a = 7.3, b = 13.7 (general powers)",
                                                {"a": 7.3, "b": 13.7})):
        p = base.replace(**ch)
        t, u = trace(5, 50, p)
        cases.append(_Case(label, p, t, u, n_ref=8))
    # u exactly 0 and negative: a trace through contact loss with exact zeros
    p = base
    t = _random_grid(rng, 1500, p.tau / 60, t0=0.0)
    u = 1.2e-3 * np.sin(2 * np.pi * t / (1.7 * p.tau)) + 2e-6 * rng.standard_normal(t.shape[0])
    u[::7] = np.where(u[::7] < 0, 0.0, u[::7])
    u[np.abs(u) < 1e-4] = 0.0
    cases.append(_Case("u exactly 0 and negative (contact lost and regained)", p, t, u,
                       u_before=0.0, n_ref=12,
                       extra={"zero_or_negative_samples": int(np.sum(u <= 0))}))
    # stiff spring
    p = base.replace(a=1.0, k=1e12)
    t, u = trace(5, 50, p)
    cases.append(_Case("k = 1e12 (a = 1)", p, t, u, n_ref=8))
    # long runs
    per_window = 8 if quick else 16
    for w in (-5.0, 0.0, 6.0):
        p = base.replace(w=w)
        t, u = trace(10_000, per_window, p, noise=1e-5)
        cases.append(_Case(f"long run: 10^4 windows, w = {w:g}", p, t, u, n_ref=12, tail=True))
    # the paper's protocols with Table II sets (noisy u, random grids)
    t, u = _protocol_trace(rng, 88.15e-3, 3e-5, 0.03, 1000.0, 1.0, noise=0.5e-6)
    cases.append(_Case("Protocol 1, Table II set 1a (≈1500 samples/window, noisy)",
                       preset("1a"), t, u, u_before=0.0, n_ref=6 if quick else 12))
    t, u = _protocol_trace(rng, 90.3e-3, 2e-3, 0.055, 0.0, 0.1, cycles=3, noise=0.5e-6)
    cases.append(_Case("Protocol 4, Table II set 4h (3 cycles to zero strain, noisy)",
                       preset("4h"), t, u, u_before=0.0, n_ref=6 if quick else 12))
    return cases


def _reference_indices(case: _Case, F: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = case.t.shape[0]
    k = min(case.n_ref, n)
    if case.tail:
        idx = np.concatenate([np.arange(n - k // 2, n), rng.choice(n, k - k // 2, replace=False)])
    else:
        idx = rng.choice(n, k, replace=False)
    extra = [0, n - 1, int(np.argmax(np.abs(F))), int(np.argmin(F))]
    off = np.flatnonzero(case.u <= 0)
    if off.size:                         # the first sample out of contact and the regain
        extra.append(int(off[0]))
        back = np.flatnonzero((case.u[1:] > 0) & (case.u[:-1] <= 0))
        extra += [int(b) + 1 for b in back[:2]]
    return np.unique(np.concatenate([idx, extra]))


def extreme_cases(quick: bool = False) -> list[dict]:
    """Part 2: every stiff/extreme case, its max error relative to max|F| and finiteness."""

    rng = np.random.default_rng(7)
    rows = []
    for case in _cases(quick):
        t0 = time.perf_counter()
        F = sdves_force(case.t, case.u, case.params, u_before=case.u_before)
        run_time = time.perf_counter() - t0
        finite = bool(np.all(np.isfinite(F)))
        idx = _reference_indices(case, F, rng)
        if case.reference == "short":
            ref = short_memory_reference(case.t, case.u, case.params, idx)
        else:
            ref = sdves_reference_mp(case.t, case.u, case.params, idx, u_before=case.u_before)
        scale = float(np.max(np.abs(ref)))
        err = float(np.max(np.abs(F[idx] - ref)) / scale) if scale > 0 else float(
            np.max(np.abs(F[idx] - ref)))
        gaps = np.diff(case.t)
        p = case.params
        row = {
            "case": case.name,
            "params": p.as_dict(),
            "samples": int(case.t.shape[0]),
            "samples_per_window": float(p.tau / gaps.mean()),
            "step_ratio": float(gaps.max() / gaps.min()),
            "windows": float((case.t[-1] - case.t[0]) / p.tau),
            "reference": ("exact short-memory formula" if case.reference == "short"
                          else "mpmath Gauss–Legendre"),
            "reference_points": int(idx.shape[0]),
            "max_rel_error": err,
            "all_finite": finite,
            "max_abs_F": float(np.max(np.abs(F))) if finite else float("nan"),
            "min_F": float(np.min(F)) if finite else float("nan"),
            "run_time_s": run_time,
            "notes": case.notes,
            **case.extra,
        }
        if "zero_or_negative_samples" in case.extra:
            row["force_zero_where_u_le_0"] = bool(np.all(F[case.u <= 0] == 0.0))
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ writing
def _fmt(x: float, digits: int = 2) -> str:
    if x == 0:
        return "0"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.{digits}e}"


def _plot(conv: dict, path: Path) -> None:
    # the object-oriented API with an explicit Agg canvas: no pyplot, no global backend switch
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = conv["rows"]
    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    style = {"ours": ("o-", "(a) sdves_force (exact for the interpolant)"),
             "direct": ("s-", "(b) direct trapezoid, O(N·M)"),
             "fft": ("^-", "(c) FFT convolution"),
             "graded": ("x--", "(a) on a graded grid (steps ×10)")}
    for name, (mk, label) in style.items():
        err = [r[f"err_{name}"] for r in rows]
        tm = [r[f"time_{name}"] for r in rows]
        ax1.loglog(tm, err, mk, label=label)
        hs = [r["h_max_graded"] if name == "graded" else r["h"] for r in rows]
        ax2.loglog(hs, err, mk, label=f"{label}: order {conv['orders'][name]:.2f}")
    h = np.array([r["h"] for r in rows])
    e0 = rows[0]["err_ours"]
    ax2.loglog(h, e0 * (h / h[0]) ** 2, "k:", label="slope 2")
    ax1.set_xlabel("run time [s]")
    ax1.set_ylabel("max |F − F_exact| / max |F_exact|")
    ax1.set_title("error against run time")
    ax2.set_xlabel("step h [s] (graded grid: largest step)")
    ax2.set_title("error against step")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("SDVES, u = A(1 − cos ωt) from rest: convergence of three evaluation methods",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _markdown(conv: dict, cases: list[dict], png_name: str, elapsed: float, quick: bool,
              hard_lines: list[str] | None = None) -> str:
    p = conv["params"]
    lines = [
        "# SDVES numerics report",
        "",
        f"Generated {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')} on "
        f"{platform.machine()} ({os.cpu_count()} CPUs), Python {platform.python_version()}, "
        f"NumPy {np.__version__}{' — quick mode' if quick else ''}. "
        f"Generation took {elapsed:.1f} s.",
        "",
        "## 1. Error against run time",
        "",
        "Input: u(t) = A(1 − cos ωt) for t ≥ 0, at rest before, with "
        f"A = {conv['amplitude'] * 1e3:g} mm, ω = {conv['omega']:.6g} rad/s; parameters "
        f"a = {p['a']:g}, k = {p['k']:.6g} N/m^a, c = {p['c']:g} N·s/m, τ = {p['tau']:g} s, "
        f"w = {p['w']:g}, b = {p['b']:g}, u_c = {p['u_c'] * 1e3:g} mm; run length "
        f"{conv['run_windows']} τ. Exact answer: the closed form of the window integral "
        "(see `app.services.reports.numerics.cosine_input_reference`), evaluated with mpmath at 40 "
        f"digits at {conv['checks']} check times t = jτ/16 (sample times of every grid). "
        "Error = max |F − F_exact| / max |F_exact| over the check times; run time = best of "
        "repeated calls.",
        "",
        "All three methods use only the samples, so they share the O(h²) error of linear "
        "interpolation of a smooth input: (a) integrates the piecewise-linear interpolant "
        "exactly, (b) and (c) apply the trapezoid rule to the window's samples (identical "
        "discretisation, different cost). (a) is also run on a graded non-uniform grid with the "
        "same number of samples (steps varying 10×), which (c) cannot handle.",
        "",
        "| samples/window M | step h [s] | samples N | (a) error | (a) time [s] | "
        "(b) direct error | (b) time [s] | (c) FFT error | (c) time [s] | "
        "(a) graded-grid error |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in conv["rows"]:
        lines.append(
            f"| {r['M']} | {_fmt(r['h'])} | {r['N']} | {_fmt(r['err_ours'])} | "
            f"{_fmt(r['time_ours'])} | {_fmt(r['err_direct'])} | {_fmt(r['time_direct'])} | "
            f"{_fmt(r['err_fft'])} | {_fmt(r['time_fft'])} | {_fmt(r['err_graded'])} |")
    o = conv["orders"]
    lines += [
        "",
        "Measured convergence orders (least-squares slope of log error against log step over "
        "the four finest steps; 2 expected):",
        "",
        "| method | order |",
        "|---|---:|",
        f"| (a) sdves_force | {o['ours']:.2f} |",
        f"| (b) direct quadrature | {o['direct']:.2f} |",
        f"| (c) FFT convolution | {o['fft']:.2f} |",
        f"| (a) on the graded grid (against its largest step) | {o['graded']:.2f} |",
        "",
        f"![error against run time and step]({png_name})",
        "",
        *(hard_lines or []),
        "## 2. Stiff and extreme cases",
        "",
        "Each case runs `sdves_force` on the whole trace and compares the force at the listed "
        "number of sample indices (random ones, the first and last sample, the largest and the "
        "smallest force; for the long runs half of them at the end) with an mpmath reference "
        "written independently of the implementation: Gauss–Legendre quadrature at 30 digits of "
        "Eq. (N3) evaluated pointwise on the piecewise-linear interpolant, split at every knot; "
        "for τ below the sample step the exact single-segment answer 2cφ₂(w)u̇(u/u_c)^b "
        "(+ k u^a). Error = max |F − F_ref| / max |F_ref|. Unless stated, grids are random with "
        "steps varying 100× and u carries noise. Target: ≤ 1e-10.",
        "",
        "| case | samples | samples/window | windows | reference points | max error / max\\|F\\| "
        "| all finite | ≤ 1e-10 | max\\|F\\| [N] | min F [N] |",
        "|---|---:|---:|---:|---:|---:|---|---|---:|---:|",
    ]
    for r in cases:
        ok = r["all_finite"] and r["max_rel_error"] <= 1e-10
        lines.append(
            f"| {r['case']} | {r['samples']} | {r['samples_per_window']:.3g} | "
            f"{r['windows']:.3g} | {r['reference_points']} | {_fmt(r['max_rel_error'])} | "
            f"{'yes' if r['all_finite'] else 'NO'} | {'yes' if ok else 'NO'} | "
            f"{r['max_abs_F']:.3g} | {r['min_F']:.3g} |")
    zero = [r for r in cases if "zero_or_negative_samples" in r]
    lines += [""]
    for r in zero:
        lines.append(
            f"Contact case: {r['zero_or_negative_samples']} samples have u ≤ 0; the force is "
            f"exactly 0 at all of them: {'yes' if r['force_zero_where_u_le_0'] else 'NO'}.")
    lines += [
        "",
        "min F < 0 is the model's own tensile prediction (u > 0 while unloading fast, b < a, or "
        "noise-driven velocities when τ is short); it is reported, not clipped. Where u ≤ 0 the "
        "force is 0 (contact).",
    ]
    noted = [r for r in cases if r["notes"]]
    if noted:
        lines += [""] + [f"*{r['case']}*: {r['notes']}." for r in noted]
    bad = [r for r in cases if not (r["all_finite"] and r["max_rel_error"] <= 1e-10)]
    if bad:
        lines += ["", "**Cases above the 1e-10 target:** " + "; ".join(
            f"{r['case']} ({_fmt(r['max_rel_error'])})" for r in bad) + "."]
    lines.append("")
    return "\n".join(lines)


def _plot_hard(hard: list[dict], path: Path) -> None:
    """Error against run time, and against step, of every regime of part 1b (Agg, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    for i, r in enumerate(hard):
        err = [max(x["err"], 1e-17) for x in r["rows"]]
        mk = "os^vx+dph*<>"[i % 12] + "-"
        ax1.loglog([x["time_s"] for x in r["rows"]], err, mk, ms=4, label=r["regime"])
        ax2.loglog([x["h"] for x in r["rows"]], err, mk, ms=4)
    for ax in (ax1, ax2):
        ax.axhline(ROUND_OFF, color="0.5", lw=0.8, ls=":")
        ax.grid(True, which="both", alpha=0.3)
    ax1.set_xlabel("run time of sdves_force [s]")
    ax1.set_ylabel("max |F − F_continuous| / max |F_continuous|")
    ax2.set_xlabel("step h [s] (graded: largest, random: mean)")
    ax1.legend(fontsize=6, loc="lower left")
    fig.suptitle("SDVES on the hard cases: error against the continuous solution", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _hard_markdown(hard: list[dict], png_name: str) -> list[str]:
    """Part 1b of the report: the summary table per regime, then every regime's steps."""
    lines = [
        "## 1b. Error against run time on the hard cases",
        "",
        "Each regime runs `sdves_force` on the smooth input u = A(L − cos ωt) (L = 1: from "
        "rest; L = 0.5: crossing zero, held at A(L − 1) before t = 0) sampled at a range of "
        "steps, and compares the force at the samples nearest t = 0.5, 0.5625, … 4 s with "
        "the exact force of the **continuous** input (the closed form of the hereditary "
        "integral, `cosine_input_reference`, mpmath at 40 digits) — the error of the whole "
        "computation, not its agreement with the interpolant. Error = max |F − F_exact| / "
        "max |F_exact|; run time = best of repeated calls on this machine. Orders: least-"
        f"squares slopes of log error against log step over the coarse and the fine half of "
        f"the steps whose error is above round-off ({ROUND_OFF:g}); where they differ by more "
        "than 0.4 the step at which the local order crosses between them.",
        "",
        "| regime | steps h [s] | order (coarse h) | order (fine h) | where it changes | "
        "expected | error at the finest h | run time there [s] |",
        "|---|---|---:|---:|---|---|---:|---:|",
    ]
    for r in hard:
        hs = [x["h"] for x in r["rows"]]
        parts = [] if r["changes_at"] is None else [f"near h = {r['changes_at']:.2g} s"]
        if r["round_off_below"] is not None:
            parts.append(f"round-off from h = {r['round_off_below']:.2g} s down")
        change = "; ".join(parts) or "—"
        def o(v: float) -> str:
            return "—" if not math.isfinite(v) else f"{v:.2f}"

        last = r["rows"][-1]
        lines.append(
            f"| {r['regime']} | {_fmt(max(hs))} … {_fmt(min(hs))} | {o(r['coarse'])} | "
            f"{o(r['fine'])} | {change} | {r['expected']} | {_fmt(last['err'])} | "
            f"{_fmt(last['time_s'])} |")
    lines += [""] + [f"*{r['regime']}*: {r['note']}." for r in hard if r["note"]]
    lines += [
        "",
        "The first-order regime of τ → 0 is the model's own Kelvin–Voigt-like limit, not a "
        "defect: with τ below the step the whole window lies inside the newest segment, "
        "where the interpolant is a straight line, so the viscous term uses that segment's "
        "slope — a backward difference of u̇, first order in h. It turns second order once "
        "the step is below τ (docs/model.md, \"Numerics\", says which step to choose).",
        "",
        f"![error against run time on the hard cases]({png_name})",
        "",
        "Every step of every regime:",
        "",
        "| regime | h [s] | samples | error | run time [s] | local order |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in hard:
        orders = [float("nan")] + r["local_orders"]
        for x, lo in zip(r["rows"], orders):
            lo_s = "" if not math.isfinite(lo) else f"{lo:.2f}"
            lines.append(f"| {r['regime']} | {_fmt(x['h'])} | {x['N']} | {_fmt(x['err'])} | "
                         f"{_fmt(x['time_s'])} | {lo_s} |")
    lines.append("")
    return lines


def write_numerics_report(out_dir: str | Path, *, quick: bool = False) -> Path:
    """Write the SDVES numerics report into ``out_dir`` (created if needed).

    Files: ``numerics.md`` (Markdown report), ``numerics.png`` (error against run time and
    against step), ``numerics_hard.png`` (the same for the hard cases of part 1b),
    ``numerics.json`` (all numbers).

    Args:
        out_dir: directory (str or Path).
        quick: fewer step sizes (M = 16..256) and shorter long runs, for smoke tests.
    Returns:
        Path of ``numerics.md``.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    conv = convergence_study(quick)
    cases = extreme_cases(quick)
    hard = hard_cases_study(quick)
    png, png_hard = out / "numerics.png", out / "numerics_hard.png"
    _plot(conv, png)
    _plot_hard(hard, png_hard)
    elapsed = time.perf_counter() - start
    md = out / "numerics.md"
    md.write_text(_markdown(conv, cases, png.name, elapsed, quick,
                            _hard_markdown(hard, png_hard.name)), encoding="utf-8")
    (out / "numerics.json").write_text(
        json.dumps({"convergence": conv, "cases": cases, "hard_cases": hard, "quick": quick,
                    "elapsed_s": elapsed}, indent=1), encoding="utf-8")
    return md
