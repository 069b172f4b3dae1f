"""The paper's analyses of compression traces, for measured data and for a model.

SI units: t in s, displacement u in m (compression positive), force F in N, energy in J;
strains are dimensionless (u / height when the packing height is known).

* :func:`cycle_energies` / :func:`dissipation_power_law`: energy dissipated per loading /
  unloading cycle, W = ∮ F du (trapezoidal rule over the loop; > 0 when the loading force
  exceeds the unloading force), and its power law W ∝ ε_max^α (Protocol 5; the paper reports
  α ≈ 3 experimentally, Fig. 7i).
* :func:`peak_force_vs_rate`: the peak force of every loading ramp against its strain rate
  (Protocol 6, Fig. 7f) and the log-log slope.
* :func:`relaxation_analysis`: every hold at constant displacement in contact: force at the
  start and end, relaxed fraction, fitted exponential decay F_∞ + A·e^{−(t−t0)/τ_r} and the
  model-free times to 50 % and 90 % of the drop.
* :func:`minimum_force`: the smallest (most tensile) force and whether it is significantly
  below zero (more than 3 noise standard deviations).
* :func:`creep_analysis`: stress control, the displacement creep at every plateau of the
  imposed force (exponential fit, t50, t90), for the data and the inverse SDVES.
* :func:`decompose_force`: elastic and viscous SDVES forces from a measured displacement
  (paper Fig. 6d–e) with the misfit to the measured or imposed force and the over/undershoot
  after force steps.
* :func:`analyze`: all of them for one trace, for the data and (given parameters) the model.

Segmentation is done on the displacement alone: turning points with a hysteresis of 2 % of
the displacement range (and at least 5 noise standard deviations) split the trace into
loading and unloading legs; a hold is the plateau around a turning point where u stays within
0.5 % of the range (and 5 σ) of the turning value for at least 1 % of the trace duration.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray
from core.jsonio import to_jsonable

from .fit import force_floor, inverse_prediction, model_force, noise_sigma

__all__ = ["turning_points", "split_cycles", "cycle_energies", "dissipation_power_law",
           "loading_legs", "peak_force_vs_rate", "find_holds", "relaxation_analysis",
           "creep_analysis",
           "fit_exponential_relaxation", "minimum_force", "decompose_force", "power_law",
           "analyze", "AnalysisReport"]


# ============================================================================ segmentation
def _threshold(u: np.ndarray, fraction: float, n_sigma: float = 5.0) -> float:
    span = float(np.max(u) - np.min(u))
    return max(fraction * span, n_sigma * noise_sigma(u), 1e-300)


def turning_points(u: npt.ArrayLike, *, threshold: float | None = None) -> list[tuple[int, str]]:
    """Alternating extremes of a sampled displacement: [(index, "min" | "max"), ...].

    An extreme is confirmed once u has moved back by more than ``threshold`` (same unit as u,
    default 2 % of the range of u, at least 5 noise σ); the first and last samples close the
    list. Within a plateau the first sample reaching the extreme value is taken. u: shape (n,),
    any unit (m for displacement; also used on forces, see :func:`creep_analysis`).
    """
    u = np.asarray(u, dtype=float)
    n = u.shape[0]
    if n < 2:
        return [(0, "min")] if n else []
    d = _threshold(u, 0.02) if threshold is None else float(threshold)
    out: list[tuple[int, str]] = []
    # direction from the first significant move
    i_hi = i_lo = 0
    direction = 0
    for i in range(1, n):
        if u[i] > u[i_hi]:
            i_hi = i
        if u[i] < u[i_lo]:
            i_lo = i
        if u[i] - u[i_lo] > d:
            direction = 1
            out.append((i_lo, "min"))
            start = i_lo
            break
        if u[i_hi] - u[i] > d:
            direction = -1
            out.append((i_hi, "max"))
            start = i_hi
            break
    if direction == 0:
        return [(0, "min"), (n - 1, "min")] if n > 1 else [(0, "min")]
    # vectorised walk: from the current extreme find the next confirmed reversal, searching
    # windows that double in length (cost proportional to the leg length, not to n)
    i = start
    while True:
        chunk = 1024
        while True:
            seg = u[i:i + chunk]
            if direction == 1:      # rising: running max, reversal when the drop exceeds d
                rev = np.nonzero(np.maximum.accumulate(seg) - seg > d)[0]
            else:                   # falling: running min, reversal when the rise exceeds d
                rev = np.nonzero(seg - np.minimum.accumulate(seg) > d)[0]
            if rev.size or i + chunk >= n:
                break
            chunk *= 2
        pick = np.argmax if direction == 1 else np.argmin
        kind, other = ("max", "min") if direction == 1 else ("min", "max")
        if rev.size == 0:
            j = i + int(pick(seg))
            out.append((j, kind))
            if j < n - 1:
                out.append((n - 1, other))
            break
        j = i + int(pick(seg[:rev[0] + 1]))
        out.append((j, kind))
        i = j
        direction = -direction
    if out[0][0] != 0:
        out.insert(0, (0, "min" if out[0][1] == "max" else "max"))
    return out


def split_cycles(u: npt.ArrayLike, *, threshold: float | None = None) -> list[tuple[int, int, int]]:
    """Loading/unloading cycles as (start, peak, end) sample indices of u (shape (n,)):
    min → max → min; ``threshold`` as :func:`turning_points`."""
    tp = turning_points(u, threshold=threshold)
    cycles = []
    for k in range(1, len(tp) - 1):
        (i0, k0), (i1, k1), (i2, k2) = tp[k - 1], tp[k], tp[k + 1]
        if k1 == "max" and k0 == "min" and k2 == "min":
            cycles.append((i0, i1, i2))
    return cycles


def loading_legs(u: npt.ArrayLike, *, threshold: float | None = None) -> list[tuple[int, int]]:
    """(start, end) sample indices of every rising leg (min → max) of u (shape (n,));
    ``threshold`` as :func:`turning_points`."""
    tp = turning_points(u, threshold=threshold)
    return [(tp[k][0], tp[k + 1][0]) for k in range(len(tp) - 1)
            if tp[k][1] == "min" and tp[k + 1][1] == "max"]


def find_holds(t: npt.ArrayLike, u: npt.ArrayLike, *, tol: float | None = None,
               min_duration: float | None = None,
               threshold: float | None = None) -> list[tuple[int, int, str]]:
    """Plateaus of constant displacement: (first, last, "max" | "min") indices.

    The plateau around each turning point: the contiguous samples with |u − u_turn| <= tol
    (default 0.5 % of the range of u, at least 5 noise σ), kept if it lasts at least
    ``min_duration`` (default 1 % of the trace duration, at least 10 samples).
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    tol = _threshold(u, 0.005) if tol is None else float(tol)
    min_duration = 0.01 * float(t[-1] - t[0]) if min_duration is None else float(min_duration)
    holds = []
    last_end = -1
    for i, kind in turning_points(u, threshold=threshold):
        ref = np.median(u[max(0, i - 2): i + 3])
        within = np.abs(u - ref) <= tol
        if not within[i]:
            continue
        right = np.nonzero(~within[i:])[0]
        j = i + (int(right[0]) - 1 if right.size else u.shape[0] - 1 - i)
        left = np.nonzero(~within[:i + 1][::-1])[0]
        s = i - (int(left[0]) - 1 if left.size else i)
        s = max(s, last_end + 1)
        if j - s >= 10 and t[j] - t[s] >= min_duration:
            holds.append((s, j, kind))
            last_end = j
    return holds


