"""The power-law-memory (PLM) model as a fittable model: its spectrum on a fixed grid.

:mod:`models.plm` builds a packing from a Prony series whose modes sit between θ_min and
θ_max. To *fit* θ_min (the packing's fastest relaxation) the modes must not move with it
(modes appearing or moving would make the force jump). So the fittable PLM puts its modes on
one fixed grid, θ_j = 10^(j/3) s for j = −9 … 21 (1 ms … 10⁷ s, three a decade), each the
centre of a cell of width Δ = ln(10)/3 in ln θ, and discretises the same spectrum,
G(t) = G (t / 1 s)^(−β) cut to [θ_min, θ_max], by the midpoint rule with the cuts smoothed
over one cell:

    g_j = G θ_j^(−β) w_j / Γ(β),   w_j = Δ·F((ℓ_j − ln θ_min)/Δ)·F((ln θ_max − ℓ_j)/Δ)   (N/m),

ℓ_j = ln θ_j and F the integral of the hat 1 − |x| on [−1, 1] (a cut between two modes
shares its weight between them). The weights are continuously differentiable in ln θ_min
and ln θ_max (a fit moves θ_min smoothly, never onto a flat spot) and smooth in G, β;
the mode memories m_j(t) depend on the displacement only, never on a parameter, so a fit
computes them once per trace (:func:`mode_memories`) and every force evaluation is

    F = k u^a + (u/u_c)^b · Σ_j g_j m_j      (u > 0; F = 0 otherwise),

with exact derivatives in every parameter (:func:`force_and_sensitivities`). Only
G·u_c^(−b) is identifiable (as c·u_c^(−b) for SDVES): u_c is held.

Units (SI): u in m, F in N, k in N/m^a, G and g_j in N/m, θ in s; a, b, β dimensionless.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import BAD_VALUE, OK
from ._inputs import as_arrays, finite_scalar, value_error
from ._kernels import kernel
from .plm import PLMParams

__all__ = ["GRID", "CELL", "spectrum_weights", "plm_params", "mode_memories",
           "ModeStream", "force_and_sensitivities", "check_params"]

#: Mode times of the fittable PLM (s): 10^(j/3), j = −9 … 21.
GRID: np.ndarray = 10.0 ** (np.arange(-9, 22) / 3.0)
#: Width of each mode's cell in ln θ.
CELL = math.log(10.0) / 3.0
_LN_GRID = np.log(GRID)


def check_params(p: dict) -> None:
    """ValueError naming the parameter for values outside the model's range: a > 0, k, G,
    b >= 0, 0 < β < 1, GRID[0] <= θ_min < θ_max <= GRID[-1], u_c > 0."""
    rules = (("a", lambda v: v > 0, "> 0"), ("k", lambda v: v >= 0, ">= 0"),
             ("b", lambda v: v >= 0, ">= 0"), ("G", lambda v: v >= 0, ">= 0"),
             ("beta", lambda v: 0 < v < 1, "in (0, 1)"), ("u_c", lambda v: v > 0, "> 0"))
    for name, ok, text in rules:
        v = p[name]
        if not (isinstance(v, (int, float)) and math.isfinite(v) and ok(v)):
            raise ValueError(f"PLM {name} must be {text}, got {v!r}")
    lo, hi = p["theta_min"], p["theta_max"]
    if not (math.isfinite(lo) and math.isfinite(hi)
            and GRID[0] <= lo < hi <= GRID[-1] * (1 + 1e-12)):
        raise ValueError(f"PLM needs {GRID[0]:g} s <= theta_min < theta_max <= "
                         f"{GRID[-1]:g} s, got {lo!r}, {hi!r}")


def _hat_cdf(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, F') of the hat density 1 − |x| on [−1, 1]: F rises from 0 at −1 to 1 at 1,
    continuously differentiable."""
    F = np.where(x <= -1, 0.0, np.where(x <= 0, 0.5 * (1 + x) ** 2,
                                        np.where(x < 1, 1 - 0.5 * (1 - x) ** 2, 1.0)))
    return F, np.clip(1.0 - np.abs(x), 0.0, None)


