"""Start values: a grid over the nonlinear parameters with the amplitudes solved exactly by
non-negative linear least squares."""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np
import numpy.typing as npt

from core.arrays import FloatArray

from ..classic import kv_force, maxwell_force
from ..params import SDVESParams
from ..plm_spectrum import spectrum_weights
from ..sdves import sdves_force
from .problem import Problem
from .traces import noise_sigma

#: Σ_traces w² (a·b) over per-trace masked columns: the weighted Gram entry of two column sets
Dot = Callable[[Sequence[FloatArray], Sequence[FloatArray]], float]


def nnls2(g11: npt.ArrayLike, g12: npt.ArrayLike, g22: npt.ArrayLike, b1: npt.ArrayLike,
          b2: npt.ArrayLike, yy: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """min over x >= 0 of ||y − x1 c1 − x2 c2||² from the Gram entries (vectorised).

    Returns (x1, x2, rss) arrays; the 2×2 solution when it is non-negative, else the best of
    the one-column solutions and zero.
    """
    g11, g12, g22, b1, b2 = np.broadcast_arrays(*map(np.asarray, (g11, g12, g22, b1, b2)))
    det = g11 * g22 - g12 ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        x1 = np.where(det > 0, (g22 * b1 - g12 * b2) / det, -1.0)
        x2 = np.where(det > 0, (g11 * b2 - g12 * b1) / det, -1.0)
        both = (x1 >= 0) & (x2 >= 0)
        rss_both = yy - 2 * (x1 * b1 + x2 * b2) + x1 ** 2 * g11 + 2 * x1 * x2 * g12 \
            + x2 ** 2 * g22
        s1 = np.where(g11 > 0, np.maximum(b1, 0) / g11, 0.0)
        s2 = np.where(g22 > 0, np.maximum(b2, 0) / g22, 0.0)
    rss1 = yy - 2 * s1 * b1 + s1 ** 2 * g11
    rss2 = yy - 2 * s2 * b2 + s2 ** 2 * g22
    rss = np.where(both, rss_both, np.minimum(rss1, rss2))
    x1o = np.where(both, x1, np.where(rss1 <= rss2, s1, 0.0))
    x2o = np.where(both, x2, np.where(rss1 <= rss2, 0.0, s2))
    return x1o, x2o, rss


def amplitudes(g11: float, g12: float, g22: float, b1: float, b2: float, yy: float,
               fixed1: float | None, fixed2: float | None) -> tuple[float, float, float]:
    """(x1, x2, rss) of min ||y − x1 c1 − x2 c2||² over x >= 0 from the Gram entries
    (scalars), with x1 and/or x2 held at ``fixed1``/``fixed2`` when given: the other solved
    for, clipped at 0 (:func:`nnls2` when neither is held)."""
    if fixed1 is None:
        if fixed2 is None:
            x1, x2, rss = (float(v) for v in nnls2(g11, g12, g22, b1, b2, yy))
            return x1, x2, rss
        x2 = float(fixed2)
        x1 = max((b1 - x2 * g12) / g11, 0.0) if g11 > 0 else 0.0
    else:
        x1 = float(fixed1)
        x2 = float(fixed2) if fixed2 is not None else \
            (max((b2 - x1 * g12) / g22, 0.0) if g22 > 0 else 0.0)
    rss = yy - 2 * (x1 * b1 + x2 * b2) + x1 * x1 * g11 + 2 * x1 * x2 * g12 + x2 * x2 * g22
    return x1, x2, float(rss)


def force_data(prob: Problem) -> list[tuple[FloatArray, float]]:
    """(masked measured force, weight) per trace for the force-domain start-value grid."""
    out = []
    for tr in prob.traces:
        w = 1.0 / noise_sigma(tr.F[tr.mask]) if prob.weighting == "noise" else 1.0
        out.append((tr.F[tr.mask], w))
    return out


def grid_candidates(prob: Problem, start: dict) -> list[dict]:
    """Start values ranked by the linear-amplitude grid (best first). ``start`` holds values
    that are not gridded (fixed or given in p0)."""
    m = prob.model
    data = force_data(prob)
    yy = sum(w * w * float(y @ y) for y, w in data)

    def dot(cols_a: Sequence[FloatArray], cols_b: Sequence[FloatArray]) -> float:
        return sum(w * w * float(a @ b) for a, b, (_, w) in zip(cols_a, cols_b, data))

    ys = [y for y, _ in data]
    masks = [tr.selected for tr in prob.traces]
    cands = []
    if m == "kv":
        ca = [up[mk] for up, mk in zip(prob.upos, masks)]
        cb = [kv_force(tr.t, up, 0.0, 1.0)[mk]
              for tr, up, mk in zip(prob.traces, prob.upos, masks)]
        prob.n_evals += 1
        x1, x2, _ = (float(v) for v in nnls2(dot(ca, ca), dot(ca, cb), dot(cb, cb),
                                             dot(ca, ys), dot(cb, ys), yy))
        k = start.get("k", float(x1) if x1 > 0 else prob.f_scale / prob.u_ref)
        c = start.get("c", float(x2) if x2 > 0 else prob.f_scale * prob.dt_med / prob.u_ref)
        return [dict(start, k=k, c=c)]
    if m in ("maxwell", "sls"):
        kn, cn = ("k", "c") if m == "maxwell" else ("k_m", "c_m")
        taus = list(np.geomspace(max(2 * prob.dt_med, prob.t_span * 1e-4), 10 * prob.t_span,
                                 12))
        if kn in start and cn in start:
            taus = [start[cn] / start[kn]]
        ca = [up[mk] for up, mk in zip(prob.upos, masks)]
        for tau in taus:
            cb = [maxwell_force(tr.t, up, 1.0, tau)[mk]
                  for tr, up, mk in zip(prob.traces, prob.upos, masks)]
            prob.n_evals += 1
            if m == "maxwell":
                g = dot(cb, cb)
                km = max(dot(cb, ys), 0.0) / g if g > 0 else 0.0
                rss = yy - 2 * km * dot(cb, ys) + km * km * g
                ks = 0.0
            else:
                ks, km, rss = (float(v) for v in nnls2(dot(ca, ca), dot(ca, cb), dot(cb, cb),
                                                         dot(ca, ys), dot(cb, ys), yy))
            km = km if km > 0 else prob.f_scale / prob.u_ref * 1e-3
            ks = ks if ks > 0 else prob.f_scale / prob.u_ref * 1e-3
            cand = {kn: start.get(kn, km)}
            cand[cn] = start.get(cn, cand[kn] * tau)
            if m == "sls":
                cand["k_s"] = start.get("k_s", ks)
            cands.append((float(rss), dict(start, **cand)))
        cands.sort(key=lambda x: x[0])
        return [c for _, c in cands]
    if m == "plm":
        return _plm_candidates(prob, start, dot, ys, yy, masks)
    # SDVES: grid over (tau, w) kernels, (a, b) powers; (k, c) by NNLS
    u_c = prob.fixed["u_c"]
    if "tau" in start:
        tau_grid = [start["tau"]]
    else:
        lo = max(5 * prob.dt_med, prob.t_span / 300.0)
        tau_grid = list(np.geomspace(lo, prob.t_span, 5))
    w_grid = [start["w"]] if "w" in start else [0.0, 3.0, 6.0]
    powers = _PowerGrid(prob, start, masks, dot, ys, yy, [0.0, 1.0, 2.0, 3.0, 4.0])
    cands = []
    for tau in tau_grid:
        for w in w_grid:
            base = SDVESParams(a=1.0, k=0.0, c=1.0, tau=float(tau), w=float(w), b=0.0, u_c=u_c)
            g0 = []
            for tr, mk in zip(prob.traces, masks):
                _, fv = sdves_force(tr.t, tr.u, base, u_before=tr.u_before,
                                    return_viscous=True)
                g0.append(fv[mk])
            prob.n_evals += 1
            for a, b, k, c, rss in powers.fits(g0, start.get("c")):
                cands.append((rss, {"a": a, "b": b, "tau": float(tau), "w": float(w),
                                    "k": k, "c": c}))
    cands.sort(key=lambda x: x[0])
    out = []
    for rss, c in cands:
        if c["k"] <= 0:
            c["k"] = prob.f_scale / prob.u_ref ** c["a"] * 1e-3
        if c["c"] <= 0:
            c["c"] = prob.f_scale * prob.t_span / prob.u_ref * 1e-3
        out.append({**start, **c, "u_c": u_c})
    return out


class _PowerGrid:
    """The (a, b) part of a start grid: for every memory column set (per trace, masked, at
    unit amplitude and b = 0) and every a, b of the grid, the amplitudes k and of the memory
    by (non-negative) linear least squares on k·u^a + amp·(u/u_c)^b·memory."""

    def __init__(self, prob: Problem, start: dict, masks: Sequence[npt.NDArray[np.bool_]],
                 dot: Dot, ys: Sequence[FloatArray], yy: float,
                 b_default: Iterable[float]) -> None:
        u_c = prob.fixed["u_c"]
        self.a_grid = [start["a"]] if "a" in start else [1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0]
        self.b_grid = [start["b"]] if "b" in start else list(b_default)
        self.fixed_k = start.get("k")
        self.dot, self.ys, self.yy = dot, ys, yy
        self.elastic = {a: [np.where(tr.u > 0, up ** a, 0.0)[mk]
                            for tr, up, mk in zip(prob.traces, prob.upos, masks)]
                        for a in self.a_grid}
        ratio = [(up / u_c)[mk] for up, mk in zip(prob.upos, masks)]
        self.powb = {b: [np.where(r > 0, r ** b, 0.0) for r in ratio] for b in self.b_grid}
        self.ee = {a: dot(self.elastic[a], self.elastic[a]) for a in self.a_grid}
        self.ey = {a: dot(self.elastic[a], ys) for a in self.a_grid}

    def fits(self, memory: Sequence[FloatArray], fixed_amp: float | None
             ) -> Iterator[tuple[float, float, float, float, float]]:
        """(a, b, k, amplitude, rss) for every grid point, for one memory column set."""
        dot = self.dot
        for b in self.b_grid:
            vb = [v * pb for v, pb in zip(memory, self.powb[b])]
            vv, vy = dot(vb, vb), dot(vb, self.ys)
            for a in self.a_grid:
                ev = dot(self.elastic[a], vb)
                k, amp, rss = amplitudes(self.ee[a], ev, vv, self.ey[a], vy, self.yy,
                                         self.fixed_k, fixed_amp)
                yield a, b, k, amp, rss

def _plm_candidates(prob: Problem, start: dict, dot: Dot, ys: Sequence[FloatArray], yy: float,
                    masks: Sequence[npt.NDArray[np.bool_]]) -> list[dict]:
    """PLM: a grid over β, θ_min (the spectrum's shape) and the powers a, b; k and G by
    non-negative least squares on the elastic and memory columns of the model without its
    contact rule (:mod:`models.plm_spectrum`: the grid modes' memories are computed once per
    trace). Strain targets rank by the force of the measured displacement, as for SDVES."""
    from ..plm_spectrum import mode_memories

    u_c = prob.fixed["u_c"]
    theta_max = float(start.get("theta_max", prob.fixed.get("theta_max", 1e5)))
    beta_grid = [start["beta"]] if "beta" in start else [0.2, 0.4, 0.6, 0.8]
    if "theta_min" in start:
        tmin_grid = [start["theta_min"]]
    else:
        lo = max(prob.dt_med, 1.01e-3)
        tmin_grid = [float(x) for x in np.geomspace(lo, max(min(prob.t_span, theta_max / 20),
                                                              2 * lo), 5)]
    modes = [mode_memories(tr.t, tr.u, u_before=tr.u_before) for tr in prob.traces]
    powers = _PowerGrid(prob, start, masks, dot, ys, yy, [0.0, 0.5, 1.0, 2.0, 3.0])
    cands = []
    for beta in beta_grid:
        for tmin in tmin_grid:
            shape = {"G": 1.0, "beta": beta, "theta_min": tmin, "theta_max": theta_max}
            g = spectrum_weights(shape)["g"]
            prob.n_evals += 1
            for a, b, k, G, rss in powers.fits([(md @ g)[mk] for md, mk in zip(modes, masks)],
                                               start.get("G")):
                cands.append((rss, {"a": a, "b": b, "beta": beta, "theta_min": tmin,
                                    "k": k, "G": G}))
    cands.sort(key=lambda x: x[0])
    out = []
    for _, c in cands:
        if c["k"] <= 0:
            c["k"] = prob.f_scale / prob.u_ref ** c["a"] * 1e-3
        if c["G"] <= 0:
            c["G"] = prob.f_scale / prob.u_ref * 1e-3
        out.append({**start, **c, "u_c": u_c, "theta_max": theta_max})
    return out