# ============================================================================ dissipation
def _trapz_work(F: np.ndarray, u: np.ndarray) -> float:
    return float(np.sum(0.5 * (F[1:] + F[:-1]) * np.diff(u)))


#: Why a cycle is left out of the dissipation power law (the ``flag`` of a cycle).
CYCLE_FLAGS = {"initial": "initial loading ramp (starts at the first sample)",
               "final": "final unloading ramp (ends at the last sample)",
               "open": "loop not closed (start and end strain differ by more than the "
                       "tolerance)",
               "negative": "negative dissipation (∮F du < 0)",
               "contact": "the plate was off the packing for most of the loop (force at the "
                          "noise floor): not an in-contact loop"}


def cycle_energies(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *,
                   height: float | None = None,
                   mask: npt.ArrayLike | None = None,
                   threshold: float | None = None, sigma_force: float | None = None,
                   closure_tol: float = 0.05) -> list[dict]:
    """Energy of every loading/unloading cycle, with whether it is a closed loop.

    Returns one dict per cycle: indices start/peak/end, t_peak (s), u_min, u_max (m),
    amplitude = u_max − u_min (m), closure = u[end] − u[start] (m), strain_max,
    strain_amplitude and strain_closure (if ``height``), W_load = ∫ F du on loading (J),
    W_unload = −∫ F du on unloading (J, the work returned), W = W_load − W_unload = ∮ F du
    (J, dissipated; a true loop energy only when the loop is closed) and W_sigma (J), its
    standard deviation from white force noise of level ``sigma_force`` (N; default the
    robust estimate of :func:`models.fit.noise_sigma`, pass 0 for a noise-free model curve),
    closed (|closure| <= ``closure_tol`` × amplitude, at least 5 noise σ of u) and flag: ""
    for a loop the power law may use, else a key of :data:`CYCLE_FLAGS` (the initial loading
    and final unloading ramps, open loops, loops in which the packing left the plate,
    negative dissipation). Cycles whose peak is outside ``mask`` are skipped.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    sigma_f = noise_sigma(F) if sigma_force is None else float(sigma_force)
    sigma_u = noise_sigma(u)
    n = u.shape[0]
    out = []
    keep = None if mask is None else np.asarray(mask, dtype=bool)
    for s, p, e in split_cycles(u, threshold=threshold):
        if keep is not None and not keep[p]:
            continue
        w_load = _trapz_work(F[s:p + 1], u[s:p + 1])
        w_unload = -_trapz_work(F[p:e + 1], u[p:e + 1])
        du = np.diff(u[s:e + 1])
        weights = 0.5 * (np.concatenate([du, [0.0]]) + np.concatenate([[0.0], du]))
        amplitude = float(u[p] - min(u[s], u[e]))
        closure = float(u[e] - u[s])
        closed = abs(closure) <= max(closure_tol * amplitude, 5.0 * sigma_u)
        W = w_load - w_unload
        flag = ("initial" if s == 0 else "final" if e == n - 1 else "" if closed else "open")
        if not flag and _lost_contact(F[s:e + 1], sigma_f):
            flag = "contact"
        if not flag and W < 0:
            flag = "negative"
        row = {"start": int(s), "peak": int(p), "end": int(e), "t_peak": float(t[p]),
               "u_min": float(min(u[s], u[e])), "u_max": float(u[p]),
               "amplitude": amplitude, "closure": closure, "closed": bool(closed),
               "flag": flag, "W_load": w_load, "W_unload": w_unload, "W": W,
               "W_sigma": sigma_f * float(np.sqrt(np.sum(weights ** 2)))}
        if height:
            row["strain_max"] = float(u[p]) / height
            row["strain_amplitude"] = amplitude / height
            row["strain_closure"] = closure / height
        out.append(row)
    return out


#: A loop is out of contact when its force is at the noise floor for more than this fraction
#: of its samples.
OFF_CONTACT_FRACTION = 0.5


def _lost_contact(F: np.ndarray, sigma: float) -> bool:
    """The plate was off the packing for most of this loop: its force, smoothed over 1/50
    of the loop (m samples), is at the noise floor 3σ/√m (a noise-free curve: 0 or below)
    for more than :data:`OFF_CONTACT_FRACTION` of the samples."""
    m = max(1, F.shape[0] // 50)
    smooth = _running_mean_same(F, m) if m > 1 else F
    floor = 3.0 * sigma / math.sqrt(m) if sigma > 0 else 0.0
    return bool(smooth.shape[0]) and float(np.mean(smooth <= floor)) > OFF_CONTACT_FRACTION


def power_law(x: npt.ArrayLike, y: npt.ArrayLike, *, min_log_span: float = math.log(1.2)) -> dict:
    """Least-squares fit of ln y = α ln x + ln C over the points with x, y > 0.

    Returns exponent α, its standard error, prefactor C, R² and the number of points
    (NaN when fewer than 2 points, or 3 for the error, or when x spans less than a factor
    e^min_log_span).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    n = int(ok.sum())
    res = {"exponent": math.nan, "stderr": math.nan, "prefactor": math.nan, "r2": math.nan,
           "n": n}
    if n < 2:
        return res
    lx, ly = np.log(x[ok]), np.log(y[ok])
    if np.ptp(lx) == 0 or np.ptp(lx) < min_log_span:
        return res
    A = np.column_stack([lx, np.ones(n)])
    coef, *_ = np.linalg.lstsq(A, ly, rcond=None)
    fit = A @ coef
    ss_res = float(np.sum((ly - fit) ** 2))
    ss_tot = float(np.sum((ly - ly.mean()) ** 2))
    with np.errstate(over="ignore"):
        pref = float(np.exp(coef[1]))
    res.update(exponent=float(coef[0]), prefactor=pref,
               r2=1 - ss_res / ss_tot if ss_tot > 0 else math.nan)
    if n > 2:
        s2 = ss_res / (n - 2)
        res["stderr"] = float(math.sqrt(s2 / float(np.sum((lx - lx.mean()) ** 2))))
    return res


