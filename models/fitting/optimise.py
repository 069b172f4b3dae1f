"""The fit itself: set-up, multistart least squares, standard errors and diagnostics."""
from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from core.arrays import FloatArray

from ..plm_spectrum import check_params as check_plm
from .calibrate import in_sample, tare_sd
from .evaluate import SingleThreadBLAS, sdves_params
from .problem import Problem, ln_two_phi
from .results import FitResult, durbin_watson, residual_structure
from .spec import (
    DEFAULT_THETA_MAX,
    DEFAULT_U_C,
    HOLDS_U_C,
    MODEL_PARAMS,
    PARAM_UNITS,
    TARGETS,
    FitError,
    check_model,
    normalise_dict,
)
from .start import grid_candidates
from .traces import Trace, TraceLike, as_trace, noise_sigma
from .uncertainty import ar1_variance_factor, covariance_factors


def fit_model(model: str, runs: TraceLike | Sequence[TraceLike], *, fixed: dict | None = None,
              bounds: dict | None = None, p0: dict | None = None, multistart: int = 0,
              target: str | None = None,
              weights: str = "auto", seed: int = 0, max_nfev: int | None = None,
              offsets: bool = False, lags: bool | None = None) -> FitResult:
    """Least-squares fit of one model to one or several traces (one shared parameter set).

    Args:
        model: "sdves", "plm", "kv", "maxwell" or "sls".
        runs: a :class:`Trace`, a (t, u, F) tuple (s, m, N) or a sequence of them.
        fixed: parameters held at given SI values, e.g. {"tau": 1500.0, "u_c": 2.6e-3}.
            SDVES, PLM: u_c is always held (default: the runs' ``Trace.meta["u_c"]`` when
            they agree — the rig's, see ``app.services.run_traces`` —, else
            :data:`DEFAULT_U_C`); PLM: θ_max held
            unless bounded (default :data:`DEFAULT_THETA_MAX`); see module docstring.
        bounds: {name: (lower, upper)} in SI units, replacing the default bounds.
        p0: start values (SI) for some or all fitted parameters; the others come from the
            start-value grid.
        multistart: number of extra starts (seeded by ``seed``); the best optimum is kept.
            Strain targets start from at least :data:`STRAIN_STARTS` grid candidates.
        target: "force" or "strain" for every trace given as a tuple (and overriding the
            target of Trace objects); default each Trace's own ("force" for tuples).
        weights: "auto" (noise weights only when force and strain targets are mixed),
            "none" or "noise".
        seed: seed of the multistart jitter.
        max_nfev: cap on residual evaluations per start (default 50 × (p + 1)).
        offsets: also fit a constant offset of the measured signal per trace (a tare error of
            the force sensor, N, or a zero error of the strain, m): reported in ``offsets``,
            counted in p.
        lags: strain targets: also fit the imposed force's reading lag per trace (s, within
            ±5 sample intervals and 1 s; the pressure read a little after the packing felt
            it): reported in ``lags``, counted in p. Off by default: on the simulated 2D rig
            the lag is a few tens of ms and a fitted one trades off against the memory's
            parameters (0.3 s on a Protocol 8 seen at 1 frame/s, a and b 3σ off).
    Returns:
        :class:`FitResult`.
    Raises:
        FitError (a ValueError) for an unknown model or parameter, bad traces, bounds or
        start values, or a strain target with a classic model.
    """
    t_start = time.perf_counter()
    with SingleThreadBLAS():
        return _fit_model(model, runs, fixed=fixed, bounds=bounds, p0=p0,
                          multistart=multistart, target=target, weights=weights, seed=seed,
                          max_nfev=max_nfev, offsets=offsets, lags=lags, t_start=t_start)


