"""How often measured data leave the live model's ±2σ band: a streaming tally.

For one measured signal y (force in N, or strain) and the model's prediction ŷ with its
parameter σ_model (the run's ``model_force_sd`` / ``model_strain_sd``), a sample is outside
the band when |y − ŷ| > 2σ with the predictive σ = √(σ_model² + σ_n²); σ_n is the measured
signal's noise: the running mean of robust estimates from second differences
(``models.fit.noise_sigma``) over chunks of at least :data:`CHUNK` samples, independent of the
model. Blocks shorter than a chunk (a camera delivering a frame or two per read) are held
until a chunk is full, so every sample is scored with a noise estimate from at least a chunk;
:meth:`BandScore.result` scores what is still held. Memory is bounded by one chunk.
"""
from __future__ import annotations

import math

import numpy as np

from models.fit import noise_sigma

__all__ = ["BandScore", "CHUNK"]

#: Fewest samples a noise estimate is taken over.
CHUNK = 64


class BandScore:
    """Tally of band exceedances for one signal (see the module docstring)."""

    def __init__(self) -> None:
        self._noise_sum = 0.0
        self._noise_n = 0
        self._n = 0
        self._outside = 0
        self._max_z = 0.0
        self._held: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._held_n = 0

    def add(self, measured: np.ndarray, model: np.ndarray, model_sd: np.ndarray) -> None:
        """One block: measured and predicted values and the prediction's σ, same unit, same
        length. Non-finite samples (a block the model refused) are not scored."""
        ok = np.isfinite(measured) & np.isfinite(model) & np.isfinite(model_sd)
        n_ok = int(np.count_nonzero(ok))
        if not n_ok:
            return
        self._held.append((np.asarray(measured, float)[ok], np.asarray(model, float)[ok],
                           np.asarray(model_sd, float)[ok]))
        self._held_n += n_ok
        if self._held_n >= CHUNK:
            self._flush()

    def _flush(self) -> None:
        y, m, sd = (np.concatenate([h[i] for h in self._held]) for i in range(3))
        self._held, self._held_n = [], 0
        if y.shape[0] >= 5:
            # noise_sigma falls back to 1 for noise-free data: that is 0 noise here
            d2 = np.diff(y, 2)
            noisy = bool(d2.max() > d2.min())   # np.ptp(d2) > 0, without np.ptp's wrapper
            self._noise_sum += noise_sigma(y) ** 2 if noisy else 0.0
            self._noise_n += 1
        if self._noise_n == 0:
            return
        sigma = np.sqrt(sd ** 2 + self._noise_sum / self._noise_n)
        scored = sigma > 0
        z = np.abs(y[scored] - m[scored]) / sigma[scored]
        self._n += int(z.shape[0])
        self._outside += int(np.count_nonzero(z > 2.0))
        if z.shape[0]:
            self._max_z = max(self._max_z, float(z.max()))

    def result(self) -> tuple[float, float, float, int]:
        """(fraction outside ±2σ, largest |y − ŷ|/σ, noise σ_n, samples scored); NaN for
        the first three when nothing could be scored."""
        if self._held:
            self._flush()
        noise = math.sqrt(self._noise_sum / self._noise_n) if self._noise_n else math.nan
        if not self._n:
            return math.nan, math.nan, noise, 0
        return self._outside / self._n, self._max_z, noise, self._n
