"""How well a fit predicts runs it did not see, and whether one parameter set serves
several protocols.

* :func:`validate` — the predictive table of a fitted model on other traces: per trace the
  RMS of prediction − data, the fraction of samples outside ±2σ of the total band
  (σ² = σ_θ² + σ_δ² + σ_n²: parameters, discrepancy, the trace's own noise) and of the
  parameter band alone (σ_θ² + σ_n²), and the RMS of the standardised errors (total band).
  Force traces score the samples in contact (u > 0: out of contact model and packing give 0
  by construction); stress-controlled traces score the inverse model's displacement,
  reported as strain (÷ (L − u)).
* :func:`held_out_fits` — a fit of all traces but a group, for each group (runs or
  protocols): the leave-one-out predictions the other functions score.
* :func:`cross_validated_errors` — leave-one-run-out prediction errors of a model: its
  cross-validated RMS (the criterion comparing models when several runs are given).
* :func:`joint_criterion` — "does one parameter set serve these protocols?": for each
  protocol, the fit of the *other* protocols predicts it (leave-one-protocol-out); its excess
  error over the protocol's own fit, √max(RMS²_cv − RMS²_own, 0), in units of the
  protocol's noise σ_n, is the effect size. One set serves the protocols when no excess
  exceeds :data:`SERVES` σ_n (what sharing a set costs stays below the sensor noise);
  the in-sample excess of the joint fit over the separate fits is reported beside it.

Units: force N, strain 1; σ_n from :func:`models.fit.noise_sigma` of the measured signal.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from .calibrate import held_out_residuals, is_stress
from .traces import Trace, noise_sigma

if TYPE_CHECKING:   # models.prediction imports the fitting package
    from ..prediction import FittedModel

__all__ = ["validate", "by_protocol", "held_out_fits", "cross_validated_errors",
           "joint_criterion", "SERVES", "validation_table"]

#: A shared parameter set serves a protocol when its cross-validated excess error is at most
#: this many noise σ.
SERVES = 1.0


def _protocol(tr: Trace) -> str:
    return str(tr.meta.get("protocol") or "?")


def validate(fitted: FittedModel, traces: Sequence[Trace]) -> list[dict]:
    """Per trace: {run, protocol, signal, unit, samples, rms, noise, outside, outside_param,
    rms_z, extrapolation, scope} for the :class:`models.prediction.FittedModel` ``fitted``."""
    rows = []
    for tr in traces:
        signal = "displacement" if is_stress(tr) else "force"
        t, r, sd = held_out_residuals(fitted, tr, signal)
        obs = (tr.u if signal == "displacement" else tr.F)[tr.mask]
        noise = noise_sigma(obs)
        disc, extrapolating = fitted.discrepancy_for(signal, tr.meta.get("protocol"))
        sd_disc = disc.sd if disc is not None else 0.0
        if signal == "force":
            keep = tr.u[tr.mask] > 0
            scale = np.ones(keep.shape[0])
            unit = "N"
        else:
            keep = np.isfinite(r)
            length = float(tr.meta.get("length", 8e-3))
            scale = 1.0 / (length - obs)        # displacement → strain
            unit = "1 (strain)"
        r, sd, scale = r[keep], sd[keep], scale[keep]
        total = np.sqrt(sd ** 2 + sd_disc ** 2 + noise ** 2)
        param = np.sqrt(sd ** 2 + noise ** 2)
        z, zp = r / total, r / param
        n = int(r.shape[0])
        rows.append({"run": tr.name, "protocol": _protocol(tr), "signal": signal,
                     "unit": unit, "samples": n,
                     "rms": float(np.sqrt(np.mean((r * scale) ** 2))) if n else math.nan,
                     "noise": float(noise * np.median(scale)) if n else math.nan,
                     "outside": float(np.mean(np.abs(z) > 2)) if n else math.nan,
                     "outside_param": float(np.mean(np.abs(zp) > 2)) if n else math.nan,
                     "rms_z": float(np.sqrt(np.mean(z ** 2))) if n else math.nan,
                     "extrapolation": extrapolating,
                     "scope": None if disc is None else disc.scope})
    return rows


def by_protocol(rows: list[dict]) -> list[dict]:
    """The rows of :func:`validate` pooled per protocol (sample-weighted)."""
    out = []
    for proto in sorted({r["protocol"] for r in rows}):
        rs = [r for r in rows if r["protocol"] == proto and r["samples"]]
        n = sum(r["samples"] for r in rs)
        if not n:
            continue

        def pool(key: str, square: bool = False) -> float:
            if square:
                return math.sqrt(sum(r[key] ** 2 * r["samples"] for r in rs) / n)
            return sum(r[key] * r["samples"] for r in rs) / n

        out.append({"run": f"{len(rs)} run(s)", "protocol": proto, "signal": rs[0]["signal"],
                    "unit": rs[0]["unit"], "samples": n, "rms": pool("rms", True),
                    "noise": pool("noise", True), "outside": pool("outside"),
                    "outside_param": pool("outside_param"), "rms_z": pool("rms_z", True),
                    "extrapolation": any(r["extrapolation"] for r in rs),
                    "scope": rs[0]["scope"]})
    return out


def validation_table(rows: list[dict], title: str) -> str:
    """Text table of :func:`validate` / :func:`by_protocol` rows."""
    lines = [title,
             f"{'run':28s} {'protocol':8s} {'samples':>8s} {'RMS':>11s} {'noise σ':>10s} "
             f"{'out ±2σ':>8s} {'(param)':>8s} {'RMS z':>7s}  note"]
    for r in rows:
        note = ("extrapolation" + (f" ({r['scope']} discrepancy)" if r["scope"] else "")
                if r["extrapolation"] else "")
        lines.append(f"{r['run'][:28]:28s} {r['protocol']:8s} {r['samples']:8d} "
                     f"{r['rms']:11.4g} {r['noise']:10.3g} {100 * r['outside']:7.1f}% "
                     f"{100 * r['outside_param']:7.1f}% {r['rms_z']:7.3g}  {note}")
    units = sorted({r["unit"] for r in rows})
    lines.append(f"RMS and noise in {', '.join(units)}; out ±2σ: outside the total band "
                 "(parameters, discrepancy, noise), (param): outside the parameter band and "
                 "noise alone; RMS z against the total band (1 when the band is right)")
    return "\n".join(lines)


def held_out_fits(traces: Sequence[Trace], groups: list[list[int]],
                  refit: Callable[[list[Trace]], FittedModel]
                  ) -> list[tuple[list[int], FittedModel]]:
    """For each group of trace indices, (the group, ``refit`` of every other trace)."""
    return [(grp, refit([tr for i, tr in enumerate(traces) if i not in grp]))
            for grp in groups]


def cross_validated_errors(traces: Sequence[Trace],
                           refit: Callable[[list[Trace]], FittedModel]) -> dict:
    """Leave-one-run-out: each trace predicted by the fit of all others. Returns
    {"rows": per held-out trace (:func:`validate` rows), "rms": pooled RMS per signal unit,
    "rms_z": pooled RMS of z}; needs at least two traces."""
    rows: list[dict] = []
    for grp, fitted in held_out_fits(traces, [[i] for i in range(len(traces))], refit):
        rows += validate(fitted, [traces[i] for i in grp])
    n = sum(r["samples"] for r in rows)
    return {"rows": rows,
            "rms": math.sqrt(sum(r["rms"] ** 2 * r["samples"] for r in rows) / n) if n
            else math.nan,
            "rms_z": math.sqrt(sum(r["rms_z"] ** 2 * r["samples"] for r in rows) / n) if n
            else math.nan}


def joint_criterion(traces: Sequence[Trace], joint: FittedModel,
                    own_fits: Mapping[str, FittedModel],
                    lopo: list[tuple[list[int], FittedModel]]) -> dict:
    """Does one parameter set serve these protocols? (module docstring).

    Args:
        traces: the jointly fitted traces; joint: the joint fit as a FittedModel;
        own_fits: per protocol, the FittedModel of that protocol's traces alone;
        lopo: :func:`held_out_fits` over the protocol groups (reused from the discrepancy's
            calibration).
    Returns {"per_protocol": [per protocol: protocol, noise, rms_own, rms_joint, rms_cv,
    excess_joint_sigma, excess_cv_sigma], "serves": bool, "criterion": text}.
    """
    rows = []
    for grp, fitted in lopo:
        held = [traces[i] for i in grp]
        proto = _protocol(held[0])
        cv = by_protocol(validate(fitted, held))[0]
        own = by_protocol(validate(own_fits[proto], held))[0]
        inj = by_protocol(validate(joint, held))[0]
        noise = own["noise"]

        def excess(rms: float) -> float:
            return math.sqrt(max(rms ** 2 - own["rms"] ** 2, 0.0)) / noise

        rows.append({"protocol": proto, "unit": own["unit"], "noise": noise,
                     "rms_own": own["rms"], "rms_joint": inj["rms"], "rms_cv": cv["rms"],
                     "excess_joint_sigma": excess(inj["rms"]),
                     "excess_cv_sigma": excess(cv["rms"])})
    serves = bool(rows) and all(r["excess_cv_sigma"] <= SERVES for r in rows)
    return {"per_protocol": rows, "serves": serves,
            "criterion": (f"leave-one-protocol-out: the fit of the other protocols predicts "
                          f"each one; one set serves them when its excess error over the "
                          f"protocol's own fit, √(RMS²_cv − RMS²_own), is at most {SERVES:g} "
                          "noise σ for every protocol")}
