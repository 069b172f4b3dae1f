"""Predicted precision of an SDVES fit before the experiment: the basis of experiment design.

For a planned displacement trace u(t) and parameters θ believed to hold, a least-squares fit
of the force with white noise of standard deviation σ has, to first order, the covariance

    Σ = σ² (Jᵀ J)⁻¹,   J = [∂F/∂θ_free | 1],

with the exact sensitivities of :mod:`models.sensitivities` (the same derivatives as the
prediction band) and a column of ones for the force sensor's offset, which the fit estimates
by default. Candidates are compared by a criterion on Σ in relative coordinates
(θ_j scaled by |θ_j|, so parameters of any unit weigh alike): ``"D"`` the log-determinant
(D-optimal: the volume of the confidence ellipsoid), ``"A"`` the sum of squared relative
standard errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import numpy.typing as npt

from .params import SDVESParams
from .sensitivities import SENSITIVITY_PARAMS, sensitivity

#: The SDVES parameters an SDVES fit estimates by default (u_c is held: only c·u_c^(−b) is
#: identifiable).
DEFAULT_FREE: tuple[str, ...] = ("a", "k", "c", "tau", "w", "b")

CRITERIA = ("D", "A")


@dataclass
class Precision:
    """Predicted precision of one planned trace.

    Attributes:
        names: the covariance's order (free parameters, then "offset" if estimated).
        cov: covariance (SI units squared), shape (p, p).
        stderr: name → predicted standard error (SI).
        criterion: the criterion's value (smaller is better); kind: "D" or "A".
        samples: samples that enter the residual.
    """

    names: list[str]
    cov: np.ndarray
    stderr: dict[str, float]
    criterion: float
    kind: str
    samples: int


def predicted_precision(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                        sigma: float, free: Sequence[str] = DEFAULT_FREE, offset: bool = True,
                        mask: npt.ArrayLike | None = None, u_before: float | None = None,
                        criterion: str = "D") -> Precision:
    """Predicted covariance of a force fit to the trace (t in s, u in m, shape (n,)).

    Args:
        params: the parameters believed to hold (the derivatives are taken there).
        sigma: force noise standard deviation in N (> 0).
        free: fitted SDVES parameters (subset of ``SENSITIVITY_PARAMS``).
        offset: the fit also estimates a constant force offset.
        mask: samples entering the residual (default all; the others still build memory).
        u_before: displacement before t[0], as in :func:`models.sdves_force`.
        criterion: "D" or "A" (module docstring).
    Returns:
        :class:`Precision`; a criterion of +inf when the parameters are not identifiable from
        this trace (singular Jᵀ J).
    Raises:
        ValueError for bad σ, an unknown parameter or criterion, or bad samples.
    """
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive number of newtons, got {sigma!r}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    unknown = [p for p in free if p not in SENSITIVITY_PARAMS]
    if unknown or not free:
        raise ValueError(f"free parameters must be among {', '.join(SENSITIVITY_PARAMS)}, got "
                         f"{list(free)}")
    _, S = sensitivity(t, u, params, u_before=u_before)
    cols = [SENSITIVITY_PARAMS.index(p) for p in free]
    J = S[:, cols]
    names = list(free)
    if offset:
        J = np.column_stack([J, np.ones(J.shape[0])])
        names.append("offset")
    if mask is not None:
        J = J[np.asarray(mask, dtype=bool)]
    values = params.as_dict()
    scale = np.array([max(abs(values[n]), 1e-300) if n != "w" else max(abs(values[n]), 1.0)
                      for n in free] + ([sigma] if offset else []))
    Jr = J * scale  # relative coordinates
    info = Jr.T @ Jr / sigma ** 2
    try:
        cov_r = np.linalg.inv(info)
        ok = bool(np.all(np.isfinite(cov_r)) and np.all(np.diag(cov_r) > 0))
    except np.linalg.LinAlgError:
        ok = False
    if not ok:
        p = len(names)
        nan = np.full((p, p), math.nan)
        return Precision(names, nan, {n: math.nan for n in names}, math.inf, criterion,
                         int(J.shape[0]))
    cov = cov_r * np.outer(scale, scale)
    stderr = {n: float(math.sqrt(cov[i, i])) for i, n in enumerate(names)}
    rel = cov_r[:len(free), :len(free)]
    if criterion == "D":
        sign, logdet = np.linalg.slogdet(rel)
        value = float(logdet) if sign > 0 else math.inf
    else:
        value = float(np.trace(rel))
    return Precision(names, cov, stderr, value, criterion, int(J.shape[0]))
