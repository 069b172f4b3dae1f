"""The lab-like virtual rigs (sim-3d-lab, sim-2d-lab): measured with softrig's own tools on
their own runs they show the paper's qualitative findings, which the SDVES rigs cannot
(docs/lab-rigs.md has the figures):

* one SDVES parameter set does not serve Protocols 1, 4 and 5: the fit of the others
  predicts each one far worse than its own fit (leave-one-protocol-out, in noise σ); the
  sets fitted separately differ by many nominal standard errors;
* Protocol 6: the peak force grows at the slow rates and flattens at the fast ones (the
  paper's experiment), while SDVES fitted on the slowest rate over-predicts the fastest;
* the Protocol 5 loop energy follows a power law over the closed in-contact loops, with
  another exponent than SDVES fitted to the same run gives;
* under stress control (Protocol 7) the SDVES force computed from the measured strain, with
  parameters fitted on Protocol 8, over/undershoots the imposed force at the steps.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import models
import protocols
from app.services.run_traces import trace_from_run
from models import analysis
from models.fit import fit_model
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from tests.doc_quotes import assert_quoted

pytestmark = pytest.mark.slow  # whole protocols (Protocol 6: 8.8 h of rig time); CI runs them

#: 10 Hz force sampling in 5 s blocks keeps the long protocols quick; the findings do not
#: depend on it (the fastest Protocol 6 ramp still holds 18 samples).
FAST_3D = {"force": {"rate": 10.0, "block_size": 50}}


def _run(tmp_path_factory, rig_name: str, number: int):
    overrides = FAST_3D if rig_name == "sim-3d-lab" else None
    rig = build_rig(rig_name, seed=7, overrides=overrides)
    out = tmp_path_factory.mktemp(f"{rig_name}-p{number}") / "run"
    result = Runner(rig, protocols.standard(number), RunOptions(out_dir=out)).run()
    assert result.status == "completed", result.reason
    return out


@pytest.fixture(scope="module")
def lab_runs(tmp_path_factory):
    cache: dict = {}

    def get(rig_name: str, number: int):
        key = (rig_name, number)
        if key not in cache:
            cache[key] = _run(tmp_path_factory, rig_name, number)
        return cache[key]
    return get


def test_one_sdves_set_does_not_serve_protocols_1_4_and_5(lab_runs):
    from app.services.fit_validation import joint_calibration

    traces = [trace_from_run(lab_runs("sim-3d-lab", n)) for n in (1, 4, 5)]
    fits = [fit_model("sdves", tr, offsets=True) for tr in traces]
    for a, b in ((0, 1), (0, 2), (1, 2)):   # the separate sets, in nominal standard errors
        z = [abs(fits[a].params[p] - fits[b].params[p])
             / math.hypot(fits[a].stderr_nominal[p], fits[b].stderr_nominal[p])
             for p in ("a", "k", "b")]
        assert max(z) > 3, (a, b, z)
    joint = fit_model("sdves", traces, offsets=True)
    crit = joint_calibration(joint, traces, "sdves", {"offsets": True})["criterion"]
    assert crit["serves"] is False
    assert min(r["excess_cv_sigma"] for r in crit["per_protocol"]) > 5
    # the figures docs/lab-rigs.md quotes
    for p in ("a", "b"):
        assert_quoted("lab-rigs.md", f"{p} = " + ", ".join(
            f"{f.params[p]:.3f} ± {f.stderr[p]:.3f}" for f in fits))
    assert_quoted("lab-rigs.md", "k = " + ", ".join(
        f"{f.params['k'] / 1e9:.2f}e9 ± {f.stderr['k'] / 1e9:.2f}e9" for f in fits) + " N/m^a")
    factors = [f.se_inflation["factor"][0] for f in fits]
    assert_quoted("lab-rigs.md", "(" + ", ".join(f"×{x:.1f}" if x < 10 else f"×{x:.0f}"
                                                for x in factors) + " over the nominal ones)")
    pairs = ((0, 1), (0, 2), (1, 2))

    def z(p: str, se: str) -> list[float]:
        return [abs(fits[a].params[p] - fits[b].params[p])
                / math.hypot(getattr(fits[a], se)[p], getattr(fits[b], se)[p]) for a, b in pairs]
    inflated = [x for p in ("a", "k", "b") for x in z(p, "stderr")]
    nominal = {p: max(z(p, "stderr_nominal")) for p in ("a", "k", "b")}
    assert_quoted("lab-rigs.md", f"the sets differ by {min(inflated):.1f}–{max(inflated):.1f}; "
                                 f"in the nominal ones by up to {nominal['a']:.0f} (a), "
                                 f"{nominal['k']:.0f} (k), {nominal['b']:.0f} (b)")
    cv = [f"{r['excess_cv_sigma']:.1f}" for r in crit["per_protocol"]]      # P1, P4, P5
    joint_ = [f"{r['excess_joint_sigma']:.1f}" for r in crit["per_protocol"]]
    assert_quoted("lab-rigs.md", f"an excess of {cv[0]} σ (P1), {cv[1]} σ (P4) and {cv[2]} σ "
                                 f"(P5)")
    assert_quoted("lab-rigs.md", f"(the joint fit of all three: {joint_[0]} σ, {joint_[1]} σ, "
                                 f"{joint_[2]} σ)")
    assert_quoted("model.md", f"(P1, P4 and P5 of seed 7: {cv[0]} σ, {cv[1]} σ, {cv[2]} σ; "
                              f"docs/lab-rigs.md)")


def _peaks(t, u, F, height):
    rows = analysis.peak_force_vs_rate(t, u, F, height=height)
    return (np.array([r["peak_force"] for r in rows]),
            np.array([r["local_slope"] for r in rows]))


def test_protocol_6_peaks_grow_at_slow_rates_and_flatten_at_fast_ones(lab_runs):
    """The paper's experimental finding (its Fig. 5f): the local log-slope of the peak force
    is at least about 0.06 at the two slowest rates and at most about 0.03 at the two
    fastest; SDVES fitted on the slowest rate's run (the paper's way: a fit of Protocol 1)
    keeps growing and over-predicts the fastest peaks."""
    proto = protocols.standard(6)
    tr = trace_from_run(lab_runs("sim-3d-lab", 6))
    peak, slope = _peaks(tr.t, tr.u, tr.F, proto.height)
    # growing through the slow rates; at the fast ones flat to within 0.5 % of the peak (one
    # sample at 10 S/s is 0.1 s of a 1.8 s ramp: the sampled peak resolves no better)
    assert peak.shape == (7,) and np.all(np.diff(peak)[:4] > 0)
    assert np.all(np.diff(peak)[4:] > -0.005 * peak[-1])
    assert np.all(slope[:2] >= 0.06) and np.all(slope[-2:] <= 0.03)
    first_run_end = proto.segment_times()[1][0]
    fit = fit_model("sdves", dataclasses.replace(tr, mask=tr.t < first_run_end), offsets=True)
    model = models.sdves_force(tr.t, tr.u, models.SDVESParams(**fit.params),
                               u_before=tr.u_before) + fit.offsets[0]["value"]
    model_peak, _ = _peaks(tr.t, tr.u, model, proto.height)
    assert model_peak[0] == pytest.approx(peak[0], rel=0.03)      # fitted there
    assert np.all(model_peak[-2:] > 1.05 * peak[-2:])
    # the figures docs/lab-rigs.md quotes
    assert_quoted("lab-rigs.md", "rate: " + ", ".join(f"{x:.3f}" for x in peak)
                  + " N over the 7 Table I rates")
    assert_quoted("lab-rigs.md", "ln ε̇) " + ", ".join(f"{round(x, 3) + 0.0:.3f}" for x in slope)
                  + f" — at least {min(slope[:2]):.3f} at the two slowest rates, at most "
                  f"{max(slope[-2:]):.3f} at the two fastest")
    assert_quoted("lab-rigs.md", f"predicts {model_peak[0]:.3f} N there and keeps growing: "
                                 f"{model_peak[-1]:.3f} N at the fastest, "
                                 f"{100 * (model_peak[-1] / peak[-1] - 1):.0f} % above")


def test_protocol_5_loop_energy_power_law_and_sdves_fitted_to_it(lab_runs):
    """Over the closed in-contact loops (the small loops the slowly recovering packing has
    left are out of contact) the loop energy is a power law of the maximum strain, over the
    range reported; SDVES fitted to the same run gives a steeper one."""
    tr = trace_from_run(lab_runs("sim-3d-lab", 5))
    fit = fit_model("sdves", tr, offsets=True)
    rep = analysis.analyze(tr.t, tr.u, tr.F, params=fit.params, height=tr.meta["height"],
                           mask=tr.mask, u_before=tr.u_before)
    data, sdves = rep.power_law, rep.power_law_model
    assert data["n"] >= 10 and data["left_out"].get("contact", 0) >= 5
    assert 0.025 < data["range"][0] < data["range"][1] <= 0.055
    assert 4.0 <= data["exponent"] <= 6.0
    assert sdves["exponent"] - data["exponent"] > 2 * math.hypot(data["stderr"],
                                                                 sdves["stderr"])
    assert "closed in-contact loop(s), strain_max" in rep.report()
    # the figures docs/lab-rigs.md quotes
    lo, hi = (100 * x for x in data["range"])
    assert_quoted("lab-rigs.md", f"α = {data['exponent']:.2f} ± {data['stderr']:.2f} over "
                                 f"{data['n']} loops of ε_max {lo:.1f}–{hi:.1f} %")
    assert_quoted("lab-rigs.md", f"gives α = {sdves['exponent']:.2f} ± {sdves['stderr']:.2f}")


def test_protocol_7_model_force_over_and_undershoots(lab_runs):
    """SDVES fitted on the rig's Protocol 8 (u_c, τ, w held at the paper's 2D values, Table II
    2d-6d), evaluated on Protocol 7's measured strain: ≥ 5 % beyond the imposed force after
    the compression step and below zero after the release."""
    p2d = models.preset("2d-6d")
    fit = fit_model("sdves", trace_from_run(lab_runs("sim-2d-lab", 8)),
                    fixed={"tau": p2d.tau, "w": p2d.w})
    assert fit.params["u_c"] == p2d.u_c     # the rig's own u_c by default
    trace = trace_from_run(lab_runs("sim-2d-lab", 7))
    model = models.sdves_force(trace.t, trace.u, models.SDVESParams(**fit.params), u_before=0.0)
    step = float(np.median(trace.F[(trace.t > 60) & (trace.t < 180)]))
    after_on = (trace.t > 0) & (trace.t < 60)
    after_off = (trace.t > 180) & (trace.t < 240)
    assert (model[after_on].max() - step) / step >= 0.05
    assert -model[after_off].min() / step >= 0.05
    # the figures docs/lab-rigs.md quotes, with the fit in force too
    in_force = fit_model("sdves", trace_from_run(lab_runs("sim-2d-lab", 8)),
                         fixed={"tau": p2d.tau, "w": p2d.w}, target="force")
    forced = models.sdves_force(trace.t, trace.u, models.SDVESParams(**in_force.params),
                                u_before=0.0)
    assert_quoted("lab-rigs.md", f"rises {100 * (model[after_on].max() - step) / step:.1f} % "
                                 f"above the imposed force after the compression step and "
                                 f"falls to {-100 * model[after_off].min() / step:.1f} % of "
                                 f"the step below zero after the release (fitted in force "
                                 f"instead: +{100 * (forced[after_on].max() - step) / step:.1f} %, "
                                 f"−{-100 * forced[after_off].min() / step:.1f} %)")
