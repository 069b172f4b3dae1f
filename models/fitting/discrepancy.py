"""Model discrepancy: the part of a model's misfit that is not sensor noise.

A fitted model is never exactly the packing. In the spirit of Kennedy and O'Hagan (2001) the
measured signal is taken as

    y(t) = f(t; θ̂) + δ(t) + ε(t),

with ε the sensor's white noise (σ_n, estimated from the data by ``noise_sigma``) and δ the
model discrepancy: a stationary, time-correlated process, here AR(1) — Gaussian with
standard deviation ``sd`` and autocorrelation exp(−Δt/``corr_time``). A prediction's band
then has three parts: the uncertainty of what it is computed from (the fit's parameters
through the sensitivities, the tare of a new run, :mod:`models.prediction`), δ and ε:
σ² = σ_θ² + sd² + σ_n².

Calibration (:func:`estimate`): from residual series r (model − data, in time order) of
runs that a fit predicts — its own (in-sample) or held-out ones (leave-one-run-out,
leave-one-protocol-out) — with the autocovariances γ_k = mean(r_n r_{n+k}) pooled over the
series. The white noise adds to γ₀ only, so the discrepancy's variance is read from the
correlated part: sd² = γ₁/ρ₁ with ρ₁ = e^(−Δt/T) its correlation over one step, and its
correlation time T is the integral time scale Δt·Σ_{k>=1} γ_k/γ₁ summed up to the first lag
where γ_k <= 0 (for an AR(1) process exactly its time constant; the residuals of a smooth
misfit decorrelate over the protocol's own time scales). No noise estimate is needed. The
raw (not mean-removed) moments count a systematic offset as discrepancy. When γ₁/γ₀ is not
significantly positive (below 3/√N, N the samples: white residuals) the discrepancy is 0: a
model that describes the data to the noise gets no extra band. For held-out runs the
residual also holds the prediction's parameter error σ_θ (smooth, so it correlates like δ):
its mean square is subtracted, sd² = max(γ₁/ρ₁ − mean σ_θ², 0).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Discrepancy", "estimate", "SIGNIFICANCE"]

#: γ₁/γ₀ must exceed SIGNIFICANCE/√N for a discrepancy to be estimated (white residuals:
#: γ₁/γ₀ ~ N(0, 1/N)).
SIGNIFICANCE = 3.0


@dataclass(frozen=True)
class Discrepancy:
    """The calibrated discrepancy of one predicted signal (see the module docstring).

    Attributes:
        sd: standard deviation of δ, in ``unit`` (0: none detected).
        corr_time: its correlation time in s (0 when sd is 0).
        unit: "N" (force) or "m" (displacement).
        method: how it was calibrated (one line).
        samples: residual samples used; runs: their run names; protocol_names: their
            protocols.
        scope: "same protocol" (in-sample or leave-one-run-out: valid for runs of the
            fitted protocols) or "new protocol" (leave-one-protocol-out).
        lag1: γ₁/γ₀ of the residuals (their lag-1 autocorrelation).
    """

    sd: float
    corr_time: float
    unit: str
    method: str
    samples: int
    runs: list = field(default_factory=list)
    protocol_names: list = field(default_factory=list)
    scope: str = "same protocol"
    lag1: float = math.nan

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Discrepancy":
        """Inverse of :meth:`as_dict`; ValueError for a missing or non-finite sd."""
        try:
            sd = float(d["sd"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"discrepancy without a usable sd: {d!r}") from None
        if not (math.isfinite(sd) and sd >= 0):
            raise ValueError(f"discrepancy sd must be finite and >= 0, got {sd!r}")
        fields = cls.__dataclass_fields__
        vals = {k: d[k] for k in fields if k in d and d[k] is not None}  # others: ignored
        vals["sd"] = sd
        vals.setdefault("corr_time", 0.0)
        vals.setdefault("unit", "N")
        vals.setdefault("method", "")
        vals.setdefault("samples", 0)
        return cls(**vals)



def estimate(series: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]], *,
             unit: str, method: str, runs: Iterable = (), protocol_names: Iterable = (),
             scope: str = "same protocol") -> Discrepancy:
    """The discrepancy from residual series (see the module docstring).

    Args:
        series: per run (t in s, r model − data, σ_θ of the prediction or None for
            in-sample residuals), each 1-d, in time order, finite.
        unit, method, runs, protocol_names, scope: recorded as given.
    Returns:
        :class:`Discrepancy` (sd 0 when no significant correlation is found or fewer than
        10 samples are given).
    """
    cov_sum: np.ndarray = np.zeros(0)
    cov_n: np.ndarray = np.zeros(0)
    n0 = 0
    param2 = 0.0
    steps = []
    for t, r, sd_param in series:
        r = np.asarray(r, dtype=float)
        n = r.shape[0]
        if n < 3:
            continue
        lags = _lag_products(r)
        if lags.shape[0] > cov_sum.shape[0]:
            cov_sum = np.concatenate([cov_sum, np.zeros(lags.shape[0] - cov_sum.shape[0])])
            cov_n = np.concatenate([cov_n, np.zeros(lags.shape[0] - cov_n.shape[0])])
        cov_sum[:lags.shape[0]] += lags
        cov_n[:lags.shape[0]] += n - np.arange(lags.shape[0])
        n0 += n
        if sd_param is not None:
            param2 += float(np.sum(np.asarray(sd_param, dtype=float) ** 2))
        steps.append(float(np.median(np.diff(np.asarray(t, dtype=float)))))
    kw = dict(unit=unit, method=method, samples=n0, runs=list(runs),
              protocol_names=list(protocol_names),
              scope=scope)
    if n0 < 10 or cov_sum.shape[0] < 3 or cov_sum[0] <= 0:
        return Discrepancy(0.0, 0.0, lag1=math.nan, **kw)  # type: ignore[arg-type]
    gamma = cov_sum / cov_n
    lag1 = float(gamma[1] / gamma[0])
    if lag1 <= SIGNIFICANCE / math.sqrt(n0) or gamma[1] <= 0:
        return Discrepancy(0.0, 0.0, lag1=lag1, **kw)  # type: ignore[arg-type]
    dt = float(np.median(steps))
    positive = gamma[1:] > 0
    last = int(np.argmin(positive)) if not positive.all() else positive.shape[0]
    corr_time = dt * float(np.sum(gamma[1:1 + last])) / float(gamma[1])
    rho1 = math.exp(-dt / corr_time) if corr_time > 0 else 0.0
    var = min(float(gamma[1]) / max(rho1, 1e-12), float(gamma[0])) - param2 / n0
    sd = math.sqrt(max(var, 0.0))
    return Discrepancy(sd, corr_time if sd > 0 else 0.0, lag1=lag1,
                       **kw)  # type: ignore[arg-type]


def _lag_products(r: np.ndarray) -> np.ndarray:
    """Σ_n r_n r_{n+k} for k = 0 … ⌊n/2⌋ (FFT, O(n log n))."""
    n = r.shape[0]
    size = 1 << int(2 * n - 1).bit_length()
    f = np.fft.rfft(r, size)
    return np.fft.irfft(f * np.conj(f), size)[: n // 2 + 1]
