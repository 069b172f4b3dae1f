"""Is the live model still describing the packing? A sequential test on its residuals.

The live model standardises every scored sample, z = (y − ŷ)/σ with σ the total band
(parameter uncertainty, model discrepancy, sensor noise; :mod:`app.services.band_score`).
While the model is adequate z ~ N(0, 1); when the packing leaves what the model (and the
discrepancy it was calibrated with) can describe, the residuals grow beyond the band.

The test is Page's CUSUM of the log-likelihood ratio of H1: z ~ N(0, λ²) against
H0: z ~ N(0, 1), λ = :data:`LAMBDA` ("the residuals are three times what the band says":
a sensor's own small systematic errors — a load cell's 1 ms filter lag on a steep force is
about one noise σ — do not flag), each sample counting for a weight w_n <= 1 of an
independent one:

    S_n = max(0, S_{n−1} − w_n ln λ + ½(1 − 1/λ²) · min(w_n z_n², Z_CLIP²)),

flagged when S_n >= :data:`THRESHOLD` — Wald's SPRT boundary ln(1/α) for α ≈ 6·10⁻⁶.
The weight is the share of an independent sample that one sample of correlated residuals
carries for their mean square: z is the white noise plus the discrepancy, an AR(1) process
of correlation time T holding the share s of the variance, so Σ z² over n samples has the
variance of n/(1 + s²T/Δt) independent ones, w_n = 1/(1 + s_n² T/Δt_n); and the samples
between two readings of the input share the input interpolated between them (the stage
positions polled every 0.5 s: an input error at a turning point spans the interval), so such
an interval counts for at most one independent sample: w_n <= Δt/(interpolation span). The
clip bounds what one sample adds (at most 6 with Z_CLIP = 4): a single
spike never flags, two consecutive independent samples beyond 4σ do, and a misfit of many σ
sustained over a few correlation times does. Under H0 the statistic drifts down by
0.65·w per sample.

The flag latches for the run: "model inadequate since t₀ (first flagged at t₁), residuals
N σ", with t₀ the change point (the first sample after S was last 0 before the flag), t₁ the
first sample beyond the threshold and N the RMS of z from t₀ on. Recorded per sample:
``model_adequacy`` = S/THRESHOLD (>= 1: inadequate) and ``model_misfit_sigma``, the RMS of z
over the current excursion of S above 0 (from t₀ on once flagged); :func:`flag_of_columns`
reads the flag back from them.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["AdequacyMonitor", "flag_of_columns", "LAMBDA", "THRESHOLD", "Z_CLIP"]

#: Residuals this many times the band are what the test looks for.
LAMBDA = 3.0
#: CUSUM boundary (log-likelihood ratio units).
THRESHOLD = 12.0
#: |z| beyond this counts as this much (a spike is not a trend).
Z_CLIP = 4.0

_LOG_LAMBDA = math.log(LAMBDA)
_HALF_GAIN = 0.5 * (1.0 - 1.0 / LAMBDA ** 2)


class AdequacyMonitor:
    """Streaming CUSUM of standardised residuals (see the module docstring)."""

    def __init__(self) -> None:
        self.statistic = 0.0
        self.since: float | None = None          # change point of the flag
        self.first_flagged: float | None = None
        self._start = math.nan                   # when S last left 0
        self._z2_since = 0.0                     # Σz², count since S last left 0
        self._n_since = 0
        self.samples = 0

    @property
    def flagged(self) -> bool:
        return self.first_flagged is not None

    @property
    def residual_sigma(self) -> float:
        """RMS of z since the change point (NaN before a flag)."""
        return math.sqrt(self._z2_since / self._n_since) if self._n_since else math.nan

    def update(self, t: np.ndarray, z: np.ndarray, w: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Advance over one block (times in s, z, the samples' weights, shape (n,)).

        Returns (S/THRESHOLD, misfit σ) after each sample: the recorded columns
        ``model_adequacy`` and ``model_misfit_sigma`` — the RMS of z over the current
        excursion of S above 0 (since the change point once flagged; 0 while S is 0), both
        carried over samples with a non-finite z. Vectorised: S_n = C_n − min(−S_0,
        min_{k<=n} C_k) with C the cumulative increments (the reflected walk in closed form).
        """
        n = t.shape[0]
        if n == 0:
            return np.empty(0), np.empty(0)
        good = np.isfinite(z)
        self.samples += int(np.count_nonzero(good))
        z2 = np.where(good, z * z, 0.0)
        x = np.where(good, -w * _LOG_LAMBDA + _HALF_GAIN * np.minimum(w * z2, Z_CLIP ** 2),
                     0.0)
        C = np.cumsum(x)
        S = np.maximum(C - np.minimum(np.minimum.accumulate(C), -self.statistic), 0.0)
        resets = S == 0.0                       # where an excursion may end (before a flag)
        stop = n
        if self.flagged:
            resets[:] = False
        else:
            cross = np.flatnonzero(S >= THRESHOLD)
            if cross.size:
                stop = int(cross[0])
                resets[stop:] = False
        idx = np.arange(n)
        last_reset = np.maximum.accumulate(np.where(resets, idx, -1))
        cz2, cn = np.cumsum(z2), np.cumsum(good)
        from_reset = last_reset >= 0
        sum_z2 = np.where(from_reset, cz2 - cz2[np.maximum(last_reset, 0)],
                          cz2 + self._z2_since)
        sum_n = np.where(from_reset, cn - cn[np.maximum(last_reset, 0)], cn + self._n_since)
        with np.errstate(invalid="ignore", divide="ignore"):
            sigma = np.where(sum_n > 0, np.sqrt(sum_z2 / np.maximum(sum_n, 1)), 0.0)
        sigma[resets] = 0.0
        if not self.flagged and self.statistic == 0.0 and not resets[0]:
            self._start = float(t[0])       # the excursion begins with the block
        if stop < n:
            k = int(last_reset[stop])
            self.first_flagged = float(t[stop])
            self.since = float(t[k + 1]) if k >= 0 else self._start
        k = int(last_reset[-1])
        if k >= 0:
            self._start = float(t[k + 1]) if k + 1 < n else math.nan
        self._z2_since, self._n_since = float(sum_z2[-1]), int(sum_n[-1])
        self.statistic = float(S[-1])
        return S / THRESHOLD, sigma

    def message(self) -> str:
        """One line for a progress display ("" while adequate)."""
        if not self.flagged:
            return ""
        return (f"MODEL INADEQUATE since t = {self.since:.0f} s, residuals "
                f"{self.residual_sigma:.3g} σ")

    def summary(self) -> dict:
        """The run summary's keys (see docs/run-format.md)."""
        return {"model_adequate": None if not self.samples else not self.flagged,
                "model_inadequate_since": self.since,
                "model_inadequate_first_flagged": self.first_flagged,
                "model_inadequate_residual_sigma": (self.residual_sigma if self.flagged
                                                    else None)}


def flag_of_columns(time: np.ndarray, adequacy: np.ndarray, misfit_sigma: np.ndarray
                    ) -> tuple[float, float, float] | None:
    """(since t₀, first flagged t₁, residuals N σ) from a run's recorded columns, or None
    while the model is adequate (see the module docstring; time in s)."""
    over = np.flatnonzero(adequacy >= 1.0)
    if not over.size:
        return None
    j = int(over[0])
    zeros = np.flatnonzero(adequacy[:j] == 0.0)
    start = int(zeros[-1]) + 1 if zeros.size else 0
    return float(time[start]), float(time[j]), float(misfit_sigma[-1])
