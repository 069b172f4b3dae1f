"""Calibrating a fit's model discrepancy (:mod:`models.fitting.discrepancy`) on its own
residuals, and on the runs it did not see (leave-one-run-out, leave-one-protocol-out).

Signals: "force" (N) for force-target traces; "displacement" (m) for stress-controlled
traces (``Trace.meta["control"] == "stress"`` or strain targets) — the inverse model's
prediction of the measured displacement from the imposed force, the signal the live band of
a stress-controlled run scores, whatever the fit's target.

Stored per signal as {"same_protocol": …, "by_protocol": {protocol: …}, "new_protocol": …}
(fit.json, ``FitResult.discrepancy``): "same_protocol" from the fit's own residuals (one
run, or several fitted jointly), replaced by the leave-one-run-out prediction errors where
two or more runs of a protocol were fitted jointly, and per protocol ("by_protocol") when
several were fitted — a run of a fitted protocol gets its protocol's; "new_protocol" from
the leave-one-protocol-out prediction errors where two or more protocols were.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .discrepancy import estimate
from .evaluate import input_weights, inverse_prediction
from .traces import Trace, force_floor, noise_sigma

if TYPE_CHECKING:   # models.prediction imports the fitting package
    from ..prediction import FittedModel

__all__ = ["in_sample", "cross_validated", "held_out_residuals", "is_stress", "SIGNALS",
           "tare_sd", "protocol_groups"]

#: The signals a discrepancy is calibrated for, with their units.
SIGNALS = {"force": "N", "displacement": "m"}


def is_stress(tr: Trace) -> bool:
    """A stress-controlled trace (imposed force, measured displacement)."""
    return tr.meta.get("control") == "stress" or tr.target == "strain"


def tare_sd(traces: list[Trace]) -> float:
    """RMS of the traces' tare σ (``Trace.meta["tare_sd"]``, N; 0 when none is known)."""
    values = [float(tr.meta["tare_sd"]) for tr in traces if tr.meta.get("tare_sd")]
    return float(np.sqrt(np.mean(np.square(values)))) if values else 0.0


def _protocols(traces: list[Trace]) -> list:
    return sorted({str(tr.meta.get("protocol")) for tr in traces if tr.meta.get("protocol")})


def in_sample(model: str, params: dict, traces: list[Trace], residuals: list[np.ndarray]
              ) -> dict:
    """The "same protocol" discrepancy of each signal from the fit's own residuals
    (``residuals``: per trace, model − data over its masked samples, in the trace's target
    unit). Stress-controlled force fits get the displacement residuals of the inverse model
    computed here."""
    out: dict = {}
    force = [(tr.t[tr.mask], r, None) for tr, r in zip(traces, residuals)
             if tr.target == "force"]
    disp = []
    for tr, r in zip(traces, residuals):
        if not is_stress(tr):
            continue
        if tr.target != "strain":
            u = inverse_prediction(params, tr.t, tr.F, u_before=tr.u_before,
                                   floor=force_floor(tr.F), model=model)
            r = (u - tr.u)[tr.mask]
        # weighted as a strain fit weighs them: the imposed force's own noise near zero
        # force is input error, not discrepancy (it is in the band's first part)
        F = np.where(np.abs(tr.F) <= force_floor(tr.F), 0.0, tr.F)[tr.mask]
        w = input_weights(F, noise_sigma(tr.u[tr.mask]), noise_sigma(tr.F, order=3),
                          params["a"], params["k"])
        disp.append((tr.t[tr.mask], r * w, None))
    method = "AR(1) moments of the fit's own residuals ({} run(s), in-sample)"
    for signal, series in (("force", force), ("displacement", disp)):
        members = [tr for tr in traces
                   if (tr.target == "force" if signal == "force" else is_stress(tr))]
        if not series:
            continue
        entry = {}
        for proto, idx in protocol_groups(members).items():
            part = [members[i] for i in idx]
            d = estimate([series[i] for i in idx], unit=SIGNALS[signal],
                         method=method.format(len(part)), runs=[tr.name for tr in part],
                         protocol_names=_protocols(part), scope="same protocol")
            entry[proto] = d.as_dict()
        out[signal] = _entry(entry, estimate(
            series, unit=SIGNALS[signal], method=method.format(len(members)),
            runs=[tr.name for tr in members], protocol_names=_protocols(members),
            scope="same protocol").as_dict())
    return out


