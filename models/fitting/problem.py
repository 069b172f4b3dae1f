"""A fit set up: internal coordinates (scaled, weakly correlated), bounds, weights, residuals
and Jacobians (analytic in the amplitudes, finite differences in τ, w, τ_M)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.arrays import FloatArray

from .._kernels import kernel
from ..classic import kv_force, maxwell_force, sls_force
from ..plm import plm_force
from ..plm_spectrum import GRID as PLM_GRID
from ..plm_spectrum import plm_params
from ..sdves import sdves_force
from .evaluate import input_weights, inverse_prediction, sdves_params
from .spec import FD_STEP, FD_STEP_CENTRAL, LOG_SPAN, MODEL_PARAMS, FitError
from .traces import Trace, force_floor, noise_sigma

#: Strain targets: the imposed force's reading lag is fitted within ±MAX_LAG s (at most 5
#: sample intervals); its finite-difference step, s.
MAX_LAG = 1.0
LAG_STEP = 1e-4

#: one trace's model prediction: (the observed signal's prediction, N or m, shape (n,); the
#: viscous part of the force, shape (n,), for SDVES force targets, else None)
Prediction = tuple[FloatArray, FloatArray | None]


@dataclass
class Coord:
    """One internal coordinate: ``name`` (for reports), the physical parameter it carries
    and whether it is logarithmic."""

    name: str
    param: str
    log: bool
    lo: float
    hi: float


class Problem:
    """A fit set up: model, traces, internal coordinates, bounds, weights and counters."""

    def __init__(self, model: str, traces: list[Trace], fixed: dict, bounds: dict,
                 weights: str, offsets: bool = False, lags: bool = False):
        self.model = model
        self.with_offsets = bool(offsets)
        self.with_lags = bool(lags)
        self.traces = traces
        self.names = MODEL_PARAMS[model]
        self.fixed = dict(fixed)
        self.n_evals = 0
        self.n_fd_evals = 0
        self._cache_key: bytes | None = None
        self._cache_val: list[Prediction] | None = None
        # data scales
        pos = np.concatenate([tr.u[tr.selected & (tr.u > 0)] for tr in traces]
                             or [np.empty(0)])
        fw = np.concatenate([tr.F[tr.selected & (tr.u > 0)] for tr in traces]
                            or [np.empty(0)])
        if pos.size == 0 or not np.any(fw != 0):
            raise FitError("no sample with positive displacement and non-zero force: nothing "
                           "to fit")
        wts = fw ** 2
        self.u_ref = float(np.exp(np.sum(wts * np.log(pos)) / np.sum(wts)))
        self.f_scale = float(np.max(np.abs(fw)))
        self.t_span = max(float(tr.t[-1] - tr.t[0]) for tr in traces)
        self.dt_med = min(float(np.median(np.diff(tr.t))) for tr in traces)
        # per-trace arrays (index of the trace in ``traces``)
        self.upos = [np.maximum(tr.u, 0.0) for tr in traces]
        self.lnu = [np.where(tr.u > 0, np.log(np.where(tr.u > 0, tr.u, 1.0)), 0.0)
                    for tr in traces]
        #: strain targets: the imposed force with its floor applied (None for force targets)
        self.F_inv: list[np.ndarray | None] = []
        # weights
        if weights not in ("auto", "none", "noise"):
            raise FitError(f"weights must be 'auto', 'none' or 'noise', got {weights!r}")
        mixed = len({tr.target for tr in traces}) > 1
        self.weighting = ("noise" if mixed else "none") if weights == "auto" else weights
        self.weights = []
        for tr in traces:
            if self.weighting == "noise":
                s = tr.sigma if tr.sigma is not None else noise_sigma(tr.observed[tr.mask])
                self.weights.append(1.0 / s)
            else:
                self.weights.append(1.0)
        self.sigmas = [1.0 / w for w in self.weights] if self.weighting == "noise" else None
        self.n = sum(tr.n for tr in traces)
        # strain targets: imposed forces within the noise of 0 are 0 (see force_floor)
        self.force_floors = []
        for tr in traces:
            floor = 0.0
            F_inv = None
            if tr.target == "strain":
                floor = force_floor(tr.F) if tr.force_floor is None else float(tr.force_floor)
                F_inv = np.where(np.abs(tr.F) <= floor, 0.0, tr.F)
            self.F_inv.append(F_inv)
            self.force_floors.append(floor)
        #: strain targets: per-sample weights for the imposed force's noise (None: 1), and
        #: (σ of the measured displacement, σ of the imposed force) they come from
        self.sample_weights: list[np.ndarray | None] = [None] * len(traces)
        self.input_noise = [(noise_sigma(tr.u[tr.mask]), noise_sigma(tr.F, order=3))
                            if F is not None else None for tr, F in zip(traces, self.F_inv)]
        self._build_coords(bounds)

    # ------------------------------------------------------------------ coordinates
    def _build_coords(self, user_bounds: dict) -> None:
        m = self.model
        free = [n for n in self.names if n not in self.fixed]
        self.free = free
        f_s, u_r, T = self.f_scale, self.u_ref, self.t_span
        self.L_k = 0.0       # SDVES, PLM ℓk = ln k + a·L_k
        self.L_G = 0.0       # PLM ℓG = ln G + b·L_G
        self.L_c = 0.0       # SDVES ℓc = ln c + b·L_c [+ ln 2φ(w) if c_w]
        self.c_w = False
        self.tau_w = False   # SDVES ℓτ = ln τ [+ ln m(w) if tau_w]
        coords = []
        for name in free:
            ub = user_bounds.get(name)
            if m == "sdves":
                if name == "a":
                    lo, hi = ub if ub else (0.1, 12.0)
                    coords.append(Coord("a", "a", False, lo, hi))
                elif name == "b":
                    lo, hi = ub if ub else (0.0, 12.0)
                    coords.append(Coord("b", "b", False, lo, hi))
                elif name == "w":
                    lo, hi = ub if ub else (-50.0, 50.0)
                    coords.append(Coord("w", "w", False, lo, hi))
                elif name == "tau":
                    if ub:
                        coords.append(Coord("ln tau", "tau", True, *log_bounds(ub[0], ub[1], name)))
                    else:
                        self.tau_w = True
                        coords.append(Coord("ln tau_eff (tau_eff = tau·m(w), s)", "tau",
                                             True, math.log(0.01 * self.dt_med),
                                             math.log(50.0 * T)))
                elif name == "k":
                    if ub:
                        coords.append(Coord("ln k", "k", True, *log_bounds(ub[0], ub[1], name)))
                    else:
                        if "a" in free:
                            self.L_k = math.log(u_r)
                        centre = math.log(f_s) if "a" in free else math.log(f_s) - \
                            self.fixed["a"] * math.log(u_r)
                        label = "ln K (K = k·u_ref^a, N)" if "a" in free else "ln k"
                        coords.append(Coord(label, "k", True, centre - LOG_SPAN,
                                             centre + LOG_SPAN))
                elif name == "c":
                    if ub:
                        coords.append(Coord("ln c", "c", True, *log_bounds(ub[0], ub[1], name)))
                    else:
                        uc = self.fixed["u_c"]
                        self.c_w = True
                        if "b" in free:
                            self.L_c = math.log(u_r / uc)
                        centre = math.log(f_s * T / u_r)
                        label = "ln C (C = 2φ(w)·c·(u_ref/u_c)^b, N·s/m)"
                        coords.append(Coord(label, "c", True, centre - LOG_SPAN,
                                             centre + LOG_SPAN))
                else:  # pragma: no cover - u_c is always fixed
                    raise FitError("u_c cannot be fitted")
            elif m == "plm":
                coords.append(self._plm_coord(name, ub, free))
            else:
                if ub:
                    coords.append(Coord(f"ln {name}", name, True, *log_bounds(ub[0], ub[1], name)))
                else:
                    centre = math.log(f_s / u_r) if name.startswith("k") else \
                        math.log(f_s * T / u_r)
                    coords.append(Coord(f"ln {name}", name, True, centre - LOG_SPAN,
                                         centre + LOG_SPAN))
        for c in coords:
            if not c.lo < c.hi:
                raise FitError(f"bounds of {c.param}: lower {c.lo!r} must be below upper "
                               f"{c.hi!r}")
        self.n_model = len(coords)
        if self.with_offsets:
            for j, tr in enumerate(self.traces):
                scale = float(np.max(np.abs(tr.observed)))
                coords.append(Coord(f"offset[{tr.name or j}]", f"offset[{tr.name or j}]",
                                     False, -scale, scale))
                self.free.append(f"offset[{tr.name or j}]")
        #: strain targets: the imposed force's reading lag (s) per trace, its coordinate
        self.lag_index: dict[int, int] = {}
        if self.with_lags:
            for j, tr in enumerate(self.traces):
                if self.F_inv[j] is None:
                    continue
                span = min(MAX_LAG, 5.0 * float(np.median(np.diff(tr.t))))
                name = f"lag[{tr.name or j}]"
                self.lag_index[j] = len(coords)
                coords.append(Coord(name, name, False, -span, span))
                self.free.append(name)
        self.coords = coords
        self.lo = np.array([c.lo for c in coords])
        self.hi = np.array([c.hi for c in coords])
        self.index = {c.param: i for i, c in enumerate(coords)}

    def _plm_coord(self, name: str, ub: tuple[float, float] | None, free: list[str]) -> Coord:
        """One internal coordinate of the PLM: a, b, β linear; ln K (K = k·u_ref^a) as SDVES;
        ln G' (G' = G·(u_ref/u_c)^b, the memory's scale at u_ref); ln θ_min, ln θ_max."""
        f_s, u_r = self.f_scale, self.u_ref
        linear = {"a": (0.1, 12.0), "b": (0.0, 12.0), "beta": (0.02, 0.98)}
        if name in linear:
            lo, hi = ub if ub else linear[name]
            return Coord(name, name, False, lo, hi)
        if ub:
            return Coord(f"ln {name}", name, True, *log_bounds(ub[0], ub[1], name))
        if name == "k":
            if "a" in free:
                self.L_k = math.log(u_r)
            centre = math.log(f_s) if "a" in free else math.log(f_s) - \
                self.fixed["a"] * math.log(u_r)
            return Coord("ln K (K = k·u_ref^a, N)" if "a" in free else "ln k", "k", True,
                         centre - LOG_SPAN, centre + LOG_SPAN)
        if name == "G":
            if "b" in free:
                self.L_G = math.log(u_r / self.fixed["u_c"])
            centre = math.log(f_s / u_r)
            return Coord("ln G' (G' = G·(u_ref/u_c)^b, N/m)", "G", True, centre - LOG_SPAN,
                         centre + LOG_SPAN)
        top = self.fixed.get("theta_max")
        if name == "theta_min":
            hi = top / 10.0 if top else 1e3
            return Coord("ln theta_min", "theta_min", True, math.log(PLM_GRID[0]),
                         math.log(hi))
        low = self.fixed.get("theta_min")
        return Coord("ln theta_max", "theta_max", True,
                     math.log(low * 10.0 if low else 1e3 * (1 + 1e-9)), math.log(PLM_GRID[-1]))

    def _shift_c(self, p: dict) -> float:
        """ℓc − ln c (SDVES)."""
        return p["b"] * self.L_c + (ln_two_phi(p["w"]) if self.c_w else 0.0)

    def _shift_tau(self, p: dict) -> float:
        """ℓτ − ln τ (SDVES)."""
        return ln_m(p["w"]) if self.tau_w else 0.0

    def phys(self, theta: FloatArray) -> dict:
        """Physical parameters (dict, SI) of internal coordinates ``theta``, shape (p,)."""
        p = dict(self.fixed)
        for c, v in zip(self.coords[:self.n_model], theta):
            p[c.param] = math.exp(v) if c.log else float(v)
        if self.model == "plm":
            if "k" in self.index:
                p["k"] = math.exp(theta[self.index["k"]] - p["a"] * self.L_k)
            if "G" in self.index:
                p["G"] = math.exp(theta[self.index["G"]] - p["b"] * self.L_G)
        if self.model == "sdves":
            if "tau" in self.index:
                p["tau"] = math.exp(theta[self.index["tau"]] - self._shift_tau(p))
            if "k" in self.index:
                p["k"] = math.exp(theta[self.index["k"]] - p["a"] * self.L_k)
            if "c" in self.index:
                p["c"] = math.exp(theta[self.index["c"]] - self._shift_c(p))
        return p

    def theta(self, p: dict) -> np.ndarray:
        """Internal coordinates of physical parameters ``p`` (free ones)."""
        out = np.empty(len(self.coords))
        for i, c in enumerate(self.coords):
            if i >= self.n_model:
                out[i] = float(p.get(c.param, 0.0))
                continue
            v = p[c.param]
            if c.log:
                if not v > 0:
                    raise FitError(f"start value of {c.param} must be > 0, got {v!r}")
                v = math.log(v)
                if self.model in ("sdves", "plm") and c.param == "k":
                    v += p["a"] * self.L_k
                if self.model == "plm" and c.param == "G":
                    v += p["b"] * self.L_G
                if self.model == "sdves" and c.param == "c":
                    v += self._shift_c(p)
                if self.model == "sdves" and c.param == "tau":
                    v += self._shift_tau(p)
            out[i] = v
        return out

    def clip(self, theta: FloatArray) -> FloatArray:
        """Strictly inside the bounds (least_squares needs an interior start)."""
        span = self.hi - self.lo
        return np.clip(theta, self.lo + 1e-9 * span, self.hi - 1e-9 * span)

    def phys_jacobian(self, theta: FloatArray) -> FloatArray:
        """∂(free physical params)/∂theta, rows and columns in ``self.free`` order."""
        p = self.phys(theta)
        D = np.zeros((len(self.coords), len(self.coords)))
        for i, c in enumerate(self.coords):
            D[i, i] = p[c.param] if c.log else 1.0
        if self.model == "plm":
            ix = self.index
            if "k" in ix and "a" in ix:
                D[ix["k"], ix["a"]] = -self.L_k * p["k"]
            if "G" in ix and "b" in ix:
                D[ix["G"], ix["b"]] = -self.L_G * p["G"]
        if self.model == "sdves":
            ix = self.index
            if "k" in ix and "a" in ix:
                D[ix["k"], ix["a"]] = -self.L_k * p["k"]
            if "c" in ix and "b" in ix:
                D[ix["c"], ix["b"]] = -self.L_c * p["c"]
            if "w" in ix:
                h = 1e-5
                if "c" in ix and self.c_w:
                    dphi = (ln_two_phi(p["w"] + h) - ln_two_phi(p["w"] - h)) / (2 * h)
                    D[ix["c"], ix["w"]] = -dphi * p["c"]
                if "tau" in ix and self.tau_w:
                    dm = (ln_m(p["w"] + h) - ln_m(p["w"] - h)) / (2 * h)
                    D[ix["tau"], ix["w"]] = -dm * p["tau"]
        return D

    # ------------------------------------------------------------------ evaluation
    def _predict(self, p: dict, j: int, lag: float = 0.0) -> Prediction:
        """(prediction of the observed signal, viscous part or None) for trace ``j``; strain
        targets read the imposed force ``lag`` s later (the packing felt at t what was
        recorded at t + lag)."""
        tr = self.traces[j]
        F_inv = self.lagged_force(j, lag)
        if F_inv is not None:   # strain target: the imposed force with its floor applied
            return inverse_prediction(p, tr.t, F_inv, u_before=tr.u_before,
                                      model=self.model), None
        if self.model == "plm":   # the packing cannot pull on the plate: contact loss
            return plm_force(tr.t, tr.u, plm_params(p), u_before=tr.u_before,
                             contact=True), None
        if self.model == "sdves":
            return sdves_force(tr.t, tr.u, sdves_params(p), u_before=tr.u_before,
                               return_viscous=True)
        up = self.upos[j]
        if self.model == "kv":
            return kv_force(tr.t, up, p["k"], p["c"]), None
        if self.model == "maxwell":
            return maxwell_force(tr.t, up, p["k"], p["c"]), None
        return sls_force(tr.t, up, p["k_s"], p["k_m"], p["c_m"]), None

    def offsets(self, theta: FloatArray) -> list[float]:
        """Per-trace offset of the measured signal (0 without offsets)."""
        if not self.with_offsets:
            return [0.0] * len(self.traces)
        return [float(v) for v in theta[self.n_model:self.n_model + len(self.traces)]]

    def lags(self, theta: FloatArray) -> list[float]:
        """Per-trace reading lag of the imposed force in s (0 where none is fitted)."""
        return [float(theta[self.lag_index[j]]) if j in self.lag_index else 0.0
                for j in range(len(self.traces))]

    def lagged_force(self, j: int, lag: float) -> np.ndarray | None:
        """Trace ``j``'s imposed force (floor applied) read ``lag`` s later, by linear
        interpolation (held at the ends); None for force targets."""
        F = self.F_inv[j]
        if F is None or lag == 0.0:
            return F
        t = self.traces[j].t
        return np.interp(t + lag, t, F)

    def evaluate(self, theta: FloatArray) -> list[Prediction]:
        """Per-trace (prediction, viscous part) at theta (cached for the last point)."""
        lags = self.lags(theta)
        key = np.concatenate([np.asarray(theta[:self.n_model], dtype=float),
                              lags]).tobytes()
        if key == self._cache_key and self._cache_val is not None:
            return self._cache_val
        p = self.phys(theta)
        out = [self._predict(p, j, lags[j]) for j in range(len(self.traces))]
        self.n_evals += 1
        self._cache_key, self._cache_val = key, out
        return out

    def weight(self, j: int) -> float | FloatArray:
        """Trace ``j``'s weight: a number, or per masked sample for strain targets."""
        sw = self.sample_weights[j]
        return self.weights[j] if sw is None else self.weights[j] * sw

    def set_input_weights(self, p: dict) -> None:
        """Errors in the variables of strain targets: the imposed force is measured too
        (pressure readings × area, noise σ_F), and near zero force the inverse is steep, so
        a sample's displacement error is √(σ_u² + σ_in²) with σ_in the force noise through
        the elastic law at the parameters ``p``: :func:`~models.fitting.evaluate
        .input_weights`."""
        for j, noise in enumerate(self.input_noise):
            F = self.F_inv[j]
            if noise is None or F is None:
                continue
            sigma_u, sigma_F = noise
            self.sample_weights[j] = input_weights(F[self.traces[j].mask], sigma_u, sigma_F,
                                                   p["a"], p["k"])

    def residuals(self, theta: FloatArray) -> FloatArray:
        """Weighted residual vector (model − data) over every trace's masked samples."""
        preds = self.evaluate(theta)
        return np.concatenate([self.weight(j) * (pr[0] + off - tr.observed)[tr.mask]
                               for j, (pr, tr, off) in enumerate(zip(preds, self.traces,
                                                                     self.offsets(theta)))])

    def per_trace_residuals(self, theta: FloatArray) -> list[FloatArray]:
        """Unweighted residuals per trace (masked samples), in N or m."""
        preds = self.evaluate(theta)
        return [(pr[0] + off - tr.observed)[tr.mask]
                for pr, tr, off in zip(preds, self.traces, self.offsets(theta))]

    def jacobian(self, theta: FloatArray, central: bool = False) -> FloatArray:
        """Weighted Jacobian of :meth:`residuals`.

        Force targets: analytic columns for the amplitude-like coordinates (SDVES ln K, a,
        ln C, b from the elastic and viscous parts the kernel returns; KV all; Maxwell/SLS
        through one difference in c), finite differences for the others. Strain targets:
        finite differences throughout. ``central``: central differences (covariance).
        """
        theta = np.asarray(theta, dtype=float)
        base = self.evaluate(theta)
        p = self.phys(theta)
        ncol = self.n_model
        m = self.model
        analytic: dict[int, list] = {}
        if m == "sdves":
            per: dict[int, list] = {i: [] for i, c in enumerate(self.coords)
                                    if c.param in ("k", "a", "c", "b")}
            for (pred, visc), tr, lnu in zip(base, self.traces, self.lnu):
                if tr.target == "strain":
                    for i in per:
                        per[i].append(None)
                    continue
                assert visc is not None, "_predict gives SDVES force targets their viscous part"
                fe = pred - visc
                pos = tr.u > 0
                for i in per:
                    name = self.coords[i].param
                    if name == "k":
                        col = fe
                    elif name == "a":
                        col = fe * (lnu - self.L_k) * pos
                    elif name == "c":
                        col = visc
                    else:
                        col = visc * (lnu - math.log(p["u_c"]) - self.L_c) * pos
                    per[i].append(col)
            analytic = per
        elif m == "kv":
            for i, c in enumerate(self.coords[:ncol]):
                if c.param == "k":
                    analytic[i] = [p["k"] * up for up in self.upos]
                else:
                    analytic[i] = [pr[0] - p["k"] * up for pr, up in zip(base, self.upos)]
        else:
            analytic = self._maxwell_columns(theta, p, base, central)
        any_strain = any(tr.target == "strain" for tr in self.traces)
        fd: dict[int, list] = {}
        for i in range(ncol):
            if i not in analytic or (any_strain and m == "sdves"):
                fd[i] = self._fd_column(theta, i, base, central)
        J = np.zeros((self.n, len(self.coords)))
        row = 0
        for j, tr in enumerate(self.traces):
            nj = tr.n
            w = self.weight(j)
            for i in range(ncol):
                col = analytic[i][j] if (i in analytic and analytic[i][j] is not None
                                         and tr.target == "force") else fd[i][j]
                J[row:row + nj, i] = w * col[tr.mask]
            if self.with_offsets:
                J[row:row + nj, self.n_model + j] = w
            row += nj
        self._lag_columns(J, theta, base, central)
        return J

    def _lag_columns(self, J: FloatArray, theta: FloatArray, base: list[Prediction], central: bool
                     ) -> None:
        """The reading lags' columns of J, by finite differences of their traces only."""
        rows = self.trace_rows()
        for j, i in self.lag_index.items():
            h = LAG_STEP
            lag = self.lags(theta)[j]
            p = self.phys(theta)
            if central:
                fp = self._predict(p, j, lag + h)[0]
                fm = self._predict(p, j, lag - h)[0]
                col = (fp - fm) / (2 * h)
            else:
                col = (self._predict(p, j, lag + h)[0] - base[j][0]) / h
            self.n_fd_evals += 2 if central else 1
            J[rows[j], i] = self.weight(j) * col[self.traces[j].mask]

    def covariance_jacobian(self, theta: FloatArray) -> FloatArray:
        """The weighted Jacobian the covariance is computed from: SDVES fits use the exact
        sensitivities (``models.sensitivities``: ∂F/∂θ for force targets, du/dθ of the
        inverse for strain targets — the same derivatives the live band propagates the
        covariance with, so that a direction the fit cannot determine stays one the band
        does not see on data like the fit's) mapped to the internal coordinates; every other
        fit the central-difference :meth:`jacobian`."""
        if self.model != "sdves":
            return self.jacobian(theta, central=True)
        from ..params import SDVESParams
        from ..sensitivities import SENSITIVITY_PARAMS, inverse_sensitivity, sensitivity

        theta = np.asarray(theta, dtype=float)
        p = self.phys(theta)
        params = SDVESParams(**{k: p[k] for k in SENSITIVITY_PARAMS})
        D = self.phys_jacobian(theta)[:self.n_model, :self.n_model]
        cols = [SENSITIVITY_PARAMS.index(c.param) for c in self.coords[:self.n_model]]
        J = np.zeros((self.n, len(self.coords)))
        row = 0
        for j, tr in enumerate(self.traces):
            F_lag = self.lagged_force(j, self.lags(theta)[j])
            if F_lag is None:   # force target
                _, S = sensitivity(tr.t, tr.u, params, u_before=tr.u_before)
            else:   # strain target: du/dθ of the inverse (as inverse_prediction runs it)
                u0 = 0.0 if tr.u_before is None else max(float(tr.u_before), 0.0)
                _, S = inverse_sensitivity(tr.t, F_lag, params, u0=u0, u_before=tr.u_before)
                S = np.nan_to_num(S)   # a fold of the branch: no derivative there
            nj = tr.n
            w = self.weight(j)
            J[row:row + nj, :self.n_model] = (S[:, cols] @ D)[tr.mask] * np.reshape(w, (-1, 1))
            if self.with_offsets:
                J[row:row + nj, self.n_model + j] = w
            row += nj
        self._lag_columns(J, theta, self.evaluate(theta), central=True)
        return J

    def trace_rows(self) -> list[slice]:
        """The rows of :meth:`residuals` (and the Jacobians) that belong to each trace."""
        out, row = [], 0
        for tr in self.traces:
            out.append(slice(row, row + tr.n))
            row += tr.n
        return out

    def _fd_column(self, theta: FloatArray, i: int, base: list[Prediction], central: bool
                   ) -> list[FloatArray]:
        """∂prediction/∂theta_i for every trace by finite differences (respecting bounds)."""
        h = FD_STEP_CENTRAL if central else FD_STEP
        if not self.coords[i].log and self.coords[i].param in ("a", "b", "w"):
            h = h * max(1.0, abs(theta[i]))
        p_plus = theta.copy()
        if central and theta[i] - h >= self.lo[i] and theta[i] + h <= self.hi[i]:
            p_plus[i] += h
            p_minus = theta.copy()
            p_minus[i] -= h
            lags = self.lags(theta)
            fp = [self._predict(self.phys(p_plus), j, lags[j])[0]
                  for j in range(len(self.traces))]
            fm = [self._predict(self.phys(p_minus), j, lags[j])[0]
                  for j in range(len(self.traces))]
            self.n_fd_evals += 2
            return [(a - b) / (2 * h) for a, b in zip(fp, fm)]
        step = h if theta[i] + h <= self.hi[i] else -h
        p_plus[i] += step
        lags = self.lags(theta)
        fp = [self._predict(self.phys(p_plus), j, lags[j])[0] for j in range(len(self.traces))]
        self.n_fd_evals += 1
        return [(a - b[0]) / step for a, b in zip(fp, base)]

    def _maxwell_columns(self, theta: FloatArray, p: dict, base: list[Prediction], central: bool
                         ) -> dict[int, list]:
        """Maxwell / SLS columns: F_M = k_m·m(τ_M) with τ_M = c_m/k_m, so one difference in
        c (at fixed k) gives D = ∂F/∂ln c and ∂F/∂ln k_m = F_M − D."""
        kn, cn = ("k", "c") if self.model == "maxwell" else ("k_m", "c_m")
        out: dict[int, list] = {}
        h = FD_STEP_CENTRAL if central else FD_STEP
        if kn in self.index or cn in self.index:
            def arm(cval: float) -> list[FloatArray]:
                return [maxwell_force(tr.t, up, p[kn], cval)
                        for tr, up in zip(self.traces, self.upos)]
            # the Maxwell arm's force at theta (the whole force minus the SLS spring)
            fm_arm = [pr[0] - (p["k_s"] * up if self.model == "sls" else 0.0)
                      for pr, up in zip(base, self.upos)]
            if central:
                fp, fm = arm(p[cn] * math.exp(h)), arm(p[cn] * math.exp(-h))
                self.n_fd_evals += 2
                D = [(a - b) / (2 * h) for a, b in zip(fp, fm)]
            else:
                fp = arm(p[cn] * math.exp(h))
                self.n_fd_evals += 1
                D = [(a - b) / h for a, b in zip(fp, fm_arm)]
            if cn in self.index:
                out[self.index[cn]] = D
            if kn in self.index:
                out[self.index[kn]] = [a - d for a, d in zip(fm_arm, D)]
        if "k_s" in self.index:
            out[self.index["k_s"]] = [p["k_s"] * up for up in self.upos]
        return out


