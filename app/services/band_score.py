"""How measured data sit in the live model's bands: a streaming tally.

For one measured signal y (force in N, or strain) and the model's prediction ŷ, the
standardised residual is z = (y − ŷ)/σ with

    total band:      σ² = σ_θ² + σ_δ² + σ_n²,
    parameter band:  σ² = σ_θ² + σ_n²,

σ_θ the parameter uncertainty (``model_force_sd`` / ``model_strain_sd``), σ_δ the model
discrepancy (``model_force_discrepancy_sd`` / ``model_strain_discrepancy_sd``) and σ_n the
measured signal's noise: the running mean of robust estimates from second differences
(``models.fit.noise_sigma``) over consecutive chunks of at least :data:`CHUNK` samples of
the measured signal, independent of the model (:class:`NoiseEstimate`). A sample is outside
a band when |z| > 2. Samples are scored with the noise estimate as of their block; the first
samples of a run, before a chunk is complete, are held and scored with the first estimate.
Memory is bounded by one chunk.
"""
from __future__ import annotations

import math

import numpy as np

from models.fit import noise_sigma

__all__ = ["BandScore", "NoiseEstimate", "CHUNK"]

#: Fewest samples a noise estimate is taken over.
CHUNK = 64


class NoiseEstimate:
    """Running noise level σ_n of one measured signal (see the module docstring); ``order``
    of the differences as :func:`models.fit.noise_sigma` (3 for a smooth but coarsely
    sampled input such as an imposed pressure)."""

    def __init__(self, order: int = 2) -> None:
        self.order = order
        self._sum = 0.0
        self._count = 0
        self._held: list[np.ndarray] = []
        self._held_n = 0

    def add(self, y: np.ndarray) -> None:
        """The next finite samples of the signal, in time order."""
        if not y.shape[0]:
            return
        self._held.append(y)
        self._held_n += y.shape[0]
        if self._held_n >= CHUNK:
            self.flush()

    def flush(self) -> None:
        """Estimate from what is held (at least 5 samples), however few."""
        if self._held_n < 5:
            return
        y = np.concatenate(self._held)
        self._held, self._held_n = [], 0
        d = np.diff(y, self.order)
        noisy = bool(d.max() > d.min())   # noise_sigma returns 1 for noise-free data: 0 here
        self._sum += noise_sigma(y, order=self.order) ** 2 if noisy else 0.0
        self._count += 1

    @property
    def sigma(self) -> float:
        """σ_n so far (NaN before the first chunk)."""
        return math.sqrt(self._sum / self._count) if self._count else math.nan


class BandScore:
    """Tally of one signal against the total and the parameter-only band."""

    def __init__(self) -> None:
        self.noise = NoiseEstimate()
        self._n = 0
        self._outside = 0
        self._outside_param = 0
        self._sum_z2 = 0.0
        self._max_z = 0.0
        self._held: list[tuple[np.ndarray, ...]] = []

    def add(self, measured: np.ndarray, model: np.ndarray, sd_param: np.ndarray,
            sd_disc: np.ndarray, scored: np.ndarray | None = None,
            measurement: np.ndarray | None = None) -> np.ndarray:
        """One block (same unit, same length): measured and predicted values, the
        prediction's σ_θ and σ_δ, which samples count (default all; non-finite ones never)
        and which are measurements (default all: the others, interpolated between
        measurements, are neither scored nor used for the noise estimate). Returns the
        block's standardised residuals against the total band (NaN for samples not scored
        or held for the first noise estimate)."""
        y = np.asarray(measured, dtype=float)
        finite = np.isfinite(y)
        if measurement is not None:
            finite &= np.asarray(measurement, dtype=bool)
        self.noise.add(y[finite])
        ok = finite & np.isfinite(model) & np.isfinite(sd_param) & np.isfinite(sd_disc)
        if scored is not None:
            ok &= scored
        z = np.full(y.shape[0], math.nan)
        parts = (y[ok], np.asarray(model, float)[ok], np.asarray(sd_param, float)[ok],
                 np.asarray(sd_disc, float)[ok])
        if math.isnan(self.noise.sigma):
            self._held.append(parts)
            return z
        if self._held:
            self._score(*(np.concatenate([h[i] for h in self._held]) for i in range(4)))
            self._held = []
        z[ok] = self._score(*parts)
        return z

    def _score(self, y: np.ndarray, m: np.ndarray, sd_param: np.ndarray,
               sd_disc: np.ndarray) -> np.ndarray:
        """Add the finite samples ``y`` to the tallies, scored against the model ``m`` and its
        band parts ``sd_param``, ``sd_disc`` (σ; all in the signal's units, shape (n,));
        returns z = (y − m) / σ_total with the noise included, shape (n,)."""
        sn2 = self.noise.sigma ** 2
        total = np.sqrt(sd_param ** 2 + sd_disc ** 2 + sn2)
        param = np.sqrt(sd_param ** 2 + sn2)
        r = y - m
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(total > 0, r / total, math.nan)
            zp = np.where(param > 0, r / param, math.nan)
        good = np.isfinite(z)
        az = np.abs(z[good])
        self._n += int(az.shape[0])
        self._outside += int(np.count_nonzero(az > 2.0))
        self._outside_param += int(np.count_nonzero(np.abs(zp[good]) > 2.0))
        self._sum_z2 += float(az @ az)
        if az.shape[0]:
            self._max_z = max(self._max_z, float(az.max()))
        return z

    def result(self) -> dict:
        """{"outside": fraction outside ±2σ (total band), "outside_param": the same for the
        parameter band, "max_z", "rms_z" (total band), "noise": σ_n, "samples"}; NaN for
        the figures when nothing could be scored."""
        if self._held:
            self.noise.flush()
            if not math.isnan(self.noise.sigma):
                self._score(*(np.concatenate([h[i] for h in self._held]) for i in range(4)))
            self._held = []
        if not self._n:
            return {"outside": math.nan, "outside_param": math.nan, "max_z": math.nan,
                    "rms_z": math.nan, "noise": self.noise.sigma, "samples": 0}
        return {"outside": self._outside / self._n,
                "outside_param": self._outside_param / self._n, "max_z": self._max_z,
                "rms_z": math.sqrt(self._sum_z2 / self._n), "noise": self.noise.sigma,
                "samples": self._n}
