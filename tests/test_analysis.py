"""The paper's analyses (models.analysis) against closed forms and known answers.

Independent references: the Kelvin–Voigt loop energy written out by hand (∮ c u̇ du over a
triangle wave is 2·c·v·A, over a sine π·c·ω·A²); an exact exponential relaxation; the
SDVES property that the viscous force vanishes once u has been held for a whole window τ
(so the relaxed force is the elastic k u^a, computed here with numpy); strain rates of the
Protocol 6 plan.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import models
import protocols
from models.analysis import (
    analyze,
    cycle_energies,
    decompose_force,
    dissipation_power_law,
    find_holds,
    fit_exponential_relaxation,
    minimum_force,
    peak_force_vs_rate,
    power_law,
    relaxation_analysis,
    split_cycles,
    turning_points,
)


def triangle(t, amplitude, period, base=0.0):
    """Triangle wave base → base + amplitude → base, starting at base."""
    phase = (t / period) % 1.0
    return base + amplitude * (1.0 - np.abs(2.0 * phase - 1.0))


# --------------------------------------------------------------------------- segmentation
def test_turning_points_and_cycles_of_a_triangle_wave():
    t = np.linspace(0, 50, 50001)
    u = triangle(t, 2e-3, 10.0)
    tp = turning_points(u)
    kinds = [k for _, k in tp]
    assert kinds[:3] == ["min", "max", "min"]
    assert all(a != b for a, b in zip(kinds, kinds[1:]))
    cyc = split_cycles(u)
    assert len(cyc) == 5
    for s, p, e in cyc:
        assert t[p] % 10.0 == pytest.approx(5.0, abs=1e-3)


def test_protocol5_cycles_with_history_masked():
    p = protocols.standard(5)
    t = np.arange(0, p.duration, 0.05)
    u = p.setpoint(t) * p.height
    mask = ~p.history_mask(t)
    F = models.sdves_force(t, u, models.preset("2b"), u_before=0.0)
    all_cycles = cycle_energies(t, u, F, height=p.height)
    used = cycle_energies(t, u, F, height=p.height, mask=mask)
    assert len(all_cycles) == 10 + 30
    assert len(used) == 30
    peaks = sorted({round(c["strain_max"], 4) for c in used})
    assert peaks == pytest.approx([0.005 * k for k in range(2, 12)], abs=1e-4)


# --------------------------------------------------------------------------- dissipation
def test_kelvin_voigt_loop_energy_triangle_and_sine():
    k, c = 50.0, 3000.0
    A, period = 2e-3, 40.0
    t = np.linspace(0, 4 * period, 400001)
    u = triangle(t, A, period)
    F = models.kv_force(t, u, k, c)
    v = 2 * A / period
    for row in cycle_energies(t, u, F):
        assert row["W"] == pytest.approx(2 * c * v * A, rel=2e-3)
        # loading work is elastic + viscous: ½kA² + c v A
        assert row["W_load"] == pytest.approx(0.5 * k * A ** 2 + c * v * A, rel=2e-3)
    omega = 2 * math.pi / period
    u = A * (1 - np.cos(omega * t)) / 2
    F = k * u + c * A * omega / 2 * np.sin(omega * t)   # exact u̇
    rows = cycle_energies(t, u, F)
    assert len(rows) == 4
    for row in rows:
        assert row["W"] == pytest.approx(math.pi * c * omega * (A / 2) ** 2, rel=1e-4)


def test_power_law_exact_and_weighted():
    x = np.array([0.01, 0.015, 0.02, 0.03, 0.04, 0.055])
    w = 2.5e-2 * x ** 3
    res = power_law(x, w)
    assert res["exponent"] == pytest.approx(3.0, abs=1e-12)
    assert res["prefactor"] == pytest.approx(2.5e-2, rel=1e-10)
    # weighted fit with noise, including cycles whose W is negative
    rng = np.random.default_rng(0)
    errs = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        sig = np.full(x.shape, 2e-7)
        wn = w + sig * rng.standard_normal(x.shape)
        cycles = [{"strain_max": xi, "W": wi, "W_sigma": si} for xi, wi, si in zip(x, wn, sig)]
        r = dissipation_power_law(cycles)
        assert r["method"].startswith("weighted")
        errs.append((r["exponent"] - 3.0) / r["stderr"])
    errs = np.array(errs)
    assert abs(errs.mean()) < 0.5 and 0.6 < errs.std() < 1.5


def test_dissipation_exponent_of_data_matches_the_model_that_made_it():
    par = models.preset("1a-alt")
    p = protocols.standard(5)
    t = np.arange(0, p.duration, 0.05)
    u = p.setpoint(t) * p.height
    mask = ~p.history_mask(t)
    F = models.sdves_force(t, u, par, u_before=0.0)
    rng = np.random.default_rng(3)
    Fn = F + 0.002 * F.max() * rng.standard_normal(F.shape)
    rep = analyze(t, u, Fn, params=par.as_dict(), height=p.height, mask=mask)
    d, m = rep.power_law, rep.power_law_model
    # 30 cycles: the final unloading ramp and the first (0 → 1 % → 0.5 %) do not close
    def closed(cycles):
        return [c["peak"] for c in cycles if c["flag"] in ("", "negative", "contact")]

    assert closed(rep.cycles) == closed(rep.cycles_model) and len(closed(rep.cycles)) == 28
    assert d["n"] + sum(d["left_out"].values()) == 30 == m["n"] + sum(m["left_out"].values())
    assert d["left_out"]["final"] == d["left_out"]["open"] == 1
    assert abs(d["exponent"] - m["exponent"]) < 3 * d["stderr"]
    for c in rep.cycles:
        mc = next(x for x in rep.cycles_model if x["peak"] == c["peak"])
        assert abs(c["W"] - mc["W"]) < 5 * c["W_sigma"]


# --------------------------------------------------------------------------- rates
def test_peak_force_against_rate_protocol6():
    p = protocols.standard(6)
    t = np.arange(0, p.duration, 0.1)
    t = np.unique(np.concatenate([t, [s.t0 for s in p.steps]]))
    u = p.setpoint(t) * p.height
    F = models.sdves_force(t, u, models.preset("1a"), u_before=0.0)
    rows = peak_force_vs_rate(t, u, F, height=p.height)
    assert [r["strain_rate"] for r in rows] == pytest.approx(list(protocols.DEFAULT_P6_RATES),
                                                            rel=0.02)
    peaks = [r["peak_force"] for r in rows]
    assert all(b > a for a, b in zip(peaks, peaks[1:]))   # the model keeps growing
    assert peaks[0] == pytest.approx(float(F[t < 5000].max()), rel=1e-3)


# --------------------------------------------------------------------------- relaxation
def test_exponential_relaxation_recovered():
    t = np.linspace(100.0, 1100.0, 5001)
    F = 0.4 + 0.25 * np.exp(-(t - 100.0) / 137.0)
    fit = fit_exponential_relaxation(t, F)
    assert fit["tau"] == pytest.approx(137.0, rel=1e-5)
    assert fit["F_inf"] == pytest.approx(0.4, rel=1e-6)
    assert fit["A"] == pytest.approx(0.25, rel=1e-5)


@pytest.mark.parametrize("tau", [3.0, 25.0, 4000.0])
def test_exponential_relaxation_recovered_whatever_tau_against_the_grid_blocks(tau):
    """The log-grid runs on 500 block means (20 s each here): a τ of a fraction of a block,
    of about one block, or of a fraction of the hold is still recovered exactly (the block
    means of an exponential are an exponential of the same τ)."""
    t = np.linspace(0.0, 10_000.0, 200_001)
    F = 0.3 + 0.2 * np.exp(-t / tau)
    fit = fit_exponential_relaxation(t, F)
    assert fit["tau"] == pytest.approx(tau, rel=1e-5)
    assert fit["F_inf"] == pytest.approx(0.3, rel=1e-6) and not fit["at_grid_edge"]


def test_relaxation_reaches_the_elastic_force_after_one_window():
    par = models.preset("2d-6d")   # τ = 50 s
    t = np.linspace(0.0, 300.0, 30001)
    u = np.interp(t, [0.0, 20.0, 300.0], [0.0, 3e-4, 3e-4])
    F = models.sdves_force(t, u, par, u_before=0.0)
    holds = find_holds(t, u)
    assert len(holds) == 1 and t[holds[0][0]] == pytest.approx(20.0, abs=0.2)
    rows = relaxation_analysis(t, u, F, holds=holds)
    elastic = par.k * 3e-4 ** par.a
    assert rows[0]["F_end"] == pytest.approx(elastic, rel=1e-9)
    assert 0 < rows[0]["relaxed_fraction"] < 1
    assert rows[0]["t90"] < 50.0            # relaxed within one window
    assert rows[0]["tau"] < 50.0


def test_protocol1_hold_found_and_relaxes():
    t = np.arange(0, 3000, 0.5)
    u = np.interp(t, [0, 1000, 2000, 3000], [0, 0.03, 0.03, 0]) * 0.08815
    F = models.sdves_force(t, u, models.preset("1a"), u_before=0.0)
    rows = relaxation_analysis(t, u, F)
    assert len(rows) == 1
    r = rows[0]
    assert r["t_start"] == pytest.approx(1000, abs=5) and r["t_end"] == pytest.approx(2000, abs=5)
    assert r["F_start"] > r["F_end"] > 0


# --------------------------------------------------------------------------- tensile force
def test_minimum_force_flags_linear_models_not_noise():
    t = np.arange(0, 3000, 0.5)
    u = np.interp(t, [0, 1000, 2000, 3000], [0, 0.03, 0.03, 0]) * 0.08815
    F_sls = models.sls_force(t, u, 30.0, 40.0, 4e4)
    assert minimum_force(t, u, F_sls)["tensile"]
    F = models.sdves_force(t, u, models.preset("3c"), u_before=0.0)   # -26 µN at most
    false_alarms = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        Fn = F + 1e-3 * rng.standard_normal(F.shape)
        false_alarms += minimum_force(t, u, Fn)["tensile"]
    assert false_alarms <= 1
    res = minimum_force(t, u, F_sls)
    assert res["F_min"] < 0 and res["u_at_min"] >= 0


def test_tensile_test_corrects_for_the_tare_and_keeps_finding_a_real_pull():
    """A packing that cannot pull (the lab rig's PLM with its contact rule), seen through a
    load cell whose tare left −200 µN: with long rests at the contact point the data show the
    offset there and the test subtracts it — no pull; without the correction the offset
    alone reads as one. A model that does pull (SLS) is still flagged, with the same tare."""
    from models.plm import PLMParams, plm_force

    packing = PLMParams.power_law(a=4.0, k=2.73e9, b=0.8, u_c=2.6e-3, G=500.0, beta=0.6,
                                  theta_min=50.0, theta_max=1e5)
    t = np.arange(0.0, 6000.0, 0.5)
    u = np.interp(t, [0, 200, 1200, 1400, 6000], [0, 1, 1, 0, 0]) * 2.6e-3
    rng = np.random.default_rng(8)
    noise = 2e-4 * rng.standard_normal(t.shape)
    F = plm_force(t, u, packing, u_before=0.0, contact=True) - 2e-4 + noise
    res = minimum_force(t, u, F, tare_sd=1.4e-4)
    assert res["tare"]["used"] == "measured" and res["tare"]["samples"] > 9000
    assert res["tare"]["value"] == pytest.approx(-2e-4, abs=5 * res["tare"]["stderr"])
    assert not res["tensile"]
    uncorrected = minimum_force(t, u, F, threshold=res["threshold"])
    uncorrected_min = uncorrected["F_min_contact"] + uncorrected["tare"]["value"]
    assert uncorrected_min < res["threshold"]       # the offset alone would read as a pull
    pull = models.sls_force(t, u, 30.0, 40.0, 4e4) - 2e-4 + noise
    assert minimum_force(t, u, pull, tare_sd=1.4e-4)["tensile"]
    # no samples off the packing: the run's tare σ widens the threshold instead
    on = u > 0
    wide = minimum_force(t[on], u[on], F[on], tare_sd=1.4e-4)
    assert wide["tare"]["used"] == "run's tare σ" and wide["threshold"] < res["threshold"]


# --------------------------------------------------------------------------- decomposition
def test_decomposition_elastic_part_and_steps():
    par = models.preset("2d-6d")
    p = protocols.standard(7)
    t = np.arange(0, p.duration, 0.1) + 0.05
    F_imposed = p.setpoint(t) * 4e-6
    u = models.displacement_from_force(t, F_imposed, par)
    dec = decompose_force(t, u, par.as_dict(), F_measured=F_imposed, u_before=0.0)
    np.testing.assert_allclose(dec["elastic"], par.k * np.maximum(u, 0) ** par.a, rtol=1e-9,
                               atol=1e-15)
    np.testing.assert_allclose(dec["elastic"] + dec["viscous"], dec["total"], rtol=1e-12)
    # exact inverse: the model force of its own displacement is the imposed force
    assert dec["rms"] < 1e-9 * F_imposed.max()
    assert [s["direction"] for s in dec["steps"]] == ["up", "down"]
    # with a delayed (smoothed) strain, the model overshoots right after the step up
    u_lag = np.convolve(u, np.ones(5) / 5, mode="full")[: u.shape[0]]
    dec = decompose_force(t, u_lag, par.as_dict(), F_measured=F_imposed, u_before=0.0)
    up = dec["steps"][0]
    assert up["undershoot"] < 0 < up["overshoot"]
    assert abs(up["t_undershoot"] - up["t"]) < 1.0


def test_analyze_report_text():
    t = np.arange(0, 3000, 1.0)
    u = np.interp(t, [0, 1000, 2000, 3000], [0, 0.03, 0.03, 0]) * 0.08815
    par = models.preset("1a")
    F = models.sdves_force(t, u, par, u_before=0.0)
    rep = analyze(t, u, F, params=par.as_dict(), height=0.08815, name="p1")
    text = rep.report()
    for word in ("dissipation", "peak force", "relaxation", "minimum force", "elastic/viscous"):
        assert word in text
    d = rep.as_dict()
    assert "elastic" not in d["decomposition"] and d["cycles"][0]["W"] > 0


def test_stress_control_analysis_creep_and_steps():
    par = models.preset("2d-6d")
    p = protocols.standard(7)
    t = np.arange(-2.0, p.duration, 0.1) + 0.05
    F = p.setpoint(t) * 4e-6
    u = models.displacement_from_force(t, F, par)
    rep = analyze(t, u, F, params=par.as_dict(), u_before=0.0, control="stress")
    assert not rep.rates and not rep.relaxation        # strain-control analyses skipped
    assert len(rep.creep) == 2 and len(rep.creep_model) == 2
    loaded = rep.creep[0]
    assert loaded["F"] == pytest.approx(0.04) and loaded["u_end"] > loaded["u_start"] > 0
    assert loaded["tau"] == pytest.approx(rep.creep_model[0]["tau"], rel=1e-6)
    # the creep approaches the elastic displacement (F/k)^(1/a) within a few τ
    assert loaded["u_end"] == pytest.approx((0.04 / par.k) ** (1 / par.a), rel=1e-3)
    assert [s["direction"] for s in rep.decomposition["steps"]] == ["up", "down"]
    assert "creep under constant imposed force" in rep.report()
