"""What a fit says about its own uncertainty: standard errors inflated for correlated
residuals (against the spread of estimates over seeds), the covariance as a square-root
factor (no cancellation on a degenerate fit), the model discrepancy from residuals (against
the process that made them), and the noise level of quantised data (against the error the
simulated load cell actually adds)."""
from __future__ import annotations

import math

import numpy as np
import pytest

import models
from models.fit import Trace, fit_model, noise_sigma
from models.fitting.discrepancy import estimate
from models.prediction import FittedModel, input_noise_sd
from models.sensitivities import sensitivity
from tests.doc_quotes import assert_quoted


def ar1(n, rho, sd, rng):
    """An AR(1) series of marginal standard deviation ``sd``."""
    e = rng.standard_normal(n) * sd * math.sqrt(1 - rho ** 2)
    out = np.empty(n)
    out[0] = rng.standard_normal() * sd
    for i in range(1, n):
        out[i] = rho * out[i - 1] + e[i]
    return out


def test_standard_errors_inflated_for_ar1_residuals_match_the_spread_over_seeds():
    """Kelvin–Voigt on a slow ramp-and-hold with AR(1) noise (ρ = 0.8): the spread of k over
    40 seeds is the inflated standard error's, not the nominal one's (×3 too small)."""
    t = np.linspace(0.0, 100.0, 2001)
    u = 1e-3 * np.clip(t / 50.0, 0, 1)
    F0 = models.kv_force(t, u, 100.0, 50.0)
    ks, se, se_nom = [], [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        res = fit_model("kv", Trace(t, u, F0 + ar1(t.shape[0], 0.8, 1e-3, rng)))
        ks.append(res.params["k"])
        se.append(res.stderr["k"])
        se_nom.append(res.stderr_nominal["k"])
    spread = float(np.std(ks, ddof=1))
    assert np.mean(se) == pytest.approx(spread, rel=0.3)
    assert np.mean(se_nom) < 0.5 * spread
    assert np.mean(se) / np.mean(se_nom) == pytest.approx(3.0, rel=0.15)   # √(1.8/0.2)


def test_white_residuals_keep_the_ordinary_standard_errors():
    t = np.linspace(0.0, 100.0, 2001)
    u = 1e-3 * np.clip(t / 50.0, 0, 1)
    F = models.kv_force(t, u, 100.0, 50.0) + 1e-3 * np.random.default_rng(1).standard_normal(
        t.shape[0])
    res = fit_model("kv", Trace(t, u, F))
    assert res.se_inflation["factor"] == [1.0]
    assert res.stderr == pytest.approx(res.stderr_nominal, rel=1e-12)
    L = np.array(res.cov_factor)
    assert np.allclose(L @ L.T, np.array(res.cov), rtol=1e-12, atol=0)


def test_the_band_of_a_degenerate_fit_is_not_round_off():
    """A six-parameter SDVES fit of a short ramp-and-hold is degenerate in c, τ, w (standard
    errors of 10⁴…10⁶ relative). On the data it was fitted to, its prediction is as good as
    the fit: the band through the square-root factor is small and smooth, while Sᵀ cov S of
    the same covariance matrix loses every digit (it goes negative)."""
    p = models.preset("1a")
    t = np.linspace(0.0, 600.0, 6001)
    u = 2.6e-3 * np.clip(t / 300.0, 0, 1)
    F = models.sdves_force(t, u, p, u_before=0.0) + 4e-4 * np.random.default_rng(2).standard_normal(
        t.shape[0])
    res = fit_model("sdves", Trace(t, u, F, u_before=0.0))
    fm = FittedModel.from_fit(res.as_dict())
    _, sd = fm.predict_force(t, u, u_before=0.0)
    _, S7 = sensitivity(t, u, models.SDVESParams(**res.params), u_before=0.0)
    order = list(models.SDVESParams.__dataclass_fields__)
    S = np.column_stack([S7[:, order.index(n)] for n in res.free])
    naive = np.einsum("ni,ij,nj->n", S, np.array(res.cov), S)
    assert max(res.stderr["tau"] / res.params["tau"], res.stderr["w"] / abs(res.params["w"])) > 10
    assert np.all(np.isfinite(sd)) and np.max(sd) < 0.5 * 4e-4   # below the noise it fitted
    assert naive.min() < 0 or np.max(np.abs(np.sqrt(np.abs(naive)) - sd)) > np.max(sd)


def test_discrepancy_from_residuals_recovers_the_ar1_process_and_is_zero_for_white_noise():
    rng = np.random.default_rng(3)
    n, dt = 200_000, 0.1
    t = dt * np.arange(n)
    delta = ar1(n, math.exp(-dt / 50.0), 2e-3, rng)
    d = estimate([(t, delta + 1e-3 * rng.standard_normal(n), None)], unit="N", method="test")
    assert d.sd == pytest.approx(2e-3, rel=0.1) and d.corr_time == pytest.approx(50.0, rel=0.35)
    white = estimate([(t, 1e-3 * rng.standard_normal(n), None)], unit="N", method="test")
    assert white.sd == 0.0 and white.corr_time == 0.0
    # held-out residuals hold the prediction's parameter error too: it is taken out
    held = estimate([(t, delta + 1e-3 * rng.standard_normal(n), np.full(n, 1.5e-3))],
                    unit="N", method="test")
    assert held.sd == pytest.approx(math.sqrt(2e-3 ** 2 - 1.5e-3 ** 2), rel=0.2)


def test_noise_level_of_the_simulated_load_cell_within_3_percent():
    """The simulated load cell's chain (1 ms filter, 0.4 mN noise, 16-bit ADC of 0.61 mN
    steps) on a slowly varying force: its measurement error's RMS — the truth, from the
    force it was given — and the estimate from the data alone agree within 3 %; the band
    score's running estimate too (the MAD of second differences read 15 % low here)."""
    from app.services.band_score import NoiseEstimate
    from drivers.clock import VirtualClock
    from sim_hardware.load_cell import SimForceSensor

    class Truth:
        class packing:      # noqa: N801 - a stand-in for the simulated packing
            @staticmethod
            def force(t, _positions):
                return 0.1 + 0.05 * np.sin(t / 50.0)

        class stage:        # noqa: N801
            @staticmethod
            def true_positions(t):
                return np.zeros_like(t)

    clock = VirtualClock()
    cell = SimForceSensor("force", clock, Truth, seed=5, rate=100.0, block_size=1000)
    cell.connect()
    cell.start()
    blocks = [cell.read() for _ in range(40)]
    t = np.concatenate([b.t for b in blocks])
    F = np.concatenate([b.values for b in blocks])
    error = F - Truth.packing.force(t, None)
    truth = float(np.std(error))
    assert 0.42e-3 < truth < 0.46e-3
    assert noise_sigma(F) == pytest.approx(truth, rel=0.03)
    running = NoiseEstimate()
    for b in blocks:
        running.add(b.values)
    assert running.sigma == pytest.approx(truth, rel=0.03)
    # docs/model.md quotes these figures: the truth, the estimate, and a MAD of second
    # differences (the earlier estimator), low on quantised data
    d2 = np.diff(F, 2)
    mad = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    assert_quoted("model.md", f"the measurement error is {truth * 1e3:.3f} mN rms, and "
                              f"`noise_sigma` (a clipped RMS of second differences) reads "
                              f"{noise_sigma(F) * 1e3:.3f} mN on it — a MAD of second "
                              f"differences, as before, read {mad * 1e3:.3f} mN, "
                              f"{100 * (1 - mad / truth):.0f} % low on quantised data")


def test_input_noise_through_the_elastic_law():
    """Far from zero force: u_el'(F)·σ_F; at zero force: bounded, the displacement of a
    force of 2σ_F over 4 (the law's own scale there)."""
    a, k, s = 2.5, 18e6, 8e-6
    F = np.array([0.0, 0.04])
    out = input_noise_sd(F, s, a, k)
    u = (F[1] / k) ** (1 / a)
    assert out[1] == pytest.approx(u / (a * F[1]) * s, rel=1e-3)
    assert out[0] == pytest.approx((2 * s / k) ** (1 / a) / 4, rel=1e-12)
