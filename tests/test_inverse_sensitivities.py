"""Exact sensitivities of the inverse SDVES displacement (stress control) and their band:
against central differences of an independent mpmath inverse (quadrature of the interpolant,
Newton at 30 digits), a closed form, streaming against batch, a sampled covariance, and bad
input."""
from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from models import SDVESParams, displacement_from_force, preset
from models.sensitivities import (
    SENSITIVITY_PARAMS,
    InverseSensitivityStream,
    covariance_matrix,
    inverse_sensitivity,
    prediction_sd,
)
from tests.reference import inverse_reference

DPS = 30


def _reference_sensitivities(t, F, params: SDVESParams, guess, u_before):
    """du/dθ by central differences of the mpmath inverse, relative step 1e-12."""
    base = {n: getattr(params, n) for n in SENSITIVITY_PARAMS}
    out = np.zeros((len(t), 7))
    with mp.workdps(DPS):
        for col, name in enumerate(SENSITIVITY_PARAMS):
            x = mp.mpf(base[name])
            h = mp.mpf(10) ** -12 * (abs(x) if x != 0 else 1)
            plus = inverse_reference(t, F, {**base, name: x + h}, guess, u_before, DPS)
            minus = inverse_reference(t, F, {**base, name: x - h}, guess, u_before, DPS)
            out[:, col] = [float((p - m) / (2 * h)) for p, m in zip(plus, minus)]
    return out