def protocol_groups(traces: list[Trace]) -> dict[str, list[int]]:
    """Trace indices per protocol (``meta["protocol"]``, "?" unknown), in first-seen order."""
    out: dict[str, list[int]] = {}
    for i, tr in enumerate(traces):
        out.setdefault(str(tr.meta.get("protocol") or "?"), []).append(i)
    return out


def _entry(per_protocol: dict, pooled: dict) -> dict:
    """{"same_protocol": pooled, "by_protocol": {protocol: …}} (no "by_protocol" for a
    single protocol: it would repeat the pooled one)."""
    entry: dict = {"same_protocol": pooled}
    if len(per_protocol) > 1:
        entry["by_protocol"] = per_protocol
    return entry


def held_out_residuals(fitted: FittedModel, trace: Trace, signal: str
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, prediction − data, σ_θ) over a held-out trace's masked samples, from a
    :class:`models.prediction.FittedModel` (force: from the measured displacement, with the
    fit's offset; displacement: the inverse model from the imposed force, as the live
    overlay takes it)."""
    if signal == "force":
        y, sd = fitted.predict_force(trace.t, trace.u, u_before=trace.u_before)
        obs = trace.F
    else:   # the imposed force as the live model takes it: clipped at 0, its noise in σ_θ
        y, sd = fitted.displacement_stream(u0=0.0).push(
            trace.t, np.maximum(trace.F, 0.0), noise_sigma(trace.F, order=3))
        obs = trace.u
    m = trace.mask
    return trace.t[m], (y - obs)[m], sd[m]


def cross_validated(traces: list[Trace],
                    held: dict[str, list[tuple[list[int], FittedModel]]],
                    base: dict) -> dict:
    """The discrepancy dict ``base`` (from :func:`in_sample`) with the "same_protocol" entry
    replaced by leave-one-run-out prediction errors and a "new_protocol" entry from
    leave-one-protocol-out prediction errors.

    ``held``: per scope ("same_protocol", "new_protocol"), the held-out fits
    (:func:`models.fitting.validation.held_out_fits`: (trace indices left out, the
    :class:`models.prediction.FittedModel` of the others)); an empty list keeps ``base``.
    """
    out = {k: dict(v) for k, v in base.items()}
    for scope, fits in held.items():
        series: dict[str, list] = {s: [] for s in SIGNALS}
        for out_idx, fitted in fits:
            for i in out_idx:
                tr = traces[i]
                if tr.target == "force":
                    series["force"].append(held_out_residuals(fitted, tr, "force"))
                if is_stress(tr):
                    series["displacement"].append(held_out_residuals(fitted, tr,
                                                                     "displacement"))
        what = ("leave-one-run-out" if scope == "same_protocol" else "leave-one-protocol-out")
        method = (f"AR(1) moments of {what} prediction errors ({{}} held-out run(s), net of "
                  "σ_θ)")
        for signal, s in series.items():
            if not s:
                continue
            held_traces = [traces[i] for grp, _ in fits for i in grp
                           if (traces[i].target == "force" if signal == "force"
                               else is_stress(traces[i]))]
            kw = dict(unit=SIGNALS[signal], scope=scope.replace("_", " "))
            d = estimate(s, method=method.format(len(held_traces)),
                         runs=[tr.name for tr in held_traces],
                         protocol_names=_protocols(held_traces), **kw)
            entry = out.setdefault(signal, {})
            entry[scope] = d.as_dict()
            if scope == "same_protocol":
                per = protocol_groups(held_traces)
                if len(per) > 1:
                    entry["by_protocol"] = {
                        proto: estimate([s[i] for i in idx], method=method.format(len(idx)),
                                        runs=[held_traces[i].name for i in idx],
                                        protocol_names=[proto], **kw).as_dict()
                        for proto, idx in per.items()}
    return out