def _fit_model(model: str, runs: TraceLike | Sequence[TraceLike], *, fixed: dict | None,
               bounds: dict | None, p0: dict | None, multistart: int, target: str | None,
               weights: str, seed: int, max_nfev: int | None, offsets: bool,
               lags: bool | None, t_start: float) -> FitResult:
    """:func:`fit_model` inside its single-thread BLAS section (``t_start``: its
    ``time.perf_counter()`` at the call, for the elapsed time)."""
    from scipy.optimize import least_squares

    check_model(model)
    if target is not None and target not in TARGETS:
        raise FitError(f"target must be 'force' or 'strain', got {target!r}")
    items: list[object]                 # each checked by as_trace
    if isinstance(runs, Trace) or (isinstance(runs, tuple) and len(runs) == 3
                                   and not isinstance(runs[0], (Trace, tuple))
                                   and np.ndim(runs[0]) == 1):
        items = [runs]
    else:
        items = list(runs)
    if not items:
        raise FitError("no traces to fit")
    traces = [as_trace(r, i, target) for i, r in enumerate(items)]
    if model not in ("sdves", "plm") and any(tr.target == "strain" for tr in traces):
        raise FitError(f"target 'strain' needs the inverse model, available for sdves and "
                       f"plm only (not {model!r}); fit {model} in force instead")
    fixed = normalise_dict(fixed, model, "fixed")
    bounds = normalise_dict(bounds, model, "bounds")
    p0 = normalise_dict(p0, model, "p0")
    notes = []
    if model in HOLDS_U_C:
        amp = "c" if model == "sdves" else "G"
        if "u_c" in bounds:
            raise FitError(f"u_c cannot be fitted: only {amp}·u_c^(-b) enters the force; fix "
                           "u_c (fixed={'u_c': ...}) instead of bounding it")
        rig_u_c = {tr.meta.get("u_c") for tr in traces}
        common = rig_u_c.pop() if len(rig_u_c) == 1 else None
        if "u_c" not in fixed and common is not None:
            fixed["u_c"] = float(common)
            notes.append(f"u_c fixed at the rig's {fixed['u_c'] * 1e3:g} mm "
                         f"({traces[0].meta.get('u_c_source', 'the runs')}): only "
                         f"{amp}·u_c^(-b) is identifiable, {amp} is reported for this u_c")
        elif "u_c" not in fixed:
            fixed["u_c"] = DEFAULT_U_C
            notes.append(f"u_c fixed at the default {DEFAULT_U_C * 1e3:g} mm: only "
                         f"{amp}·u_c^(-b) is identifiable, {amp} is reported for this u_c")
        else:
            notes.append(f"u_c fixed at {fixed['u_c'] * 1e3:g} mm (only {amp}·u_c^(-b) is "
                         "identifiable)")
    if model == "plm" and "theta_max" not in fixed and "theta_max" not in bounds:
        fixed["theta_max"] = DEFAULT_THETA_MAX
        notes.append(f"theta_max fixed at the default {DEFAULT_THETA_MAX:g} s (beyond the "
                     "run, the longest relaxation time is not determined)")
    for name, v in fixed.items():
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise FitError(f"fixed {name} must be a number, got {v!r}") from None
        if not math.isfinite(v):
            raise FitError(f"fixed {name} must be finite, got {v!r}")
        fixed[name] = v
    if model == "sdves":
        try:
            sdves_params({**{"a": 1, "k": 1, "c": 1, "tau": 1, "w": 0, "b": 0, "u_c": 1},
                           **fixed})
        except ValueError as exc:
            raise FitError(f"fixed values: {exc}") from None
    elif model == "plm":
        try:
            check_plm({**{"a": 1.0, "k": 1.0, "b": 0.0, "G": 1.0, "beta": 0.5,
                          "theta_min": 1.0, "theta_max": DEFAULT_THETA_MAX, "u_c": 1.0},
                       **fixed})
        except ValueError as exc:
            raise FitError(f"fixed values: {exc}") from None
    else:
        for name, v in fixed.items():
            if v < 0:
                raise FitError(f"fixed {name} must be >= 0, got {v!r}")
    for name, b in bounds.items():
        if name in fixed:
            raise FitError(f"{name} is both fixed and bounded")
        try:
            lo, hi = (float(x) for x in b)
        except (TypeError, ValueError):
            raise FitError(f"bounds of {name} must be a (lower, upper) pair, got {b!r}") \
                from None
        bounds[name] = (lo, hi)
    strain_traces = any(tr.target == "strain" for tr in traces)
    prob = Problem(model, traces, fixed, bounds, weights, offsets,
                   lags=bool(lags) and strain_traces)
    free = prob.free
    if not free:
        raise FitError("every parameter is fixed: nothing to fit")
    if prob.n <= len(free):
        raise FitError(f"{prob.n} samples cannot determine {len(free)} parameters")
    if prob.weighting == "noise":
        notes.append("traces weighted by 1/σ̂ (robust noise estimate per trace); RSS and RMS "
                     "are in units of σ̂")
    if any(tr.target == "strain" for tr in traces):
        notes.append("strain target: residuals are displacements (m) through the inverse "
                     f"{model.upper()}; Jacobian by finite differences; imposed |F| <= "
                     + ", ".join(f"{f:.3g}" for f in prob.force_floors if f > 0)
                     + " N (5 noise σ̂) taken as 0")
    if model not in ("sdves", "plm"):
        notes.append("classic model sees the compression max(u, 0)")
    reduced = [tr for tr in traces if ((getattr(tr, "meta", None) or {}).get("reduction")
                                       or {}).get("block", 1) > 1]
    if reduced:     # the reader averaged blocks of samples: the fit sees the means
        notes.append("every point of the traces enters the fit; those of "
                     + ", ".join(tr.name for tr in reduced) + " are block means (the reader's "
                     "note), so RSS and RMS are of the means, not of single samples")
    else:
        notes.append("no decimation: every sample enters the fit")

    # ---- starts
    start_given = {k: float(v) for k, v in p0.items() if k not in fixed}
    grid = grid_candidates(prob, {**fixed, **start_given})
    if any(tr.target == "strain" for tr in traces) and len(grid) > 1:
        # the grid ranks by the force residual of the measured displacement, which the
        # noise of the measured displacement biases (errors in the variables): re-rank its
        # best candidates — all of them for traces of up to RERANK_ALL samples — by the
        # actual (strain) objective
        top = len(grid) if prob.n <= RERANK_ALL else RERANK_TOP
        head = []
        for cand in grid[:top]:
            try:
                rr = prob.residuals(prob.clip(prob.theta(cand)))
                head.append((float(rr @ rr), cand))
            except ValueError:
                continue
        head.sort(key=lambda x: x[0])
        grid = [c for _, c in head] + grid[top:]
    strain = any(tr.target == "strain" for tr in traces)
    if strain:   # errors in the variables: the imposed force's noise, at the best candidate
        prob.set_input_weights(grid[0])
    starts = [prob.theta(grid[0])]
    rng = np.random.default_rng(seed)
    jitter = np.array([1.0 if c.log else (1.5 if c.param == "w" else 0.5)
                       for c in prob.coords[:prob.n_model]] + [0.0] * (len(prob.coords)
                                                                     - prob.n_model))
    pick = 1
    if any(tr.target == "strain" for tr in traces):
        # the strain objective has local minima an order of magnitude above the global one
        # (sim-2d Protocol 8: a ≈ 1.6 instead of 2.5 from the best-ranked candidate alone):
        # always start from the STRAIN_STARTS best distinct grid candidates at least
        multistart = max(multistart, STRAIN_STARTS - 1)
    for s in range(multistart):
        if s % 2 == 0 and pick < len(grid):
            # next grid candidate that differs in the nonlinear parameters
            while pick < len(grid):
                theta0 = prob.theta(grid[pick])
                pick += 1
                if all(np.max(np.abs(theta0 - s0) / (prob.hi - prob.lo)) > 1e-3
                       for s0 in starts):
                    starts.append(theta0)
                    break
            else:
                starts.append(starts[0] + jitter * rng.standard_normal(len(jitter)))
        else:
            starts.append(starts[0] + jitter * rng.standard_normal(len(jitter)))
    p_cnt = len(free)
    max_nfev = max_nfev or 50 * (p_cnt + 1)
    best = None
    start_log: list[dict[str, Any]] = []
    nfev = njev = 0
    for x0 in starts:
        x0 = prob.clip(x0)
        try:
            res = least_squares(prob.residuals, x0, jac=prob.jacobian,
                                bounds=(prob.lo, prob.hi), method="trf", x_scale="jac",
                                ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev)
        except (ValueError, FloatingPointError) as exc:
            start_log.append({"cost": None, "success": False, "message": str(exc)})
            continue
        nfev += res.nfev
        njev += res.njev or 0
        start_log.append({"cost": float(res.cost), "success": bool(res.success),
                          "message": res.message})
        if best is None or res.cost < best.cost:
            best = res
    if best is None:
        raise FitError("every start failed: "
                       + "; ".join(str(s["message"]) for s in start_log))
    if strain:   # the input weights at the fitted parameters, and the fit refined with them
        prob.set_input_weights(prob.phys(best.x))
        try:
            refined = least_squares(prob.residuals, prob.clip(best.x), jac=prob.jacobian,
                                    bounds=(prob.lo, prob.hi), method="trf", x_scale="jac",
                                    ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev)
            nfev += refined.nfev
            njev += refined.njev or 0
            best = refined
        except (ValueError, FloatingPointError) as exc:
            notes.append(f"the refit with the input weights at the optimum failed ({exc}): "
                         "the weights of the best candidate were kept")
        notes.append("strain target: each sample weighted by 1/√(σ_u² + σ_in²), σ_in the "
                     "imposed force's noise through the elastic law (errors in the "
                     "variables)")
    return summarise(prob, best.x, best, start_log, nfev, njev, notes,
                      time.perf_counter() - t_start)


