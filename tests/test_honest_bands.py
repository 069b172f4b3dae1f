"""The live band and the adequacy test on whole runs, scored from the recorded columns with
this file's own code (its own noise estimate from third differences, its own counting):

* a fit of one run predicting another run of the same protocol covers the measured signal
  at about its nominal level on the lab-like rigs (≤ 10 % outside ±2σ, RMS of the
  standardised errors 0.5–2), where the parameter band alone does not;
* where the packing is SDVES the discrepancy adds nothing (total band ≤ 2× the parameter
  band);
* the adequacy test flags a fit predicting another protocol on the lab rig early in the run,
  and stays quiet on the SDVES rig with the packing's own parameters;
* stress-controlled fits recover the 2D packing's parameters within 4 standard errors.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import models
import protocols
from app.services.live_model import FittedLiveModel
from app.services.model_source import resolve_model
from app.services.run_traces import trace_from_run
from core.jsonio import write_json
from models.fit import fit_model
from models.fitting.problem import ln_two_phi
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from rundata.recorder import read_run
from tests.doc_quotes import assert_quoted

pytestmark = pytest.mark.slow    # whole protocols at the rigs' rates, and their fits


def own_noise(y: np.ndarray) -> float:
    """RMS of the third differences / √20 (white noise), 6-MAD outliers left out."""
    d = np.diff(y, 3)
    med = np.median(d)
    s = 1.4826 * np.median(np.abs(d - med))
    keep = np.abs(d - med) <= 6 * s
    return float(np.sqrt(np.mean((d[keep] - med) ** 2)) / math.sqrt(20))


def scored(folder) -> dict:
    """Coverage of a run's recorded live band, by this file's own code: samples in contact
    (force) or all (strain), history-only steps left out, as the live model scores."""
    run = read_run(folder)
    d = run.data
    meta = run.metadata["protocol"]
    proto = protocols.standard(meta["name"], **{k: v for k, v in meta["params"].items()
                                                 if k not in ("number", "height",
                                                              "frame_rate")})
    history = proto.history_mask(d["time"] - d["time"][0])
    if "model_strain" in d:
        y, m = d["strain"], d["model_strain"]
        sd, disc = d["model_strain_sd"], d["model_strain_discrepancy_sd"]
        sel = ~history
    else:
        y, m = d["force"], d["model_force"]
        sd, disc = d["model_force_sd"], d["model_force_discrepancy_sd"]
        sel = (d["strain"] > 0) & ~history
    noise = own_noise(y)
    r = (y - m)[sel]
    z = r / np.sqrt(sd[sel] ** 2 + disc[sel] ** 2 + noise ** 2)
    zp = r / np.sqrt(sd[sel] ** 2 + noise ** 2)
    return {"outside": float(np.mean(np.abs(z) > 2)), "rms_z": float(np.sqrt(np.mean(z ** 2))),
            "outside_param": float(np.mean(np.abs(zp) > 2)),
            "band_ratio": float(np.median(np.hypot(sd[sel], disc[sel]))
                                / max(np.median(sd[sel]), 1e-300)),
            "summary": run.metadata["summary"], "t0": float(d["time"][0])}


def band_row(rig_name: str, source: str, target: int, s: dict) -> str:
    """The row of docs/model.md's band table for the scores ``s`` of a run of P``target``
    on ``rig_name`` with the live overlay of ``source`` (e.g. "P1 (SDVES)")."""
    return (f"| {rig_name} | {source} | P{target} | {100 * s['outside_param']:.1f} % | "
            f"{100 * s['outside']:.1f} % | {s['rms_z']:.2f} | {s['band_ratio']:.1f} |")


def live_run(tmp_path, rig_name, number, source, seed=2, **params):
    """Protocol ``number`` on ``rig_name`` with the live overlay of ``source``."""
    proto = protocols.standard(number, **params)
    rig = build_rig(rig_name, seed=seed)
    live = FittedLiveModel(resolve_model(str(source), rig.name, rig.settings.sim, proto,
                                         tmp_path / "none"), protocol=proto)
    out = tmp_path / f"{rig_name}-p{number}-{seed}-{abs(hash(str(source)))}"
    try:
        assert Runner(rig, proto, RunOptions(out_dir=out, seed=seed,
                                             live_model=live)).run().status == "completed"
    finally:
        rig.close()
    return out


def fitted(tmp_path, rig_name, number, seed=1, **fixed):
    """The fit.json of an SDVES fit (force offset fitted for force fits) of one run."""
    rig = build_rig(rig_name, seed=seed)
    out = tmp_path / f"src-{rig_name}-p{number}-{seed}"
    try:
        Runner(rig, protocols.standard(number), RunOptions(out_dir=out, seed=seed)).run()
    finally:
        rig.close()
    tr = trace_from_run(out)
    fit = fit_model("sdves", tr, offsets=tr.target == "force", fixed=fixed)
    path = out / "fit.json"
    write_json(path, {"runs": [str(out)], "models": {"sdves": fit.as_dict()}})
    return path


@pytest.mark.parametrize("rig_name,number", [("sim-3d-lab", 1), ("sim-3d-lab", 4),
                                             ("sim-2d-lab", 8), ("sim-2d-lab", 7)])
def test_same_protocol_prediction_covers_at_the_nominal_level_on_the_lab_rigs(
        tmp_path, rig_name, number):
    fit = fitted(tmp_path, rig_name, number)
    s = scored(live_run(tmp_path, rig_name, number, fit))
    assert s["outside"] <= 0.10 and 0.5 <= s["rms_z"] <= 2.0, s
    assert s["summary"]["model_adequate"] is True and not s["summary"]["model_extrapolation"]
    if rig_name == "sim-3d-lab":       # the parameter band alone is far too narrow there
        assert s["outside_param"] > 0.3
    assert_quoted("model.md", band_row(rig_name, f"P{number} (SDVES)", number, s))


def test_on_the_sdves_rig_the_discrepancy_adds_nothing(tmp_path):
    fit = fitted(tmp_path, "sim-3d", 1)
    s = scored(live_run(tmp_path, "sim-3d", 1, fit))
    assert s["band_ratio"] <= 2.0 and s["outside"] <= 0.07 and 0.85 < s["rms_z"] < 1.15, s
    truth = scored(live_run(tmp_path, "sim-3d", 1, "packing"))
    assert truth["summary"]["model_adequate"] is True and truth["outside"] <= 0.07
    assert_quoted("model.md", band_row("sim-3d", "P1 (SDVES)", 1, s))
    assert_quoted("model.md", band_row("sim-3d", "the packing (no fit)", 1, truth)
                  .rsplit("|", 2)[0] + "| — |")


def test_adequacy_flags_another_protocol_early_on_the_lab_rig(tmp_path):
    """The P1 fit predicting P4 on sim-3d-lab: an extrapolation, flagged within the first
    cycle's loading ramp (27.5 s), with residuals of many σ."""
    fit = fitted(tmp_path, "sim-3d-lab", 1)
    s = scored(live_run(tmp_path, "sim-3d-lab", 4, fit))
    summary = s["summary"]
    assert summary["model_extrapolation"] is True and summary["model_adequate"] is False
    assert summary["model_inadequate_first_flagged"] - s["t0"] < 27.5
    assert summary["model_inadequate_residual_sigma"] > 4
    assert_quoted("model.md", band_row("sim-3d-lab", "P1 (SDVES)", 4, s))
    assert_quoted("model.md", f"| sim-3d-lab | SDVES fit of P1 | P4 | "
                              f"{summary['model_inadequate_first_flagged'] - s['t0']:.1f} s | "
                              f"{summary['model_inadequate_since'] - s['t0']:.1f} s | "
                              f"{summary['model_inadequate_residual_sigma']:.1f} σ |")


