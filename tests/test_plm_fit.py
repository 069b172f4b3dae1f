"""The power-law-memory model as a fittable model: its spectrum on a fixed grid against the
integral it discretises, its force against the PLM kernel, its fit against the packing that
made the data, its streamed sensitivities against the analytic ones."""
from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from models.fit import Trace, fit_model
from models.plm import PLMParams, plm_force
from models.plm_spectrum import (
    GRID,
    force_and_sensitivities,
    mode_memories,
    plm_params,
    spectrum_weights,
)
from models.prediction import FittedModel

TRUTH = dict(a=4.0, k=2.73e9, b=0.8, G=500.0, beta=0.6, theta_min=50.0, theta_max=1e5,
             u_c=2.6e-3)


def ramp_hold(n_per_s=5.0, ramp=300.0, hold=300.0, depth=2.6e-3):
    t = np.arange(0.0, ramp + hold + ramp, 1.0 / n_per_s)
    u = depth * np.interp(t, [0, ramp, ramp + hold, 2 * ramp + hold], [0, 1, 1, 0.9])
    return t, u


def test_grid_spectrum_follows_the_cut_power_law():
    """Σ g_j e^{−t/θ_j} against the 30-digit G/Γ(β) ∫ θ^{−β} e^{−t/θ} dln θ over
    [θ_min, θ_max] — the same integral the packing's Prony series discretises."""
    mp.mp.dps = 30
    g = spectrum_weights(TRUTH)["g"]
    lo, hi = math.log(TRUTH["theta_min"]), math.log(TRUTH["theta_max"])
    for t in (1.0, 10.0, 100.0, 1e3, 1e4):
        middle = math.log(t) if lo < math.log(t) < hi else (lo + hi) / 2
        exact = TRUTH["G"] / mp.gamma(TRUTH["beta"]) * mp.quad(
            lambda x, t=t: mp.exp(-TRUTH["beta"] * x) * mp.exp(-t / mp.exp(x)),
            [lo, middle, hi])
        assert float(np.sum(g * np.exp(-t / GRID))) == pytest.approx(float(exact), rel=0.03)


def test_grid_force_equals_the_plm_kernel_and_its_derivatives_their_differences():
    t, u = ramp_hold()
    M = mode_memories(t, u, u_before=0.0)
    F, _, sens = force_and_sensitivities(u, M, TRUTH, names=("a", "k", "b", "G", "beta",
                                                            "theta_min"))
    assert np.max(np.abs(F - plm_force(t, u, plm_params(TRUTH), u_before=0.0))) <= \
        1e-13 * np.max(F)
    for name, S in sens.items():
        h = 1e-6 * TRUTH[name]
        up, dn = dict(TRUTH, **{name: TRUTH[name] + h}), dict(TRUTH, **{name: TRUTH[name] - h})
        fd = (force_and_sensitivities(u, M, up)[0] - force_and_sensitivities(u, M, dn)[0]) / (2 * h)
        assert np.max(np.abs(fd - S)) <= 1e-6 * np.max(np.abs(S)), name


def test_plm_fit_recovers_the_packing_and_streams_its_band():
    """Data from the lab rig's truth (its own Prony series, 3 a decade from θ_min = 50 s,
    not the fit's grid) with 0.4 mN noise: the fit finds a, k, b, G, β, θ_min within 4
    standard errors; its streamed prediction's sensitivities (central differences of
    streams at θ ± h) equal the analytic ones where the plate keeps contact."""
    truth = PLMParams.power_law(a=4.0, k=2.73e9, b=0.8, u_c=2.6e-3, G=500.0, beta=0.6,
                                theta_min=50.0, theta_max=1e5, per_decade=3)
    t, u = ramp_hold()
    F = plm_force(t, u, truth, u_before=0.0, contact=True)
    F = F + 4e-4 * np.random.default_rng(6).standard_normal(t.shape[0])
    res = fit_model("plm", Trace(t, u, F, u_before=0.0), fixed={"u_c": 2.6e-3})
    for name in ("a", "k", "b", "G", "beta", "theta_min"):
        assert abs(res.params[name] - TRUTH[name]) < 4 * res.stderr[name], name
    assert res.rms < 4.5e-4
    fm = FittedModel.from_fit(res.as_dict())
    loading = t <= 300.0
    stream = fm.force_stream(u_before=0.0)
    F_pred, sd = stream.push(t[loading], u[loading])
    M = mode_memories(t[loading], u[loading], u_before=0.0)
    F_an, _, sens = force_and_sensitivities(u[loading], M, fm.params, names=fm.free)
    assert np.allclose(F_pred, F_an, rtol=1e-12, atol=1e-15)
    S = np.column_stack([sens[n] for n in fm.free])
    expected = np.sqrt(np.sum((S @ fm.factor) ** 2, axis=1))
    assert np.allclose(sd, expected, rtol=1e-4, atol=1e-9)
