"""Exact SDVES parameter sensitivities (models.sensitivities) against high-precision finite
differences of an independent mpmath evaluation of the same interpolant, streaming against
batch, and the linear propagation of a covariance to the prediction band."""
from __future__ import annotations

import mpmath as mp
import numpy as np
import pytest

from models import SDVESParams, preset, sdves_force
from models.sensitivities import (
    SENSITIVITY_PARAMS,
    SensitivityStream,
    covariance_matrix,
    prediction_sd,
    sensitivity,
)
from tests.reference import memory_integrals

DPS = 30


def _mp_force(t, u, p: dict, indices, u_before):
    """Force at ``indices`` from mpmath parameters (the memory integral by quadrature)."""
    Js = memory_integrals(t, u, p["tau"], p["w"], indices, u_before, dps=DPS)
    out = []
    for n, J in zip(indices, Js):
        un = mp.mpf(float(u[n]))
        if un <= 0:
            out.append(mp.mpf(0))
            continue
        out.append(p["k"] * un ** p["a"]
                   + 2 * p["c"] / p["tau"] ** 2 * (un / p["u_c"]) ** p["b"] * J)
    return out


def _reference_sensitivities(t, u, params: SDVESParams, indices, u_before):
    """∂F/∂θ by central differences at 30 digits with a relative step 1e-12."""
    out = np.zeros((len(indices), 7))
    with mp.workdps(DPS):
        base = {n: mp.mpf(getattr(params, n)) for n in SENSITIVITY_PARAMS}
        for col, name in enumerate(SENSITIVITY_PARAMS):
            h = mp.mpf(10) ** -12 * (abs(base[name]) if base[name] != 0 else 1)
            plus = _mp_force(t, u, {**base, name: base[name] + h}, indices, u_before)
            minus = _mp_force(t, u, {**base, name: base[name] - h}, indices, u_before)
            out[:, col] = [float((a - b) / (2 * h)) for a, b in zip(plus, minus)]
    return out


def _irregular_trace(seed: int, n: int, t_end: float, amplitude: float):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.3, 1.7, n)) * t_end / n
    u = amplitude * (0.6 + 0.4 * np.sin(2 * np.pi * t / (0.37 * t_end))) \
        + amplitude * 0.05 * rng.standard_normal(n)
    return t, u


CASES = [
    # (params, trace seed, samples, duration / τ, u_before)
    (preset("1a"), 1, 160, 2.7, 0.0),                                    # w = 6, dense
    (preset("2d-6d"), 2, 120, 3.1, None),                                # w = 4, b = 2.5
    (SDVESParams(a=1.7, k=3e4, c=50.0, tau=2.0, w=-3.0, b=1.3, u_c=1e-3), 3, 150, 4.0, 5e-4),
    (SDVESParams(a=2.0, k=1e5, c=20.0, tau=0.05, w=0.7, b=0.0, u_c=1e-3), 4, 60, 12.0, 0.0),
]


