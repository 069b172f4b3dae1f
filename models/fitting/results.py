"""Fit results: the FitResult record (report, strict JSON), residual statistics and the
model-comparison table."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from core.jsonio import dumps, to_jsonable

from .spec import MODEL_PARAMS, FitError


@dataclass
class FitResult:
    """Outcome of :func:`fit_model`. Units SI (see :data:`PARAM_UNITS`).

    Attributes:
        model: "sdves", "kv", "maxwell" or "sls".
        params: every parameter (fitted and fixed), SI.
        free: names of the fitted parameters; fixed: the held ones with their values.
        stderr: standard error of every fitted parameter (None if not determined; fixed
            parameters are absent).
        corr: correlation matrix of the fitted parameters (order ``free``).
        cov: covariance matrix (order ``free``, SI units squared).
        derived: identifiable combinations with errors, e.g. c_eff = c·u_c^(−b).
        rms: residual RMS over all traces (N, or weighted units); rms_per_trace: per trace
            in N (force) or m (strain).
        rss, n, dof, aic, bic: weighted sum of squares, samples, n − p, information criteria.
        n_evaluations: model evaluations on all traces (residuals and finite differences);
            nfev, njev: least_squares' counts summed over the starts.
        durbin_watson, lag1_autocorr: per trace, on the residuals in time order.
        cond: condition number of the column-normalised Jacobian at the optimum.
        warnings: human-readable problems (bounds, conditioning, correlated residuals...).
        notes: what was held fixed and why, weighting, decimation (none).
        starts: (cost, success) of every start; time: wall time in s.
        traces: name, target, samples of each trace; coords: internal coordinates;
        corr_internal: their correlation matrix; linearity: ΔRSS/s² one standard deviation
        along each principal axis (1 when the model is linear there).
        offsets: fitted offsets of the measured signal per trace (``offsets=True``), each
        {trace, value, stderr, unit}; their names "offset[trace]" are also in ``free``.
        cov_factor: L (order ``free`` × k) with cov = L Lᵀ, for propagating the covariance
            without cancellation (:mod:`models.fitting.uncertainty`).
        stderr_nominal, cov_nominal: the standard errors and covariance for white residuals;
            ``stderr`` and ``cov`` are inflated for the residuals' correlation
            (``se_inflation``: the method and each trace's factor on the standard errors).
        discrepancy: the model discrepancy calibrated on the fit's residuals
            (:mod:`models.fitting.discrepancy`: per predicted signal, "force" in N and, for
            stress-controlled traces, "displacement" in m), or {}.
        noise: each trace's noise level σ̂ of the fitted signal (:func:`noise_sigma`).
        trace_protocols: the protocol of each trace (``Trace.meta["protocol"]``, None if
            unknown).
        tare_sd: the RMS of the force traces' tare σ (N; 0 unknown): a prediction of another
            run carries the difference of two tares, √2 of it.
        lags: strain targets: the imposed force's fitted reading lag per trace, each
            {trace, value, stderr, unit "s"}; their names "lag[trace]" are also in ``free``.
    """

    model: str
    params: dict
    free: list
    fixed: dict
    stderr: dict
    corr: list
    cov: list
    derived: dict
    rms: float
    rms_per_trace: list
    rss: float
    n: int
    dof: int
    aic: float
    bic: float
    n_evaluations: int
    nfev: int
    njev: int
    durbin_watson: list
    lag1_autocorr: list
    cond: float
    success: bool
    message: str
    warnings: list
    notes: list
    starts: list
    time: float
    traces: list
    units: dict
    weighting: str
    u_ref: float
    coords: list
    corr_internal: list
    linearity: list
    offsets: list
    cov_factor: list = field(default_factory=list)
    stderr_nominal: dict = field(default_factory=dict)
    cov_nominal: list = field(default_factory=list)
    se_inflation: dict = field(default_factory=dict)
    discrepancy: dict = field(default_factory=dict)
    noise: list = field(default_factory=list)
    trace_protocols: list = field(default_factory=list)
    tare_sd: float = 0.0
    lags: list = field(default_factory=list)

    def as_dict(self) -> dict:
        """Plain-JSON-compatible dict (NaN/inf → None)."""
        return to_jsonable({k: getattr(self, k) for k in self.__dataclass_fields__})

    def to_json(self, indent: int | None = 2) -> str:
        """JSON text of :meth:`as_dict`."""
        return dumps(self.as_dict(), indent=indent)

    @classmethod
    def from_dict(cls, d: dict) -> "FitResult":
        """Inverse of :meth:`as_dict` (None standard errors stay None)."""
        fields = cls.__dataclass_fields__
        missing = [k for k in fields if k not in d and k not in OPTIONAL_FIELDS]
        if missing:
            raise FitError(f"not a FitResult: missing {', '.join(missing)}")
        vals = {k: d[k] for k in fields if k in d}
        for k in ("rms", "rss", "aic", "bic", "cond", "time", "u_ref"):
            vals[k] = math.nan if vals[k] is None else float(vals[k])
        return cls(**vals)

    @classmethod
    def from_json(cls, text: str) -> "FitResult":
        return cls.from_dict(json.loads(text))

    def report(self) -> str:
        """Multi-line human-readable fit report."""
        lines = [f"model {self.model}: {len(self.free)} fitted parameter(s), {self.n} samples "
                 f"in {len(self.traces)} trace(s)"
                 + (", joint fit (one parameter set)" if len(self.traces) > 1 else "")]
        units = self.units
        for name in MODEL_PARAMS[self.model]:
            v = self.params[name]
            if name in self.fixed:
                lines.append(f"  {name:5s} = {v:<12.6g} {units[name]:8s} (fixed)")
                continue
            se = self.stderr.get(name)
            if se is None or not math.isfinite(se):
                lines.append(f"  {name:5s} = {v:<12.6g} {units[name]:8s} ± undetermined")
            else:
                rel = f"({100 * se / abs(v):.2g} %)" if v != 0 else ""
                nominal = self.stderr_nominal.get(name)
                nom = (f"  [nominal ± {nominal:.3g}]" if nominal is not None
                       and math.isfinite(nominal) and not math.isclose(nominal, se,
                                                                       rel_tol=1e-3) else "")
                lines.append(f"  {name:5s} = {v:<12.6g} {units[name]:8s} ± {se:.3g} {rel}{nom}")
        for off in self.offsets + self.lags:
            se = off["stderr"]
            what = "offset" if off in self.offsets else "reading lag of the force"
            lines.append(f"  {what} of {off['trace'] or 'trace'} = {off['value']:.4g} "
                         f"{off['unit']}" + (f" ± {se:.3g}" if se is not None else ""))
        for name, d in self.derived.items():
            se = d.get("stderr")
            se_txt = f"± {se:.3g}" if se is not None and math.isfinite(se) else ""
            lines.append(f"  {name} = {d['value']:.6g} {d['unit']} {se_txt}  ({d['doc']})")
        for i, tr in enumerate(self.traces):
            unit = "N" if tr["target"] == "force" else "m"
            lines.append(f"  trace {tr['name'] or i}: {tr['target']} fit, {tr['n']} samples, "
                         f"RMS {self.rms_per_trace[i]:.4g} {unit}, Durbin–Watson "
                         f"{fmt(self.durbin_watson[i], '.3g')}")
        lines.append(f"  RSS {self.rss:.6g}, AIC {self.aic:.2f}, BIC {self.bic:.2f}, "
                     f"cond {self.cond:.3g}")
        lines.append(f"  {self.n_evaluations} model evaluations ({self.nfev} residual, "
                     f"{self.njev} Jacobian calls, {len(self.starts)} start(s)), "
                     f"{self.time:.2f} s; {self.message}")
        if len(self.free) > 1 and self.corr:
            big = [(self.free[i], self.free[j], self.corr[i][j])
                   for i in range(len(self.free)) for j in range(i + 1, len(self.free))
                   if self.corr[i][j] is not None and abs(self.corr[i][j]) > 0.9]
            if big:
                lines.append("  strong correlations: " + ", ".join(
                    f"{a}–{b} {r:+.3f}" for a, b, r in big))
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  WARNING: {w}" for w in self.warnings]
        return "\n".join(lines)


#: FitResult fields that fit files written before they existed lack.
OPTIONAL_FIELDS = ("cov_factor", "stderr_nominal", "cov_nominal", "se_inflation",
                   "discrepancy", "noise", "trace_protocols", "tare_sd", "lags")


def fmt(v: float | None, spec: str) -> str:
    """``v`` formatted by ``spec``, "n/a" for None or a non-finite value."""
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)


def residual_structure(r: np.ndarray, name: str, unit: str, chunks: int = 10,
                       z_limit: float = 5.0) -> list[str]:
    """Warnings when residuals in time order have a mean the model does not capture: the mean
    over the whole trace, or over one of ``chunks`` consecutive parts, more than ``z_limit``
    standard errors from 0. The standard error of a mean of m residuals is s·√(f/m) with s
    their RMS and f = (1 + ρ)/(1 − ρ) the AR(1) factor of the lag-1 autocorrelation ρ (so
    merely correlated noise does not warn). Empty when there is no structure."""
    n = r.shape[0]
    if n < 4 * chunks:
        return []
    s = float(np.sqrt(np.mean(r * r)))
    if s == 0:
        return []
    _, rho = durbin_watson(r)
    rho = min(max(rho, 0.0), 0.99) if math.isfinite(rho) else 0.0
    f = (1 + rho) / (1 - rho)
    out = []
    mean = float(np.mean(r))
    z = mean / (s * math.sqrt(f / n))
    if abs(z) > z_limit:
        out.append(f"residual mean of trace {name or '?'} is {mean:.3g} {unit} ({z:+.1f} "
                   "standard errors): an offset the model does not capture (fit the force "
                   "offset: the default of `softrig fit`)")
    worst = max(((float(np.mean(part)), part.shape[0], k)
                 for k, part in enumerate(np.array_split(r, chunks))),
                key=lambda x: abs(x[0]) / math.sqrt(f / x[1]))
    zc = worst[0] / (s * math.sqrt(f / worst[1]))
    if abs(zc) > z_limit and not out:
        out.append(f"residuals of trace {name or '?'} have structure: part {worst[2] + 1} of "
                   f"{chunks} (in time) has mean {worst[0]:.3g} {unit} ({zc:+.1f} standard "
                   "errors): a systematic misfit the model does not capture there")
    return out


def durbin_watson(r: np.ndarray) -> tuple[float, float]:
    """(Durbin–Watson statistic, lag-1 autocorrelation) of a residual series."""
    ss = float(r @ r)
    if r.shape[0] < 3 or ss == 0:
        return math.nan, math.nan
    d = np.diff(r)
    return float(d @ d) / ss, float(r[1:] @ r[:-1]) / ss



def comparison_table(results: dict) -> str:
    """Model-comparison table (RMS, AIC, BIC, ΔAIC, ΔBIC, Durbin–Watson, number of warnings)
    of {name: FitResult}; fits of different targets or weights get separate tables (their
    sums of squares are not comparable)."""
    if not results:
        return "(no fits)"
    groups: dict[tuple, dict] = {}
    for name, r in results.items():
        key = (tuple(t["target"] for t in r.traces), r.weighting)
        groups.setdefault(key, {})[name] = r
    out = []
    for (targets, weighting), group in groups.items():
        aic0 = min(r.aic for r in group.values())
        bic0 = min(r.bic for r in group.values())
        tset = set(targets)
        unit = "σ̂ units" if weighting == "noise" else ("N" if tset == {"force"} else
                                                       ("m" if tset == {"strain"} else "mixed"))
        what = "force" if tset == {"force"} else ("strain" if tset == {"strain"} else "mixed")
        if len(groups) > 1:
            out.append(f"fits in {what}:")
        out.append(f"{'model':14s} {'p':>2s} {'RMS':>11s} {'AIC':>14s} {'ΔAIC':>11s} "
                   f"{'BIC':>14s} {'ΔBIC':>11s} {'DW':>6s} warn")
        out.append("-" * 92)
        for name, r in sorted(group.items(), key=lambda kv: kv[1].aic):
            dw = min((d for d in r.durbin_watson if d is not None and math.isfinite(d)),
                     default=math.nan)
            out.append(f"{name:14s} {len(r.free):2d} {r.rms:11.4g} {r.aic:14.1f} "
                       f"{r.aic - aic0:11.1f} {r.bic:14.1f} {r.bic - bic0:11.1f} "
                       f"{fmt(dw, '6.3f'):>6s} {len(r.warnings)}")
        out.append(f"RMS in {unit}; lower AIC/BIC is better (same data and weights); DW = "
                   "smallest Durbin–Watson over the traces (2 for white residuals)")
    return "\n".join(out)
