"""The live overlay handed to the run engine (implements ``protocols.live.LiveModel``).

Per block it predicts, from the chosen model (:class:`app.services.model_source
.ModelChoice`: SDVES or PLM, a preset, a fit or the simulated packing), the force from the
measured displacement — with the fit's force offset — and, under stress control, the strain
from the imposed force (the inverse model; ε = −ln(1 − u/L), σ_ε = σ_u/(L − u)). Each
prediction has two band parts, recorded as columns (``protocols.live.MODEL_COLUMNS``):

  * the uncertainty of what the prediction is computed from, σ_θ (``model_force_sd``,
    ``model_strain_sd``): the fit's covariance through the sensitivities, the difference of
    two tares for the force, the imposed force's noise through the elastic law for the
    strain (``models.prediction``);
  * model discrepancy σ_δ (``model_force_discrepancy_sd``, ``model_strain_discrepancy_sd``):
    the fit's calibrated discrepancy for a run of this protocol
    (``models.fitting.discrepancy``); 0 for presets and the packing's truth.

The scored signal (the force under strain control, the strain under stress control: there
the force is the imposed input) is standardised against the total band with the measured
signal's own noise (:mod:`app.services.band_score`; strain control scores the samples in
contact, u > 0; history-only steps are not scored) and fed to the sequential adequacy test
(columns ``model_adequacy`` and ``model_misfit_sigma``, :mod:`app.services.adequacy`).

The run summary (:meth:`FittedLiveModel.summary`, keys in docs/run-format.md): the bands'
coverage (``band_outside_fraction`` against the total band, ``parameter_band_outside_fraction``
against σ_θ and the noise only, ``rms_standardised_residual``, ``max_standardised_residual``,
``force_noise_sigma``, ``model_band_samples``; under stress control the same with the
prefix ``strain_``), the adequacy (``model_adequate``, ``model_inadequate_since``,
``model_inadequate_first_flagged``, ``model_inadequate_residual_sigma``), whether the
prediction extrapolates to a protocol the fit did not see (``model_extrapolation``,
``model_fitted_protocols``, ``model_protocol``, ``model_discrepancy_scope``),
``model_skipped_blocks`` and ``model_source``.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Mapping

import numpy as np

from core.geometry import log_strain_from_displacement
from models.fitting.discrepancy import Discrepancy
from models.fitting.traces import median_1d

from .adequacy import AdequacyMonitor
from .band_score import BandScore, NoiseEstimate
from .model_source import ModelChoice

if TYPE_CHECKING:
    from protocols import Protocol

__all__ = ["FittedLiveModel"]

_BAND = ("σ² = σ_θ² + σ_δ² (+ the measured noise when scoring): σ_θ the fit's covariance "
         "through the sensitivities, σ_δ the model discrepancy calibrated with the fit")


class FittedLiveModel:
    """Live overlay of one :class:`ModelChoice` for runs of ``protocol`` (a
    ``protocols.Protocol``, or its name, e.g. "p1"; None: unknown, never an extrapolation);
    reusable across runs (``start`` resets). Samples of the protocol's history-only steps
    are predicted but not scored (the fit does not use them either): the time since the
    first sample pushed locates them."""

    def __init__(self, choice: ModelChoice, protocol: Protocol | str | None = None) -> None:
        self.choice = choice
        self.protocol: str | None
        #: the protocol's history-only steps (predicted, not scored), as a function of the
        #: time since the protocol's first sample
        self._history: Callable[[np.ndarray], bool | np.ndarray] | None
        if protocol is None or isinstance(protocol, str):
            self.protocol, self._history = protocol, None
        else:
            self.protocol, self._history = protocol.name, protocol.history_mask
        self.control = "strain"
        self._length = math.nan
        self._span = 0.0
        fm = choice.predictor
        self._disc_force, self.extrapolating = fm.discrepancy_for("force", self.protocol)
        self._disc_disp, _ = fm.discrepancy_for("displacement", self.protocol)
        self._reset()

    def _reset(self) -> None:
        fm = self.choice.predictor
        self._force = fm.force_stream(u_before=0.0)
        self._inverse = fm.displacement_stream(u0=0.0) if self.control == "stress" else None
        self._score = BandScore()
        self._force_noise = NoiseEstimate(order=3)   # the imposed force's, stress control
        self.adequacy = AdequacyMonitor()
        self._skipped = 0
        self._t_last = math.nan
        self._t_first = math.nan

    def start(self, control: str, geometry: Mapping[str, float]) -> None:
        if control not in ("strain", "stress"):
            raise ValueError(f"control must be 'strain' or 'stress', got {control!r}")
        self.control = control
        self._span = float(geometry.get("interpolation_span", 0.0))
        if control == "stress":
            length = float(geometry["length"])
            if not (math.isfinite(length) and length > 0):
                raise ValueError(f"the packing length must be finite and > 0 m, got {length!r}")
            self._length = length
        self._reset()

    def _names(self) -> list[str]:
        from protocols.live import MODEL_COLUMNS

        return [name for name, _ in MODEL_COLUMNS[self.control]]

    def push(self, t: np.ndarray, measured: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        n = t.shape[0]
        try:
            F, sd = self._force.push(t, measured["displacement"])
            disc_f = _sd(self._disc_force)
            out = {"model_force": F, "model_force_sd": sd,
                   "model_force_discrepancy_sd": np.full(n, disc_f)}
            if self.control == "stress":
                assert self._inverse is not None
                F_in = np.asarray(measured["force"], dtype=float)
                self._force_noise.add(F_in)
                sigma_F = self._force_noise.sigma
                u_model, sd_u = self._inverse.push(t, F_in,
                                                   sigma_F if math.isfinite(sigma_F) else 0.0)
                gap = self._length - u_model
                out["model_strain"] = log_strain_from_displacement(u_model, self._length)
                out["model_strain_sd"] = sd_u / gap
                out["model_strain_discrepancy_sd"] = _sd(self._disc_disp) / gap
        except ValueError:
            self._skipped += 1
            return {k: np.full(n, np.nan) for k in self._names()}
        if math.isnan(self._t_first):
            self._t_first = float(t[0])
        scored = np.ones(n, dtype=bool)
        if self._history is not None:
            scored &= ~np.asarray(self._history(np.asarray(t) - self._t_first), dtype=bool)
        if self.control == "strain":
            y = np.asarray(measured["force"], dtype=float)
            scored &= np.asarray(measured["displacement"], dtype=float) > 0
            z = self._score.add(y, F, sd, out["model_force_discrepancy_sd"], scored)
            disc, unit_sd = self._disc_force, out["model_force_discrepancy_sd"]
            band2 = sd ** 2 + unit_sd ** 2
        else:
            y = np.asarray(measured["strain"], dtype=float)
            z = self._score.add(y, out["model_strain"], out["model_strain_sd"],
                                out["model_strain_discrepancy_sd"], scored,
                                measured.get("measurement"))
            disc, unit_sd = self._disc_disp, out["model_strain_discrepancy_sd"]
            band2 = out["model_strain_sd"] ** 2 + unit_sd ** 2
        out["model_adequacy"], out["model_misfit_sigma"] = self.adequacy.update(
            t, z, self._weights(t, disc, unit_sd, band2))
        return out

    def _weights(self, t: np.ndarray, disc: Discrepancy | None, disc_sd: np.ndarray,
                 band2: np.ndarray) -> np.ndarray:
        """Each sample's weight in the adequacy test: 1/(1 + s²T/Δt), s the discrepancy's
        share of the total variance and T its correlation time, and at most Δt over the
        interpolation span (:meth:`start`) — the samples between two readings of the input
        share the error of the input interpolated between them (:mod:`app.services.adequacy`)."""
        steps = np.diff(np.concatenate([[self._t_last], t]))
        self._t_last = float(t[-1])
        steps = steps[np.isfinite(steps) & (steps > 0)]
        step = median_1d(steps) if steps.shape[0] else math.nan
        n = t.shape[0]
        shared = min(1.0, step / self._span) if self._span > 0 and math.isfinite(step) \
            else 1.0
        w = np.full(n, shared)
        noise2 = self._score.noise.sigma ** 2
        if disc is None or not disc.sd > 0 or not math.isfinite(noise2) or \
                not math.isfinite(step):
            return w
        share = disc_sd ** 2 / np.maximum(band2 + noise2, 1e-300)
        return np.minimum(w, 1.0 / (1.0 + share ** 2 * disc.corr_time / step))

    def metadata(self) -> dict:
        # written before the run starts: describes both control modes
        fm = self.choice.predictor
        return {**self.choice.metadata(),
                "band": f"model_force ± 2·√(model_force_sd² + model_force_discrepancy_sd²), "
                        f"{_BAND}; under stress control also model_strain ± 2·√("
                        f"model_strain_sd² + model_strain_discrepancy_sd²) (inverse model)",
                "discrepancy_used": {
                    "force": None if self._disc_force is None else self._disc_force.as_dict(),
                    "displacement": None if self._disc_disp is None
                    else self._disc_disp.as_dict()},
                "protocol": self.protocol, "extrapolation": self.extrapolating,
                "fitted_protocols": fm.protocols}

    def summary(self) -> dict:
        r = self._score.result()
        keys = {"band_outside_fraction": r["outside"],
                "parameter_band_outside_fraction": r["outside_param"],
                "rms_standardised_residual": r["rms_z"],
                "max_standardised_residual": r["max_z"]}
        s: dict = {}
        if self.control == "strain":
            s.update(keys)
            s.update({"force_noise_sigma": r["noise"], "model_band_samples": r["samples"]})
        else:
            # the force is the imposed input: not scored (its band would leave out the
            # camera noise pushed through the stiff elastic term)
            s.update({k: None for k in keys})
            s.update({"force_noise_sigma": None, "model_band_samples": 0})
            s.update({f"strain_{k}": v for k, v in keys.items()})
            s.update({"strain_noise_sigma": r["noise"],
                      "model_strain_band_samples": r["samples"]})
        disc = self._disc_force if self.control == "strain" else self._disc_disp
        s.update(self.adequacy.summary())
        s.update({"model_extrapolation": self.extrapolating,
                  "model_protocol": self.protocol,
                  "model_fitted_protocols": self.choice.predictor.protocols,
                  "model_discrepancy_scope": None if disc is None else disc.scope,
                  "model_skipped_blocks": self._skipped, "model_source": self.choice.source})
        return s


def _sd(disc: Discrepancy | None) -> float:
    return 0.0 if disc is None else disc.sd
