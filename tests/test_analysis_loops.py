"""Analyses count only what is there: closed loops on a simulated Protocol 5, the local
log-slope of peak force against rate, the relaxation sentence."""
from __future__ import annotations

import math

import numpy as np
import pytest

import models
import protocols
from app.services.run_traces import trace_from_run
from models.analysis import AnalysisReport, analyze, peak_force_vs_rate
from protocols.engine import Runner, RunOptions
from rigs import build_rig


@pytest.fixture(scope="module")
def p5(tmp_path_factory):
    folder = tmp_path_factory.mktemp("p5") / "run"
    rig = build_rig("sim-3d", seed=4, overrides={"force": {"rate": 20.0, "block_size": 20}})
    try:
        res = Runner(rig, protocols.standard(5), RunOptions(out_dir=folder, seed=4)).run()
    finally:
        rig.close()
    assert res.status == "completed"
    return trace_from_run(folder)


def test_protocol5_power_law_uses_closed_loops_only(p5):
    h = p5.meta["height"]
    rep = analyze(p5.t, p5.u, p5.F, params=models.preset("1a").as_dict(), height=h,
                  mask=p5.mask, u_before=p5.u_before)
    cycles = rep.cycles
    assert len(cycles) == 30  # 3 stages × 10 loops; the preparatory cycles are history
    used = [c for c in cycles if not c["flag"]]
    for c in cycles:
        # amplitude and closure as the protocol made them (strain from the measured stage)
        tol = max(0.05 * c["amplitude"], 1e-5)
        assert c["closed"] == (abs(c["closure"]) <= tol + 1e-12) or c["flag"] in ("final",)
        if not c["flag"]:
            assert c["closed"] and c["W"] >= 0 and c["start"] > 0 and c["end"] < len(p5.t) - 1
            assert c["strain_amplitude"] == pytest.approx(c["strain_max"] - 0.005, abs=2e-4)
    # the loop that starts at 0 % (end of the preparation) does not close, nor the last ramp
    assert cycles[0]["flag"] == "open" and cycles[0]["strain_closure"] == pytest.approx(
        0.005, abs=2e-4)
    assert cycles[-1]["flag"] == "final"
    negative = [c for c in cycles if c["flag"] == "negative"]
    assert all(c["W"] < 0 for c in negative)
    pl = rep.power_law
    assert pl["n"] == len(used) and sum(pl["left_out"].values()) == len(cycles) - len(used)
    assert math.isfinite(pl["stderr"]) and pl["stderr"] > 0
    text = rep.report()
    assert f"over {len(used)} closed in-contact loop(s)" in text and "no: loop not closed" in text
    # the power law through the used loops only: refit those well above their noise
    # independently on the log scale (a log cannot take the loops near W = 0)
    strong = [c for c in used if c["W"] > 3 * c["W_sigma"]]
    x = np.log([c["strain_max"] for c in strong])
    y = np.log([c["W"] for c in strong])
    slope = np.polyfit(x, y, 1)[0]
    assert abs(slope - pl["exponent"]) < 5 * pl["stderr"] + 0.5


def test_local_log_slope_of_peak_force_shows_saturation():
    p = protocols.standard(6)
    t = np.arange(0, p.duration, 0.1)
    t = np.unique(np.concatenate([t, [s.t0 for s in p.steps]]))
    u = p.setpoint(t) * p.height
    rows = peak_force_vs_rate(t, u, models.sdves_force(t, u, models.preset("1a"),
                                                       u_before=0.0), height=p.height)
    rows.sort(key=lambda r: r["velocity"])
    lx = np.log([r["velocity"] for r in rows])
    ly = np.log([r["peak_force"] for r in rows])
    for i, r in enumerate(rows):  # centred differences, one-sided at the ends
        lo, hi = max(i - 1, 0), min(i + 1, len(rows) - 1)
        assert r["local_slope"] == pytest.approx((ly[hi] - ly[lo]) / (lx[hi] - lx[lo]))
    assert rows[-1]["local_slope"] < rows[0]["local_slope"]  # the viscous part saturates


def test_relaxation_sentence_says_decrease_and_of_what():
    rep = AnalysisReport(name="r", height=None, params=None, relaxation=[
        {"start": 0, "t_start": 0.0, "t_end": 1000.0, "u": 2.6e-3, "F_start": 0.722,
         "F_end": 0.4835, "relaxed_fraction": (0.722 - 0.4835) / 0.722, "tau": 250.0,
         "t50": 100.0, "t90": 500.0},
        {"start": 5, "t_start": 0.0, "t_end": 10.0, "u": 1e-3, "F_start": 0.1, "F_end": 0.12,
         "relaxed_fraction": -0.2, "tau": 5.0, "t50": 1.0, "t90": 4.0}])
    text = rep.report()
    assert "F 0.722 → 0.4835 N (relaxed by 33.0 % of the initial force)" in text
    assert "(rose by 20.0 % of the initial force)" in text and "+33.0 %" not in text
