"""Exact parameter sensitivities of the SDVES force (and of the inverse model's displacement)
and the prediction band they give.

For a displacement trace u(t) the force F(t; θ) with θ = (a, k, c, τ, w, b, u_c) has the
sensitivities S = ∂F/∂θ (shape (n, 7), column order :data:`SENSITIVITY_PARAMS`), exact for the
piecewise-linear interpolant of the samples: the kernel differentiates the same exact
integral the force comes from (see :mod:`models._sens_kernel`), no finite differences. They
are computed streaming alongside the force, O(1) per sample.

A fit's covariance Σ (SI) propagates linearly to the standard deviation of the predicted
force, σ_F = √(Sᵀ Σ S) (N); the prediction band is F ± 2σ_F.

    F, S = sensitivity(t, u, params)
    F, S, sd = sensitivity(t, u, params, cov=covariance_matrix(fit.free, fit.cov))

Under stress control the model runs inverted: the displacement u_n solves F(u; θ) = F_n at
every sample (:mod:`models.inverse`). Its sensitivities V = du/dθ (shape (n, 7), m per SI
unit of each parameter) follow exactly from the implicit function theorem applied to the
discrete step equation, carrying the sensitivity of the memory (the earlier u_m depend on θ
too) along — see :mod:`models._sens_kernel`; σ_u = √(Vᵀ Σ V) (m):

    u, V, sd_u = inverse_sensitivity(t, F, params, cov=cov)
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import FORWARD, INVERSE, SENS_ROWS, SENS_ROWS_INVERSE
from ._inputs import as_arrays, finite_scalar, matrix
from ._kernels import kernel
from .params import SDVESParams
from .sdves import KernelRun, initial_capacity

#: Column order of the sensitivities and of the 7×7 covariance (SDVESParams' fields).
SENSITIVITY_PARAMS: tuple[str, ...] = ("a", "k", "c", "tau", "w", "b", "u_c")

__all__ = ["SENSITIVITY_PARAMS", "sensitivity", "SensitivityStream", "inverse_sensitivity",
           "InverseSensitivityStream", "covariance_matrix", "prediction_sd"]


def covariance_matrix(names: Sequence[str], cov: npt.ArrayLike) -> FloatArray:
    """The 7×7 covariance in :data:`SENSITIVITY_PARAMS` order from a fit's covariance over its
    free parameters ``names`` (e.g. ``FitResult.free``, ``FitResult.cov``); parameters not
    named (held fixed) and names that are not SDVES parameters (offsets) get no variance.

    Raises ValueError for a shape mismatch, a non-finite entry among the SDVES parameters
    (an undetermined fit), or a matrix that is not symmetric positive semi-definite.
    """
    c = matrix(cov, "the covariance")
    names = list(names)
    if c.shape != (len(names), len(names)):
        raise ValueError(f"covariance has shape {c.shape}, expected {len(names)}×{len(names)} "
                         f"for the parameters {names}")
    out = np.zeros((7, 7))
    idx = [(SENSITIVITY_PARAMS.index(n), i) for i, n in enumerate(names)
           if n in SENSITIVITY_PARAMS]
    for p, i in idx:
        for q, j in idx:
            out[p, q] = c[i, j]
    if not np.isfinite(out).all():
        raise ValueError("the covariance of the SDVES parameters has undetermined (NaN/inf) "
                         "entries: the fit did not determine its standard errors; refit or "
                         "hold the undetermined parameters fixed")
    if not np.allclose(out, out.T, rtol=1e-8, atol=0.0):
        raise ValueError("the covariance is not symmetric")
    if np.linalg.eigvalsh(0.5 * (out + out.T)).min() < -1e-9 * max(np.abs(out).max(), 1e-300):
        raise ValueError("the covariance is not positive semi-definite")
    return out


def prediction_sd(S: npt.ArrayLike, cov: npt.ArrayLike) -> FloatArray:
    """σ_F = √(diag(S Σ Sᵀ)) in N for sensitivities S (n, 7) and a 7×7 covariance Σ."""
    S = np.asarray(S, dtype=float)
    v = np.einsum("ni,ij,nj->n", S, np.asarray(cov, dtype=float), S)
    return np.sqrt(np.maximum(v, 0.0))


class _SensRun(KernelRun):
    """Kernel state of one sensitivity evaluation (the force kernel's, with moment sums; for
    the inverse also the memory of every parameter's displacement sensitivity)."""

    kind = "sens"

    def __init__(self, params: SDVESParams, *, u_before: float, u_start: float = 0.0,
                 inverse: bool = False, cap: int = 4096):
        self._rows = SENS_ROWS_INVERSE if inverse else SENS_ROWS
        super().__init__(params, u_before=u_before, u_start=u_start, cap=cap)
        self.pi[4] = INVERSE if inverse else FORWARD

    def _make_state(self, cap: int) -> tuple[np.ndarray, np.ndarray]:
        return kernel("sens_make_state")(cap, self._rows)

    def block(self, t: FloatArray, x: FloatArray, cov: FloatArray, with_sd: bool,
              names: tuple[str, str] = ("t", "u")) -> tuple[FloatArray, ...]:
        """Process one block (t, x of shape (n,), as :func:`as_arrays` returns them): (y, S)
        with y shape (n,) and S shape (n, 7), and with ``with_sd`` the triple (y, S, sd);
        ValueError (state unchanged) for bad samples."""
        out = np.empty_like(t)
        sens = np.empty((t.shape[0], 7))
        sd = np.empty_like(t) if with_sd else np.empty(0)
        self.drive(lambda: self.kernel(self.f, self.ist, t, x, out, sens, cov, sd, self.pf,
                                       self.pi), t, x, names)
        return (out, sens, sd) if with_sd else (out, sens)


def _cov_arg(cov: npt.ArrayLike | None) -> FloatArray:
    """The kernel's 7×7 covariance (zeros without one); ValueError for a wrong shape or a
    non-finite entry (the band would be NaN everywhere)."""
    if cov is None:
        return np.zeros((7, 7))
    c = np.ascontiguousarray(cov, dtype=np.float64)
    if c.shape != (7, 7):
        raise ValueError(f"cov must be 7×7 in the order {SENSITIVITY_PARAMS} (see "
                         f"covariance_matrix), got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("cov has non-finite (NaN/inf) entries: the fit did not determine "
                         "its standard errors (see covariance_matrix)")
    return c


def sensitivity(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                u_before: float | None = None, cov: npt.ArrayLike | None = None
                ) -> tuple[FloatArray, ...]:
    """SDVES force and its exact sensitivities to every parameter at every sample.

    Args:
        t: sample times in s, shape (n,), strictly increasing.
        u: displacement in m (compression positive), shape (n,).
        params: the parameters θ at which the derivatives are taken.
        u_before: displacement held before t[0] (default u[0]), as in :func:`sdves_force`.
        cov: optional 7×7 covariance of θ (SI, order :data:`SENSITIVITY_PARAMS`).
    Returns:
        (F, S): F in N shape (n,), S = ∂F/∂θ shape (n, 7) in N per SI unit of each parameter;
        with ``cov`` the triple (F, S, sd), sd = √(Sᵀ Σ S) in N.
    Raises:
        ValueError for bad samples (as :func:`sdves_force`) or a covariance of the wrong shape.
    """
    t, u = as_arrays(t, u)
    ub = float(u[0]) if u_before is None else finite_scalar(u_before, "u_before")
    run = _SensRun(params, u_before=ub, cap=initial_capacity(t, params.tau))
    return run.block(t, u, _cov_arg(cov), cov is not None)


class SensitivityStream:
    """Streaming force, sensitivities and (with a covariance) the band's σ_F.

    ``push`` on consecutive blocks equals :func:`sensitivity` on the concatenated trace (same
    ``u_before``) to round-off, at O(1) cost per sample and bounded memory.

    Args:
        params: parameters θ; cov: optional 7×7 covariance (order :data:`SENSITIVITY_PARAMS`);
        u_before: displacement before the first sample (default 0.0: plate not touching).
    """

    def __init__(self, params: SDVESParams, *, cov: npt.ArrayLike | None = None,
                 u_before: float = 0.0) -> None:
        self.params = params
        self._cov = _cov_arg(cov)
        self._with_sd = cov is not None
        self._run = _SensRun(params, u_before=finite_scalar(u_before, "u_before"))

    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike) -> tuple[FloatArray, ...]:
        """(F, S) or, with a covariance, (F, S, sd) for the next block; ValueError (state
        unchanged) for bad samples or a block that does not start after the previous one."""
        t, u = as_arrays(t_block, u_block, names=("t_block", "u_block"))
        return self._run.block(t, u, self._cov, self._with_sd, ("t_block", "u_block"))


