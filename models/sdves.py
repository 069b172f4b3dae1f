"""The SDVES model, Eqs. (N1)–(N3) of the paper: force from displacement, batch and streaming.

    F(t) = k u^a + 2 c/τ² (u/u_c)^b ∫_{t−τ}^{t} (u(t) − u(α)) e^{w(α − t + τ)/τ} dα

Contact: the packing cannot pull on the plate. Where u <= 0 the plate does not touch: the
elastic term and the prefactor use max(u, 0) and the force is 0 (also for b = 0). The memory
integral itself runs over the interpolated displacement as given; callers modelling a packing
that a plate may leave pass the packing's deformation max(u, 0) (the simulated packing and the
run engine's live model do). Where u > 0 the model may
still predict a small tensile force (b < a, fast unloading): it is returned as is, not clipped.

Both forms are exact (to round-off) for the piecewise-linear interpolant of the samples, on any
strictly increasing time grid, and cost O(1) per sample whatever the window holds; see
:mod:`models._sdves_kernel` for the scheme.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Literal, overload

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ._codes import BAD_VALUE, FORWARD, NEED_ROOM, OK
from ._inputs import TAU_RANGE, W_MAX, as_arrays, finite_scalar, value_error
from ._kernels import kernel, raw_kernel
from .params import SDVESParams


def _power_form(p: float) -> tuple[int, int]:
    """(integer part, 1 if a half) when p is a multiple of 1/2 up to 64, else (-1, 0)."""
    twice = 2.0 * p
    if twice == round(twice) and 0 <= p <= 64:
        n = int(round(twice))
        return n // 2, n % 2
    return -1, 0


def check_params(params: SDVESParams) -> SDVESParams:
    """Type and range checks beyond SDVESParams' own (the |w| the kernel can carry)."""
    if not isinstance(params, SDVESParams):
        raise TypeError(f"params must be SDVESParams, got {type(params).__name__}")
    if not TAU_RANGE[0] <= params.tau <= TAU_RANGE[1]:
        raise ValueError(f"tau = {params.tau!r} s is outside {TAU_RANGE}: 2c/τ² cannot be "
                         "represented in double precision")
    if abs(params.w) > W_MAX:
        raise ValueError(f"|w| = {abs(params.w)!r} is above {W_MAX}: the kernel weight e^w "
                         "overflows double precision")
    return params


class KernelRun:
    """Kernel state of one SDVES evaluation (batch or stream, forward or inverse).

    Grows its arrays when a window holds more samples than it has room for; holds at most the
    knots of about two windows. ``kind`` names the kernels (``{kind}_make_state``,
    ``{kind}_run`` of :mod:`models._kernels`): "sdves" here, "sens" for the sensitivities.
    The run kernel is called without the loader's argument check (``raw_kernel``): every
    argument is built here with the exported types (state from the kernels' constructor,
    pf/pi below, samples from ``as_arrays``, outputs with ``np.empty_like``); a subclass
    must do the same for the arguments it adds. ``uniform_path`` False keeps the SDVES
    kernel's uniform blocks on its general path (a reference for tests and benchmarks).
    """

    kind = "sdves"

    def __init__(self, params: SDVESParams, *, u_before: float, u_start: float = 0.0,
                 cap: int = 4096, uniform_path: bool = True):
        self.params = check_params(params)
        self.kernel = raw_kernel(f"{self.kind}_run")
        self.f, self.ist = self._make_state(max(int(cap), 8))
        p = params
        self.pf = np.array([p.a, p.k, p.c, p.tau, p.w, p.b, p.u_c, u_before, u_start])
        self.pi = np.array([*_power_form(p.a), *_power_form(p.b), 0, 0, int(uniform_path)],
                           dtype=np.int64)

    def _make_state(self, cap: int) -> tuple[np.ndarray, np.ndarray]:
        """Fresh knot state of ``cap`` knots from the kernels' own constructor."""
        return kernel(f"{self.kind}_make_state")(cap)

    @property
    def started(self) -> bool:
        """True once a sample has been processed."""
        return bool(self.ist[4] == 2)

    @property
    def last_time(self) -> float | None:
        return float(self.f[0, self.ist[0] - 1]) if self.started else None

    @property
    def knots_held(self) -> int:
        return int(self.ist[0] - self.ist[1])

    def _grow(self) -> None:
        """Room for more knots: the live ones moved to the front of the state, which doubles
        only when they fill more than a quarter of it (a long stream's memory stays bounded
        by the knots it holds, about two windows)."""
        live = self.knots_held
        cap = self.f.shape[1]
        f = self.f if 4 * live + 8 <= cap else np.empty((self.f.shape[0], 2 * cap + 4 * live))
        p0 = int(self.ist[1])
        f[:, :live] = self.f[:, p0:p0 + live]
        self.ist[0] -= p0
        self.ist[2] -= p0
        self.ist[3] -= p0
        self.ist[1] = 0
        self.f = f

    def advance(self, mode: int, t: FloatArray, x: FloatArray, out: FloatArray,
                out_visc: FloatArray, names: tuple[str, str] = ("t", "u")) -> None:
        """Validate and process one block (mode FORWARD or INVERSE of :mod:`models._codes`):
        ``t`` (s) and ``x`` (u in m, or F in N when inverting), shape (n,); the result goes
        to ``out``, shape (n,), the viscous force to ``out_visc`` (shape (n,), or (0,) for
        none).

        Raises ValueError naming the first bad sample; the state is then unchanged.
        """
        self.pi[4] = mode
        self.drive(lambda: self.kernel(self.f, self.ist, t, x, out, out_visc, self.pf, self.pi),
                   t, x, names)

    def drive(self, call: Callable[[], tuple[int, int]], t: FloatArray, x: FloatArray,
              names: tuple[str, str] = ("t", "u")) -> None:
        """Run a kernel call ``call() -> (code, index)`` over a block until it is done:
        grow the state and resume where it asked for room; ValueError naming the first bad
        sample (state unchanged) for the kernel's BAD_VALUE / NOT_INCREASING."""
        self.pi[5] = 0
        while True:
            code, index = call()
            if code == OK:
                return
            if code == NEED_ROOM:
                self._grow()
                self.pi[5] = index
                continue
            kind = "value" if code == BAD_VALUE else "order"
            raise value_error(kind, index, t, x, names, self.last_time)


