"""The live SDVES overlay handed to the run engine (implements ``protocols.live.LiveModel``).

Per block it predicts the force from the measured displacement with its exact parameter
sensitivities, and the ±2σ band from the chosen fit's covariance (``models.sensitivities``).
Under stress control it also predicts the strain from the imposed force (inverse SDVES) with
its own band: the displacement's exact sensitivities du/dθ (implicit function theorem on the
inverse's step equation) give σ_u = √(Vᵀ Σ V), and the strain ε = −ln(1 − u/L) has
σ_ε = σ_u / (L − u) (column ``model_strain_sd``).

Agreement with the data, reported in the run summary (``app.services.band_score``: σ² = σ_model² +
σ_noise², σ_noise estimated from the measured signal, independent of the model):
  * force: ``band_outside_fraction``, ``max_standardised_residual``, ``force_noise_sigma``
    (N), ``model_band_samples``;
  * strain (stress control only): ``strain_band_outside_fraction``,
    ``strain_max_standardised_residual``, ``strain_noise_sigma`` (1),
    ``model_strain_band_samples``;
  * ``model_skipped_blocks``: blocks the model refused (bad samples), whose model columns
    are NaN.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from core.geometry import log_strain_from_displacement
from models.sensitivities import InverseSensitivityStream, SensitivityStream

from .band_score import BandScore
from .model_source import ModelChoice

__all__ = ["SDVESLiveModel"]

_BAND = "(linear propagation of the covariance through the exact sensitivities)"


class SDVESLiveModel:
    """Live overlay of one :class:`ModelChoice`; reusable across runs (``start`` resets)."""

    def __init__(self, choice: ModelChoice):
        self.choice = choice
        self.control = "strain"
        self._length = math.nan
        self._reset()

    def _reset(self) -> None:
        p = self.choice.params
        cov = self.choice.cov if self.choice.cov is not None else np.zeros((7, 7))
        self._force = SensitivityStream(p, cov=cov, u_before=0.0)
        self._inverse = (InverseSensitivityStream(p, cov=cov) if self.control == "stress"
                         else None)
        self._force_score = BandScore()
        self._strain_score = BandScore()
        self._skipped = 0

    def start(self, control: str, geometry: Mapping[str, float]) -> None:
        if control not in ("strain", "stress"):
            raise ValueError(f"control must be 'strain' or 'stress', got {control!r}")
        self.control = control
        if control == "stress":
            length = float(geometry["length"])
            if not (math.isfinite(length) and length > 0):
                raise ValueError(f"the packing length must be finite and > 0 m, got {length!r}")
            self._length = length
        self._reset()

    def push(self, t: np.ndarray, measured: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        n = t.shape[0]
        try:
            F, _, sd = self._force.push(t, measured["displacement"])
            out = {"model_force": F, "model_force_sd": sd}
            if self.control == "stress":
                assert self._inverse is not None
                u_model, _, sd_u = self._inverse.push(t, measured["force"])
                out["model_strain"] = log_strain_from_displacement(u_model, self._length)
                out["model_strain_sd"] = sd_u / (self._length - u_model)
        except ValueError:
            self._skipped += 1
            names = ["model_force", "model_force_sd"] + (
                ["model_strain", "model_strain_sd"] if self.control == "stress" else [])
            return {k: np.full(n, np.nan) for k in names}
        if self.control == "strain":
            self._force_score.add(np.asarray(measured["force"], dtype=float), F, sd)
        else:
            # the force is the imposed input here and its band leaves out the strain
            # camera's noise pushed through the stiff elastic term: only the predicted
            # strain is scored against its band
            self._strain_score.add(np.asarray(measured["strain"], dtype=float),
                                   out["model_strain"], out["model_strain_sd"])
        return out

    def metadata(self) -> dict:
        # written before the run starts: describes both control modes
        return {**self.choice.metadata(),
                "band": f"model_force ± 2·model_force_sd {_BAND}; under stress control also "
                        f"model_strain ± 2·model_strain_sd (inverse model, du/dθ by the "
                        f"implicit function theorem) {_BAND}"}

    def summary(self) -> dict:
        out_f, z_f, noise_f, n_f = self._force_score.result()
        s = {"band_outside_fraction": out_f, "max_standardised_residual": z_f,
             "force_noise_sigma": noise_f, "model_band_samples": n_f,
             "model_skipped_blocks": self._skipped, "model_source": self.choice.source}
        if self.control == "stress":
            out_e, z_e, noise_e, n_e = self._strain_score.result()
            s.update({"strain_band_outside_fraction": out_e,
                      "strain_max_standardised_residual": z_e,
                      "strain_noise_sigma": noise_e, "model_strain_band_samples": n_e})
        return s