def _cut_weights(theta_min: float, theta_max: float) -> tuple[np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """(w_j, ∂w_j/∂ln θ_min, ∂w_j/∂ln θ_max): each mode's share Δ·F((ℓ_j − ln θ_min)/Δ)·
    F((ln θ_max − ℓ_j)/Δ) of the cut spectrum — the hard cuts smoothed by a hat of one cell,
    so that moving a cut moves weight between its two neighbouring modes continuously
    (total derivative −1 per unit ln θ_min wherever the cut is: no flat spots)."""
    lo, hi = math.log(theta_min), math.log(theta_max)
    a, da = _hat_cdf((_LN_GRID - lo) / CELL)
    b, db = _hat_cdf((hi - _LN_GRID) / CELL)
    return CELL * a * b, -da * b, a * db


def spectrum_weights(p: dict) -> dict[str, np.ndarray]:
    """The mode weights g_j (N/m) of parameters ``p`` and their derivatives: keys "g",
    "G" (∂g/∂G), "beta", "theta_min", "theta_max" (per unit of θ, s⁻¹), each shape (31,)."""
    G, beta = float(p["G"]), float(p["beta"])
    w, d_lo, d_hi = _cut_weights(p["theta_min"], p["theta_max"])
    base = GRID ** (-beta) / math.gamma(beta)
    g = G * base * w
    from scipy.special import digamma

    return {"g": g, "G": base * w, "beta": g * (-_LN_GRID - float(digamma(beta))),
            "theta_min": G * base * d_lo / p["theta_min"],
            "theta_max": G * base * d_hi / p["theta_max"]}


def plm_params(p: dict) -> PLMParams:
    """The :class:`models.plm.PLMParams` of a fittable parameter set (modes of zero weight
    left out; at least one kept), e.g. for the inverse under stress control."""
    check_params(p)
    g = spectrum_weights(p)["g"]
    keep = g > 0
    if not keep.any():
        keep[np.argmin(np.abs(_LN_GRID - math.log(p["theta_min"])))] = True
    return PLMParams(a=float(p["a"]), k=float(p["k"]), b=float(p["b"]), u_c=float(p["u_c"]),
                     g=tuple(g[keep]), theta=tuple(GRID[keep]))


class ModeStream:
    """Memories of the grid's modes, streaming: ``push`` blocks of (t, u), get (n, 31).

    Args: u_before: displacement held since forever before the first sample (None: the
    first sample's, so no step at t[0]).
    """

    def __init__(self, *, u_before: float | None = None):
        self._u_before = None if u_before is None else finite_scalar(u_before, "u_before")
        self._m = np.zeros(GRID.shape[0])
        self._last = np.array([math.nan, math.nan, 0.0])

    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike) -> FloatArray:
        """Mode memories (m) after each sample, shape (n, 31); ValueError (state unchanged)
        for NaN/inf, non-increasing times or a block not after the previous one."""
        t, u = as_arrays(t_block, u_block, names=("t_block", "u_block"))
        m, last = self._m.copy(), self._last.copy()
        if not last[2]:
            ub = float(u[0]) if self._u_before is None else self._u_before
            m[:] = float(u[0]) - ub
        out = np.empty((t.shape[0], GRID.shape[0]))
        code, index = kernel("plm_modes")(t, u, out, m, GRID.copy(), last)
        if code != OK:
            kind = "value" if code == BAD_VALUE else "order"
            t_prev = None if math.isnan(self._last[0]) else float(self._last[0])
            raise value_error(kind, index, t, u, ("t_block", "u_block"), t_prev)
        self._m, self._last = m, last
        return out


def mode_memories(t: npt.ArrayLike, u: npt.ArrayLike, *, u_before: float | None = None
                  ) -> FloatArray:
    """Mode memories of a whole trace (t in s, u in m, shape (n,)): shape (n, 31), m."""
    return ModeStream(u_before=u_before).push(t, u)


def force_and_sensitivities(u: npt.ArrayLike, M: FloatArray, p: dict,
                            names: Iterable[str] = ()
                            ) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    """(F, memory part, {name: ∂F/∂name}) of the fittable PLM at displacements u (n,) with
    the mode memories M (n, 31), N and N per SI unit; derivatives for ``names`` (any of a,
    k, b, G, beta, theta_min, theta_max). F is 0 where u <= 0; the contact rule of
    :func:`models.plm.plm_force` is not applied (the start values' linear solve)."""
    u = np.asarray(u, dtype=float)
    pos = u > 0
    up = np.where(pos, u, 1.0)
    lnu = np.log(up)
    elastic = np.where(pos, p["k"] * up ** p["a"], 0.0)
    pre = np.where(pos, (up / p["u_c"]) ** p["b"], 0.0)
    wts = spectrum_weights(p)
    mem = pre * (M @ wts["g"])
    sens: dict[str, np.ndarray] = {}
    for name in names:
        if name == "a":
            sens[name] = elastic * lnu
        elif name == "k":
            sens[name] = np.where(pos, up ** p["a"], 0.0)
        elif name == "b":
            sens[name] = mem * (lnu - math.log(p["u_c"])) * pos
        elif name in ("G", "beta", "theta_min", "theta_max"):
            sens[name] = pre * (M @ wts[name])
        else:
            raise ValueError(f"no PLM sensitivity to {name!r}")
    return elastic + mem, mem, sens
