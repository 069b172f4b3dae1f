"""Calibrating a fit's model discrepancy (:mod:`models.fitting.discrepancy`) on its own
residuals, and on the runs it did not see (leave-one-run-out, leave-one-protocol-out).

Signals: "force" (N) for force-target traces; "displacement" (m) for stress-controlled
traces (``Trace.meta["control"] == "stress"`` or strain targets) — the inverse model's
prediction of the measured displacement from the imposed force, the signal the live band of
a stress-controlled run scores, whatever the fit's target.

Stored per signal as {"same_protocol": …, "new_protocol": …} (fit.json, ``FitResult
.discrepancy``): "same_protocol" from the fit's own residuals (one run, or several fitted
jointly), replaced by the leave-one-run-out prediction errors where two or more runs of a
protocol were fitted jointly; "new_protocol" from the leave-one-protocol-out prediction
errors where two or more protocols were.
"""
from __future__ import annotations

import numpy as np

from .discrepancy import estimate
from .evaluate import inverse_prediction
from .traces import Trace, force_floor

__all__ = ["in_sample", "cross_validated", "held_out_residuals", "is_stress", "SIGNALS"]

#: The signals a discrepancy is calibrated for, with their units.
SIGNALS = {"force": "N", "displacement": "m"}


def is_stress(tr: Trace) -> bool:
    """A stress-controlled trace (imposed force, measured displacement)."""
    return tr.meta.get("control") == "stress" or tr.target == "strain"


def _tare_sd(traces: list[Trace]) -> float:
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
        if tr.target == "strain":
            disp.append((tr.t[tr.mask], r, None))
        elif is_stress(tr):
            u = inverse_prediction(params, tr.t, tr.F, u_before=tr.u_before,
                                   floor=force_floor(tr.F), model=model)
            disp.append((tr.t[tr.mask], (u - tr.u)[tr.mask], None))
    names = [tr.name for tr in traces]
    method = (f"AR(1) moments of the fit's own residuals ({len(traces)} run(s), in-sample)")
    for signal, series, tare in (("force", force, _tare_sd(traces)), ("displacement", disp, 0.0)):
        if series:
            d = estimate(series, unit=SIGNALS[signal], method=method, runs=names,
                         protocols=_protocols(traces), scope="same protocol", tare_sd=tare)
            out[signal] = {"same_protocol": d.as_dict()}
    return out


def held_out_residuals(fitted, trace: Trace, signal: str
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, prediction − data, σ_θ) over a held-out trace's masked samples, from a
    :class:`models.prediction.FittedModel` (force: from the measured displacement, with the
    fit's offset; displacement: the inverse model from the imposed force)."""
    if signal == "force":
        y, sd = fitted.predict_force(trace.t, trace.u, u_before=trace.u_before)
        obs = trace.F
    else:
        F = np.where(np.abs(trace.F) <= force_floor(trace.F), 0.0, trace.F)
        y, sd = fitted.displacement_stream(u0=0.0).push(trace.t, F)
        obs = trace.u
    m = trace.mask
    return trace.t[m], (y - obs)[m], sd[m]


def cross_validated(traces: list[Trace], held: dict[str, list[tuple[list[int], object]]],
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
        ids = [i for grp, _ in fits for i in grp]
        for signal, s in series.items():
            if not s:
                continue
            d = estimate(s, unit=SIGNALS[signal],
                         method=f"AR(1) moments of {what} prediction errors "
                                f"({len(fits)} held-out group(s), net of σ_θ)",
                         runs=[traces[i].name for i in ids],
                         protocols=_protocols([traces[i] for i in ids]),
                         scope=scope.replace("_", " "))   # their tares are in the errors
            out.setdefault(signal, {})[scope] = d.as_dict()
    return out