def dissipation_power_law(cycles: list[dict], *, x: str = "strain_max") -> dict:
    """Power law W = C·x^α over the closed loops among ``cycles`` (x = "strain_max",
    "u_max" or "strain_amplitude").

    Only cycles without a ``flag`` (see :func:`cycle_energies`: not the initial or final
    ramp, closed, in contact throughout, non-negative dissipation) are fitted; ``n`` is the
    number of loops used, ``range`` the [smallest, largest] x among them (the law's range of
    validity), ``left_out`` counts the others by flag.

    With noise levels (``W_sigma`` > 0 on every cycle) the fit is weighted least squares on
    the linear scale, W_i − C x_i^α weighted by 1/W_sigma_i, so noisy cycles near W = 0 (or
    below) count with their real weight; started from the log-log fit of the cycles with
    W > 3·W_sigma; standard error of α from the Jacobian with the known noise levels,
    inflated by √(χ²/dof) when that exceeds 1. Without noise levels (a model
    curve) it is the log-log fit of the cycles with W > 0. ``excluded`` counts cycles left
    out; ``method`` says which fit was used.
    """
    from scipy.optimize import least_squares

    left_out: dict[str, int] = {}
    for c in cycles:
        if c.get("flag"):
            left_out[c["flag"]] = left_out.get(c["flag"], 0) + 1
    cycles = [c for c in cycles if not c.get("flag")]
    fit = _power_law_of_loops(cycles, x, least_squares)
    xs = [c[fit["x"]] for c in cycles]
    return {**fit, "left_out": left_out,
            "range": [min(xs), max(xs)] if xs else [math.nan, math.nan]}


def _power_law_of_loops(cycles: list[dict], x: str, least_squares: Callable[..., Any]
                        ) -> dict:
    """Power law W ∝ x^α of the cycles' dissipation ``W`` (J) against their column ``x``
    (``u_max`` when the cycles have no such column), weighted by ``W_sigma`` when every cycle
    has one; ``least_squares`` is scipy's."""
    if cycles and x not in cycles[0]:
        x = "u_max"
    xs = np.array([c[x] for c in cycles], dtype=float)
    ws = np.array([c["W"] for c in cycles], dtype=float)
    sig = np.array([c.get("W_sigma", 0.0) for c in cycles], dtype=float)
    if xs.size < 2 or np.ptp(np.log(np.where(xs > 0, xs, 1.0))) < math.log(1.2):
        return {"exponent": math.nan, "stderr": math.nan, "prefactor": math.nan,
                "r2": math.nan, "n": int(xs.size), "x": x, "excluded": 0,
                "method": "none (fewer than 2 distinct maximum strains)"}
    if xs.size >= 3 and np.all(sig > 0) and np.all(xs > 0):
        strong = ws > 3 * sig
        start = power_law(xs[strong], ws[strong]) if strong.sum() >= 2 else {}
        alpha0 = start.get("exponent", math.nan)
        if not math.isfinite(alpha0):
            alpha0 = 3.0
        xr = float(np.exp(np.mean(np.log(xs))))
        pos = ws > 0
        c0 = float(np.mean(ws[pos] / (xs[pos] / xr) ** alpha0)) if pos.any() else \
            float(np.max(sig))

        def resid(p: FloatArray) -> FloatArray:
            return (p[0] * (xs / xr) ** p[1] - ws) / sig

        res = least_squares(resid, [c0, alpha0], method="lm")
        J = res.jac
        dof = xs.size - 2
        out = {"exponent": float(res.x[1]), "stderr": math.nan,
               "prefactor": float(res.x[0] * xr ** (-res.x[1])), "r2": math.nan,
               "n": int(xs.size), "x": x, "excluded": 0, "method": "weighted linear-scale",
               "chi2_per_dof": float(2 * res.cost / dof) if dof > 0 else math.nan}
        if dof > 0:
            try:
                # the W_sigma are the known noise levels: covariance (JᵀJ)⁻¹, inflated by the
                # reduced χ² when the points scatter more than their noise (no power law)
                cov = np.linalg.inv(J.T @ J) * max(2 * res.cost / dof, 1.0)
                out["stderr"] = float(math.sqrt(cov[1, 1]))
            except np.linalg.LinAlgError:
                pass
        ss_tot = float(np.sum(((ws - np.average(ws, weights=1 / sig ** 2)) / sig) ** 2))
        out["r2"] = 1 - 2 * res.cost / ss_tot if ss_tot > 0 else math.nan
        return out
    use = ws > 0
    res = power_law(xs[use], ws[use])
    return {**res, "x": x, "excluded": int((~use).sum()), "method": "log-log"}


