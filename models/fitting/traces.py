"""Measured traces as the fits take them, and their noise level."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .._inputs import check_values
from .spec import TARGETS, FitError


@dataclass
class Trace:
    """One measured trace.

    Attributes:
        t: sample times in s, strictly increasing.
        u: measured displacement in m (compression positive), same length.
        F: force in N: measured (strain control) or imposed (stress control).
        target: ``"force"`` (residual F_model(u) − F, in N) or ``"strain"`` (residual
            u_model(F) − u through the inverse SDVES, in m).
        mask: boolean, samples that enter the residual (default all). Samples outside the
            mask still build the model's memory (e.g. history-only segments).
        u_before: displacement held before t[0] in m (memory of the model); default u[0]
            for force targets and 0 (no contact) for strain targets.
        name: label for reports.
        sigma: noise level of the fitted signal (N or m) for ``weights="noise"``; default
            estimated by :func:`noise_sigma`.
        meta: free-form information (run folder, height, notes).
        force_floor: strain targets only: imposed forces with |F| <= force_floor (N) are set
            to 0 before the inverse (default :func:`force_floor`, 5 noise σ̂). Near F = 0 the
            inverse displacement (F/k)^(1/a) is very sensitive: pressure-sensor noise of a few
            Pa around a zero setpoint would otherwise make the packing detach and re-touch
            at random, dominating the strain residual.
    """

    t: np.ndarray
    u: np.ndarray
    F: np.ndarray
    target: str = "force"
    mask: np.ndarray | None = None
    u_before: float | None = None
    name: str = ""
    sigma: float | None = None
    meta: dict = field(default_factory=dict)
    force_floor: float | None = None

    def __post_init__(self) -> None:
        self.t = np.ascontiguousarray(self.t, dtype=np.float64)
        self.u = np.ascontiguousarray(self.u, dtype=np.float64)
        self.F = np.ascontiguousarray(self.F, dtype=np.float64)
        for name in ("t", "u", "F"):
            arr = getattr(self, name)
            if arr.ndim != 1 or arr.shape[0] < 2:
                raise FitError(f"trace {self.name!r}: {name} must be a 1-d array with at least "
                               f"2 samples, got shape {arr.shape}")
        if not (self.t.shape == self.u.shape == self.F.shape):
            raise FitError(f"trace {self.name!r}: length mismatch t {self.t.shape[0]}, "
                           f"u {self.u.shape[0]}, F {self.F.shape[0]}")
        try:
            check_values(self.t, self.u, names=("t", "u"))
            check_values(self.t, self.F, names=("t", "F"))
        except ValueError as exc:
            raise FitError(f"trace {self.name!r}: {exc}") from None
        if self.target not in TARGETS:
            raise FitError(f"trace {self.name!r}: target must be 'force' or 'strain', got "
                           f"{self.target!r}")
        if self.mask is None:
            self.mask = np.ones(self.t.shape[0], dtype=bool)
        else:
            self.mask = np.asarray(self.mask, dtype=bool)
            if self.mask.shape != self.t.shape:
                raise FitError(f"trace {self.name!r}: mask has shape {self.mask.shape}, "
                               f"expected {self.t.shape}")
        if not self.mask.any():
            raise FitError(f"trace {self.name!r}: the mask excludes every sample")
        if self.u_before is not None and not math.isfinite(float(self.u_before)):
            raise FitError(f"trace {self.name!r}: u_before must be finite")

    @property
    def observed(self) -> np.ndarray:
        """The fitted signal: F (N) for force targets, u (m) for strain targets."""
        return self.F if self.target == "force" else self.u

    @property
    def selected(self) -> np.ndarray:
        """The mask as a boolean array (all True when none was given)."""
        return np.ones(self.t.shape[0], dtype=bool) if self.mask is None else self.mask

    @property
    def n(self) -> int:
        """Number of samples in the residual."""
        return int(np.count_nonzero(self.selected))


#: what a fit takes as one trace: a Trace or a (t, u, F) tuple (s, m, N; shapes (n,))
TraceLike = Trace | tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]


def as_trace(run: object, index: int, target: str | None) -> Trace:
    """``runs[index]`` of a fit as a Trace: a Trace (given ``target`` when not None) or a
    (t, u, F) tuple or list; FitError for anything else."""
    if isinstance(run, Trace):
        if target is not None and run.target != target:
            return dataclasses.replace(run, target=target)
        return run
    if isinstance(run, (tuple, list)) and len(run) == 3:
        t, u, F = run
        return Trace(t, u, F, target=target or "force", name=f"trace {index}")
    raise FitError(f"runs[{index}]: expected a Trace or a (t, u, F) tuple, got "
                   f"{type(run).__name__}")


def force_floor(F: npt.ArrayLike) -> float:
    """Default zero band of an imposed force (N): 5 × :func:`noise_sigma` of F from third
    differences (an imposed force is smooth but may be sampled coarsely: a sine of 600 s
    seen every 5 s has second differences 30 times the pressure sensor's noise, third ones
    below it)."""
    return 5.0 * noise_sigma(F, order=3)


def noise_sigma(y: npt.ArrayLike, order: int = 2) -> float:
    """Noise level of a sampled signal from its second differences, robust and right on
    quantised data. Same unit as y.

    For white noise of σ, Var Δ²y = 6σ². The scale of Δ²y is taken as the root mean square
    of its deviations from their median, *clipped*: deviations beyond :data:`CLIP` times a
    preliminary scale are left out (isolated jumps, the kinks of a ramp), the preliminary
    scale being 1.4826·MAD and then the clipped RMS itself (two passes). A MAD alone is
    biased on quantised data, whose second differences take few distinct values: on the
    simulated load cell (0.4 mN noise, 0.61 mN ADC steps, measurement error 0.437 mN rms)
    it reads 0.369 mN, 15 % low, where the clipped RMS reads 0.438 mN
    (``tests/test_fit.py``). A smooth signal adds only its own (tiny) second differences.
    Falls back to the plain RMS when the MAD is 0 (most differences equal: heavily
    quantised data), and to 1 for fewer than 5 samples or noise-free data. ``order`` 3 uses
    third differences (Var Δ³y = 20σ²), blinder still to a smooth signal.
    """
    y = np.asarray(y, dtype=float)
    if y.shape[0] < 5:
        return 1.0
    d2 = np.diff(y, order)
    dev = d2 - median_1d(d2)
    dev2 = dev * dev
    s = 1.4826 * median_1d(np.abs(dev))
    if not s > 0:
        s = math.sqrt(float(np.mean(dev2)))
    for _ in range(2):
        if not s > 0:
            break
        kept = dev2[dev2 <= (CLIP * s) ** 2]
        clipped = math.sqrt(float(np.mean(kept))) if kept.shape[0] else 0.0
        if not clipped > 0:   # only the outliers vary (noise-free steps): keep the RMS
            break
        s = clipped
    s /= math.sqrt(_DIFF_VARIANCE[order])
    return s if s > 0 else 1.0


#: Var(Δᵏy)/σ² of white noise: the sum of the squared binomial coefficients, C(2k, k).
_DIFF_VARIANCE = {2: 6.0, 3: 20.0}


#: Deviations of the second differences beyond CLIP preliminary scales are outliers (jumps,
#: ramp kinks) in :func:`noise_sigma`; for Gaussian noise the cut removes 6e-7 of the samples
#: and 1e-5 of the variance.
CLIP = 5.0


def median_1d(x: np.ndarray) -> float:
    """``np.median(x)`` to the bit for a non-empty 1-d float array (NaN when x holds one),
    without its generic machinery, which costs more than the partition itself on the short
    chunks the live band score estimates the noise of (and imports numpy.ma, a tenth of a
    second in a fresh process): the middle order statistics by one
    partition (which also puts the largest value, a NaN if any, last), their mean."""
    n = x.shape[0]
    half = n // 2
    middle = [half - 1, half] if n % 2 == 0 else [half]
    part = np.partition(x, [*middle, -1])
    if math.isnan(part[-1]):
        return math.nan
    if n % 2:
        return float(part[half])
    return float((part[half - 1] + part[half]) / 2)