def _force_trace(seed: int, n: int, t_end: float, amplitude: float):
    """Irregular sampling, a compressive force with noise (the contact never opens)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.3, 1.7, n)) * t_end / n
    F = amplitude * (0.6 + 0.4 * np.sin(2 * np.pi * t / (0.37 * t_end)))
    return t, F * (1 + 0.05 * rng.standard_normal(n))


CASES = [
    # (params, trace seed, samples, duration / τ, force amplitude N, u0)
    (preset("2d-6d"), 1, 30, 3.0, 0.04, 0.0),                              # w = 4, b = 2.5
    (SDVESParams(a=1.7, k=3e4, c=50.0, tau=2.0, w=-3.0, b=1.3, u_c=1e-3), 3, 30, 4.0, 0.04,
     0.0),                                                                  # w < 0
    (SDVESParams(a=2.0, k=1e5, c=20.0, tau=0.05, w=0.7, b=0.0, u_c=1e-3), 4, 25, 40.0, 0.2,
     5e-4),   # b = 0; steps of 0.5–2.7 τ: windows inside the newest segment or across two;
              # a start in contact
    (preset("1a"), 2, 25, 2.5, 0.3, 0.0),                                   # w = 6, a = 4
]


@pytest.mark.parametrize("params, seed, n, span, amplitude, u0", CASES)
def test_inverse_sensitivities_match_high_precision_differences(params, seed, n, span,
                                                                amplitude, u0):
    t, F = _force_trace(seed, n, span * params.tau, amplitude)
    u, V = inverse_sensitivity(t, F, params, u0=u0)
    assert np.allclose(u, displacement_from_force(t, F, params, u0=u0), rtol=1e-13, atol=0)
    ref_u = np.array([float(x) for x in inverse_reference(
        t, F, {n_: getattr(params, n_) for n_ in SENSITIVITY_PARAMS}, u, u0, DPS)])
    assert np.max(np.abs(u - ref_u) / ref_u) < 1e-13      # the reference solves the same
    ref = _reference_sensitivities(t, F, params, u, u0)
    for col, name in enumerate(SENSITIVITY_PARAMS):
        scale = np.max(np.abs(ref[:, col]))
        if name == "u_c" and params.b == 0:                 # (u/u_c)^0: u_c does not act
            assert scale == 0 and np.all(V[:, col] == 0)
            continue
        assert scale > 0, name                              # every other parameter acts
        err = np.max(np.abs(V[:, col] - ref[:, col])) / scale
        assert err < 1e-12, f"{name}: relative error {err:.2e}"


def test_elastic_packing_under_a_force_step_has_the_closed_form():
    """c = 0: u = (F/k)^{1/a}, so du/da = −u ln u / a, du/dk = −u/(a k); the viscous term's
    sensitivity is −2/τ² (u/u_c)^b J / (k a u^{a−1}) with the step's memory
    J(t) = u (e^{λ(t0 − t + τ)} − 1)/λ while the step is inside the window (0 after), λ = w/τ;
    τ, w, b, u_c do not act at c = 0."""
    p = SDVESParams(a=2.5, k=2e7, c=0.0, tau=40.0, w=3.0, b=1.5, u_c=1e-3)
    t = np.linspace(5.0, 105.0, 201)
    F = np.full_like(t, 0.03)
    u, V = inverse_sensitivity(t, F, p)
    u_el = (0.03 / p.k) ** (1 / p.a)
    assert np.allclose(u, u_el, rtol=1e-14, atol=0)
    lam = p.w / p.tau
    J = np.where(t < t[0] + p.tau, u_el * np.expm1(lam * (t[0] - t + p.tau)) / lam, 0.0)
    expected = np.zeros((t.shape[0], 7))
    expected[:, 0] = -u_el * math.log(u_el) / p.a
    expected[:, 1] = -u_el / (p.a * p.k)
    expected[:, 2] = -(2 / p.tau ** 2) * (u_el / p.u_c) ** p.b * J / (
        p.k * p.a * u_el ** (p.a - 1))
    scale = np.abs(expected).max(axis=0)
    assert np.all(np.abs(V - expected) <= 1e-13 * np.where(scale > 0, scale, 1.0)), \
        np.abs(V - expected).max(axis=0)
    assert expected[0, 2] != 0 and expected[-1, 2] == 0    # the memory acts, then has gone


def test_no_contact_and_detachment_have_zero_sensitivity():
    p = preset("2d-6d")
    t = np.linspace(0.0, 3000.0, 601)
    F = np.where((t >= 100) & (t < 1000), 0.04, 0.0)
    u, V = inverse_sensitivity(t, F, p)
    assert np.all(u[t < 100] == 0) and np.all(V[t < 100] == 0)
    assert u[-1] == 0.0 and np.all(V[u == 0] == 0.0)
    assert np.all(V[(t >= 100) & (t < 1000), 1] < 0)      # stiffer: less displacement


def test_inverse_stream_equals_batch_and_band_is_the_propagated_covariance():
    params = preset("2d-6d")
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(0.3, 1.7, 5000)) * 40 * params.tau / 5000
    F = 0.05 * (1 - np.cos(2 * np.pi * t / (3.3 * params.tau)))
    cov = np.diag([0.01, (0.1 * params.k) ** 2, (0.05 * params.c) ** 2, 4.0, 0.04, 0.0, 0.0])
    u, V, sd = inverse_sensitivity(t, F, params, cov=cov)
    stream = InverseSensitivityStream(params, cov=cov)
    cuts = [0, 1, 2, 17, 400, 401, 2600, 5000]
    parts = [stream.push(t[a:b], F[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    us, Vs, sds = (np.concatenate([p[i] for p in parts]) for i in range(3))
    assert np.allclose(us, u, rtol=1e-12, atol=1e-18)
    assert np.allclose(Vs, V, rtol=1e-10, atol=1e-12 * np.abs(V).max(axis=0))
    assert np.allclose(sd, prediction_sd(V, cov), rtol=1e-12, atol=1e-20)
    assert np.allclose(sds, sd, rtol=1e-10, atol=1e-20)
    assert np.all(sd[u > 0] > 0) and np.all(sd[u == 0] == 0)


def test_band_matches_the_spread_of_sampled_parameters():
    """Draw parameter sets from a covariance; the spread of their inverse displacements matches
    σ_u where the model is near-linear over ±σ (small relative errors)."""
    params = preset("2d-6d")
    t = np.linspace(0, 3000, 400)
    F = 0.03 * (1 - np.cos(2 * np.pi * t / 600))
    se = {"a": 0.002, "k": 0.004 * params.k, "c": 0.004 * params.c, "tau": 0.1, "w": 0.01}
    names = list(se)
    corr = np.eye(5)
    corr[1, 0] = corr[0, 1] = -0.6
    cov5 = corr * np.outer(list(se.values()), list(se.values()))
    u, _, sd = inverse_sensitivity(t, F, params, cov=covariance_matrix(names, cov5))
    draws = np.random.default_rng(3).multivariate_normal(
        [getattr(params, n) for n in names], cov5, size=400)
    us = np.array([displacement_from_force(t, F, params.replace(**dict(zip(names, d))))
                   for d in draws])
    contact = u > 0.1 * u.max()
    assert np.median(np.abs(us.std(axis=0)[contact] / sd[contact] - 1)) < 0.1


def test_singular_covariance_is_a_band_and_undetermined_ones_are_refused():
    params = preset("2d-6d")
    t = np.linspace(0, 600, 121)
    F = 0.03 * (1 - np.cos(2 * np.pi * t / 600))
    _, V = inverse_sensitivity(t, F, params)
    # rank 1 (k and c perfectly correlated): σ_u = |V · l|, not an error
    l_vec = np.zeros(7)
    l_vec[1], l_vec[2] = 0.01 * params.k, -0.02 * params.c
    _, _, sd = inverse_sensitivity(t, F, params, cov=np.outer(l_vec, l_vec))
    assert np.allclose(sd, np.abs(V @ l_vec), rtol=1e-9, atol=1e-22)
    bad = np.diag([1e-4, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    bad[2, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        inverse_sensitivity(t, F, params, cov=bad)
    with pytest.raises(ValueError, match="non-finite"):
        InverseSensitivityStream(params, cov=bad)
    with pytest.raises(ValueError, match="7×7"):
        InverseSensitivityStream(params, cov=np.eye(3))
    with pytest.raises(ValueError, match="undetermined"):
        covariance_matrix(["k", "c"], [[1.0, 0.0], [0.0, np.inf]])


def test_bad_force_block_leaves_the_stream_unchanged():
    params = preset("2d-6d")
    stream = InverseSensitivityStream(params, cov=np.diag([1e-4] + [0.0] * 6))
    u1, _, _ = stream.push([0.0, 1.0], [0.01, 0.02])
    with pytest.raises(ValueError, match=r"F_block\[1\] is nan"):
        stream.push([2.0, 3.0], [0.02, np.nan])
    with pytest.raises(ValueError, match="not after the previous block"):
        stream.push([1.0, 2.0], [0.02, 0.02])
    u2, V2, sd2 = stream.push([2.0, 3.0], [0.02, 0.02])
    u_all, V_all = inverse_sensitivity([0.0, 1.0, 2.0, 3.0], [0.01, 0.02, 0.02, 0.02], params)
    assert np.allclose(np.concatenate([u1, u2]), u_all, rtol=1e-14, atol=0)
    assert np.allclose(V2, V_all[2:], rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match=r"F\[0\] is inf"):
        inverse_sensitivity([0.0, 1.0], [np.inf, 0.0], params)