#: Strain targets: every start-grid candidate is ranked by the strain objective for traces of
#: up to RERANK_ALL samples (an inverse evaluation each), else the RERANK_TOP best by force.
RERANK_ALL = 20_000
RERANK_TOP = 50
#: Strain targets: fewest starts (the best distinct grid candidates first).
STRAIN_STARTS = 3

#: How the reported standard errors are inflated for correlated residuals (FitResult).
SE_INFLATION = ("AR(1) sandwich: each trace's residual variance times (1 + ρ)/(1 − ρ), ρ its "
                "lag-1 autocorrelation clipped to [0, 1 − 2/n] (1 unless ρ > 3/√n); "
                "stderr_nominal and cov_nominal assume white residuals")


def linearity_check(prob: Problem, theta: FloatArray, rss: float, s2: float,
                    cov_theta: FloatArray) -> list[float]:
    """ΔRSS/s² at θ̂ ± one standard deviation along each principal axis of the covariance
    (mean of both signs; 1 for a linear model). Steps leaving the bounds are skipped."""
    out: list[float] = []
    if not (math.isfinite(s2) and s2 > 0 and np.all(np.isfinite(cov_theta))):
        return out
    lam, vec = np.linalg.eigh(cov_theta)
    for j in range(len(lam)):
        if not lam[j] > 0:
            continue
        d = math.sqrt(lam[j]) * vec[:, j]
        rises = []
        for sign in (1.0, -1.0):
            x = theta + sign * d
            if np.any(x < prob.lo) or np.any(x > prob.hi):
                continue
            try:
                r = prob.residuals(x)
            except ValueError:
                continue
            rises.append((float(r @ r) - rss) / s2)
        if rises:
            out.append(float(np.mean(rises)))
    return out