# ============================================================================ rate dependence
def peak_force_vs_rate(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *,
                       height: float | None = None,
                       mask: npt.ArrayLike | None = None,
                       threshold: float | None = None, min_rise: float = 0.5) -> list[dict]:
    """Peak force of every loading ramp against its loading rate.

    A ramp is a rising leg that climbs at least ``min_rise`` of the largest leg (so small
    re-loadings are not counted). The rate is the slope of a straight line through the leg's
    middle 80 % (m/s; strain rate 1/s with ``height``); the peak force is the maximum of the
    force, smoothed by a running mean over 1/5000 of the window (noise would bias the raw
    maximum upwards), from the start of the leg until the next falling leg has ended (i.e.
    including a hold).
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    tp = turning_points(u, threshold=threshold)
    legs = [(tp[k][0], tp[k + 1][0], tp[k + 2][0] if k + 2 < len(tp) else len(u) - 1)
            for k in range(len(tp) - 1) if tp[k][1] == "min" and tp[k + 1][1] == "max"]
    if not legs:
        return []
    rise = [u[e] - u[s] for s, e, _ in legs]
    big = max(rise)
    out = []
    keep = None if mask is None else np.asarray(mask, dtype=bool)
    for (s, e, nxt), r in zip(legs, rise):
        if r < min_rise * big or (keep is not None and not keep[e]):
            continue
        lo = u[s] + 0.1 * r
        hi = u[s] + 0.9 * r
        sel = np.arange(s, e + 1)
        sel = sel[(u[sel] >= lo) & (u[sel] <= hi)]
        if sel.size < 3:
            continue
        slope = float(np.polyfit(t[sel], u[sel], 1)[0])
        seg = F[s:nxt + 1]
        m = max(1, seg.shape[0] // 5000)  # running mean: the raw maximum is biased by noise
        smooth = np.convolve(seg, np.ones(m) / m, mode="same") if m > 1 else seg
        lo_i, hi_i = (m, seg.shape[0] - m) if seg.shape[0] > 2 * m else (0, seg.shape[0])
        ip = s + lo_i + int(np.argmax(smooth[lo_i:hi_i]))
        row = {"start": int(s), "peak_index": int(ip), "velocity": slope,
               "peak_force": float(smooth[ip - s]), "t_peak": float(t[ip]),
               "u_max": float(u[e]), "smoothing": m}
        if height:
            row["strain_rate"] = slope / height
            row["strain_max"] = float(u[e]) / height
        out.append(row)
    _local_log_slopes(out)
    return out


def _local_log_slopes(rows: list[dict]) -> None:
    """Set ``local_slope`` = d ln(peak force)/d ln(rate) on every ramp: the centred
    difference between the neighbouring rates (one-sided at the ends; NaN with fewer than
    two distinct positive rates). A slope falling towards 0 at high rates is saturation."""
    ok = [r for r in rows if r["velocity"] > 0 and r["peak_force"] > 0]
    for r in rows:
        r["local_slope"] = math.nan
    ok.sort(key=lambda r: r["velocity"])
    lx = [math.log(r["velocity"]) for r in ok]
    ly = [math.log(r["peak_force"]) for r in ok]
    for i, r in enumerate(ok):
        lo, hi = max(i - 1, 0), min(i + 1, len(ok) - 1)
        if hi > lo and lx[hi] > lx[lo]:
            r["local_slope"] = (ly[hi] - ly[lo]) / (lx[hi] - lx[lo])


# ============================================================================ relaxation
def _block_means(t: np.ndarray, F: np.ndarray, most: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``t`` and ``F`` over consecutive blocks of ``max(1, n // most)`` samples (the
    last block may be shorter)."""
    k = max(1, t.shape[0] // most)
    starts = np.arange(0, t.shape[0], k)
    sizes = np.diff(np.append(starts, t.shape[0]))
    return np.add.reduceat(t, starts) / sizes, np.add.reduceat(F, starts) / sizes


def fit_exponential_relaxation(t: npt.ArrayLike, F: npt.ArrayLike) -> dict:
    """F(t) ≈ F_inf + A·exp(−(t − t[0])/τ_r) by least squares (A, F_inf linear, τ_r by a
    log-grid then a bounded scalar search). Returns tau (s), F_inf, A (N), rms (N).

    The τ_r search runs on means of consecutive blocks: the log-grid on at most 500 of them,
    the bounded search on at most 2000 (the block means of uniformly sampled
    A·exp(−t/τ) + F_inf are again such an exponential in the block mean times, with the same
    τ); F_inf, A and rms are then solved on every sample."""
    from scipy.optimize import minimize_scalar

    t = np.asarray(t, dtype=float)
    t = t - float(t[0])
    F = np.asarray(F, dtype=float)
    span = float(t[-1]) if t[-1] > 0 else 1.0
    dt = float(np.median(np.diff(t))) if t.shape[0] > 1 else 1.0
    tb, Fb = _block_means(t, F, 2000)
    tg, Fg = _block_means(t, F, 500)

    def solve(ltau: float, tt: FloatArray, FF: FloatArray
              ) -> tuple[float, tuple[float, float]]:
        # linear least squares in (F_inf, A), centred 2x2 normal equations: O(n), no SVD
        e = np.exp(np.maximum(-tt / math.exp(ltau), -700.0))  # no subnormals
        e_mean, F_mean = float(np.mean(e)), float(np.mean(FF))
        de, dF = e - e_mean, FF - F_mean
        see = float(de @ de)
        amp = float(de @ dF) / see if see > 0.0 else 0.0
        r = dF - amp * de
        return float(r @ r), (F_mean - amp * e_mean, amp)

    grid = np.linspace(math.log(max(dt, span * 1e-4)), math.log(span * 100), 60)
    # the whole grid at once: the same centred normal equations, one row per τ; the residual
    # sum of squares of the best (F_inf, A) is |dF|² − (dE·dF)²/|dE|²
    E = np.exp(np.maximum(-tg[None, :] / np.exp(grid)[:, None], -700.0))
    dE = E - E.mean(axis=1, keepdims=True)
    dFg = Fg - Fg.mean()
    see = np.einsum("ij,ij->i", dE, dE)
    proj = dE @ dFg
    explained = np.divide(proj * proj, see, out=np.zeros_like(see), where=see > 0)
    costs = float(dFg @ dFg) - explained
    j = int(np.argmin(costs))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
    if hi > lo:
        best = minimize_scalar(lambda g: solve(g, tb, Fb)[0], bounds=(lo, hi),
                               method="bounded", options={"xatol": 1e-6})
        lt = float(best.x)
    else:
        lt = float(grid[j])
    cost, coef = solve(lt, t, F)
    return {"tau": math.exp(lt), "F_inf": float(coef[0]), "A": float(coef[1]),
            "rms": math.sqrt(cost / t.shape[0]),
            "at_grid_edge": j in (0, len(grid) - 1)}


def _times_to_fractions(t: FloatArray, F: FloatArray, fracs: Sequence[float]) -> list[float]:
    """Time from t[0] until the force, smoothed by a running mean over 1 % of the samples,
    has covered each fraction in ``fracs`` of its change from start to end (NaN if never)."""
    n = F.shape[0]
    w = max(1, n // 100)
    if w > 1:   # the running mean over w samples in O(n), centred as the times ts
        c = np.concatenate([[0.0], np.cumsum(F)])
        Fs = (c[w:] - c[:-w]) / w
        ts = t[w // 2: w // 2 + Fs.shape[0]]
    else:
        Fs, ts = F, t
    start, end = Fs[0], Fs[-1]
    if start == end:
        return [math.nan] * len(fracs)
    out = []
    for frac in fracs:
        target = start + frac * (end - start)
        idx = np.nonzero((Fs - target) * np.sign(end - start) >= 0)[0]
        out.append(float(ts[idx[0]] - t[0]) if idx.size else math.nan)
    return out


def relaxation_analysis(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *,
                        holds: Sequence[tuple[int, int, str]] | None = None,
                        mask: npt.ArrayLike | None = None, min_force: float | None = None
                        ) -> list[dict]:
    """Relaxation of the force during every hold in contact (see :func:`find_holds`).

    Returns per hold: t_start, t_end (s), u (m), F_start, F_end (N, means of the first and
    last 1 % of the hold), relaxed_fraction = (F_start − F_end)/F_start, the exponential fit
    (tau, F_inf, A, rms) and t50, t90 (s): time to 50 %/90 % of the change. Holds with
    |F| below ``min_force`` (default 5 % of max |F|) or outside ``mask`` are skipped.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    holds = find_holds(t, u) if holds is None else holds
    fmin = 0.05 * float(np.max(np.abs(F))) if min_force is None else float(min_force)
    out = []
    keep = None if mask is None else np.asarray(mask, dtype=bool)
    for s, e, kind in holds:
        if keep is not None and not keep[(s + e) // 2]:
            continue
        seg = slice(s, e + 1)
        ts, Fs = t[seg], F[seg]
        m = max(1, Fs.shape[0] // 100)
        f0, f1 = float(np.mean(Fs[:m])), float(np.mean(Fs[-m:]))
        if max(abs(f0), abs(f1)) < fmin or float(np.mean(u[seg])) <= 0:
            continue
        fit = fit_exponential_relaxation(ts, Fs)
        out.append({"start": int(s), "end": int(e), "kind": kind, "t_start": float(ts[0]),
                    "t_end": float(ts[-1]), "u": float(np.mean(u[seg])), "F_start": f0,
                    "F_end": f1, "relaxed_fraction": (f0 - f1) / f0 if f0 else math.nan,
                    "tau": fit["tau"], "F_inf": fit["F_inf"], "A": fit["A"],
                    "fit_rms": fit["rms"], "tau_at_grid_edge": fit["at_grid_edge"],
                    **dict(zip(("t50", "t90"), _times_to_fractions(ts, Fs, (0.5, 0.9))))})
    return out


def creep_analysis(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *,
                   min_force: float | None = None) -> list[dict]:
    """Creep under constant imposed force (stress control): for every plateau of F (see
    :func:`find_holds`, applied to F) with |F| above ``min_force`` (default 5 % of max |F|)
    or at F ≈ 0 after a load (recovery): u at the start and end (m), the exponential fit
    u_∞ − A·e^{−(t−t0)/τ_c} (tau in s) and t50, t90 (s) of the displacement change."""
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    out = []
    for s, e, kind in find_holds(t, F):
        seg = slice(s, e + 1)
        ts, us = t[seg], u[seg]
        m = max(1, us.shape[0] // 100)
        u0, u1 = float(np.mean(us[:m])), float(np.mean(us[-m:]))
        if max(abs(u0), abs(u1)) <= 0:
            continue
        fit = fit_exponential_relaxation(ts, us)
        out.append({"start": int(s), "end": int(e), "t_start": float(ts[0]),
                    "t_end": float(ts[-1]), "F": float(np.mean(F[seg])), "u_start": u0,
                    "u_end": u1, "tau": fit["tau"], "u_inf": fit["F_inf"],
                    "fit_rms": fit["rms"],
                    **dict(zip(("t50", "t90"), _times_to_fractions(ts, us, (0.5, 0.9))))})
    return out


# ============================================================================ tensile force
def _running_mean_same(F: np.ndarray, m: int) -> np.ndarray:
    """``np.convolve(F, np.ones(m) / m, mode="same")`` in O(n) (cumulative sums)."""
    n = F.shape[0]
    c = np.concatenate([[0.0], np.cumsum(F)])
    k = np.arange(n)
    hi = np.minimum(k + (m - 1) // 2, n - 1)
    lo = np.maximum(k + (m - 1) // 2 - m + 1, 0)
    return (c[hi + 1] - c[lo]) / m


def measured_tare(u: npt.ArrayLike, F: npt.ArrayLike, *, mask: npt.ArrayLike | None = None,
                  sigma: float | None = None) -> dict:
    """The force sensor's residual tare error seen in the data: the mean force while the plate
    is at or above the contact point (u <= 0, where no packing can push or pull on it).

    Returns {"value": N, "stderr": N (σ/√n of those samples, σ the noise of the whole
    signal unless given), "samples": n}; value 0 and stderr NaN without such samples."""
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    sel = u <= 0
    if mask is not None:
        sel &= np.asarray(mask, dtype=bool)
    n = int(np.count_nonzero(sel))
    if n == 0:
        return {"value": 0.0, "stderr": math.nan, "samples": 0}
    s = noise_sigma(F) if sigma is None else float(sigma)
    return {"value": float(np.mean(F[sel])), "stderr": s / math.sqrt(n), "samples": n}


def minimum_force(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *,
                  mask: npt.ArrayLike | None = None,
                  sigma: float | None = None, threshold: float | None = None,
                  tare_sd: float | None = None) -> dict:
    """The smallest force overall and while in contact (u > 0), and whether it is a
    significant pull (which a cohesionless packing cannot exert; the paper sees none in
    experiments, the linear models predict one).

    The force is smoothed by a running mean over m = max(1, n/200) samples; with noise σ
    (robust estimate unless given) the smoothed minimum of pure noise reaches about
    −σ/√m·√(2 ln(n/m)), so the noise threshold is −σ/√m·(√(2 ln(n/m)) + 2).

    The tare: a load cell zeroed before the run keeps a residual offset (the tare's own
    noise, ``tare_sd`` N when known), which would read as a pull. Where the data hold samples
    with the plate at or above contact (:func:`measured_tare`) their mean is that offset and
    is subtracted from the contact minimum, unless its standard error exceeds ``tare_sd``
    (a few samples only: the run's tare is then the better estimate, nothing is subtracted);
    the uncertainty σ_t used (that standard error, else ``tare_sd``, else 0) widens the
    threshold: threshold = −√(T_noise² + (3σ_t)²).

    Returns F_min (raw, N), t_min (s), u_at_min (m), F_min_contact (smoothed, in contact,
    tare-corrected, N; NaN if never in contact), t_min_contact, sigma (N), threshold (N,
    negative), tare ({value, stderr, samples, used: "measured" | "run's tare σ" | "none"})
    and ``tensile`` = F_min_contact < threshold.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    sel = np.ones(F.shape[0], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    idx = np.nonzero(sel)[0]
    s = noise_sigma(F[sel]) if sigma is None else float(sigma)
    n = idx.size
    m = max(1, n // 200)
    Fs = _running_mean_same(F, m) if m > 1 else F
    tare: dict = measured_tare(u, F, mask=sel, sigma=s)
    run_tare = float(tare_sd) if tare_sd is not None and math.isfinite(tare_sd) else None
    if tare["samples"] and not (run_tare is not None and tare["stderr"] >= run_tare):
        tare["used"], sigma_t = "measured", float(tare["stderr"])
    elif run_tare is not None:
        tare.update(value=0.0, used="run's tare σ")
        sigma_t = run_tare
    else:
        tare.update(value=0.0, used="none")
        sigma_t = 0.0
    if threshold is None:
        noise_term = s / math.sqrt(m) * (math.sqrt(2 * math.log(max(n / m, 2.0))) + 2.0)
        threshold = -math.hypot(noise_term, 3.0 * sigma_t)
    i = int(idx[np.argmin(F[idx])])
    out: dict = {"F_min": float(F[i]), "t_min": float(t[i]), "u_at_min": float(u[i]),
                 "sigma": s, "F_min_contact": math.nan, "t_min_contact": math.nan,
                 "threshold": float(threshold), "smoothing": m, "tare": tare}
    contact = idx[u[idx] > 0]
    if m > 1:  # keep away from the ends where the running mean is truncated
        contact = contact[(contact >= m) & (contact < F.shape[0] - m)]
    if contact.size:
        j = int(contact[np.argmin(Fs[contact])])
        out.update(F_min_contact=float(Fs[j]) - tare["value"], t_min_contact=float(t[j]))
    fmc = float(out["F_min_contact"])
    out["tensile"] = bool(math.isfinite(fmc) and fmc < threshold)
    return out


# ============================================================================ decomposition
def decompose_force(t: npt.ArrayLike, u: npt.ArrayLike, params: dict, *,
                    F_measured: npt.ArrayLike | None = None, u_before: float | None = None,
                    step_fraction: float | None = 0.2) -> dict:
    """SDVES elastic and viscous force from a measured displacement (paper Fig. 6d–e).

    Args:
        t, u: times (s) and measured displacement (m).
        params: SDVES parameters (dict, SI).
        F_measured: measured (strain control) or imposed (stress control) force, N.
        step_fraction: a jump of the measured force larger than this fraction of max |F|
            between two samples counts as a force step (Protocol 7); None: no step search
            (strain control, where fast ramps also make large jumps).
    Returns:
        dict with arrays ``elastic``, ``viscous``, ``total`` (N) and, with F_measured,
        ``rms`` (N), ``max_abs_error`` (N) and ``steps``: per force step its time, sign, the
        largest over- and undershoot of the model (max and min of F_model − F) until the
        next step (N) and their times, and the same over the first 5 % of the segment
        (``early_overshoot``, ``early_undershoot`` within ``early_window`` s: the paper's
        "over/undershoot at the start of the compression/decompression").
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    total, visc = model_force("sdves", params, t, u, u_before=u_before, return_parts=True)
    out: dict[str, Any] = {"elastic": total - visc, "viscous": visc, "total": total}
    if F_measured is not None:
        Fm = np.asarray(F_measured, dtype=float)
        err = total - Fm
        out["rms"] = float(np.sqrt(np.mean(err ** 2)))
        out["max_abs_error"] = float(np.max(np.abs(err)))
        jumps = np.empty(0, dtype=int)
        if step_fraction is not None:
            jump_min = step_fraction * np.max(np.abs(Fm))
            jumps = np.nonzero(np.abs(np.diff(Fm)) > jump_min)[0] + 1
            if abs(Fm[0]) > jump_min:
                jumps = np.concatenate([[0], jumps])   # the trace starts right after a step from 0
        # a step spread over consecutive samples (finite controller response) counts once
        if jumps.size:
            jumps = jumps[np.concatenate([[True], np.diff(jumps) > 1])]
        steps = []
        bounds = list(jumps) + [Fm.shape[0]]
        for k, j in enumerate(jumps):
            seg = slice(j, bounds[k + 1])
            e = err[seg]
            if e.size == 0:
                continue
            io, iu = int(np.argmax(e)), int(np.argmin(e))
            n_early = max(3, e.size // 20)
            eo, eu = int(np.argmax(e[:n_early])), int(np.argmin(e[:n_early]))
            before = Fm[j - 1] if j > 0 else 0.0
            steps.append({"t": float(t[j]), "direction": "up" if Fm[j] > before else "down",
                          "overshoot": float(e[io]), "t_overshoot": float(t[j + io]),
                          "undershoot": float(e[iu]), "t_undershoot": float(t[j + iu]),
                          "early_window": float(t[j + min(n_early, e.size) - 1] - t[j]),
                          "early_overshoot": float(e[eo]), "early_undershoot": float(e[eu])})
        out["steps"] = steps
    return out


def _change_text(relaxed_fraction: float) -> str:
    """"relaxed by 33.0 % of the initial force" (or "rose by …") for (F_start − F_end)/F_start."""
    if not math.isfinite(relaxed_fraction):
        return "change undetermined"
    verb = "relaxed by" if relaxed_fraction >= 0 else "rose by"
    return f"{verb} {100 * abs(relaxed_fraction):.1f} % of the initial force"


# ============================================================================ all together
@dataclass
class AnalysisReport:
    """Results of :func:`analyze` for one trace: each section for the data and, when model
    parameters were given, for the SDVES model on the same displacement."""

    name: str
    height: float | None
    params: dict | None
    cycles: list = field(default_factory=list)
    cycles_model: list = field(default_factory=list)
    power_law: dict = field(default_factory=dict)
    power_law_model: dict = field(default_factory=dict)
    rates: list = field(default_factory=list)
    rates_model: list = field(default_factory=list)
    rate_slope: dict = field(default_factory=dict)
    rate_slope_model: dict = field(default_factory=dict)
    relaxation: list = field(default_factory=list)
    relaxation_model: list = field(default_factory=list)
    creep: list = field(default_factory=list)
    creep_model: list = field(default_factory=list)
    control: str = "strain"
    min_force: dict = field(default_factory=dict)
    min_force_model: dict = field(default_factory=dict)
    decomposition: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """JSON-compatible summary (decomposition arrays omitted)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["decomposition"] = {k: v for k, v in self.decomposition.items()
                              if not isinstance(v, np.ndarray)}
        return to_jsonable(d)

    def report(self) -> str:
        """Human-readable text."""
        L = [f"analysis of {self.name or 'trace'}"
             + (f" (height {self.height * 1e3:.5g} mm)" if self.height else "")]
        strain = self.height is not None

        def xval(c: dict) -> str:
            return f"{100 * c['strain_max']:7.3f} %" if strain else f"{c['u_max'] * 1e3:8.4f} mm"

        if self.cycles:
            L.append(f"dissipation per cycle (∮F du), {len(self.cycles)} cycle(s):")
            L.append(f"   {'max strain' if strain else 'u_max':>10s} {'W data [J]':>12s}"
                     + (f" {'W model [J]':>12s}" if self.cycles_model else ""))
            L[-1] += f" {'amplitude':>10s} {'closure':>10s}  used?"
            model_by_peak = {c["peak"]: c for c in self.cycles_model}

            height = self.height

            def span(v: float) -> str:
                return (f"{100 * v / height:8.3f} %" if height is not None
                        else f"{v * 1e3:7.4f} mm")

            for c in self.cycles:
                mc = model_by_peak.get(c["peak"])
                L.append(f"   {xval(c):>10s} {c['W']:12.4g} ± {c['W_sigma']:.2g}"
                         + (f" {mc['W']:12.4g}" if mc else "")
                         + f" {span(c['amplitude']):>10s} {span(c['closure']):>10s}  "
                         + ("yes" if not c["flag"] else f"no: {CYCLE_FLAGS[c['flag']]}"))
            for lab, pl in (("data", self.power_law), ("model", self.power_law_model)):
                if pl and math.isfinite(pl.get("exponent", math.nan)):
                    out_txt = ", ".join(f"{k} {CYCLE_FLAGS[f].split(' (')[0]}"
                                        for f, k in pl.get("left_out", {}).items())
                    lo, hi = pl.get("range", (math.nan, math.nan))
                    extent = (f"{100 * lo:.3g}–{100 * hi:.3g} %" if pl["x"].startswith("strain")
                              else f"{lo * 1e3:.4g}–{hi * 1e3:.4g} mm")
                    L.append(f"   power law ({lab}): W ∝ {pl['x']}^α, α = {pl['exponent']:.3f}"
                             f" ± {pl['stderr']:.2g} ({pl['method']} fit over {pl['n']} closed "
                             f"in-contact loop(s), {pl['x']} {extent}"
                             + (f"; left out: {out_txt}" if out_txt else "") + ")")
                elif pl:
                    L.append(f"   power law ({lab}): not determined ({pl.get('method')}; "
                             f"{pl.get('n', 0)} closed loop(s) usable)")
        else:
            L.append("dissipation: no complete loading/unloading cycle found")
        key = "strain_rate" if strain else "velocity"
        unit = "1/s" if strain else "m/s"
        rates = [r[key] for r in self.rates]
        if len(self.rates) >= 2 and max(rates) < 1.2 * min(rates):
            peaks = [r["peak_force"] for r in self.rates]
            L.append(f"peak force: {len(self.rates)} loading ramps, all at {np.median(rates):.4g}"
                     f" {unit}: {min(peaks):.4g} … {max(peaks):.4g} N (no rate dependence "
                     "to analyse)")
        elif len(self.rates) >= 1:
            L.append(f"peak force per loading ramp ({len(self.rates)}):")
            mod = {r["start"]: r for r in self.rates_model}
            for r in self.rates:
                m = mod.get(r["start"])
                ls = r.get("local_slope", math.nan)
                L.append(f"   rate {r[key]:10.4g} {unit}  peak {r['peak_force']:10.4g} N"
                         + (f"  local log-slope {ls:6.3f}" if math.isfinite(ls) else "")
                         + (f"  model {m['peak_force']:10.4g} N" if m else "")
                         + (f" (slope {m['local_slope']:6.3f})"
                            if m and math.isfinite(m.get("local_slope", math.nan)) else ""))
            for lab, sl in (("data", self.rate_slope), ("model", self.rate_slope_model)):
                if sl and math.isfinite(sl.get("exponent", math.nan)):
                    L.append(f"   log-log slope of peak force vs rate ({lab}): "
                             f"{sl['exponent']:.3f}")
        if self.relaxation:
            L.append(f"relaxation at constant strain ({len(self.relaxation)} hold(s)):")
            mod = {r["start"]: r for r in self.relaxation_model}
            for r in self.relaxation:
                m = mod.get(r["start"])
                L.append(f"   t {r['t_start']:9.1f}–{r['t_end']:9.1f} s, u {r['u'] * 1e3:.4g} mm:"
                         f" F {r['F_start']:.4g} → {r['F_end']:.4g} N"
                         f" ({_change_text(r['relaxed_fraction'])}), τ_r {r['tau']:.4g} s,"
                         f" t50 {r['t50']:.4g} s, t90 {r['t90']:.4g} s"
                         + (f"; model τ_r {m['tau']:.4g} s, F_end {m['F_end']:.4g} N"
                            if m else ""))
        if self.creep:
            L.append(f"creep under constant imposed force ({len(self.creep)} plateau(s)):")
            mod = {r["start"]: r for r in self.creep_model}
            for r in self.creep:
                m = mod.get(r["start"])
                L.append(f"   t {r['t_start']:8.1f}–{r['t_end']:8.1f} s, F {r['F']:.4g} N: u "
                         f"{r['u_start'] * 1e3:.4g} → {r['u_end'] * 1e3:.4g} mm, τ_c "
                         f"{r['tau']:.4g} s, t50 {r['t50']:.4g} s, t90 {r['t90']:.4g} s"
                         + (f"; model (inverse) u_end {m['u_end'] * 1e3:.4g} mm, τ_c "
                            f"{m['tau']:.4g} s" if m else ""))
        for lab, mf in (("data", self.min_force), ("model", self.min_force_model)):
            if mf:
                tare = mf.get("tare") or {}
                tare_txt = ""
                if tare.get("used") == "measured":
                    tare_txt = (f", tare-corrected by {tare['value']:.3g} ± "
                                f"{tare['stderr']:.2g} N (the mean of {tare['samples']} samples"
                                " with the plate off the packing)")
                elif tare.get("used") == "run's tare σ":
                    tare_txt = ", the run's tare σ in the threshold"
                L.append(f"minimum force ({lab}): {mf['F_min']:.4g} N at t = {mf['t_min']:.1f}"
                         f" s; smoothed in contact {mf['F_min_contact']:.4g} N (threshold "
                         f"{mf['threshold']:.3g} N from noise σ {mf['sigma']:.3g} N"
                         f"{tare_txt}) → "
                         + ("significant TENSILE force" if mf["tensile"] else "no significant "
                            "tensile force"))
        dec = self.decomposition
        if dec:
            L.append(f"elastic/viscous decomposition (SDVES from the measured displacement): "
                     f"max elastic {np.max(dec['elastic']):.4g} N, viscous "
                     f"{np.min(dec['viscous']):.4g}…{np.max(dec['viscous']):.4g} N"
                     + (f", RMS misfit to the measured force {dec['rms']:.4g} N"
                        if "rms" in dec else ""))
            for s in dec.get("steps", []):
                L.append(f"   force step {s['direction']:4s} at t = {s['t']:.2f} s: model − "
                         f"imposed within {s['early_window']:.3g} s: "
                         f"{s['early_undershoot']:+.3g} … {s['early_overshoot']:+.3g} N; until "
                         f"the next step {s['undershoot']:+.3g} (t = {s['t_undershoot']:.1f} s)"
                         f" … {s['overshoot']:+.3g} N (t = {s['t_overshoot']:.1f} s)")
        return "\n".join(L)


def analyze(t: npt.ArrayLike, u: npt.ArrayLike, F: npt.ArrayLike, *, params: dict | None = None,
            height: float | None = None, mask: npt.ArrayLike | None = None, name: str = "",
            u_before: float | None = None, control: str = "strain",
            tare_sd: float | None = None) -> AnalysisReport:
    """Every analysis of this module for one trace (and for SDVES with ``params``).

    Args:
        t, u, F: times (s), displacement (m), measured or imposed force (N).
        params: SDVES parameters (dict, SI) for the model columns and the decomposition.
        height: packing height (m) to express strains.
        mask: samples to analyse (False: history-only, ignored); the model is still run on
            the whole trace.
        control: "strain" or "stress" (stress control: F is the imposed force and the
            decomposition reports the model's over/undershoot after force steps).
        tare_sd: the run's tare σ (N) for the tensile-force test (:func:`minimum_force`).
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    rep = AnalysisReport(name=name, height=height, params=params)
    Fm = None
    if params is not None:
        dec = decompose_force(t, u, params, F_measured=F, u_before=u_before,
                              step_fraction=0.2 if control == "stress" else None)
        rep.decomposition = dec
        Fm = dec["total"]
    rep.control = control
    rep.cycles = cycle_energies(t, u, F, height=height, mask=mask)
    rep.power_law = dissipation_power_law(rep.cycles) if rep.cycles else {}
    key = "strain_rate" if height else "velocity"
    stress = control == "stress"
    if not stress:
        rep.rates = peak_force_vs_rate(t, u, F, height=height, mask=mask)
        if len(rep.rates) >= 2:
            rep.rate_slope = power_law([r[key] for r in rep.rates],
                                       [r["peak_force"] for r in rep.rates])
        holds = find_holds(t, u)
        rep.relaxation = relaxation_analysis(t, u, F, holds=holds, mask=mask)
    else:
        rep.creep = creep_analysis(t, u, F)
        if params is not None:
            um = inverse_prediction(params, t, F, u_before=u_before, floor=force_floor(F))
            rep.creep_model = creep_analysis(t, um, F)
    rep.min_force = minimum_force(t, u, F, mask=mask,
                                  tare_sd=tare_sd if control == "strain" else None)
    if Fm is not None:
        rep.cycles_model = cycle_energies(t, u, Fm, height=height, mask=mask,
                                          sigma_force=0.0)
        # in contact is a property of the measured loop: the model's loops are the data's
        data_flag = {c["peak"]: c["flag"] for c in rep.cycles}
        for c in rep.cycles_model:
            if data_flag.get(c["peak"]) == "contact":
                c["flag"] = "contact"
            elif c["flag"] == "contact":
                c["flag"] = "negative" if c["W"] < 0 else ""
        # weigh the model's cycles like the data's so that both exponents are comparable
        sig_by_peak = {c["peak"]: c["W_sigma"] for c in rep.cycles}
        weighted = [dict(c, W_sigma=sig_by_peak[c["peak"]]) for c in rep.cycles_model
                    if c["peak"] in sig_by_peak]
        if weighted and len(weighted) == len(rep.cycles_model) and \
                all(c["W_sigma"] > 0 for c in weighted):
            rep.power_law_model = dissipation_power_law(weighted)
        else:
            rep.power_law_model = dissipation_power_law(rep.cycles_model) \
                if rep.cycles_model else {}
        if not stress:
            rep.rates_model = peak_force_vs_rate(t, u, Fm, height=height, mask=mask)
            if len(rep.rates_model) >= 2:
                rep.rate_slope_model = power_law([r[key] for r in rep.rates_model],
                                                 [r["peak_force"] for r in rep.rates_model])
            rep.relaxation_model = relaxation_analysis(
                t, u, Fm, holds=holds, mask=mask, min_force=0.05 * float(np.max(np.abs(F))))
        rep.min_force_model = minimum_force(t, u, Fm, mask=mask,
                                            sigma=rep.min_force["sigma"],
                                            threshold=rep.min_force["threshold"])
    return rep
