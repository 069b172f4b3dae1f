"""`softrig fit` defaults: the force sensor's offset is fitted (a simulated Protocol 1 comes
back within a few standard errors of the packing's truth, and not without it), residual
structure and an unfinished run are flagged."""
from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from models import preset

TRUTH = preset("1a")


@pytest.fixture(scope="module")
def p1_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("p1") / "run"
    assert main(["run", "p1", "--out", str(folder), "--no-figure", "--set", "rate=2e-4/s",
                 "--set", "hold=300s"]) == 0
    return folder


def _fit(folder, *extra):
    out = folder.parent / ("fit-" + "-".join(e.strip("-") for e in extra) if extra else "fit")
    assert main(["fit", str(folder), "--model", "sdves", "--fix", "tau=1500s", "--fix", "w=6",
                 "--no-figure", "--out", str(out), *extra]) == 0
    return json.loads((out / "fit.json").read_text())["models"]["sdves"]


def _z(fit):
    return {k: (fit["params"][k] - getattr(TRUTH, k)) / fit["stderr"][k]
            for k in ("a", "k", "c", "b")}


def test_offset_is_fitted_by_default_and_recovers_the_truth(p1_run, capsys):
    fit = _fit(p1_run)
    assert [o["trace"] for o in fit["offsets"]] and any(f.startswith("offset") for f in fit["free"])
    z = _z(fit)
    assert max(abs(v) for v in z.values()) < 4.0, z
    assert not any("residual mean" in w for w in fit["warnings"])
    without = _fit(p1_run, "--no-offset")
    assert without["offsets"] == []
    assert max(abs(v) for v in _z(without).values()) > 4.0  # the tare offset biases them
    # the unfitted offset shows in the residuals: as their mean, or (when the biased
    # parameters absorb the mean) as a part of the run with a systematic misfit
    assert any(("residual mean" in w and "offset" in w) or "systematic misfit" in w
               for w in without["warnings"]), without["warnings"]
    capsys.readouterr()


def test_fit_warns_when_the_run_did_not_complete(p1_run, tmp_path, capsys):
    import shutil

    copy = tmp_path / "aborted"
    shutil.copytree(p1_run, copy)
    meta = json.loads((copy / "metadata.json").read_text())
    meta["status"] = "aborted"
    (copy / "metadata.json").write_text(json.dumps(meta))
    capsys.readouterr()
    _fit(copy)
    out = capsys.readouterr().out
    assert "WARNING" in out and "status is 'aborted'" in out


def test_residual_structure_flags_a_mean_not_correlated_noise():
    from models.fitting.results import residual_structure

    rng = np.random.default_rng(0)
    white = rng.standard_normal(20000)
    ar = np.zeros(20000)  # AR(1), ρ = 0.8: correlated, but no mean
    for i in range(1, ar.shape[0]):
        ar[i] = 0.8 * ar[i - 1] + white[i]
    assert residual_structure(white, "w", "N") == []
    assert residual_structure(ar, "ar", "N") == []
    assert "residual mean" in residual_structure(white + 0.1, "o", "N")[0]
    bump = white.copy()
    bump[4000:6000] += 0.5  # a local misfit, zero overall mean
    bump -= bump.mean()
    assert "part 3 of 10" in residual_structure(bump, "b", "N")[0]
