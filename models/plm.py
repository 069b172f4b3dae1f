"""The power-law-memory (PLM) packing: a richer truth for the lab-like virtual rigs.

Soft hydrogel packings relax with a broad spectrum of times (particle contacts creep, water
drains from the gel network through pores of many sizes), which rheology describes by a
power-law relaxation modulus G(t) ∝ t^(−β) — a fractional (springpot) element — rather than by
one exponential. The PLM model keeps SDVES's nonlinear elastic term and its strain-dependent
prefactor, and replaces the single finite memory window by a power-law memory:

    F(t) = k u^a + (u/u_c)^b · Σ_i g_i m_i(t),
    m_i(t) = ∫_{−∞}^{t} e^{−(t−s)/θ_i} u̇(s) ds,

with the modes (g_i, θ_i) a Prony series of G(t) = G (t / 1 s)^(−β) on [θ_min, θ_max]:
θ_i log-spaced with ``per_decade`` modes a decade, g_i = G θ_i^(−β) w_i / Γ(β) (the
spectrum of t^(−β) is θ^(−β)/Γ(β); w_i the trapezoidal weights in ln θ). Well inside
[θ_min, θ_max] the memory relaxes as t^(−β) (the cut at θ_max removes about
(t/θ_max)^β / (β Γ(β)) of it):
a ramp at velocity v gives a memory force ∝ v^β, so peaks keep growing with rate; a cycle of
amplitude A dissipates ∝ A^(2 − β + b).

Units (SI): u in m, F in N, k in N/m^a, g_i and G in N/m, θ_i in s; a, b, β dimensionless.

Contact: as for SDVES, the packing cannot pull on the plate: where u <= 0 the force is 0.
Callers pass the packing's own deformation max(u, 0) (the simulated packings do).

Numerics: for the piecewise-linear interpolant of the samples each mode obeys exactly

    m_i(t_n) = e^{−h/θ_i} m_i(t_{n−1}) + Δu · (1 − e^{−h/θ_i}) θ_i / h,    h = t_n − t_{n−1},

with (1 − e^{−x})/x evaluated as −expm1(−x)/x, accurate for every x > 0 — θ far below the
step (x → ∞: the mode forgets at once) and far above the run (x → 0: the mode is a spring)
alike. Each step is a contraction (e^{−x} <= 1), so round-off does not grow along a run. The
inverse (force → displacement, for stress control) solves at each sample the scalar equation

    k u^a + (u/u_c)^b (A_n + B_n (u − u_{n−1})) = F_n,   A_n = Σ g_i e^{−x_i} m_i,  B_n = Σ g_i q_i,

(affine memory in the newest sample) by a bracketed, safeguarded Newton iteration, with the
SDVES inverse's branch rule: the root continuous with the previous displacement, u = 0 when
F <= 0 and no positive root continues the branch (detached).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import BAD_VALUE, OK
from ._inputs import as_arrays, finite_scalar, value_error
from ._kernels import kernel

#: the most modes a PLM Prony series may have. The cost of a run grows with the modes (the
#: lab rigs' 3 a decade over 3–7 decades are 9–22, the fittable grid of
#: :mod:`models.plm_spectrum` has 31); a series beyond this is refused, not run for hours.
MAX_MODES = 300


@dataclass(frozen=True)
class PLMParams:
    """Parameters of the PLM model (see the module docstring). SI units.

    Attributes:
        a: elastic exponent (> 0).
        k: elastic prefactor in N/m^a (>= 0).
        b: exponent of the strain-dependent prefactor (u/u_c)^b (>= 0).
        u_c: characteristic displacement in m (> 0).
        g: mode weights g_i in N/m (each >= 0), a tuple.
        theta: mode times θ_i in s (each > 0), a tuple of the same length as ``g``.
    Raises:
        ValueError naming the field for a non-finite or out-of-range value.
    """

    a: float
    k: float
    b: float
    u_c: float
    g: tuple[float, ...]
    theta: tuple[float, ...]

    def __post_init__(self) -> None:
        for name, ok, text in (("a", lambda v: v > 0, "> 0"), ("k", lambda v: v >= 0, ">= 0"),
                               ("b", lambda v: v >= 0, ">= 0"),
                               ("u_c", lambda v: v > 0, "> 0")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating,
                                                                 np.integer)):
                raise ValueError(f"PLMParams.{name} must be a real number, got {value!r}")
            if not math.isfinite(value) or not ok(value):
                raise ValueError(f"PLMParams.{name} must be {text}, got {value!r}")
            object.__setattr__(self, name, float(value))
        g = tuple(float(v) for v in self.g)
        theta = tuple(float(v) for v in self.theta)
        if len(g) != len(theta) or not g:
            raise ValueError(f"PLMParams.g and .theta must be non-empty and of equal length, "
                             f"got {len(g)} and {len(theta)}")
        if len(g) > MAX_MODES:
            raise ValueError(f"PLMParams: {len(g)} modes, more than the maximum {MAX_MODES} "
                             f"(the cost of a run grows with the modes)")
        for i, (gi, ti) in enumerate(zip(g, theta)):
            if not (math.isfinite(gi) and gi >= 0):
                raise ValueError(f"PLMParams.g[{i}] must be finite and >= 0, got {gi!r}")
            if not (math.isfinite(ti) and 1e-300 < ti < 1e300):
                raise ValueError(f"PLMParams.theta[{i}] must be in (1e-300, 1e300) s, got {ti!r}")
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "theta", theta)

    @classmethod
    def power_law(cls, *, a: float, k: float, b: float, u_c: float, G: float, beta: float,
                  theta_min: float, theta_max: float, per_decade: int = 3) -> "PLMParams":
        """Prony series of G(t) = G·(t / 1 s)^(−β) on [θ_min, θ_max] (see module docstring).

        Args:
            G: modulus at t = 1 s in N/m (>= 0); beta: power-law exponent in (0, 1);
            theta_min < theta_max: the spectrum's range in s; per_decade: modes a decade (>= 1).
        Raises:
            ValueError for values out of range.
        """
        if not (0 < beta < 1):
            raise ValueError(f"beta must be in (0, 1), got {beta!r}")
        if not (0 < theta_min < theta_max and math.isfinite(theta_max)):
            raise ValueError(f"need 0 < theta_min < theta_max, got {theta_min!r}, {theta_max!r}")
        if int(per_decade) != per_decade or per_decade < 1:
            raise ValueError(f"per_decade must be a whole number >= 1, got {per_decade!r}")
        if not (math.isfinite(G) and G >= 0):
            raise ValueError(f"G must be finite and >= 0, got {G!r}")
        decades = math.log10(theta_max / theta_min)
        n = max(2, int(round(decades * per_decade)) + 1)
        if n > MAX_MODES:
            raise ValueError(f"per_decade = {per_decade:g} over {decades:.3g} decades "
                             f"(theta_min to theta_max) gives {n} modes, more than the maximum "
                             f"{MAX_MODES} (a run's cost grows with the modes; 3 a decade is "
                             f"the lab rigs' choice)")
        theta = np.geomspace(theta_min, theta_max, n)
        dln = math.log(theta_max / theta_min) / (n - 1)
        weight = np.full(n, dln)
        weight[[0, -1]] *= 0.5  # trapezoidal rule in ln θ
        g = G * theta ** (-beta) * weight / math.gamma(beta)
        return cls(a=a, k=k, b=b, u_c=u_c, g=tuple(g), theta=tuple(theta))

    def relaxation_modulus(self, t: npt.ArrayLike) -> FloatArray:
        """G(t) = Σ g_i e^{−t/θ_i} in N/m at times t >= 0 (s), in the shape of ``t``."""
        t = np.asarray(t, dtype=float)[..., None]
        return np.sum(np.asarray(self.g) * np.exp(-t / np.asarray(self.theta)), axis=-1)

    def as_dict(self) -> dict:
        return {"a": self.a, "k": self.k, "b": self.b, "u_c": self.u_c,
                "g": list(self.g), "theta": list(self.theta)}


def plm_params_from_spec(spec: object) -> PLMParams:
    """PLMParams from any configuration value: PLMParams, or a dict either with ``g`` and
    ``theta`` lists, or with ``G``, ``beta``, ``theta_min``, ``theta_max`` (and optionally
    ``per_decade``) for a power-law spectrum. Raises ValueError for bad or unknown keys."""
    if isinstance(spec, PLMParams):
        return spec
    if not isinstance(spec, dict):
        raise ValueError(f"PLM parameters must be a table, got {spec!r}")
    spec = dict(spec)
    if "g" in spec or "theta" in spec:
        allowed = {"a", "k", "b", "u_c", "g", "theta"}
    else:
        allowed = {"a", "k", "b", "u_c", "G", "beta", "theta_min", "theta_max", "per_decade"}
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise ValueError(f"unknown PLM parameter(s) {', '.join(unknown)}; expected "
                         f"{', '.join(sorted(allowed))}")
    try:
        if "g" in spec or "theta" in spec:
            return PLMParams(**spec)
        return PLMParams.power_law(**spec)
    except TypeError as exc:  # a missing key
        raise ValueError(f"incomplete PLM parameters: {exc}") from None


class _State:
    """Per-run state of the PLM recursion: the mode memories and the last sample."""

    def __init__(self, params: PLMParams, u_before: float | None, contact: bool = False):
        self.p = params
        self.contact = contact
        self.g = np.asarray(params.g, dtype=np.float64)
        self.theta = np.asarray(params.theta, dtype=np.float64)
        self.m = np.zeros_like(self.g)
        self.last = np.array([math.nan, math.nan, 0.0])  # t_prev, u_prev, started
        self.u_before = u_before

    @property
    def pf(self) -> np.ndarray:
        p = self.p
        return np.array([p.a, p.k, p.b, p.u_c])

    def start_value(self, u0: float) -> None:
        """Memory at the first sample: a step from ``u_before`` to u0 (none by default)."""
        if not self.last[2]:
            ub = u0 if self.u_before is None else self.u_before
            self.m[:] = u0 - (max(ub, 0.0) if self.contact else ub)


def _run(kind: str, state: _State, t: FloatArray, x: FloatArray, names: tuple[str, str]
         ) -> FloatArray:
    """The PLM recursion over one block, ``kind`` "forward" (x = u in m → F in N) or
    "inverse" (x = F in N → u in m), shapes (n,); ValueError naming the first bad sample."""
    out = np.empty_like(t)
    if kind == "forward":
        u0 = float(x[0]) if np.isfinite(x[0]) else 0.0
        state.start_value(max(u0, 0.0) if state.contact else u0)
        code, index = kernel("plm_forward")(t, x, out, state.m, state.g, state.theta,
                                            state.last, state.pf, 1 if state.contact else 0)
    else:
        code, index = kernel("plm_inverse")(t, x, out, state.m, state.g, state.theta,
                                            state.last, state.pf)
    if code != OK:
        kind_ = "value" if code == BAD_VALUE else "order"
        t_prev = None if math.isnan(state.last[0]) else float(state.last[0])
        raise value_error(kind_, index, t, x, names, t_prev)
    return out


def plm_force(t: npt.ArrayLike, u: npt.ArrayLike, params: PLMParams, *,
              u_before: float | None = None, contact: bool = False) -> FloatArray:
    """PLM force (N) at every sample of a displacement trace u (m) at times t (s).

    Shapes (n,); t strictly increasing, any spacing. ``u_before`` is the displacement held
    since forever before t[0] (default u[0]; a different value is a step at t[0]).
    ``contact``: u is a plate's displacement that the packing cannot pull on — where the
    force would be negative the packing separates and recovers freely at zero force until
    the plate reaches it again (contact loss and re-formation); the force is then >= 0.
    Without it the memory follows u as given and a tensile force is returned as is.
    Raises ValueError for NaN/inf, non-increasing t, length mismatch, empty input.
    """
    t, u = as_arrays(t, u)
    ub = None if u_before is None else finite_scalar(u_before, "u_before")
    return _run("forward", _State(params, ub, contact), t, u, ("t", "u"))


class PLMStream:
    """Streaming PLM force: push blocks of (t, u), get the force of each block. Equal to
    :func:`plm_force` on the concatenated data; O(modes) work per sample, O(modes) memory.

    Args: params; u_before: displacement before the first sample (default 0: no contact);
    contact: as for :func:`plm_force`.
    """

    def __init__(self, params: PLMParams, *, u_before: float = 0.0, contact: bool = False):
        self._state = _State(params, finite_scalar(u_before, "u_before"), contact)

    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike) -> FloatArray:
        """Force in N for the next block; ValueError (state unchanged) for bad samples."""
        t, u = as_arrays(t_block, u_block, names=("t_block", "u_block"))
        saved = (self._state.m.copy(), self._state.last.copy())
        try:
            return _run("forward", self._state, t, u, ("t_block", "u_block"))
        except ValueError:
            self._state.m[:], self._state.last[:] = saved
            raise


def plm_displacement_from_force(t: npt.ArrayLike, F: npt.ArrayLike, params: PLMParams, *,
                                u0: float = 0.0) -> FloatArray:
    """Displacement (m) that carries an imposed force F (N) at times t (s), starting from
    ``u0`` held since forever (default 0: no contact). Branch rule in the module docstring.
    Raises ValueError for NaN/inf, non-increasing t, length mismatch, empty input."""
    t, F = as_arrays(t, F, names=("t", "F"))
    state = _State(params, None)
    state.last[1] = finite_scalar(u0, "u0")
    return _run("inverse", state, t, F, ("t", "F"))


class PLMDisplacementStream:
    """Streaming inverse PLM: push blocks of (t, F), get the displacement of each block.

    Equal to :func:`plm_displacement_from_force` on the concatenated data.
    Args: params; u0: displacement before the first sample (default 0: no contact).
    """

    def __init__(self, params: PLMParams, *, u0: float = 0.0):
        self._state = _State(params, None)
        self._state.last[1] = finite_scalar(u0, "u0")

    def push(self, t_block: npt.ArrayLike, F_block: npt.ArrayLike) -> FloatArray:
        """Displacement in m for the next block; ValueError (state unchanged) for bad input."""
        t, F = as_arrays(t_block, F_block, names=("t_block", "F_block"))
        saved = (self._state.m.copy(), self._state.last.copy())
        try:
            return _run("inverse", self._state, t, F, ("t_block", "F_block"))
        except ValueError:
            self._state.m[:], self._state.last[:] = saved
            raise
