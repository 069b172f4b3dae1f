"""What ``softrig fit`` adds to a fit beyond its own residuals: predictions of runs it did not
see (``--validate-on``), the discrepancy and the "one set for all?" criterion of a joint fit
(leave-one-run-out, leave-one-protocol-out), and the cross-validated comparison of models
when several runs are given. Headless; the figures are in :mod:`models.fitting.validation`.
"""
from __future__ import annotations

import math
from typing import Callable

from models.fit import MODEL_PARAMS, FitResult, Trace, fit_model
from models.fitting.calibrate import cross_validated, protocol_groups
from models.fitting.validation import (
    by_protocol,
    cross_validated_errors,
    held_out_fits,
    joint_criterion,
    validate,
)
from models.prediction import FittedModel

__all__ = ["refitter", "joint_calibration", "validation_rows", "model_cross_validation",
           "protocol_groups", "model_kwargs"]


def model_kwargs(model: str, kwargs: dict) -> dict:
    """``kwargs`` of :func:`fit_model` with fixed, bounds and p0 restricted to ``model``'s
    parameters (as :func:`models.fit.fit_models` does); a strain target only for the models
    with an inverse."""
    out = dict(kwargs)
    for key in ("fixed", "bounds", "p0"):
        if out.get(key):
            out[key] = {k: v for k, v in out[key].items() if k in MODEL_PARAMS[model]}
    if out.get("target") == "strain" and model not in ("sdves", "plm"):
        out["target"] = "force"
    return out


def refitter(model: str, kwargs: dict) -> Callable[[list[Trace]], FittedModel]:
    """A function fitting ``model`` with the settings ``kwargs`` (as :func:`fit_model`) to
    a list of traces, returning the fit as a predictor."""
    def refit(traces: list[Trace]) -> FittedModel:
        return FittedModel.from_fit(fit_model(model, traces, **kwargs).as_dict())
    return refit


def joint_calibration(result: FitResult, traces: list[Trace], model: str,
                      kwargs: dict) -> dict:
    """A joint fit's discrepancy recalibrated out of sample and its criterion.

    Leave-one-run-out over the protocols fitted with >= 2 runs ("same protocol"),
    leave-one-protocol-out over >= 2 protocols ("new protocol"); with >= 2 protocols also
    :func:`models.fitting.validation.joint_criterion` (each protocol's own fit is one more
    fit per protocol). Returns {"discrepancy": the dict for ``result.discrepancy``,
    "criterion": the criterion or None}. Costs one fit per held-out group."""
    refit = refitter(model, kwargs)
    groups = protocol_groups(traces)
    loro = [[i] for idx in groups.values() if len(idx) >= 2 for i in idx]
    lopo_groups = list(groups.values()) if len(groups) >= 2 else []
    held = {"same_protocol": held_out_fits(traces, loro, refit),
            "new_protocol": held_out_fits(traces, lopo_groups, refit)}
    discrepancy = cross_validated(traces, held, result.discrepancy)
    criterion = None
    if lopo_groups:
        own = {proto: refit([traces[i] for i in idx]) for proto, idx in groups.items()}
        joint = FittedModel.from_fit({**result.as_dict(), "discrepancy": discrepancy})
        criterion = joint_criterion(traces, joint, own, held["new_protocol"])
    return {"discrepancy": discrepancy, "criterion": criterion}


def validation_rows(result: FitResult, traces: list[Trace]) -> dict:
    """{"runs": per validation trace, "per_protocol": pooled per protocol} of ``result``'s
    predictions (:func:`models.fitting.validation.validate`)."""
    rows = validate(FittedModel.from_fit(result.as_dict()), traces)
    return {"runs": rows, "per_protocol": by_protocol(rows)}


def model_cross_validation(models: list[str], traces: list[Trace], kwargs: dict) -> dict:
    """Per model, leave-one-run-out prediction errors over ``traces`` (>= 2): {model:
    {"rms": pooled RMS, "rms_z": RMS of z, "rows": ...}}; a model whose fit fails on a subset
    gets {"error": text}."""
    out: dict = {}
    for m in models:
        try:
            out[m] = cross_validated_errors(traces, refitter(m, model_kwargs(m, kwargs)))
        except ValueError as exc:
            out[m] = {"error": str(exc), "rms": math.nan, "rms_z": math.nan, "rows": []}
    return out
