"""The lab-like virtual rigs (sim-3d-lab, sim-2d-lab): measured with softrig's own tools on
their own runs they show the paper's qualitative findings, which the SDVES rigs cannot
(docs/lab-rigs.md has the figures):

* SDVES sets fitted on Protocols 1, 4 and 5 separately differ by more than their standard
  errors (one parameter set does not serve every protocol);
* the Protocol 6 peak force keeps growing over Table I's rates;
* the Protocol 5 loop energy grows as a power of the maximum strain near 3;
* under stress control (Protocol 7) the SDVES force computed from the measured strain, with
  parameters fitted on Protocol 8, over/undershoots the imposed force at the steps.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import models
import protocols
from rigs import build_rig
from models import analysis
from models.fit import fit_model
from rundata.recorder import read_run
from protocols.engine import RunOptions, Runner
from app.services.run_traces import trace_from_run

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


def test_sdves_fits_of_different_protocols_disagree(lab_runs):
    fits = {n: fit_model("sdves", trace_from_run(lab_runs("sim-3d-lab", n)), offsets=True)
            for n in (1, 4, 5)}
    for first, second in ((1, 4), (1, 5), (4, 5)):
        a, b = fits[first], fits[second]
        z = [abs(a.params[p] - b.params[p]) / math.hypot(a.stderr[p], b.stderr[p])
             for p in ("a", "k", "b") if math.isfinite(a.stderr[p]) and
             math.isfinite(b.stderr[p])]
        assert max(z) > 3, (first, second, z)


def test_protocol_6_peak_keeps_growing_with_rate(lab_runs):
    out = lab_runs("sim-3d-lab", 6)
    run = read_run(out)
    d = run.data
    proto = protocols.standard(6)
    u = d["position"] - run.metadata["contact_position"]
    rows = analysis.peak_force_vs_rate(d["time"], u, d["force"], height=proto.height)
    assert len(rows) == 7
    rate = np.array([r["strain_rate"] for r in rows])
    peak = np.array([r["peak_force"] for r in rows])
    slope = np.diff(np.log(peak)) / np.diff(np.log(rate))
    assert np.all(np.diff(peak) > 0)
    assert slope[-1] >= 0.05


def test_protocol_5_loop_energy_exponent_is_near_three(lab_runs):
    out = lab_runs("sim-3d-lab", 5)
    run = read_run(out)
    d = run.data
    proto = protocols.standard(5)
    u = d["position"] - run.metadata["contact_position"]
    cycles = analysis.cycle_energies(d["time"], u, d["force"], height=proto.height,
                                     mask=~proto.history_mask(d["time"]))
    law = analysis.dissipation_power_law(cycles)
    assert 2.5 <= law["exponent"] <= 3.5


def test_protocol_7_model_force_over_and_undershoots(lab_runs):
    """SDVES fitted on the rig's Protocol 8 (u_c, τ, w held at the paper's 2D values, Table II
    2d-6d), evaluated on Protocol 7's measured strain: ≥ 5 % beyond the imposed force after
    the compression step and below zero after the release."""
    p2d = models.preset("2d-6d")
    fit = fit_model("sdves", trace_from_run(lab_runs("sim-2d-lab", 8)),
                    fixed={"u_c": p2d.u_c, "tau": p2d.tau, "w": p2d.w})
    trace = trace_from_run(lab_runs("sim-2d-lab", 7))
    model = models.sdves_force(trace.t, trace.u, models.SDVESParams(**fit.params), u_before=0.0)
    step = float(np.median(trace.F[(trace.t > 60) & (trace.t < 180)]))
    after_on = (trace.t > 0) & (trace.t < 60)
    after_off = (trace.t > 180) & (trace.t < 240)
    assert (model[after_on].max() - step) / step >= 0.05
    assert -model[after_off].min() / step >= 0.05
