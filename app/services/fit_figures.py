"""PNG figures of model fits and of the paper's analyses (matplotlib, Agg backend).

Display units: time in s, displacement in mm, force in N, energy in mJ. Long traces are
thinned by a stride for drawing only (the fits and analyses use every sample).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from app.services.figures import pyplot

if TYPE_CHECKING:
    from models.analysis import AnalysisReport
    from models.fit import FitResult, Trace

COLORS = {"sdves": "tab:purple", "kv": "tab:olive", "maxwell": "tab:red", "sls": "tab:green"}
LABELS = {"sdves": "SDVES", "kv": "Kelvin–Voigt", "maxwell": "Maxwell", "sls": "SLS"}


def _stride(n: int, max_points: int) -> int:
    return max(1, n // max_points)


def _curves(trace: Trace, result: FitResult, index: int = 0
            ) -> tuple[np.ndarray, np.ndarray, str]:
    """(observed, predicted) of one trace for a FitResult, in display units, and the label
    of the quantity. A fitted offset of the measured signal is added to the prediction."""
    from models.fit import inverse_prediction, model_force

    offset = 0.0
    if result.offsets and index < len(result.offsets):
        offset = result.offsets[index]["value"]
    if trace.target == "strain" and result.model == "sdves":
        floor = (result.traces[index].get("force_floor") or 0.0
                 if index < len(result.traces) else 0.0)
        pred = inverse_prediction(result.params, trace.t, trace.F, u_before=trace.u_before,
                                   floor=floor)
        return trace.u * 1e3, (pred + offset) * 1e3, "displacement [mm]"
    pred = model_force(result.model, result.params, trace.t, trace.u,
                       u_before=trace.u_before)
    return trace.F, pred + offset, "force [N]"


def fit_figure(traces: Sequence[Trace], results: Mapping[str, FitResult], out: str | Path, *,
               title: str = "", max_points: int = 20000) -> Path:
    """Data with every model's curve, the residuals and force against displacement.

    Args:
        traces: the fitted :class:`models.fit.Trace` objects (in the order of the fits).
        results: {model name: FitResult} fitted to these traces.
        out: PNG path.
    Returns:
        the PNG path.
    """
    plt = pyplot()
    out = Path(out)
    rows = []
    for i, tr in enumerate(traces):
        groups: dict[str, list] = {}
        for name, res in results.items():
            target = res.traces[i]["target"] if i < len(res.traces) else tr.target
            groups.setdefault(target, []).append(name)
        for target, names in groups.items():
            rows.append((i, tr, target, names))
    fig, axes = plt.subplots(len(rows), 3, figsize=(15, 3.6 * len(rows)), squeeze=False,
                             constrained_layout=True)
    for r, (i, tr, target, names) in enumerate(rows):
        step = _stride(tr.t.shape[0], max_points)
        ts = tr.t[::step]
        ax_sig, ax_res, ax_fu = axes[r]
        obs_label = None
        view = tr if target == tr.target else dataclasses.replace(tr, target=target)
        for name in names:
            res = results[name]
            idx = min(i, len(res.rms_per_trace) - 1)
            obs, pred, obs_label = _curves(view, res, idx)
            ax_sig.plot(ts, pred[::step], color=COLORS.get(name), lw=1.2,
                        label=f"{LABELS.get(name, name)} (RMS {res.rms_per_trace[idx]:.3g})")
            ax_res.plot(ts, (pred - obs)[::step], color=COLORS.get(name), lw=0.8,
                        label=LABELS.get(name, name))
            if target == "force":
                ax_fu.plot(tr.u[::step] * 1e3, pred[::step], color=COLORS.get(name), lw=1.0,
                           label=LABELS.get(name, name))
            else:
                ax_fu.plot(pred[::step], tr.F[::step], color=COLORS.get(name), lw=1.0,
                           label=LABELS.get(name, name))
        obs = tr.F if target == "force" else tr.u * 1e3
        assert tr.mask is not None          # Trace.__post_init__ fills a missing mask
        excluded = ~tr.mask[::step]
        ax_sig.plot(ts, obs[::step], ".", ms=1.5, color="tab:orange", alpha=0.5,
                    label="data", zorder=0)
        if excluded.any():
            ax_sig.plot(ts[excluded], obs[::step][excluded], ".", ms=1.5, color="0.7",
                        label="history only (not fitted)", zorder=0)
        ax_fu.plot(tr.u[::step] * 1e3, tr.F[::step], ".", ms=1.5, color="tab:orange",
                   alpha=0.5, label="data", zorder=0)
        ax_fu.set_xlabel("displacement [mm]")
        ax_fu.set_ylabel("force [N]" if target == "force" else "imposed force [N]")
        ax_sig.set_ylabel(obs_label or "")
        ax_res.set_ylabel("model − data" + (" [N]" if target == "force" else " [mm]"))
        ax_res.axhline(0.0, color="k", lw=0.5)
        name = tr.name or f"trace {r}"
        ax_sig.set_title(f"{name}: {target} fit" + (f" — {title}" if title and r == 0 else ""),
                         fontsize=9)
        for ax in (ax_sig, ax_res):
            ax.set_xlabel("time [s]")
        for ax in axes[r]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def analysis_figure(report: AnalysisReport, t: np.ndarray, u: np.ndarray, F: np.ndarray,
                    out: str | Path, *, max_points: int = 20000) -> Path:
    """The analyses of :func:`models.analysis.analyze` as one PNG: dissipation per cycle
    against maximum strain (log-log, with the power laws), peak force against strain rate,
    force with the relaxation fits at every hold, and the elastic/viscous decomposition."""
    plt = pyplot()
    out = Path(out)
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.asarray(F, dtype=float)
    step = _stride(t.shape[0], max_points)
    fig, axes = plt.subplots(2, 2, figsize=(13, 9), constrained_layout=True)
    strain = report.height is not None
    # (a) dissipation
    ax = axes[0, 0]
    xkey = "strain_max" if strain else "u_max"
    xscale = 100.0 if strain else 1e3
    xlabel = "maximum strain [%]" if strain else "maximum displacement [mm]"
    if report.cycles:
        x = np.array([c[xkey] for c in report.cycles]) * xscale
        w = np.array([c["W"] for c in report.cycles]) * 1e3
        e = np.array([c["W_sigma"] for c in report.cycles]) * 1e3
        pos = w > 0
        ax.errorbar(x[pos], w[pos], yerr=e[pos], fmt="o", color="tab:orange", ms=4,
                    label="data (W > 0)")
        if report.cycles_model:
            xm = np.array([c[xkey] for c in report.cycles_model]) * xscale
            wm = np.array([c["W"] for c in report.cycles_model]) * 1e3
            ax.plot(xm[wm > 0], wm[wm > 0], "s", mfc="none", color="tab:purple", ms=5,
                    label="SDVES")
        xx = np.geomspace(max(x.min(), 1e-12), x.max(), 50)
        for pl, color, lab in ((report.power_law, "tab:orange", "data"),
                               (report.power_law_model, "tab:purple", "SDVES")):
            if pl and np.isfinite(pl.get("exponent", np.nan)):
                yy = pl["prefactor"] * (xx / xscale) ** pl["exponent"] * 1e3
                ax.plot(xx, yy, "--", color=color,
                        label=f"{lab}: α = {pl['exponent']:.2f} ± {pl['stderr']:.2g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no loading/unloading cycle", ha="center", transform=ax.transAxes)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("dissipated energy ∮F du [mJ]")
    ax.set_title("dissipation per cycle", fontsize=10)
    # (b) peak force vs rate
    ax = axes[0, 1]
    key = "strain_rate" if strain else "velocity"
    if report.rates:
        ax.plot([r[key] for r in report.rates], [r["peak_force"] for r in report.rates], "o-",
                color="tab:orange", label="data")
        if report.rates_model:
            ax.plot([r[key] for r in report.rates_model],
                    [r["peak_force"] for r in report.rates_model], "s--", mfc="none",
                    color="tab:purple", label="SDVES")
        ax.set_xscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no loading ramp", ha="center", transform=ax.transAxes)
    ax.set_xlabel("strain rate [1/s]" if strain else "loading velocity [m/s]")
    ax.set_ylabel("peak force [N]")
    ax.set_title("peak force against rate", fontsize=10)
    # (c) force with relaxation fits
    ax = axes[1, 0]
    ax.plot(t[::step], F[::step], ".", ms=1.5, color="tab:orange", alpha=0.5, label="data")
    for k, r in enumerate(report.relaxation):
        tt = np.linspace(r["t_start"], r["t_end"], 200)
        ax.plot(tt, r["F_inf"] + r["A"] * np.exp(-(tt - r["t_start"]) / r["tau"]), "k-",
                lw=1.2, label="exponential fit" if k == 0 else None)
    mf = report.min_force
    if mf:
        ax.plot([mf["t_min"]], [mf["F_min"]], "v", color="tab:red", ms=7,
                label=f"minimum {mf['F_min']:.3g} N")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title("relaxation at constant strain, minimum force", fontsize=10)
    ax.legend(fontsize=8)
    # (d) decomposition
    ax = axes[1, 1]
    dec = report.decomposition
    if dec:
        ax.plot(t[::step], F[::step], ".", ms=1.5, color="tab:blue", alpha=0.4,
                label="measured / imposed")
        ax.plot(t[::step], dec["elastic"][::step], color="tab:green", lw=1, label="elastic")
        ax.plot(t[::step], dec["viscous"][::step], color="tab:red", lw=1, label="viscous")
        ax.plot(t[::step], dec["total"][::step], color="tab:purple", lw=1.2,
                label=f"SDVES total (RMS {dec.get('rms', float('nan')):.3g} N)")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no model parameters", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title("elastic / viscous decomposition from the measured displacement",
                 fontsize=10)
    for a in axes.flat:
        a.grid(alpha=0.3)
    fig.suptitle(report.name or "analysis", fontsize=11)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
