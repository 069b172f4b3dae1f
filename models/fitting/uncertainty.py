"""Parameter uncertainty of a least-squares fit as a square-root factor of its covariance,
nominal and inflated for correlated residuals.

With J the (weighted) Jacobian of the residuals at the optimum in the fit's internal
coordinates, column-normalised and decomposed once, J/‖J‖ = U Σ Vᵀ:

* nominal: cov = s²·(JᵀJ)⁻¹ with s² = RSS/(n − p) (white residuals of one variance);
* inflated (the default reported): the sandwich (JᵀJ)⁻¹ (Σ_j f_j s_j² J_jᵀJ_j) (JᵀJ)⁻¹ over
  the traces j, with s_j² the residual variance of trace j (RSS_j/n_j · n/(n − p)) and
  f_j = (1 + ρ_j)/(1 − ρ_j) the variance factor of the mean of AR(1) residuals with the
  lag-1 autocorrelation ρ_j the fit measured (ρ clipped to [0, 1 − 2/n_j], so a trace never
  counts for less than about one independent sample; f_j = 1 unless ρ_j is significantly
  positive, above 3/√n_j). For white residuals of equal variance both are the same.

Both are returned as a factor L (physical free parameters × k) with cov = L Lᵀ: the
predicted force's σ is then ‖S L‖ (S the sensitivities), a sum of squares without the
cancellation that Sᵀ cov S suffers when the fit is nearly degenerate (correlations of ±1 to
ten digits, standard errors of 10⁹ s in τ: the 7×7 matrix cannot hold the well-determined
combinations to the precision the band needs, and Sᵀ cov S of such a fit came out as
round-off of order 1 mN).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["ar1_variance_factor", "covariance_factors", "SIGNIFICANT"]

#: A lag-1 autocorrelation counts (inflates) above SIGNIFICANT/√n.
SIGNIFICANT = 3.0


def ar1_variance_factor(rho: float, n: int) -> float:
    """(1 + ρ)/(1 − ρ) with ρ clipped to [0, 1 − 2/n]; 1 for a non-finite ρ, n < 3, or a ρ
    not significantly positive (at most :data:`SIGNIFICANT`/√n: white residuals give
    ρ̂ ~ N(0, 1/n), and their standard errors stay the ordinary ones)."""
    if n < 3 or not math.isfinite(rho) or rho <= SIGNIFICANT / math.sqrt(n):
        return 1.0
    r = min(max(float(rho), 0.0), 1.0 - 2.0 / n)
    return (1.0 + r) / (1.0 - r)


def covariance_factors(U: np.ndarray, sv: np.ndarray, vt: np.ndarray, scale: np.ndarray,
                       D: np.ndarray, rows: list[slice], rss: list[float], dof: int,
                       factors: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """(L_inflated, L_nominal), each of shape (p, p), physical free parameters × k.

    Args:
        U, sv, vt: the thin SVD of the column-normalised Jacobian J/scale (n × p).
        scale: the column norms of J (p,), D: ∂(physical)/∂(internal) (p × p).
        rows: the rows of J (slices) of each trace; rss: each trace's residual sum of
            squares (weighted as J); dof: n − p; factors: each trace's f_j.
    Returns NaN factors when the Jacobian is rank-deficient or dof <= 0.
    """
    p = sv.shape[0]
    n = U.shape[0]
    nan = np.full((p, p), math.nan)
    if dof <= 0 or not (sv[-1] > 0):
        return nan, nan
    base = (vt.T / sv) / scale[:, None]          # internal coordinates: (JᵀJ)^(-1/2) form
    s2 = sum(rss) / dof
    nominal = D @ (base * math.sqrt(s2))
    meat = np.zeros((p, p))
    for sl, r, f in zip(rows, rss, factors):
        Uj = U[sl]
        nj = Uj.shape[0]
        if nj == 0:
            continue
        s2j = r / nj * n / dof
        meat += f * s2j * (Uj.T @ Uj)
    lam, Q = np.linalg.eigh(0.5 * (meat + meat.T))
    inflated = D @ (base @ (Q * np.sqrt(np.clip(lam, 0.0, None))))
    return inflated, nominal