def test_stress_controlled_fits_recover_the_2d_packing_over_seeds(tmp_path):
    """sim-2d Protocol 8 (its packing SDVES set 2d-6d): the default fit (the strain through
    the inverse model, the rig's u_c) finds a, k, b, c·u_c^(−b) and the slow-deformation
    viscosity 2φ₂(w)·c·u_c^(−b) within 4 standard errors, seed after seed."""
    truth = models.preset("2d-6d")
    c_eff = truth.c * truth.u_c ** -truth.b
    expected = {"a": truth.a, "k": truth.k, "b": truth.b, "c_eff": c_eff,
                "c_visc": math.exp(ln_two_phi(truth.w)) * c_eff}
    for seed in range(4):
        out = tmp_path / f"p8-{seed}"
        rig = build_rig("sim-2d", seed=seed)
        try:
            Runner(rig, protocols.standard(8), RunOptions(out_dir=out, seed=seed)).run()
        finally:
            rig.close()
        fit = fit_model("sdves", trace_from_run(out))
        assert fit.traces[0]["target"] == "strain" and fit.params["u_c"] == truth.u_c
        got = {**{k: (fit.params[k], fit.stderr[k]) for k in ("a", "k", "b")},
               **{k: (fit.derived[k]["value"], fit.derived[k]["stderr"])
                  for k in ("c_eff", "c_visc")}}
        for name, (value, se) in got.items():
            assert abs(value - expected[name]) < 4 * se, (seed, name, value, se)