def summarise(prob: Problem, theta: FloatArray, res: Any, start_log: list[dict[str, Any]],
              nfev: int, njev: int, notes: list[str], elapsed: float) -> FitResult:
    """Standard errors, diagnostics and the FitResult at the optimum ``theta`` (``res``:
    scipy's least_squares result there; ``start_log`` one entry per start; ``elapsed`` s)."""
    p = prob.phys(theta)
    free = prob.free
    r = prob.residuals(theta)
    rss = float(r @ r)
    n, k = prob.n, len(free)
    dof = n - k
    J = prob.covariance_jacobian(theta)
    norms = np.sqrt(np.sum(J * J, axis=0))
    warnings = []
    safe = np.where(norms > 0, norms, 1.0)
    U, sv, vt = np.linalg.svd(J / safe, full_matrices=False)   # once: cond and covariance
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    s2 = rss / dof if dof > 0 else math.nan
    cov_theta = np.full((k, k), math.nan)
    determined = bool(np.all(norms > 0) and math.isfinite(cond))
    if determined:
        inv = (vt.T / sv ** 2) @ vt
        cov_theta = s2 * inv / np.outer(safe, safe)
    D = prob.phys_jacobian(theta)
    # residual correlation per trace (Durbin–Watson, AR(1)): the standard errors' inflation
    per = prob.per_trace_residuals(theta)
    dws, rhos = zip(*(durbin_watson(rr) for rr in per))
    rows = prob.trace_rows()
    factors = [ar1_variance_factor(rho, tr.n) for rho, tr in zip(rhos, prob.traces)]
    L, L_nominal = (covariance_factors(U, sv, vt, safe, D, rows,
                                       [float(r[sl] @ r[sl]) for sl in rows], dof, factors)
                    if determined else (np.full((k, k), math.nan),) * 2)
    cov = L @ L.T
    cov_nominal = L_nominal @ L_nominal.T
    se = np.sqrt(np.sum(L * L, axis=1))
    se_nominal = np.sqrt(np.sum(L_nominal * L_nominal, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    stderr = {name: (float(se[i]) if math.isfinite(se[i]) else None)
              for i, name in enumerate(free)}
    stderr_nominal = {name: (float(se_nominal[i]) if math.isfinite(se_nominal[i]) else None)
                      for i, name in enumerate(free)}
    # ---- warnings
    if not res.success:
        warnings.append(f"optimiser did not converge: {res.message}")
    for i, c in enumerate(prob.coords):
        span = prob.hi[i] - prob.lo[i]
        at_lo = theta[i] - prob.lo[i] <= 1e-6 * span or res.active_mask[i] < 0
        at_hi = prob.hi[i] - theta[i] <= 1e-6 * span or res.active_mask[i] > 0
        if at_lo or at_hi:
            edge = "lower" if at_lo else "upper"
            warnings.append(f"{c.param} = {p[c.param]:.4g} is at its {edge} bound "
                            f"({c.name} = {prob.lo[i] if at_lo else prob.hi[i]:.4g}): the data "
                            "do not pull it inside; its standard error is not meaningful")
    if not math.isfinite(cond) or cond > 1e8:
        warnings.append(f"ill-conditioned Jacobian (condition number {cond:.3g}): some "
                        "parameter combination is not determined by these data; standard "
                        "errors are unreliable")
    if np.any(norms == 0):
        dead = [free[i] for i in range(k) if norms[i] == 0]
        warnings.append(f"the force does not depend on {', '.join(dead)} at the optimum")
    se_t = np.sqrt(np.clip(np.diag(cov_theta), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr_t = cov_theta / np.outer(se_t, se_t)
    big = [(prob.coords[i].name, prob.coords[j].name, corr_t[i, j]) for i in range(k)
           for j in range(i + 1, k) if math.isfinite(corr_t[i, j]) and abs(corr_t[i, j]) > 0.999]
    if big and math.isfinite(cond) and cond <= 1e8:
        warnings.append("nearly degenerate parameters (correlation of the fit coordinates "
                        "above 0.999): " + ", ".join(f"{a} / {b} {c:+.4f}" for a, b, c in big)
                        + "; standard errors are large and only their combination is fixed")
    linearity = linearity_check(prob, theta, rss, s2, cov_theta)
    bad_lin = [x for x in linearity if not 0.5 <= x <= 2.0]
    if bad_lin:
        warnings.append("strongly nonlinear within one standard error: along the principal "
                        "axes of the covariance the sum of squares rises by "
                        f"{min(linearity):.2g}…{max(linearity):.2g} × s² instead of 1 × s²; the "
                        "standard errors are only a linear approximation (use a profile or "
                        "fix poorly determined parameters)")
    rms_tr = []
    for tr, rr, d, rho in zip(prob.traces, per, dws, rhos):
        rms_tr.append(float(np.sqrt(np.mean(rr * rr))))
        warnings += residual_structure(rr, tr.name, "N" if tr.target == "force" else "m")
        if math.isfinite(d) and d < 1.5:
            factor = math.sqrt((1 + rho) / (1 - rho)) if rho < 1 else math.inf
            warnings.append(f"correlated residuals in trace {tr.name or '?'} (Durbin–Watson "
                            f"{d:.3g}, lag-1 autocorrelation {rho:.3g}): model misfit or "
                            f"coloured noise; the nominal standard errors are too small, by "
                            f"≈×{factor:.3g} for AR(1) residuals (the reported ones are "
                            "inflated for it)")
    # ---- derived quantities: products of powers of the parameters, their standard errors
    # from the gradient of their logarithm through the covariance factor
    def log_combination_se(value: float, dlog: dict[str, float]) -> float | None:
        """σ of ``value`` from ∂ln(value)/∂parameter (held parameters add nothing)."""
        g = np.zeros(k)
        for name, d in dlog.items():
            if name in free:
                g[free.index(name)] = d
        var = float(np.sum((g @ L) ** 2)) * value ** 2
        return math.sqrt(var) if var >= 0 else None

    derived = {}
    if prob.model in ("sdves", "plm"):
        uc = p["u_c"]
        amp = "c" if prob.model == "sdves" else "G"
        eff = p[amp] * uc ** (-p["b"])
        dlog = {amp: 1.0 / p[amp], "b": -math.log(uc)}
        se = log_combination_se(eff, dlog) if amp in free else math.nan
        unit = "N·s·m^(-1-b)" if amp == "c" else "N·m^(-1-b)"
        derived[f"{amp}_eff"] = {"value": eff, "stderr": se, "unit": unit,
                                 "doc": f"{amp}·u_c^(-b), independent of u_c"}
        if prob.model == "sdves":
            # the memory's effective viscosity on deformations slower than τ: 2φ₂(w)·c_eff
            visc = math.exp(ln_two_phi(p["w"])) * eff
            h = 1e-6 * max(1.0, abs(p["w"]))
            dlog["w"] = (ln_two_phi(p["w"] + h) - ln_two_phi(p["w"] - h)) / (2 * h)
            derived["c_visc"] = {"value": visc,
                                 "stderr": log_combination_se(visc, dlog) if "c" in free
                                 else math.nan, "unit": unit,
                                 "doc": "2φ₂(w)·c·u_c^(-b): the viscosity of deformations "
                                        "slower than τ (what a slow cycle determines)"}
    elif prob.model in ("maxwell", "sls"):
        kn, cn = ("k", "c") if prob.model == "maxwell" else ("k_m", "c_m")
        tau = p[cn] / p[kn]
        se = log_combination_se(tau, {kn: -1.0 / p[kn], cn: 1.0 / p[cn]}) \
            if kn in free and cn in free else math.nan
        derived["tau_M"] = {"value": tau, "stderr": se, "unit": "s",
                            "doc": f"relaxation time {cn}/{kn}"}
    discrepancy = in_sample(prob.model, p, prob.traces, list(per)) if determined else {}
    aic = n * math.log(rss / n) + 2 * (k + 1) if rss > 0 else -math.inf
    bic = n * math.log(rss / n) + (k + 1) * math.log(n) if rss > 0 else -math.inf
    if prob.model in ("sdves", "plm") and prob.L_k != 0.0:
        notes.append(f"fit coordinates use u_ref = {prob.u_ref * 1e3:.4g} mm")
    return FitResult(
        model=prob.model, params={nm: p[nm] for nm in MODEL_PARAMS[prob.model]},
        free=list(free), fixed=dict(prob.fixed), stderr=stderr,
        corr=corr.tolist(), cov=cov.tolist(), derived=derived,
        cov_factor=L.tolist(), stderr_nominal=stderr_nominal, cov_nominal=cov_nominal.tolist(),
        se_inflation={"method": SE_INFLATION,
                      "factor": [math.sqrt(f) for f in factors]},
        discrepancy=discrepancy,
        noise=[noise_sigma(tr.observed[tr.mask]) for tr in prob.traces],
        trace_protocols=[tr.meta.get("protocol") for tr in prob.traces],
        tare_sd=tare_sd([tr for tr in prob.traces if tr.target == "force"]),
        rms=float(math.sqrt(rss / n)), rms_per_trace=rms_tr, rss=rss, n=n, dof=dof,
        aic=aic, bic=bic, n_evaluations=prob.n_evals + prob.n_fd_evals, nfev=nfev,
        njev=njev, durbin_watson=list(dws), lag1_autocorr=list(rhos), cond=cond,
        success=bool(res.success), message=str(res.message), warnings=warnings,
        notes=notes, starts=start_log, time=elapsed,
        traces=[{"name": tr.name, "target": tr.target, "n": tr.n,
                 "sigma": (prob.sigmas[i] if prob.sigmas else None),
                 "force_floor": prob.force_floors[i]}
                for i, tr in enumerate(prob.traces)],
        units=dict(PARAM_UNITS[prob.model]), weighting=prob.weighting, u_ref=prob.u_ref,
        coords=[c.name for c in prob.coords], corr_internal=corr_t.tolist(),
        linearity=linearity,
        offsets=[{"trace": tr.name, "value": off,
                  "stderr": stderr.get(prob.coords[prob.n_model + j].param),
                  "unit": "N" if tr.target == "force" else "m"}
                 for j, (tr, off) in enumerate(zip(prob.traces, prob.offsets(theta)))]
        if prob.with_offsets else [],
        lags=[{"trace": prob.traces[j].name, "value": prob.lags(theta)[j],
               "stderr": stderr.get(prob.coords[i].param), "unit": "s"}
              for j, i in prob.lag_index.items()])


def fit_models(models: Iterable[str], runs: TraceLike | Sequence[TraceLike], *,
               fixed: dict | None = None, **kwargs: Any) -> dict[str, FitResult]:
    """Fit several models to the same traces; ``fixed`` entries apply to the models that
    have the parameter (an entry no model has raises FitError). Returns {model: FitResult}.

    With ``target="strain"`` the classic models (no inverse) are fitted in force; SDVES and
    PLM are then fitted in strain (keys "sdves", "plm") and also in force ("sdves (force)",
    "plm (force)") so that the force comparison holds all models.
    """
    models = list(models)
    for m in models:
        check_model(m)
    fixed = dict(fixed or {})
    unknown = [k for k in fixed if not any(k in MODEL_PARAMS[m] for m in models)]
    if unknown:
        raise FitError(f"fixed: no model among {', '.join(models)} has parameter(s) "
                       f"{', '.join(unknown)}")
    target = kwargs.pop("target", None)

    def fit_one(m: str, tgt: str | None) -> FitResult:
        # fixed, bounds and p0 restricted to the parameters model m has
        kw: dict[str, Any] = dict(kwargs, target=tgt)
        for key in ("bounds", "p0"):
            if kw.get(key):
                kw[key] = {k: v for k, v in kw[key].items() if k in MODEL_PARAMS[m]}
        return fit_model(m, runs, fixed={k: v for k, v in fixed.items()
                                          if k in MODEL_PARAMS[m]}, **kw)

    inverse = ("sdves", "plm")
    out = {}
    for m in models:
        out[m] = fit_one(m, "force" if target == "strain" and m not in inverse else target)
    if target == "strain" and any(m not in inverse for m in models):
        for m in models:
            if m in inverse:
                out[f"{m} (force)"] = fit_one(m, "force")
    return out