def initial_capacity(t: np.ndarray, tau: float) -> int:
    """Knot capacity for a batch call: four times the samples in the first window (the
    kernel holds about two windows), so dense windows do not regrow the state repeatedly."""
    in_window = int(np.searchsorted(t, t[0] + tau))
    return min(t.shape[0] + 8, max(4096, 4 * in_window + 64))


@overload
def sdves_force(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                u_before: float | None = ..., return_viscous: Literal[False] = ...
                ) -> FloatArray: ...
@overload
def sdves_force(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                u_before: float | None = ..., return_viscous: Literal[True]
                ) -> tuple[FloatArray, FloatArray]: ...
@overload
def sdves_force(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                u_before: float | None = ..., return_viscous: bool
                ) -> FloatArray | tuple[FloatArray, FloatArray]: ...
def sdves_force(t: npt.ArrayLike, u: npt.ArrayLike, params: SDVESParams, *,
                u_before: float | None = None, return_viscous: bool = False
                ) -> FloatArray | tuple[FloatArray, FloatArray]:
    """SDVES force at every sample of a displacement trace.

    Args:
        t: sample times in s, shape (n,), strictly increasing, any spacing.
        u: displacement in m (compression positive), shape (n,).
        params: model parameters.
        u_before: displacement held since forever before t[0] (default u[0]); a different
            value is a step at t[0].
        return_viscous: also return the viscous (memory) part of the force.
    Returns:
        F in N, shape (n,); with ``return_viscous`` the tuple (F, F_viscous).
    Raises:
        ValueError for NaN/inf, non-increasing t, length mismatch, empty or 0-d input (naming
        the first offending index), or |w| beyond what double precision can carry.
    """
    t, u = as_arrays(t, u)
    ub = float(u[0]) if u_before is None else finite_scalar(u_before, "u_before")
    run = KernelRun(params, u_before=ub, cap=initial_capacity(t, params.tau))
    out = np.empty_like(t)
    visc = np.empty_like(t) if return_viscous else np.empty(0)
    run.advance(FORWARD, t, u, out, visc)
    return (out, visc) if return_viscous else out


class SDVESStream:
    """Streaming SDVES: push blocks of (t, u), get the force of each block.

    The result equals :func:`sdves_force` on the concatenated data (with the same
    ``u_before``) to round-off; the cost of a block does not depend on how long the run has
    lasted and the memory held is bounded by the samples inside about two windows.

    Args:
        params: model parameters.
        u_before: displacement before the first sample (default 0.0: plate not touching).
    """

    def __init__(self, params: SDVESParams, *, u_before: float = 0.0):
        self.params = check_params(params)
        self._run = KernelRun(params, u_before=finite_scalar(u_before, "u_before"))
        self._empty = np.empty(0)

    @property
    def samples_held(self) -> int:
        """Knots currently kept in memory (bounded by about two windows)."""
        return self._run.knots_held

    @overload
    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike, *,
             return_viscous: Literal[False] = ...) -> FloatArray: ...
    @overload
    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike, *,
             return_viscous: Literal[True]) -> tuple[FloatArray, FloatArray]: ...
    @overload
    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike, *,
             return_viscous: bool) -> FloatArray | tuple[FloatArray, FloatArray]: ...
    def push(self, t_block: npt.ArrayLike, u_block: npt.ArrayLike, *,
             return_viscous: bool = False) -> FloatArray | tuple[FloatArray, FloatArray]:
        """Force in N for the next block (same conventions as :func:`sdves_force`).

        Raises ValueError (state unchanged) for bad samples or a block that does not start
        after the previous one.
        """
        t, u = as_arrays(t_block, u_block, names=("t_block", "u_block"))
        out = np.empty_like(t)
        visc = np.empty_like(t) if return_viscous else self._empty
        self._run.advance(FORWARD, t, u, out, visc, ("t_block", "u_block"))
        return (out, visc) if return_viscous else out