def psi_terms(w: float) -> tuple[float, float]:
    """(ψ(w), ψ₁(w)) with ψ = e^w − 1 − w = w²φ₂(w) and ψ₁ = (e^w − 1)/w − 1 − w/2 =
    ∫₀¹ψ(wz)dz, by series for small |w| (only their ratio is used, by :func:`ln_m`)."""
    if abs(w) < 1e-2:
        return (w * w / 2 + w ** 3 / 6 + w ** 4 / 24 + w ** 5 / 120,
                w * w / 6 + w ** 3 / 24 + w ** 4 / 120 + w ** 5 / 720)
    em = math.expm1(w)
    return em - w, em / w - 1.0 - w / 2


def ln_two_phi(w: float) -> float:
    """ln(2φ₂(w)), φ₂(w) = ∫₀¹(1−s)e^{ws}ds = (e^w − 1 − w)/w² (``models._phi.phi12_psi``):
    during a steady ramp at speed v the SDVES viscous force is 2φ₂(w)·c·v·(u/u_c)^b (any τ),
    so 2φ₂(w)·c is the effective viscosity."""
    return math.log(2.0 * kernel("phi12_psi")(float(w))[1])


def ln_m(w: float) -> float:
    """ln m(w), m = ψ₁(w)/ψ(w): after a ramp stops, the viscous force relaxes to 0 within τ
    and its integral over the hold is F_v(0)·τ·m(w); τ·m(w) (τ/3 at w = 0, ≈ τ/w for large
    w) is the effective relaxation time."""
    psi, psi1 = psi_terms(w)
    if w == 0:
        return math.log(1.0 / 3.0)
    return math.log(psi1 / psi)


def log_bounds(lo: float, hi: float, name: str) -> tuple[float, float]:
    """Bounds (lo, hi) of a parameter as bounds of its logarithm (lo <= 0: 2·LOG_SPAN below
    ln hi); FitError naming ``name`` unless hi is finite and positive."""
    lo, hi = float(lo), float(hi)
    if not hi > 0 or not math.isfinite(hi):
        raise FitError(f"upper bound of {name} must be a finite positive number, got {hi!r}")
    lo = math.log(lo) if lo > 0 else math.log(hi) - 2 * LOG_SPAN
    return lo, math.log(hi)
