"""Fitting (models.fit): recovery of known parameters from synthetic and simulated-rig traces,
honest standard errors, warnings, identifiability, the CLI sub-commands.

Independent references: strain paths of Protocols 1 and 4 written here from Table I with
np.interp (not through protocols/); the Kelvin–Voigt standard errors against the textbook
OLS formula s²(XᵀX)⁻¹ with a numpy design matrix; joint fits against separate fits.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import models
import protocols
from app.services.run_traces import trace_from_run
from core.geometry import displacement_from_log_strain, log_strain_from_displacement
from models.fit import (
    DEFAULT_U_C,
    FitError,
    FitResult,
    Trace,
    comparison_table,
    fit_model,
    fit_models,
    model_displacement,
    model_force,
    noise_sigma,
    parse_param_value,
)


# --------------------------------------------------------------------------- synthetic data
def p1_path(rate_hz: float, height: float = 0.08815):
    """Protocol 1 from Table I: 3e-5 /s to 3 %, hold 1000 s, back at 3e-5 /s (3000 s)."""
    t = np.arange(0.0, 3000.0 + 1e-9, 1.0 / rate_hz)
    eps = np.interp(t, [0.0, 1000.0, 2000.0, 3000.0], [0.0, 0.03, 0.03, 0.0])
    return t, eps * height


def p4_path(rate_hz: float, height: float = 0.0903, cycles: int = 10):
    """Protocol 4 from Table I: cycles 0 → 5.5 % → 0 at 2e-3 /s, no wait (27.5 s legs)."""
    leg = 0.055 / 2e-3
    knots_t = np.arange(2 * cycles + 1) * leg
    knots_e = np.array([0.0, 0.055] * cycles + [0.0])
    t = np.arange(0.0, knots_t[-1] + 1e-9, 1.0 / rate_hz)
    return t, np.interp(t, knots_t, knots_e) * height


def protocol_path(n: int, rate_hz: float):
    """(t, u, history mask) of a standard protocol from protocols.standard."""
    p = protocols.standard(n)
    t = np.arange(0.0, p.duration + 1e-9, 1.0 / rate_hz)
    return t, p.setpoint(t) * p.height, ~p.history_mask(t)


def noisy(F, seed, level=0.01):
    """F plus white noise of ``level`` × max|F|."""
    rng = np.random.default_rng(seed)
    return F + level * np.max(np.abs(F)) * rng.standard_normal(F.shape)


def sdves_trace(t, u, params, seed=0, mask=None, level=0.01, name=""):
    F = models.sdves_force(t, u, params, u_before=0.0)
    return Trace(t, u, noisy(F, seed, level), mask=mask, u_before=0.0, name=name)


def assert_recovered(res: FitResult, truth: dict, n_se: float = 3.0) -> None:
    for name in res.free:
        if name.startswith("offset"):
            continue
        se = res.stderr[name]
        assert se is not None and se > 0, (name, se)
        z = (res.params[name] - truth[name]) / se
        assert abs(z) <= n_se, f"{name}: fitted {res.params[name]:.6g}, true {truth[name]:.6g}, " \
                               f"{z:+.2f} standard errors (se {se:.3g})\n{res.report()}"


# --------------------------------------------------------------------------- recovery
def test_recover_protocol1_all_six_parameters():
    par = models.preset("1a")
    t, u = p1_path(10.0)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=3), fixed={"u_c": par.u_c})
    assert res.success and res.free == ["a", "k", "c", "tau", "w", "b"]
    assert_recovered(res, par.as_dict())
    assert res.stderr["tau"] / par.tau < 0.2 and res.stderr["a"] < 0.05
    assert not res.warnings, res.warnings
    assert abs(res.durbin_watson[0] - 2.0) < 0.1


def test_recover_protocol2_from_standard_plan():
    par = models.preset("2b")
    t, u, mask = protocol_path(2, 0.5)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=5, mask=mask), fixed={"u_c": par.u_c})
    assert_recovered(res, par.as_dict())
    assert res.n == t.shape[0]


@pytest.mark.parametrize("preset_name", ["3c", "1a-alt"])
def test_recover_protocol4_with_paper_tau_w(preset_name):
    # P4 lasts 550 s < τ = 1500 s: τ and w are not separately identifiable (see
    # test_unidentifiable_tau_w_is_flagged); fix them as the paper does (τ = 1500 s, w = 6)
    par = models.preset(preset_name)
    t, u = p4_path(20.0)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=1),
                    fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    assert_recovered(res, par.as_dict())
    assert res.free == ["a", "k", "c", "b"]


def test_recover_protocol5_history_cycles_masked():
    par = models.preset("2b")
    t, u, mask = protocol_path(5, 20.0)
    assert 0 < (~mask).sum() < mask.size  # the preparatory cycles are history-only
    tr = sdves_trace(t, u, par, seed=2, mask=mask)
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    assert res.n == int(mask.sum())
    assert_recovered(res, par.as_dict())
    # the masked samples still build the memory: dropping them from the trace changes the fit
    keep = mask.copy()
    cut = Trace(t[keep], u[keep], tr.F[keep], u_before=float(u[keep][0]))
    res_cut = fit_model("sdves", cut, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    assert res_cut.rss > res.rss * 1.02


def test_unidentifiable_tau_w_is_flagged():
    par = models.preset("3c")
    t, u = p4_path(20.0)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=0), fixed={"u_c": par.u_c})
    text = " ".join(res.warnings)
    assert "degenerate" in text or "nonlinear" in text or "ill-conditioned" in text, res.report()


def _rig_config(preset_name: str, height: float) -> dict:
    from rigs import load_rig_config

    cfg = load_rig_config("sim-3d")[0]
    cfg = {**cfg, "sim": {**cfg["sim"], "params": preset_name, "height": height}}
    # start with the plate at the contact position: the model core carries negative u (plate
    # above the packing) in its memory, and the approach happens before the recording starts,
    # so a fit of the recorded part cannot reproduce it (reported to the lead)
    cfg["experiment"] = {**cfg["experiment"], "start_position": cfg["sim"]["contact_position"]}
    cfg["devices"] = {**cfg["devices"],
                      "stage": {**cfg["devices"]["stage"],
                                "start_position": cfg["sim"]["contact_position"],
                                "reference_position": cfg["sim"]["contact_position"]}}
    return cfg


def run_on_sim_rig(tmp_path, number: int, preset_name: str, seed: int, rate: float = 100.0):
    from protocols.engine import Runner, RunOptions
    from rigs import build_rig

    proto = protocols.standard(number)
    rig = build_rig(_rig_config(preset_name, proto.height), seed=seed,
                    overrides={"force": {"rate": rate, "block_size": max(1, int(rate / 10))}})
    out = tmp_path / f"p{number}-{preset_name}-{seed}"
    res = Runner(rig, proto, RunOptions(out_dir=out, seed=seed)).run()
    rig.close()
    assert res.status == "completed", res.reason
    return out


def test_recover_protocol4_through_simulated_rig(tmp_path):
    par = models.preset("3c")
    out = run_on_sim_rig(tmp_path, 4, "3c", seed=4)
    tr = trace_from_run(out)
    assert tr.meta["height"] == pytest.approx(0.0903)
    tr.F = noisy(tr.F, 11)  # 1 % noise on top of the simulated load cell
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0},
                    offsets=True)
    assert_recovered(res, par.as_dict())
    assert res.offsets and abs(res.offsets[0]["value"]) < 1e-3  # tare error, well below 1 mN


# --------------------------------------------------------------------------- classic models
def test_kelvin_voigt_noise_free_exact_and_ols_standard_errors():
    t, u = p1_path(5.0)
    F = models.kv_force(t, u, 60.0, 4000.0)
    res = fit_model("kv", (t, u, F))
    assert res.params["k"] == pytest.approx(60.0, rel=1e-7)
    assert res.params["c"] == pytest.approx(4000.0, rel=1e-7)
    # with noise: the standard errors equal the OLS formula s²(XᵀX)⁻¹ for X = [u, u̇]
    Fn = noisy(F, 7)
    res = fit_model("kv", (t, u, Fn))
    v = np.concatenate([[0.0], np.diff(u) / np.diff(t)])
    X = np.column_stack([u, v])
    beta, *_ = np.linalg.lstsq(X, Fn, rcond=None)
    r = Fn - X @ beta
    s2 = r @ r / (len(Fn) - 2)
    se = np.sqrt(np.diag(s2 * np.linalg.inv(X.T @ X)))
    assert res.params["k"] == pytest.approx(beta[0], rel=1e-6)
    assert res.params["c"] == pytest.approx(beta[1], rel=1e-6)
    assert res.stderr["k"] == pytest.approx(se[0], rel=1e-4)
    assert res.stderr["c"] == pytest.approx(se[1], rel=1e-4)


def test_maxwell_and_sls_recover_their_own_data():
    t, u = p4_path(10.0)
    Fm = noisy(models.maxwell_force(t, u, 300.0, 6000.0), 1)
    res = fit_model("maxwell", (t, u, Fm))
    assert_recovered(res, {"k": 300.0, "c": 6000.0})
    assert res.derived["tau_M"]["value"] == pytest.approx(20.0, rel=0.05)
    Fs = noisy(models.sls_force(t, u, 100.0, 300.0, 6000.0), 2)
    res = fit_model("sls", (t, u, Fs))
    assert_recovered(res, {"k_s": 100.0, "k_m": 300.0, "c_m": 6000.0})


def test_model_comparison_prefers_the_generating_model():
    par = models.preset("1a")
    t, u = p1_path(2.0)
    results = fit_models(["sdves", "kv", "maxwell", "sls"], sdves_trace(t, u, par, seed=9),
                         fixed={"u_c": par.u_c})
    best = min(results.values(), key=lambda r: r.aic)
    assert best.model == "sdves"
    assert min(results.values(), key=lambda r: r.bic).model == "sdves"
    for name in ("kv", "maxwell", "sls"):
        assert any("correlated residuals" in w for w in results[name].warnings)
    table = comparison_table(results)
    assert table.splitlines()[2].startswith("sdves")
    t4, u4 = p4_path(10.0)
    sls_data = (t4, u4, noisy(models.sls_force(t4, u4, 100.0, 300.0, 6000.0), 3))
    results = fit_models(["kv", "maxwell", "sls"], sls_data)
    assert min(results.values(), key=lambda r: r.aic).model == "sls"


# --------------------------------------------------------------------------- joint fits
def test_joint_fit_shares_one_parameter_set():
    par = models.preset("1a-alt")
    t1, u1 = p1_path(2.0)
    t4, u4 = p4_path(10.0, height=0.08815)
    tr1 = sdves_trace(t1, u1, par, seed=1, name="p1")
    tr4 = sdves_trace(t4, u4, par, seed=2, name="p4")
    fixed = {"u_c": par.u_c}
    joint = fit_model("sdves", [tr1, tr4], fixed=fixed)
    assert joint.n == tr1.n + tr4.n and len(joint.traces) == 2
    assert_recovered(joint, par.as_dict())
    # the same data from two different parameter sets: one set fits worse than two
    other = models.preset("2b")
    tr4b = sdves_trace(t4, u4, other, seed=2, name="p4-2b")
    sep = [fit_model("sdves", tr, fixed=fixed) for tr in (tr1, tr4b)]
    mixed = fit_model("sdves", [tr1, tr4b], fixed=fixed)
    assert mixed.rss > 1.5 * sum(r.rss for r in sep)
    assert sum(r.aic for r in sep) < mixed.aic


def test_joint_fit_of_identical_copies_halves_variance():
    par = models.preset("1a")
    t, u = p1_path(2.0)
    tr = sdves_trace(t, u, par, seed=4)
    single = fit_model("sdves", tr, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    double = fit_model("sdves", [tr, tr], fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    for name in single.free:
        assert double.params[name] == pytest.approx(single.params[name], rel=1e-6)
        assert double.stderr[name] == pytest.approx(single.stderr[name] / math.sqrt(2),
                                                    rel=1e-3)


# --------------------------------------------------------------------------- stress control
def _p7_trace(seed: int, target: str):
    par = models.preset("2d-6d")
    p = protocols.standard(7)
    t = np.arange(0.0, p.duration, 1.0 / p.frame_rate) + 0.05
    F = p.setpoint(t) * 4e-6                      # pressure × effective area
    u = model_displacement(par.as_dict(), t, F)
    eps = log_strain_from_displacement(u, 8e-3)
    eps_n = noisy(eps, seed)                      # 1 % noise on the measured strain
    return par, Trace(t, displacement_from_log_strain(eps_n, 8e-3), F, target=target,
                      u_before=0.0)


def test_stress_control_fit_in_strain_through_the_inverse():
    par, tr = _p7_trace(seed=1, target="strain")
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c})
    assert res.traces[0]["target"] == "strain"
    assert_recovered(res, par.as_dict())
    assert res.rms_per_trace[0] < 1e-5  # m
    with pytest.raises(FitError, match="inverse"):
        fit_model("kv", tr)


def test_stress_control_fit_in_force_is_biased_by_strain_noise():
    # errors in variables: with the noise in the measured strain, the force fit (the
    # paper's consistency check) is biased while the strain fit is not
    par, tr = _p7_trace(seed=1, target="force")
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c})
    z = abs(res.params["b"] - par.b) / res.stderr["b"]
    assert z > 5


def test_mixed_targets_are_weighted_by_noise():
    par, tr_s = _p7_trace(seed=2, target="strain")
    _, tr_f = _p7_trace(seed=3, target="force")
    res = fit_model("sdves", [tr_s, tr_f], fixed={"u_c": par.u_c})
    assert res.weighting == "noise"
    assert all(t["sigma"] > 0 for t in res.traces)


# --------------------------------------------------------------------------- identifiability
def test_u_c_is_fixed_and_only_c_eff_is_identified():
    par = models.preset("2b")
    t, u = p1_path(2.0)
    tr = sdves_trace(t, u, par, seed=6)
    r1 = fit_model("sdves", tr)
    assert r1.fixed["u_c"] == DEFAULT_U_C and "u_c" not in r1.free
    assert any("u_c fixed" in n and "identifiable" in n for n in r1.notes)
    r2 = fit_model("sdves", tr, fixed={"u_c": 5e-3})
    assert r1.derived["c_eff"]["value"] == pytest.approx(r2.derived["c_eff"]["value"],
                                                        rel=1e-4)
    assert r1.params["c"] / r2.params["c"] == pytest.approx(
        (DEFAULT_U_C / 5e-3) ** r1.params["b"], rel=1e-4)
    assert r1.rss == pytest.approx(r2.rss, rel=1e-8)
    assert_recovered(r2, {**par.as_dict(), "c": par.c * (5e-3 / par.u_c) ** par.b})
    with pytest.raises(FitError, match="u_c"):
        fit_model("sdves", tr, bounds={"u_c": (1e-3, 1e-2)})


# --------------------------------------------------------------------------- warnings
def test_parameter_at_bound_is_warned():
    par = models.preset("1a")
    t, u = p1_path(2.0)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=1), fixed={"u_c": par.u_c},
                    bounds={"tau": (100.0, 800.0)})
    assert res.params["tau"] == pytest.approx(800.0, rel=1e-3)
    assert any("tau" in w and "upper bound" in w for w in res.warnings)


def test_purely_elastic_data_warn_about_the_viscous_parameters():
    t, u = p4_path(10.0)
    F = noisy(models.preset("3c").k * np.maximum(u, 0) ** 2.5, 0)
    res = fit_model("sdves", (t, u, F), fixed={"u_c": 5.3e-3})
    assert res.warnings  # c, τ, w, b are not determined by an elastic trace
    assert res.params["a"] == pytest.approx(2.5, abs=0.02)


def test_offsets_recover_a_tare_error():
    par = models.preset("1a")
    t, u = p1_path(5.0)
    tr = sdves_trace(t, u, par, seed=8)
    tr.F = tr.F - 2e-3
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0},
                    offsets=True)
    off = res.offsets[0]
    assert abs(off["value"] + 2e-3) < 3 * off["stderr"]
    assert_recovered(res, par.as_dict())
    plain = fit_model("sdves", tr, fixed={"u_c": par.u_c, "tau": 1500.0, "w": 6.0})
    assert plain.aic > res.aic


# --------------------------------------------------------------------------- mechanics
def test_multistart_is_seeded_and_never_worse():
    par = models.preset("2b")
    t, u = p1_path(1.0)
    tr = sdves_trace(t, u, par, seed=2)
    a = fit_model("sdves", tr, multistart=3, seed=5)
    b = fit_model("sdves", tr, multistart=3, seed=5)
    single = fit_model("sdves", tr)
    assert a.params == b.params and len(a.starts) == 4
    assert a.rss <= single.rss * (1 + 1e-9)


def test_p0_and_fixed_values_are_respected():
    par = models.preset("1a")
    t, u = p1_path(2.0)
    tr = sdves_trace(t, u, par, seed=3)
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c, "b": 2.0, "w": 6.0},
                    p0={"tau": 1000.0, "a": 3.5})
    assert res.params["b"] == 2.0 and res.params["w"] == 6.0
    assert set(res.free) == {"a", "k", "c", "tau"}
    assert_recovered(res, par.as_dict())


def test_json_round_trip_and_report():
    par = models.preset("1a")
    t, u = p1_path(1.0)
    res = fit_model("sdves", sdves_trace(t, u, par, seed=1), fixed={"u_c": par.u_c})
    text = res.to_json()
    data = json.loads(text)
    assert data["params"]["a"] == pytest.approx(res.params["a"])
    back = FitResult.from_json(text)
    assert back.params == res.params and back.stderr == res.stderr
    assert back.free == res.free and back.aic == pytest.approx(res.aic)
    report = res.report()
    for word in ("tau", "u_c", "(fixed)", "AIC", "Durbin", "c_eff"):
        assert word in report


def test_model_force_matches_the_model_functions():
    t, u = p4_path(5.0)
    uu = u - 1e-4   # partly negative: the classic models see max(u, 0)
    assert np.array_equal(model_force("kv", {"k": 2.0, "c": 3.0}, t, uu),
                          models.kv_force(t, np.maximum(uu, 0), 2.0, 3.0))
    p = models.preset("1a")
    assert np.array_equal(model_force("sdves", p.as_dict(), t, uu, u_before=0.0),
                          models.sdves_force(t, uu, p, u_before=0.0))


def test_noise_sigma_estimates_white_noise():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 100, 20001)
    y = np.sin(t / 10) + 0.01 * rng.standard_normal(t.shape)
    assert noise_sigma(y) == pytest.approx(0.01, rel=0.05)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 63, 64, 65, 1000])
def test_noise_sigma_median_is_np_median_to_the_bit(n):
    """noise_sigma's own median equals np.median exactly: odd and even counts, ties
    (quantised data), a NaN anywhere, ±inf."""
    from models.fitting.traces import median_1d

    rng = np.random.default_rng(n)
    cases = [rng.standard_normal(n), np.round(3 * rng.standard_normal(n)) / 3, np.ones(n)]
    with_nan = rng.standard_normal(n)
    with_nan[rng.integers(n)] = np.nan
    with_inf = rng.standard_normal(n)
    with_inf[0], with_inf[-1] = np.inf, -np.inf
    with np.errstate(invalid="ignore"):   # inf + -inf in the middle of two: NaN, both ways
        for x in [*cases, with_nan, with_inf]:
            np.testing.assert_array_equal(median_1d(x), np.median(x))


def test_bad_input_raises_clear_errors():
    t, u = p4_path(2.0)
    F = models.kv_force(t, u, 1.0, 1.0)
    with pytest.raises(FitError, match="unknown model"):
        fit_model("burgers", (t, u, F))
    with pytest.raises(FitError, match="unknown parameter"):
        fit_model("kv", (t, u, F), fixed={"tau": 3.0})
    with pytest.raises(FitError, match="length mismatch"):
        fit_model("kv", (t, u[:-1], F))
    with pytest.raises(FitError, match="finite"):
        fit_model("kv", (t, np.where(t > 5, np.nan, u), F))
    with pytest.raises(FitError, match="no traces"):
        fit_model("kv", [])
    with pytest.raises(FitError, match="every parameter is fixed"):
        fit_model("kv", (t, u, F), fixed={"k": 1.0, "c": 1.0})
    with pytest.raises(FitError, match="nothing to fit"):
        fit_model("kv", (t, -np.abs(u), F))
    with pytest.raises(FitError, match="both fixed and bounded"):
        fit_model("kv", (t, u, F), fixed={"k": 1.0}, bounds={"k": (0.1, 2.0)})
    with pytest.raises(FitError, match="lower"):
        fit_model("sdves", (t, u, F), bounds={"a": (3.0, 2.0)})
    with pytest.raises(FitError, match="target"):
        fit_model("sdves", (t, u, F), target="stress")


def test_parse_param_value():
    assert parse_param_value("u_c", "2.6mm") == pytest.approx(2.6e-3)
    assert parse_param_value("u_c", "150 um") == pytest.approx(1.5e-4)
    assert parse_param_value("u_c", "0.0026") == pytest.approx(2.6e-3)
    assert parse_param_value("tau", "25 min") == pytest.approx(1500.0)
    assert parse_param_value("k", "2.73G") == pytest.approx(2.73e9)
    assert parse_param_value("c", "50k") == pytest.approx(5e4)
    assert parse_param_value("w", "-4") == -4.0
    for name, text in (("u_c", "2.6 parsec"), ("a", "3 mm"), ("tau", "abc"), ("zeta", "1")):
        with pytest.raises(FitError):
            parse_param_value(name, text)


# --------------------------------------------------------------------------- CLI
def _write_strain_run(folder, seed=0, preset_name="1a"):
    """A run folder as the recorder writes it (Protocol 1 at 5 Hz, SDVES + 1 % noise)."""
    from protocols.engine import STRAIN_COLUMNS
    from rundata.recorder import Recorder

    par = models.preset(preset_name)
    height = 0.08815
    t, u = p1_path(5.0, height)
    F = noisy(models.sdves_force(t, u, par, u_before=0.0), seed)
    rec = Recorder(folder, STRAIN_COLUMNS,
                   {"protocol": {"name": "p1", "control": "strain", "height": height,
                                 "params": {"number": 1, "height": height}},
                    "rig": {"name": "synthetic", "config": {}}, "model": par.as_dict()})
    eps = u / height
    values = {"time": t, "setpoint_strain": eps, "setpoint_position": 0.02 + u,
              "position": 0.02 + u, "strain": eps, "force": F, "force_raw": F / 2,
              "model_force": F}
    rec.append(np.column_stack([values.get(name, np.zeros_like(t))
                                for name, _ in STRAIN_COLUMNS]))
    rec.finish("completed", contact_position=0.02)
    return folder


def test_cli_fit_writes_report_json_and_png(tmp_path, capsys):
    from app.cli import main

    run = _write_strain_run(tmp_path / "run1")
    code = main(["fit", str(run), "--model", "all", "--fix", "u_c=2.6mm", "--fix", "tau=1500s"])
    out = capsys.readouterr().out
    assert code == 0
    assert "model sdves" in out and "ΔAIC" in out and "(fixed)" in out
    data = json.loads((run / "fit.json").read_text())
    assert set(data["models"]) == {"sdves", "plm", "kv", "maxwell", "sls"}
    assert data["models"]["sdves"]["params"]["tau"] == 1500.0
    assert data["models"]["sdves"]["params"]["u_c"] == pytest.approx(2.6e-3)
    assert (run / "fit.png").stat().st_size > 10_000
    # the analysis reads the fit back
    code = main(["analyze", str(run)])
    out = capsys.readouterr().out
    assert code == 0 and "SDVES fit from" in out and "relaxation" in out
    assert (run / "analysis.png").exists()
    assert json.loads((run / "analysis.json").read_text())["relaxation"]


def test_cli_joint_fit_and_out_folder(tmp_path, capsys):
    from app.cli import main

    r1 = _write_strain_run(tmp_path / "a", seed=1)
    r2 = _write_strain_run(tmp_path / "b", seed=2)
    out = tmp_path / "fits"
    code = main(["fit", str(r1), str(r2), "--model", "sdves", "--joint", "--out", str(out),
                 "--no-figure"])
    assert code == 0
    data = json.loads((out / "fit_joint.json").read_text())
    assert len(data["runs"]) == 2
    assert data["models"]["sdves"]["n"] == 2 * 15001
    assert "joint" in capsys.readouterr().out


def test_cli_bad_input_exits_2(tmp_path, capsys):
    from app.cli import main

    run = _write_strain_run(tmp_path / "run")
    assert main(["fit", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["fit", str(run), "--fix", "u_c=2.6parsec"]) == 2
    assert "unknown unit" in capsys.readouterr().err
    assert main(["fit", str(run), "--fix", "u_c"]) == 2
    assert main(["fit", str(run), "--model", "kv", "--fix", "tau=3s"]) == 2
    assert "not a parameter" in capsys.readouterr().err
    assert main(["analyze", str(tmp_path / "missing")]) == 2
    assert main(["analyze", str(run), "--preset", "nope"]) == 2
    assert main(["fit", str(run), "--model", "burgers"]) == 2


def test_trace_from_stress_run(tmp_path):
    from protocols.engine import STRESS_COLUMNS
    from rundata.recorder import Recorder

    par, tr = _p7_trace(seed=0, target="strain")
    eps = log_strain_from_displacement(tr.u, 8e-3)
    P = tr.F / 4e-6
    rec = Recorder(tmp_path / "s", STRESS_COLUMNS,
                   {"protocol": {"name": "p7", "control": "stress", "params": {"number": 7}},
                    "rig": {"name": "sim-2d", "config": {"sim": {"length": 8e-3}}}})
    values = {"time": tr.t, "setpoint_pressure": P, "pressure": P, "strain": eps,
              "force": tr.F, "model_strain": eps, "model_force": tr.F}
    rec.append(np.column_stack([values.get(name, np.zeros_like(tr.t))
                                for name, _ in STRESS_COLUMNS]))
    rec.finish("completed")
    back = trace_from_run(tmp_path / "s", target="strain")
    assert back.target == "strain" and back.u_before == 0.0
    np.testing.assert_allclose(back.u, tr.u, rtol=1e-12, atol=1e-15)
    res = fit_model("sdves", back, fixed={"u_c": par.u_c})
    assert_recovered(res, par.as_dict())


# --------------------------------------------------------------------------- honesty
@pytest.mark.slow
@pytest.mark.parametrize("case", ["p1-1a-all", "p4-3c-paper"])
def test_standard_error_coverage_over_seeds(case):
    """Coverage of the Jacobian standard errors over 24 noise seeds: |z| < 1 in about 68 %,
    |z| < 2 in about 95 %, mean z² about 1, for every fitted parameter."""
    n_seeds = 24
    if case == "p1-1a-all":
        par, (t, u), fixed = models.preset("1a"), p1_path(20.0), {}
    else:
        par, (t, u), fixed = models.preset("3c"), p4_path(20.0), {"tau": 1500.0, "w": 6.0}
    F = models.sdves_force(t, u, par, u_before=0.0)
    zs = []
    for seed in range(n_seeds):
        tr = Trace(t, u, noisy(F, 100 + seed), u_before=0.0)
        res = fit_model("sdves", tr, fixed={"u_c": par.u_c, **fixed})
        zs.append([(res.params[n] - getattr(par, n)) / res.stderr[n] for n in res.free])
    z = np.array(zs)
    within1 = (np.abs(z) < 1).mean(axis=0)
    within2 = (np.abs(z) < 2).mean(axis=0)
    # binomial tolerances for 24 seeds (about ±2.5 σ)
    assert np.all(within1 >= 0.42) and np.all(within1 <= 0.92), within1
    assert np.all(within2 >= 0.83), within2
    assert np.all((z ** 2).mean(axis=0) < 2.0), (z ** 2).mean(axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("number, preset_name, rate", [(1, "1a", 100.0), (2, "2b", 2.0)])
def test_recover_protocol1_and_2_through_simulated_rig(tmp_path, number, preset_name, rate):
    par = models.preset(preset_name)
    out = run_on_sim_rig(tmp_path, number, preset_name, seed=3, rate=rate)
    tr = trace_from_run(out)
    tr.F = noisy(tr.F, 12)
    res = fit_model("sdves", tr, fixed={"u_c": par.u_c}, offsets=True)
    assert_recovered(res, par.as_dict())


def test_recover_protocol7_through_simulated_2d_rig_in_strain(tmp_path):
    """Stress control on sim-2d (pressure controller with 150 ms response, 2 Pa noise; strain
    camera at 10 Hz) plus 1 % strain noise: the strain fit through the inverse recovers the
    packing's parameters. The pressure noise around the zero setpoint would make the inverse
    detach at random; the force floor (5 σ̂) removes it."""
    from protocols.engine import Runner, RunOptions
    from rigs import build_rig

    par = models.preset("2d-6d")
    rig = build_rig("sim-2d", seed=2)
    out = tmp_path / "p7"
    res = Runner(rig, protocols.standard(7), RunOptions(out_dir=out, seed=2)).run()
    rig.close()
    assert res.status == "completed", res.reason
    tr = trace_from_run(out, target="strain")
    eps = log_strain_from_displacement(tr.u, tr.meta["length"])
    tr.u = displacement_from_log_strain(noisy(eps, 21), tr.meta["length"])
    fit = fit_model("sdves", tr, fixed={"u_c": par.u_c})
    assert fit.traces[0]["force_floor"] > 0
    assert_recovered(fit, par.as_dict())
    no_floor = Trace(tr.t, tr.u, tr.F, target="strain", u_before=0.0, force_floor=0.0)
    biased = fit_model("sdves", no_floor, fixed={"u_c": par.u_c})
    assert biased.rss > 1.2 * fit.rss
