"""What the run engine needs from a live model: the contract, not a model.

The runner is handed a :class:`LiveModel` (built by whoever wires the run, e.g. ``app``) and
feeds it the measured blocks; it never imports a model itself. The model's outputs fill the
run's model columns (:data:`MODEL_COLUMNS`, SI units); without a live model they are NaN.

Strain control — ``measured`` holds ``"displacement"`` (m, the packing's deformation
max(u, 0) from the measured stage position) and ``"force"`` (N, measured); the model returns
``"model_force"`` (N), ``"model_force_sd"`` (N, one standard deviation of the prediction from
the parameters' uncertainty) and ``"model_force_discrepancy_sd"`` (N, one standard deviation
of the model discrepancy; the band is ±2·√(sd² + discrepancy_sd²)).

Stress control — ``measured`` holds ``"force"`` (N, imposed: pressure × area, clipped at 0),
``"displacement"`` (m, from the measured strain) and ``"strain"`` (1, measured); the model
returns ``"model_strain"`` (1, inverse model from the imposed force), ``"model_strain_sd"``
and ``"model_strain_discrepancy_sd"`` (1, the two parts of that strain's σ), ``"model_force"``
(N, forward model on the measured displacement), ``"model_force_sd"`` and
``"model_force_discrepancy_sd"`` (N).

Both — ``measured`` may hold ``"measurement"`` (bool, per sample): which samples' scored
signal was measured (True) rather than interpolated between measurements (False: predicted
and recorded, never scored, and not used for the signal's noise); absent, every sample was
measured. ``"model_adequacy"`` (1, the sequential test on the scored signal's standardised
residuals — the force under strain control, the strain under stress control —, its
statistic over its threshold: >= 1 means the model no longer describes the packing) and
``"model_misfit_sigma"`` (1, the RMS standardised residual over the test's current
excursion; once flagged, since the change point). Both are finite on every row.
"""
from __future__ import annotations

from typing import Mapping, Protocol

import numpy as np

#: Model columns of the run data, (name, SI unit), per control mode, in file order.
MODEL_COLUMNS: dict[str, list[tuple[str, str]]] = {
    "strain": [("model_force", "N"), ("model_force_sd", "N"),
               ("model_force_discrepancy_sd", "N"), ("model_adequacy", "1"),
               ("model_misfit_sigma", "1")],
    "stress": [("model_strain", "1"), ("model_strain_sd", "1"),
               ("model_strain_discrepancy_sd", "1"), ("model_force", "N"),
               ("model_force_sd", "N"), ("model_force_discrepancy_sd", "N"),
               ("model_adequacy", "1"), ("model_misfit_sigma", "1")],
}


class LiveModel(Protocol):
    """A consumer of measured blocks that returns the model's prediction with its band."""

    def start(self, control: str, geometry: Mapping[str, float]) -> None:
        """Forget any previous run; ``control`` is "strain" or "stress"; ``geometry`` the
        run's sizes in m (``height`` for strain control, ``length`` for stress control) and
        ``interpolation_span`` (s): how far apart the readings are that the pushed inputs
        are interpolated between (stage positions under strain control, pressures under
        stress control) — samples that close share their input's error."""

    def push(self, t: np.ndarray, measured: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Prediction for one block (see the module docstring for the keys), each array as
        long as ``t``. Must not block; raises ValueError for samples it cannot take."""

    def metadata(self) -> dict:
        """What the run's metadata records about the model (source, parameters, covariance)."""

    def summary(self) -> dict:
        """Agreement of data and prediction so far, and whether the model is adequate
        (recorded in the run summary; keys in docs/run-format.md)."""


def no_model_block(control: str, n: int) -> dict[str, np.ndarray]:
    """NaN model columns for a run without a live model."""
    return {name: np.full(n, np.nan) for name, _ in MODEL_COLUMNS[control]}