def inverse_sensitivity(t: npt.ArrayLike, F: npt.ArrayLike, params: SDVESParams, *,
                        u0: float = 0.0, u_before: float | None = None,
                        cov: npt.ArrayLike | None = None) -> tuple[FloatArray, ...]:
    """Inverse SDVES displacement under an imposed force and its exact sensitivities.

    Args:
        t: sample times in s, shape (n,), strictly increasing.
        F: imposed force in N, shape (n,).
        params: the parameters θ at which the derivatives are taken.
        u0, u_before: as for :func:`models.displacement_from_force` (the branch's start and
            the displacement held before t[0]; u_before defaults to u0); neither depends on θ.
        cov: optional 7×7 covariance of θ (SI, order :data:`SENSITIVITY_PARAMS`).
    Returns:
        (u, V): u in m shape (n,) (equal to :func:`models.displacement_from_force` to
        round-off), V = du/dθ shape (n, 7) in m per SI unit of each parameter (0 where u = 0,
        NaN at a fold of the branch where no derivative exists); with ``cov`` the triple
        (u, V, sd), sd = √(Vᵀ Σ V) in m.
    Raises:
        ValueError for bad samples (as :func:`models.displacement_from_force`) or a
        covariance of the wrong shape or with non-finite entries.
    """
    t, F = as_arrays(t, F, names=("t", "F"))
    u0 = finite_scalar(u0, "u0")
    ub = u0 if u_before is None else finite_scalar(u_before, "u_before")
    covk = _cov_arg(cov)
    run = _SensRun(params, u_before=ub, u_start=u0, inverse=True,
                   cap=initial_capacity(t, params.tau))
    return run.block(t, F, covk, cov is not None, ("t", "F"))


class InverseSensitivityStream:
    """Streaming inverse SDVES with the displacement's sensitivities and (with a covariance)
    its σ_u.

    ``push`` on consecutive blocks equals :func:`inverse_sensitivity` on the concatenated
    force trace (same ``u0``) to round-off, at O(1) cost per sample and bounded memory.

    Args:
        params: parameters θ; cov: optional 7×7 covariance (order :data:`SENSITIVITY_PARAMS`);
        u0: displacement before the first sample (default 0: no contact).
    """

    def __init__(self, params: SDVESParams, *, cov: npt.ArrayLike | None = None,
                 u0: float = 0.0) -> None:
        self.params = params
        self._cov = _cov_arg(cov)
        self._with_sd = cov is not None
        u0 = finite_scalar(u0, "u0")
        self._run = _SensRun(params, u_before=u0, u_start=u0, inverse=True)

    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike) -> tuple[FloatArray, ...]:
        """(u, V) or, with a covariance, (u, V, sd) for the next block; ValueError (state
        unchanged) for bad samples or a block that does not start after the previous one."""
        t, F = as_arrays(t_block, F_block, names=("t_block", "F_block"))
        return self._run.block(t, F, self._cov, self._with_sd, ("t_block", "F_block"))
