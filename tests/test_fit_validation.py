"""softrig fit beyond a fit's own residuals: the predictive table of --validate-on (checked
against the prediction recomputed here), the --joint criterion "does one parameter set serve
these protocols?" (yes on the SDVES rig, no on the lab-like one) and the discrepancy it
recalibrates out of sample, and the cross-validated comparison of models."""
from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from app.services.run_traces import trace_from_run
from models import SDVESParams
from models.sensitivities import sensitivity

SHORT_P1 = ["--set", "rate=1e-3/s", "--set", "hold=50s"]
SHORT_P4 = ["--set", "cycles=2"]


def _runs(tmp_path, rig, specs):
    out = []
    for name, proto, extra, seed in specs:
        folder = tmp_path / name
        assert main(["run", proto, "--rig", rig, "--out", str(folder), "--seed", str(seed),
                     "--no-figure", *extra]) == 0
        out.append(folder)
    return out


def test_validate_on_gives_the_predictive_table_of_the_fit(tmp_path, capsys):
    a, b = _runs(tmp_path, "sim-3d", [("a", "p1", SHORT_P1, 0), ("b", "p1", SHORT_P1, 1)])
    assert main(["fit", str(a), "--model", "sdves", "--fix", "tau=1500s", "--fix", "w=6",
                 "--validate-on", str(b), "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert "prediction of the --validate-on runs by the sdves fit" in out
    data = json.loads((a / "fit.json").read_text())
    row = data["validation"]["sdves"]["runs"][0]
    assert row["run"] == "b" and row["protocol"] == "p1" and not row["extrapolation"]
    # the same figures recomputed here from the fit's parameters and covariance
    fit = data["models"]["sdves"]
    tr = trace_from_run(b)
    F, S7 = sensitivity(tr.t, tr.u, SDVESParams(**fit["params"]), u_before=tr.u_before)
    order = list(SDVESParams.__dataclass_fields__)
    S = np.column_stack([S7[:, order.index(n)] if n in order else np.ones(F.shape[0])
                         for n in fit["free"]])
    sd2 = np.einsum("ni,ij,nj->n", S, np.array(fit["cov"]), S) + 2 * fit["tare_sd"] ** 2
    r = (F + fit["offsets"][0]["value"] - tr.F)[tr.u > 0]
    d3 = np.diff(tr.F, 3)
    noise = np.std(d3[np.abs(d3) < 6 * np.std(d3)]) / np.sqrt(20)    # own estimate
    z = r / np.sqrt(sd2[tr.u > 0] + noise ** 2)
    assert row["outside"] == pytest.approx(np.mean(np.abs(z) > 2), abs=0.01)
    assert row["rms_z"] == pytest.approx(np.sqrt(np.mean(z ** 2)), rel=0.03)
    assert row["rms"] == pytest.approx(np.sqrt(np.mean(r ** 2)), rel=1e-9)
    assert 0.85 < row["rms_z"] < 1.15        # the SDVES rig: the band is right


@pytest.mark.parametrize("rig,serves", [("sim-3d", True), ("sim-3d-lab", False)])
def test_joint_fit_says_whether_one_set_serves_the_protocols(tmp_path, capsys, rig, serves):
    p1, p4 = _runs(tmp_path, rig, [("p1", "p1", SHORT_P1, 0), ("p4", "p4", SHORT_P4, 0)])
    assert main(["fit", str(p1), str(p4), "--model", "sdves", "--joint", "--fix", "tau=1500s",
                 "--fix", "w=6", "--out", str(tmp_path / "fits"), "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert f"serve these protocols? {'YES' if serves else 'NO'}" in out
    data = json.loads((tmp_path / "fits" / "fit_joint.json").read_text())
    crit = data["joint"]["sdves"]
    assert crit["serves"] is serves and {r["protocol"] for r in crit["per_protocol"]} == {"p1",
                                                                                     "p4"}
    worst = max(r["excess_cv_sigma"] for r in crit["per_protocol"])
    assert (worst <= 1.0) if serves else (worst > 5.0)
    disc = data["models"]["sdves"]["discrepancy"]["force"]
    assert "leave-one-protocol-out" in disc["new_protocol"]["method"]
    if not serves:   # the misfit predicting an unseen protocol is larger than in-sample
        assert disc["new_protocol"]["sd"] > disc["same_protocol"]["sd"] > 0
