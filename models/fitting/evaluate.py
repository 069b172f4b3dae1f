"""Model evaluation for the fits: force or displacement of a model with physical parameters,
and OpenBLAS limited to one thread while fitting."""
from __future__ import annotations

from typing import Literal, Self, overload

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ..classic import kv_force, maxwell_force, sls_force
from ..inverse import displacement_from_force
from ..params import SDVESParams
from ..plm import plm_displacement_from_force, plm_force
from ..plm_spectrum import plm_params
from ..sdves import sdves_force
from .spec import MODEL_PARAMS, FitError, check_model


class SingleThreadBLAS:
    """Context manager: OpenBLAS (numpy's and scipy's copies) limited to one thread.

    The fit's linear algebra is on tall, thin matrices (n × p with p <= 6), memory-bound;
    multi-threaded OpenBLAS gains nothing there and on a busy 2-core machine its spinning
    threads made a 11000-element dot product 150 times slower. Best effort: finds the loaded
    OpenBLAS libraries in /proc/self/maps and calls their set_num_threads; does nothing where
    that is not possible (other BLAS, other OS).
    """

    _libs: list | None = None

    @classmethod
    def _find(cls) -> list:
        if cls._libs is not None:
            return cls._libs
        import ctypes

        libs = []
        try:
            with open("/proc/self/maps") as fh:
                paths = {line.split()[-1] for line in fh if "openblas" in line.lower()
                         and line.split()[-1].startswith("/")}
        except OSError:
            paths = set()
        for path in sorted(paths):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for get, set_ in (("scipy_openblas_get_num_threads64_",
                               "scipy_openblas_set_num_threads64_"),
                              ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                              ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
                              ("openblas_get_num_threads", "openblas_set_num_threads")):
                g, s = getattr(lib, get, None), getattr(lib, set_, None)
                if g is not None and s is not None:
                    g.restype = ctypes.c_int
                    libs.append((g, s))
                    break
        cls._libs = libs
        return libs

    def __enter__(self) -> Self:
        import scipy.linalg  # noqa: F401 - make sure scipy's OpenBLAS is loaded too

        self._saved = []
        for g, s in self._find():
            try:
                self._saved.append((s, int(g())))
                s(1)
            except Exception:  # noqa: BLE001 - best effort only
                pass
        return self

    def __exit__(self, *exc: object) -> Literal[False]:
        for s, n in self._saved:
            try:
                s(n)
            except Exception:  # noqa: BLE001
                pass
        return False


def sdves_params(p: dict) -> SDVESParams:
    """The SDVESParams of a fit's physical parameters (a dict holding at least a, k, c, tau,
    w, b, u_c in SI)."""
    return SDVESParams(a=p["a"], k=p["k"], c=p["c"], tau=p["tau"], w=p["w"], b=p["b"],
                       u_c=p["u_c"])


@overload
def model_force(model: str, params: dict, t: npt.ArrayLike, u: npt.ArrayLike, *,
                u_before: float | None = ..., return_parts: Literal[False] = ...
                ) -> FloatArray: ...
@overload
def model_force(model: str, params: dict, t: npt.ArrayLike, u: npt.ArrayLike, *,
                u_before: float | None = ..., return_parts: Literal[True]
                ) -> tuple[FloatArray, FloatArray]: ...
@overload
def model_force(model: str, params: dict, t: npt.ArrayLike, u: npt.ArrayLike, *,
                u_before: float | None = ..., return_parts: bool
                ) -> FloatArray | tuple[FloatArray, FloatArray]: ...
def model_force(model: str, params: dict, t: npt.ArrayLike, u: npt.ArrayLike, *,
                u_before: float | None = None, return_parts: bool = False
                ) -> FloatArray | tuple[FloatArray, FloatArray]:
    """Force in N of a model with physical ``params`` for a displacement trace (t in s, u in m).

    SDVES gets u as measured (``u_before`` as :func:`models.sdves_force`); PLM
    (:mod:`models.plm_spectrum`) the plate's displacement with the contact rule of
    :func:`models.plm.plm_force` (the packing cannot pull; where it would, it recovers
    freely); the classic models see max(u, 0) with u[0] held before t[0].
    ``return_parts``: also return the viscous part (SDVES: the memory term; PLM: F minus the
    elastic force of the plate's displacement; KV: c·u̇; Maxwell: all; SLS: the Maxwell
    arm).

    Returns F, shape (n,) (with ``return_parts`` the tuple (F, F_viscous)). Raises FitError for
    an unknown model or a missing parameter, ValueError (from the model functions) for bad
    samples or parameter values.
    """
    check_model(model)
    missing = [n for n in MODEL_PARAMS[model] if n not in params]
    if missing:
        raise FitError(f"{model}: missing parameter(s) {', '.join(missing)}")
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    if model == "sdves":
        F, Fv = sdves_force(t, u, sdves_params(params), u_before=u_before,
                            return_viscous=True)
        return (F, Fv) if return_parts else F
    if model == "plm":   # the packing cannot pull on the plate (models.plm: contact)
        F = plm_force(t, u, plm_params(params), u_before=u_before, contact=True)
        elastic = params["k"] * np.maximum(u, 0.0) ** params["a"]
        return (F, F - elastic) if return_parts else F
    up = np.maximum(u, 0.0)
    if model == "kv":
        F = kv_force(t, up, params["k"], params["c"])
        visc = F - params["k"] * up
    elif model == "maxwell":
        F = maxwell_force(t, up, params["k"], params["c"])
        visc = F
    else:
        F = sls_force(t, up, params["k_s"], params["k_m"], params["c_m"])
        visc = F - params["k_s"] * up
    return (F, visc) if return_parts else F