@pytest.mark.parametrize("params, seed, n, span, u_before", CASES)
def test_sensitivities_match_high_precision_differences(params, seed, n, span, u_before):
    t, u = _irregular_trace(seed, n, span * params.tau, 2e-3)
    F, S = sensitivity(t, u, params, u_before=u_before)
    F0 = sdves_force(t, u, params, u_before=u_before)
    assert np.max(np.abs(F - F0)) < 1e-13 * np.max(np.abs(F0))
    idx = list(range(0, n, max(1, n // 12))) + [n - 1]
    ref = _reference_sensitivities(t, u, params, idx, u[0] if u_before is None else u_before)
    for col, name in enumerate(SENSITIVITY_PARAMS):
        scale = np.max(np.abs(ref[:, col])) or 1.0
        err = np.max(np.abs(S[idx, col] - ref[:, col])) / scale
        assert err < 1e-12, f"{name}: relative error {err:.2e}"


def test_window_inside_one_segment_and_steps():
    """τ shorter than the sample step (window inside the newest segment) and a step from
    u_before at t0 — the kernel's special cases."""
    params = SDVESParams(a=2.0, k=1e5, c=20.0, tau=0.3, w=2.0, b=1.0, u_c=1e-3)
    t = np.array([0.0, 1.0, 1.5, 3.0, 3.2, 5.0])
    u = np.array([1e-3, 1.5e-3, 1.2e-3, 2e-3, 2.1e-3, 1e-3])
    F, S = sensitivity(t, u, params, u_before=2e-4)
    ref = _reference_sensitivities(t, u, params, list(range(len(t))), 2e-4)
    for col, name in enumerate(SENSITIVITY_PARAMS):
        scale = np.max(np.abs(ref[:, col])) or 1.0
        assert np.max(np.abs(S[:, col] - ref[:, col])) / scale < 1e-12, name


def test_no_contact_gives_zero_sensitivity():
    t = np.linspace(0, 10, 11)
    u = np.where(t < 5, 1e-3, -1e-4)
    _, S = sensitivity(t, u, preset("1a"))
    assert np.all(S[t >= 5] == 0.0) and np.all(S[t < 5, 1] > 0)


def test_stream_equals_batch_across_blocks_and_window_closures():
    params = preset("2d-6d")
    t, u = _irregular_trace(7, 5000, 40 * params.tau, 1.5e-3)
    cov = np.diag([0.01, (0.1 * params.k) ** 2, (0.05 * params.c) ** 2, 4.0, 0.04, 0.0, 0.0])
    F, S, sd = sensitivity(t, u, params, u_before=0.0, cov=cov)
    stream = SensitivityStream(params, cov=cov, u_before=0.0)
    cuts = [0, 1, 2, 17, 400, 401, 2600, 5000]
    parts = [stream.push(t[a:b], u[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    Fs = np.concatenate([p[0] for p in parts])
    Ss = np.concatenate([p[1] for p in parts])
    sds = np.concatenate([p[2] for p in parts])
    assert np.allclose(Fs, F, rtol=1e-12, atol=1e-15)
    assert np.allclose(Ss, S, rtol=1e-10, atol=1e-12 * np.abs(S).max(axis=0))
    assert np.allclose(sds, prediction_sd(S, cov), rtol=1e-12, atol=1e-18)
    assert np.allclose(sd, sds, rtol=1e-12, atol=1e-18)


def test_bad_block_leaves_stream_unchanged():
    stream = SensitivityStream(preset("1a"))
    stream.push([0.0, 1.0], [1e-3, 1e-3])
    with pytest.raises(ValueError, match="not after the previous block"):
        stream.push([1.0, 2.0], [1e-3, 1e-3])
    with pytest.raises(ValueError, match=r"u_block\[1\] is nan"):
        stream.push([2.0, 3.0], [1e-3, np.nan])
    F, _ = stream.push([2.0], [1e-3])
    assert np.isfinite(F).all()


def test_band_is_the_linear_propagation_of_a_sampled_covariance():
    """Draw parameter sets from the covariance; the spread of their forces matches σ_F where
    the model is near-linear over ±σ (small relative errors)."""
    params = preset("2d-6d")
    t = np.linspace(0, 200, 400)
    u = 1e-3 * (1.2 + np.sin(t / 15))
    se = {"a": 0.002, "k": 0.004 * params.k, "c": 0.004 * params.c, "tau": 0.1, "w": 0.01}
    names = list(se)
    corr = np.eye(5)
    corr[1, 0] = corr[0, 1] = -0.6
    cov5 = corr * np.outer(list(se.values()), list(se.values()))
    cov = covariance_matrix(names, cov5)
    _, _, sd = sensitivity(t, u, params, cov=cov)
    rng = np.random.default_rng(3)
    draws = rng.multivariate_normal([getattr(params, n) for n in names], cov5, size=400)
    forces = np.array([sdves_force(t, u, params.replace(**dict(zip(names, d)))) for d in draws])
    spread = forces.std(axis=0)
    assert np.median(np.abs(spread / sd - 1)) < 0.1


def test_covariance_matrix_places_and_checks():
    c = covariance_matrix(["k", "offset[r]", "a"], [[4.0, 0.1, 1.0], [0.1, 9.0, 0.0],
                                                     [1.0, 0.0, 1.0]])
    assert c[1, 1] == 4.0 and c[0, 0] == 1.0 and c[0, 1] == c[1, 0] == 1.0
    assert np.count_nonzero(c) == 4
    with pytest.raises(ValueError, match="undetermined"):
        covariance_matrix(["k"], [[np.nan]])
    with pytest.raises(ValueError, match="shape"):
        covariance_matrix(["k", "a"], [[1.0]])
    with pytest.raises(ValueError, match="positive semi-definite"):
        covariance_matrix(["k", "a"], [[1.0, 2.0], [2.0, 1.0]])
