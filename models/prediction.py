"""A fitted model's prediction of a new trace, with its parameter band and its discrepancy.

    fm = FittedModel.from_fit(fit_json["models"]["sdves"])
    stream = fm.force_stream()
    F, sd_theta = stream.push(t_block, u_block)          # N, N
    disc = fm.discrepancy_for("force", "p1")               # models.fitting.discrepancy

The prediction carries the fit's force offset (the mean of its fitted offsets: a tare error
and whatever model structure it absorbed), so that a prediction is the same function the fit
minimised. Its band's first part, σ_θ, is the uncertainty of what it is computed from:

* the parameters: ‖S L‖ with S the sensitivities of the predicted signal to the fit's free
  parameters (offsets included) and L the fit's square-root covariance factor
  (``FitResult.cov_factor``; :mod:`models.fitting.uncertainty` says why not Sᵀ cov S);
* a force prediction of another run: that run's tare differs from the fitted run's,
  √2·``tare_sd`` (N, the fit's runs' tare σ);
* a displacement predicted from an imposed force (stress control): the force's own noise
  σ_F propagated through the elastic law u_el(F) = (F/k)^(1/a), as the half width of
  [u_el(F − 2σ_F), u_el(F + 2σ_F)] halved — near F = 0 the inverse is steepest and a few Pa of
  pressure noise move the predicted contact by micrometres (:func:`input_noise_sd`).

The second part, the model discrepancy, is :meth:`FittedModel.discrepancy_for`.
Sensitivities: SDVES exact (:mod:`models.sensitivities`); PLM by central
differences of streams run alongside at θ ± h (relative step :data:`FD_STEP`, each
perturbed model its own stream, so a live prediction stays O(1) per sample; the contact rule
and the inverse have no closed-form derivative); the classic models (batch only) by central
differences as well.

Units SI: t in s, u in m, F in N.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._inputs import matrix
from .fitting.discrepancy import Discrepancy
from .fitting.evaluate import input_noise_sd, model_force, sdves_params
from .fitting.spec import MODEL_PARAMS
from .plm import PLMDisplacementStream, PLMStream
from .plm_spectrum import plm_params
from .sensitivities import SENSITIVITY_PARAMS, InverseSensitivityStream, SensitivityStream

__all__ = ["FittedModel", "ForcePrediction", "DisplacementPrediction", "FD_STEP",
           "band_sd", "STREAMING", "input_noise_sd"]

#: Relative step of the finite-difference sensitivities (PLM, classic models).
FD_STEP = 1e-5
#: Models with streaming predictions (the live overlay).
STREAMING = ("sdves", "plm")


def band_sd(S: np.ndarray, factor: np.ndarray | None) -> np.ndarray:
    """σ = ‖S L‖ per row: S (n, p) sensitivities to the free parameters, L (p, k) the
    covariance factor (None: no uncertainty, σ = 0)."""
    if factor is None or factor.size == 0:
        return np.zeros(S.shape[0])
    return np.sqrt(np.sum((S @ factor) ** 2, axis=1))


@dataclass
class FittedModel:
    """A fit as a predictor (see the module docstring).

    Attributes:
        model: "sdves", "plm", "kv", "maxwell" or "sls"; params: every parameter (SI).
        free: the fit's free parameters (offsets "offset[trace]" included), the rows of
            ``factor``; factor: (len(free), k) covariance factor, or None (no uncertainty).
        offset: force offset carried into predictions (N; 0 without fitted offsets).
        discrepancy: per signal ("force", "displacement") {"same_protocol": {...},
            "new_protocol": {...}} as fit.json stores them.
        protocols: the protocols of the fitted runs.
        tare_sd: the fitted runs' tare σ (N; 0 unknown).
    """

    model: str
    params: dict
    free: list = field(default_factory=list)
    factor: np.ndarray | None = None
    offset: float = 0.0
    discrepancy: dict = field(default_factory=dict)
    protocols: list = field(default_factory=list)
    tare_sd: float = 0.0

    @classmethod
    def from_fit(cls, fit: dict) -> "FittedModel":
        """From a FitResult's dict (``FitResult.as_dict()``, an entry of fit.json's
        "models", a live-fit record). Older files without ``cov_factor`` get a factor from
        the eigen-decomposition of ``cov``. Raises ValueError for a fit without usable
        parameters or with a covariance of the wrong shape."""
        model = fit.get("model", "sdves")
        if model not in MODEL_PARAMS:
            raise ValueError(f"unknown model {model!r} in the fit")
        try:
            params = {k: float(fit["params"][k]) for k in MODEL_PARAMS[model]}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"no usable {model} parameters ({exc})") from None
        free = list(fit.get("free") or [])
        factor = _factor_of(fit, len(free))
        offsets = fit.get("offsets") or []
        values = [float(o["value"]) for o in offsets if o.get("unit", "N") == "N"
                  and o.get("value") is not None]
        offset = float(np.mean(values)) if values else 0.0
        return cls(model, params, free, factor, offset, dict(fit.get("discrepancy") or {}),
                   [p for p in (fit.get("trace_protocols") or []) if p],
                   float(fit.get("tare_sd") or 0.0))

    # ------------------------------------------------------------------ band pieces
    def _offset_column(self) -> np.ndarray:
        """d(mean offset)/d(free): 1/m on each of the m offset parameters."""
        col = np.array([1.0 if n.startswith("offset[") else 0.0 for n in self.free])
        return col / col.sum() if col.sum() else col

    def _physical_free(self) -> list[str]:
        return [n for n in self.free if n in MODEL_PARAMS[self.model]]

    def discrepancy_for(self, signal: str, protocol: str | None
                        ) -> tuple[Discrepancy | None, bool]:
        """(discrepancy of ``signal`` for a run of ``protocol``, extrapolating?): a fitted
        protocol's own calibration ("by_protocol") or the pooled "same protocol" one; a
        protocol the fit did not see is an extrapolation: the "new protocol" calibration when
        the fit has one (leave-one-protocol-out), else the "same protocol" one, flagged.
        Unknown protocols on either side count as the same."""
        entry = self.discrepancy.get(signal) or {}
        same, new = entry.get("same_protocol"), entry.get("new_protocol")
        same = (entry.get("by_protocol") or {}).get(protocol, same)
        extrapolating = bool(protocol and self.protocols and protocol not in self.protocols)
        chosen = new if (extrapolating and new) else same
        return (Discrepancy.from_dict(chosen) if chosen else None), extrapolating

    # ------------------------------------------------------------------ predictions
    def force_stream(self, *, u_before: float = 0.0) -> "ForcePrediction":
        """A streaming force prediction from the measured displacement (plate not touching
        before the first sample by default). SDVES and PLM only."""
        return ForcePrediction(self, u_before)

    def displacement_stream(self, *, u0: float = 0.0) -> "DisplacementPrediction":
        """A streaming displacement prediction under an imposed force (the inverse model).
        SDVES and PLM only."""
        return DisplacementPrediction(self, u0)

    def predict_force(self, t: npt.ArrayLike, u: npt.ArrayLike, *,
                      u_before: float | None = None) -> tuple[FloatArray, FloatArray]:
        """(F, σ_θ) of a whole trace (N): streaming models through :meth:`force_stream`
        (u_before None: the first sample's), the classic models by central differences."""
        t = np.asarray(t, dtype=float)
        u = np.asarray(u, dtype=float)
        if self.model in STREAMING:
            return self.force_stream(u_before=float(u[0]) if u_before is None
                                     else float(u_before)).push(t, u)

        def evaluate(p: dict) -> np.ndarray:
            return model_force(self.model, p, t, u, u_before=u_before)

        F = evaluate(self.params)
        S = _central_differences(evaluate, self.params, self._physical_free())
        return F + self.offset, self._with_tare(band_sd(self._extend(S, t.shape[0]),
                                                        self.factor))

    def _with_tare(self, sd: np.ndarray) -> np.ndarray:
        """σ_θ with another run's tare difference, √(sd² + 2·tare_sd²)."""
        return np.hypot(sd, np.sqrt(2.0) * self.tare_sd) if self.tare_sd else sd

    def _extend(self, S_phys: dict[str, np.ndarray], n: int) -> np.ndarray:
        """Sensitivities (n, len(free)) from those to the physical free parameters (the
        offsets' columns: the mean offset's derivative)."""
        off = self._offset_column()
        cols = [S_phys[name] if name in S_phys else np.full(n, off[i])
                for i, name in enumerate(self.free)]
        return np.column_stack(cols) if cols else np.zeros((n, 0))


def _factor_of(fit: dict, p: int) -> np.ndarray | None:
    factor = fit.get("cov_factor")
    if factor:
        L = matrix(factor, "the covariance factor")
    elif fit.get("cov") is not None and p:
        cov = matrix(fit["cov"], "the covariance")
        if cov.shape != (p, p):
            raise ValueError(f"covariance of shape {cov.shape} for {p} free parameters")
        lam, Q = np.linalg.eigh(0.5 * (cov + cov.T))
        L = Q * np.sqrt(np.clip(lam, 0.0, None))
    else:
        return None
    if L.ndim != 2 or L.shape[0] != p:
        raise ValueError(f"covariance factor of shape {L.shape} for {p} free parameters")
    if not np.isfinite(L).all():
        raise ValueError("the fit's covariance has undetermined (NaN/inf) entries: refit, or "
                         "hold the undetermined parameters fixed")
    return L


def _step(name: str, value: float) -> float:
    return FD_STEP * (max(1.0, abs(value)) if name in ("a", "b", "w") else abs(value) or 1.0)


def _central_differences(evaluate: Callable[[dict], np.ndarray], params: dict,
                         names: list[str]) -> dict[str, np.ndarray]:
    out = {}
    for name in names:
        h = _step(name, params[name])
        plus, minus = dict(params), dict(params)
        plus[name] += h
        minus[name] -= h
        out[name] = (evaluate(plus) - evaluate(minus)) / (2 * h)
    return out


class _Perturbed:
    """Streams of a model at θ and at θ ± h for each free parameter (PLM), pushed together:
    the central-difference sensitivities of a streamed prediction."""

    def __init__(self, fm: FittedModel, make: Callable[[dict], object]):
        self.names = fm._physical_free()
        self.base = make(fm.params)
        self.steps = {n: _step(n, fm.params[n]) for n in self.names}
        self.pairs = {}
        for n in self.names:
            plus, minus = dict(fm.params), dict(fm.params)
            plus[n] += self.steps[n]
            minus[n] -= self.steps[n]
            self.pairs[n] = (make(plus), make(minus))

    def push(self, t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        y = self.base.push(t, x)  # type: ignore[attr-defined]
        sens = {n: (sp.push(t, x) - sm.push(t, x)) / (2 * self.steps[n])  # type: ignore
                for n, (sp, sm) in self.pairs.items()}
        return y, sens


class ForcePrediction:
    """Streaming force (N) and σ_θ (N) of a :class:`FittedModel` from displacement blocks."""

    def __init__(self, fm: FittedModel, u_before: float):
        if fm.model not in STREAMING:
            raise ValueError(f"no streaming prediction for the {fm.model} model")
        self.fm = fm
        if fm.model == "sdves":
            self._sdves = SensitivityStream(sdves_params(fm.params), u_before=u_before)
            self._cols = {n: SENSITIVITY_PARAMS.index(n) for n in fm._physical_free()}
        else:
            self._plm = _Perturbed(fm, lambda p: PLMStream(plm_params(p), u_before=u_before,
                                                           contact=True))

    def push(self, t: npt.ArrayLike, u: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(F + offset, σ_θ) for the next block; ValueError (state unchanged for SDVES) for
        bad samples."""
        if self.fm.model == "sdves":
            F, S7 = self._sdves.push(t, u)
            sens = {n: S7[:, j] for n, j in self._cols.items()}
        else:
            F, sens = self._plm.push(np.asarray(t, float), np.asarray(u, float))
        sd = band_sd(self.fm._extend(sens, F.shape[0]), self.fm.factor)
        return F + self.fm.offset, self.fm._with_tare(sd)


class DisplacementPrediction:
    """Streaming displacement (m) and σ_θ (m) of a :class:`FittedModel` under imposed force
    blocks (the inverse model; the force offset does not enter)."""

    def __init__(self, fm: FittedModel, u0: float):
        if fm.model not in STREAMING:
            raise ValueError(f"no streaming prediction for the {fm.model} model")
        self.fm = fm
        if fm.model == "sdves":
            self._sdves = InverseSensitivityStream(sdves_params(fm.params), u0=u0)
            self._cols = {n: SENSITIVITY_PARAMS.index(n) for n in fm._physical_free()}
        else:
            self._plm = _Perturbed(fm, lambda p: PLMDisplacementStream(plm_params(p), u0=u0))

    def push(self, t: npt.ArrayLike, F: npt.ArrayLike, sigma_force: float = 0.0
             ) -> tuple[FloatArray, FloatArray]:
        """(u, σ_θ) for the next block (σ NaN at a fold of the branch); ``sigma_force`` (N)
        the imposed force's noise (:func:`input_noise_sd`)."""
        if self.fm.model == "sdves":
            u, V7 = self._sdves.push(t, F)
            sens = {n: V7[:, j] for n, j in self._cols.items()}
        else:
            u, sens = self._plm.push(np.asarray(t, float), np.asarray(F, float))
        S = np.column_stack([sens.get(n, np.zeros(u.shape[0])) for n in self.fm.free]) \
            if self.fm.free else np.zeros((u.shape[0], 0))
        sd = band_sd(S, self.fm.factor)
        if sigma_force > 0:
            sd = np.hypot(sd, input_noise_sd(np.asarray(F, float), sigma_force,
                                             self.fm.params["a"], self.fm.params["k"]))
        return u, sd