def model_displacement(params: dict, t: npt.ArrayLike, F: npt.ArrayLike, *, u0: float = 0.0,
                       u_before: float | None = None, model: str = "sdves") -> FloatArray:
    """SDVES (or PLM) displacement in m, shape (n,), under an imposed force F (N) at times t
    (s), shape (n,); ``u0``/``u_before`` in m and the errors (ValueError) as
    :func:`models.displacement_from_force` (PLM: from u0 held since forever, its memory
    starting empty)."""
    if model == "plm":
        return plm_displacement_from_force(t, F, plm_params(params), u0=u0)
    return displacement_from_force(t, F, sdves_params(params), u0=u0, u_before=u_before)


def inverse_prediction(params: dict, t: npt.ArrayLike, F: npt.ArrayLike, *, u_before: float | None,
                        floor: float = 0.0, model: str = "sdves") -> FloatArray:
    """SDVES (or PLM) displacement in m under an imposed force F (N) at times t (s) as
    strain targets are fitted: imposed |F| <= ``floor`` (N) taken as 0 (see
    :attr:`Trace.force_floor`), the branch continued from u0 = max(u_before, 0) (0 when
    ``u_before`` is None)."""
    if floor > 0:
        F = np.where(np.abs(F) <= floor, 0.0, F)
    u0 = 0.0 if u_before is None else max(float(u_before), 0.0)
    return model_displacement(params, t, F, u0=u0, u_before=u_before, model=model)


def input_noise_sd(F: np.ndarray, sigma_force: float, a: float, k: float) -> np.ndarray:
    """σ (m) of the displacement an imposed force F (N, shape (n,)) with noise
    ``sigma_force`` (N) gives through the elastic law u_el = (F/k)^(1/a):
    (u_el(F + 2σ_F) − u_el(max(F − 2σ_F, 0)))/4 — u_el'(F)·σ_F where the law is smooth,
    bounded where F is within the noise of 0 (k <= 0: 0)."""
    if not (k > 0 and a > 0):
        return np.zeros(F.shape[0])
    hi = (np.maximum(F + 2 * sigma_force, 0.0) / k) ** (1.0 / a)
    lo = (np.maximum(F - 2 * sigma_force, 0.0) / k) ** (1.0 / a)
    return (hi - lo) / 4.0


#: This many imposed forces in a row at zero (within the floor) are a vented channel, whose
#: force is exactly 0.
VENTED_SAMPLES = 20


def vented_stretches(zero: np.ndarray, length: int) -> np.ndarray:
    """True on the runs of at least ``length`` consecutive True values of ``zero``."""
    out = np.zeros(zero.shape[0], dtype=bool)
    edges = np.diff(np.concatenate([[0], zero.astype(np.int8), [0]]))
    for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        if stop - start >= length:
            out[start:stop] = True
    return out


def input_weights(F: np.ndarray, sigma_u: float, sigma_F: float, a: float, k: float
                  ) -> np.ndarray:
    """Per-sample weights of a displacement predicted from an imposed force F (N, the floor
    applied) with noise ``sigma_F`` (N), the measured displacement's noise ``sigma_u`` (m):
    1/√(σ_u² + σ_in²), σ_in = :func:`input_noise_sd` — 0 on a vented stretch
    (:data:`VENTED_SAMPLES` or more zero forces in a row: a vented channel's force is 0; a
    passage through zero, a sine's minimum, is not) —, normalised to an RMS of 1."""
    s_in = np.where(vented_stretches(F <= 0.0, VENTED_SAMPLES), 0.0,
                    input_noise_sd(F, sigma_F, a, k))
    w = 1.0 / np.sqrt(sigma_u ** 2 + s_in ** 2)
    return w / np.sqrt(np.mean(w * w))
