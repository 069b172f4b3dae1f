"""The live overlay: its parameters are a recorded choice (--model), its ±2σ band covers the
truth on simulated runs, live fits are recorded as the run goes, and the runner knows no model."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import models
import protocols
from app.cli import main
from app.services.live_fit import read_live_fits
from app.services.live_model import FittedLiveModel
from app.services.model_source import ModelSourceError, resolve_model
from app.services.run_traces import trace_from_run
from drivers.rig import SimSettings
from models import SDVESParams, displacement_from_force, preset, sdves_force
from models.fit import fit_model
from models.sensitivities import covariance_matrix, inverse_sensitivity, sensitivity
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from rundata.recorder import read_run

REPO = Path(__file__).resolve().parents[1]
SHORT_P1 = ["--set", "rate=1e-3/s", "--set", "hold=50s"]


def test_runner_does_not_import_models():
    code = "import sys, protocols.engine; print(sorted(m for m in sys.modules if m == 'models' " \
           "or m.startswith('models.')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]"


def traces_of_seeded_runs(tmp_path, rig_name, proto, overrides=None, seeds=range(8)):
    """Run ``proto`` on ``rig_name`` once per seed (noise, tare differ) into tmp_path/r<seed>;
    the fit traces of those runs, in seed order."""
    traces = []
    for seed in seeds:
        rig = build_rig(rig_name, seed=seed, overrides=overrides)
        out = tmp_path / f"r{seed}"
        try:
            Runner(rig, proto, RunOptions(out_dir=out, seed=seed)).run()
        finally:
            rig.close()
        traces.append(trace_from_run(out))
    return traces


def assert_band_covers(zs):
    """``zs``: per fit, the standardised errors (truth − prediction)/σ of its prediction of
    another run. About 95 % lie inside ±2σ, and the band's width is right, not just wide:
    the errors mid-run (one per fit, nearly independent) have unit spread."""
    coverage = float(np.mean([np.mean(np.abs(z) <= 2.0) for z in zs]))
    rms_z = float(np.sqrt(np.mean([z[z.shape[0] // 2] ** 2 for z in zs])))
    assert 0.85 <= coverage <= 1.0, coverage
    assert 0.55 < rms_z < 1.6, rms_z


@pytest.mark.slow   # 8 simulated runs and 8 fits
def test_band_covers_the_truth_with_fits_of_other_runs(tmp_path):
    """Fit each of 8 simulated runs (seeds differ: noise, tare), then predict ANOTHER run's
    force with that fit's ±2σ band and compare with the noise-free truth (the packing's own
    parameters on that run's measured displacement)."""
    truth = preset("1a")
    proto = protocols.standard(1, rate=1e-4, hold=300.0)
    traces = traces_of_seeded_runs(tmp_path, "sim-3d", proto,
                                   overrides={"force": {"rate": 10.0, "block_size": 10}})
    zs = []
    for i, tr in enumerate(traces):
        fit = fit_model("sdves", tr, fixed={"u_c": truth.u_c, "tau": truth.tau, "w": truth.w},
                        offsets=True)
        other = traces[(i + 1) % len(traces)]
        cov = covariance_matrix(fit.free, fit.cov)
        F, _, sd = sensitivity(other.t, other.u, SDVESParams(**fit.params),
                               u_before=other.u_before, cov=cov)
        F_true = sdves_force(other.t, other.u, truth, u_before=other.u_before)
        sel = other.u > 0.2e-3  # in contact: the force is not 0 by construction
        zs.append((F_true - F)[sel] / sd[sel])
    assert_band_covers(zs)


def test_model_round_trips_through_fit_file_and_run_folder(tmp_path, capsys):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert main(["run", "p1", "--out", str(a), "--no-figure", *SHORT_P1]) == 0
    assert main(["fit", str(a), "--model", "sdves", "--fix", "tau=1500s", "--fix", "w=6",
                 "--no-figure"]) == 0
    fit = json.loads((a / "fit.json").read_text())["models"]["sdves"]
    assert any(name.startswith("offset") for name in fit["free"])  # offset fitted by default
    assert main(["run", "p1", "--out", str(b), "--no-figure", "--model", str(a / "fit.json"),
                 *SHORT_P1]) == 0
    assert main(["run", "p1", "--out", str(c), "--no-figure", "--model", str(a),
                 *SHORT_P1]) == 0
    expected_cov = covariance_matrix(fit["free"], fit["cov"])
    for folder in (b, c):
        run = read_run(folder)
        model = run.metadata["model"]
        assert model["source"]["kind"] == "fit"
        assert model["source"]["path"] == str(a / "fit.json")
        assert model["params"] == fit["params"]
        assert np.allclose(np.array(model["cov"]), expected_cov, rtol=1e-12, atol=0)
        contact = run["strain"] > 0.005
        assert np.all(run["model_force_sd"][contact] > 0)
        assert np.all(np.isfinite(run["model_force"]))
        s = run.metadata["summary"]
        assert 0 <= s["band_outside_fraction"] <= 1 and s["max_standardised_residual"] > 0
    # the overlay is the fit's prediction with its fitted force offset, the band its
    # propagated covariance (the offset's variance included): σ² = Sᵀ cov S over the free
    # parameters, S the exact sensitivities and 1 for the offset
    run = read_run(b)
    tr = trace_from_run(b)
    F, S7 = sensitivity(tr.t, np.maximum(tr.u, 0.0), SDVESParams(**fit["params"]),
                        u_before=0.0)
    order = list(SDVESParams.__dataclass_fields__)
    S = np.column_stack([S7[:, order.index(n)] if n in order else np.ones(F.shape[0])
                         for n in fit["free"]])
    # … and another run's tare: √2 × the fitted run's tare σ
    sd = np.sqrt(np.einsum("ni,ij,nj->n", S, np.array(fit["cov"]), S)
                 + 2 * fit["tare_sd"] ** 2)
    assert 0 < fit["tare_sd"] < 1e-4        # 0.44 mN noise, a 1 s tare at 100 S/s
    offset = fit["offsets"][0]["value"]
    assert np.allclose(run["model_force"], F + offset, rtol=1e-12, atol=1e-15)
    assert np.allclose(run["model_force_sd"], sd, rtol=1e-6, atol=1e-12)
    out = capsys.readouterr().out
    assert f"model: SDVES fit {a / 'fit.json'}" in out and "outside ±2σ band" in out


def test_model_presets_and_bad_sources(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["run", "p1", "--out", str(out), "--no-figure", "--model", "3c",
                 *SHORT_P1]) == 0
    model = read_run(out).metadata["model"]
    assert model["source"] == {"kind": "preset", "name": "3c",
                               "provenance": models.PRESET_INFO["3c"].describe()}
    assert model["params"] == preset("3c").as_dict() and model["cov"] is None
    # the simulated packing keeps its own parameters: the data are the 1a packing's
    assert read_run(out).metadata["rig"]["config"]["sim"]["params"] == "1a"
    assert main(["run", "p1", "--out", str(tmp_path / "q"), "--model", "3gg"]) == 2
    err = capsys.readouterr().err
    assert "did you mean '3g'" in err and not (tmp_path / "q").exists()
    assert main(["run", "p1", "--out", str(tmp_path / "r"), "--model",
                 str(tmp_path / "nothing.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(ModelSourceError, match="holds no fit"):
        resolve_model(str(out), "sim-3d", None, protocols.standard(1))


def _fake_run_with_fit(folder: Path, rig: str, k: float, mtime: float) -> None:
    folder.mkdir(parents=True)
    (folder / "metadata.json").write_text(json.dumps({"rig": {"name": rig}}))
    params = {**preset("1a").as_dict(), "k": k}
    fit = {"runs": [str(folder)], "models": {"sdves": {
        "params": params, "free": ["a", "k"], "cov": [[1e-6, 0.0], [0.0, 1e10]], "rms": 1e-4}}}
    path = folder / "fit.json"
    path.write_text(json.dumps(fit))
    import os
    os.utime(path, (mtime, mtime))


def test_real_rig_default_is_its_latest_fit_else_a_literature_preset(tmp_path):
    runs = tmp_path / "runs"
    real = None  # no [sim]: a real rig
    for number in range(1, 9):
        choice = resolve_model(None, "lab-3d", real, protocols.standard(number), runs)
        name = choice.source["name"]
        assert not models.PRESET_INFO[name].suspect
        assert "LITERATURE" in choice.note and choice.cov is None
    _fake_run_with_fit(runs / "old", "lab-3d", 1e9, 1_000_000.0)
    _fake_run_with_fit(runs / "new", "lab-3d", 2e9, 2_000_000.0)
    _fake_run_with_fit(runs / "other", "lab-2d", 3e9, 3_000_000.0)
    choice = resolve_model(None, "lab-3d", real, protocols.standard(1), runs)
    assert choice.params.k == 2e9 and choice.source["path"] == str(runs / "new" / "fit.json")
    assert choice.cov[1, 1] == 1e10 and choice.cov[0, 0] == 1e-6
    assert "latest fit of rig lab-3d" in choice.note
    # a simulated rig keeps overlay = packing unless told otherwise
    sim = resolve_model(None, "sim-3d", SimSettings(params="1a"), protocols.standard(1), runs)
    assert sim.params == preset("1a") and sim.source == {"kind": "simulated packing"}


def test_live_fit_records_each_fit_as_it_comes(tmp_path, capsys):
    out = tmp_path / "lf"
    assert main(["run", "p1", "--out", str(out), "--no-figure", "--live-fit", "40s",
                 *SHORT_P1]) == 0
    recs = read_live_fits(out / "live_fits.jsonl")
    assert len(recs) >= 1 and recs[-1]["final"] and not any(r["final"] for r in recs[:-1])
    assert [r["index"] for r in recs] == list(range(len(recs)))
    times = [r["time"] for r in recs]
    assert times == sorted(times)
    run = read_run(out)
    assert times[-1] == pytest.approx(float(run["time"][-1]))
    for r in recs:
        assert r["run"] == str(out) and "error" not in r
        assert r["data"]["first"] == pytest.approx(float(run["time"][0]))
        assert set(r["stderr"]) >= {"a", "k", "c", "b"} and r["rms"] > 0
    last = recs[-1]
    truth = preset("1a")
    for name in ("a", "b"):  # the packing's truth within a few standard errors
        assert abs(last["params"][name] - getattr(truth, name)) < 5 * last["stderr"][name]
    assert f"{len(recs)} fit(s) recorded" in capsys.readouterr().out
    assert main(["run", "p1", "--out", str(tmp_path / "x"), "--live-fit", "0s"]) == 2
    assert "--live-fit" in capsys.readouterr().err


SHORT_P8 = ["--rig", "sim-2d", "--set", "cycles=1", "--set", "frames_per_cycle=300"]


@pytest.mark.slow   # 8 simulated runs and 8 fits (about 80 s)
def test_strain_band_covers_the_truth_with_fits_of_other_runs(tmp_path):
    """Stress control (sim-2d, Protocol 8): fit each of 8 simulated runs (seeds differ:
    camera and pressure noise), then predict ANOTHER run's strain from its imposed force by
    the inverse model with that fit's ±2σ band, and compare with the noise-free truth (the
    packing's own parameters, inverted on the same imposed force)."""
    truth = preset("2d-6d")
    proto = protocols.standard(8, cycles=2, frames_per_cycle=600)
    traces = traces_of_seeded_runs(tmp_path, "sim-2d", proto)
    zs = []
    for i, tr in enumerate(traces):
        # the force target (at 1 frame/s unbiased here; the default strain target's
        # reading lag leaves a, k 2–3σ high at this frame rate: docs/model.md)
        fit = fit_model("sdves", tr, fixed={"u_c": truth.u_c, "tau": truth.tau, "w": truth.w},
                        target="force")
        other = traces[(i + 1) % len(traces)]
        cov = covariance_matrix(fit.free, fit.cov)
        u, _, sd = inverse_sensitivity(other.t, other.F, SDVESParams(**fit.params), cov=cov)
        u_true = displacement_from_force(other.t, other.F, truth)
        sel = u_true > 0.1 * u_true.max()   # in contact: u is not 0 by construction
        zs.append((u_true - u)[sel] / sd[sel])
    assert_band_covers(zs)


def test_stress_run_records_the_strain_band_and_its_summary(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", "p8", "--out", str(a), "--no-figure", *SHORT_P8]) == 0
    truth_run = read_run(a)
    # the packing's truth: no parameter σ, only the imposed force's noise (2 Pa) through
    # the elastic law, below the camera's 2e-5 once the force is a fifth of its peak and
    # growing towards zero force
    high = truth_run["force"] > 0.2 * truth_run["force"].max()
    low = (truth_run["force"] > 0) & (truth_run["force"] < 0.01 * truth_run["force"].max())
    assert np.all(truth_run["model_strain_sd"][high] < 1e-5)
    assert np.median(truth_run["model_strain_sd"][low]) > 2e-5
    assert np.all(truth_run["model_strain_discrepancy_sd"] == 0)
    s = truth_run.metadata["summary"]
    assert s["model_strain_band_samples"] > 0 and 0 <= s["strain_band_outside_fraction"] <= 1
    assert main(["fit", str(a), "--model", "sdves", "--fix", "tau=50s", "--fix", "w=4",
                 "--no-figure"]) == 0
    fit = json.loads((a / "fit.json").read_text())["models"]["sdves"]
    capsys.readouterr()
    assert main(["run", "p8", "--out", str(b), "--model", str(a / "fit.json"), "--seed", "3",
                 *SHORT_P8]) == 0
    run = read_run(b)
    assert run.units["model_strain_sd"] == "1"
    # the band is the inverse model's, from the imposed force the live model was given
    cov = covariance_matrix(fit["free"], fit["cov"])
    length = run.metadata["rig"]["config"]["sim"]["length"]
    u, _, sd_u = inverse_sensitivity(run["time"], np.maximum(run["force"], 0.0),
                                     SDVESParams(**fit["params"]), cov=cov)
    assert np.allclose(run["model_strain"], -np.log1p(-u / length), rtol=1e-9, atol=1e-15)
    # σ of the strain: the parameters' part, and the imposed force's noise through the
    # elastic law (σ_F a few Pa × area), which matters only near zero force
    param = sd_u / (length - u)
    assert np.all(run["model_strain_sd"] >= param * (1 - 1e-9))
    p = SDVESParams(**fit["params"])
    F = run["force"]
    d3 = np.diff(F, 3)
    sigma_F = np.std(d3[np.abs(d3) < 6 * np.std(d3)]) / np.sqrt(20)   # this test's own
    assert 4e-6 < sigma_F < 2e-5                                       # ≈ 2 Pa × 4 mm²

    def elastic(x):
        return (np.maximum(x, 0.0) / p.k) ** (1 / p.a)

    inp = (elastic(F + 2 * sigma_F) - elastic(F - 2 * sigma_F)) / 4 / (length - u)
    loaded = F > 0.2 * F.max()
    loaded[:128] = False       # the live model's σ_F comes with its first 64-frame chunks
    extra = np.sqrt(np.maximum(run["model_strain_sd"] ** 2 - param ** 2, 0.0))
    assert np.allclose(extra[loaded], inp[loaded], rtol=0.3)
    near = (F > 0) & (F < 40 * sigma_F)        # near zero force the input term dominates
    assert np.median(run["model_strain_sd"][near] / param[near]) > 1.5
    contact = run["model_strain"] > 0.005
    assert np.all(run["model_strain_sd"][contact] > 0)
    s = run.metadata["summary"]
    # every frame scored but those of the history cycle (predicted, not scored: the fit
    # does not use them either)
    history = protocols.standard(8, cycles=1, frames_per_cycle=300).history_mask(
        run["time"] - run["time"][0])
    assert 0 < history.sum() < history.shape[0]
    assert s["model_strain_band_samples"] == np.count_nonzero(~history)
    # the figures by hand: |measured − model| against 2√(σ_θ² + σ_δ² + σ_noise²) (total
    # band) and 2√(σ_θ² + σ_noise²) (parameter band)
    noise2 = s["strain_noise_sigma"] ** 2
    r = np.abs(run["strain"] - run["model_strain"])[~history]
    sd, disc = run["model_strain_sd"][~history], run["model_strain_discrepancy_sd"][~history]
    z = r / np.sqrt(sd ** 2 + disc ** 2 + noise2)
    zp = r / np.sqrt(sd ** 2 + noise2)
    assert s["strain_band_outside_fraction"] == pytest.approx(np.mean(z > 2), abs=0.02)
    assert s["strain_parameter_band_outside_fraction"] == pytest.approx(np.mean(zp > 2),
                                                                        abs=0.02)
    assert s["strain_max_standardised_residual"] == pytest.approx(z.max(), rel=0.05)
    assert 1e-5 < s["strain_noise_sigma"] < 4e-5       # the camera's 2e-5 per frame
    assert "model_strain_sd" in run.metadata["model"]["band"]
    out = capsys.readouterr().out
    assert "of {} samples (strain; σ² = σ_θ² + σ_δ² + σ_noise²)".format(
        s["model_strain_band_samples"]) in out
    assert (b / "run.png").stat().st_size > 10_000


def test_band_score_counts_gaussian_exceedances_whatever_the_block_size():
    """White noise of σ = 1e-5 around the model, no model σ: about 4.55 % of the samples lie
    outside ±2σ (the Gaussian tail), the noise estimate is σ — fed in blocks of 1000 samples
    or one frame at a time (blocks shorter than a noise chunk are held, not dropped)."""
    from app.services.band_score import BandScore

    rng = np.random.default_rng(5)
    n = 40_000
    model = 0.02 * np.sin(np.arange(n) / 500.0)
    y = model + 1e-5 * rng.standard_normal(n)
    results = []
    for block in (1000, 1, 3):
        score = BandScore()
        for a in range(0, n, block):
            zeros = np.zeros(min(block, n - a))
            score.add(y[a:a + block], model[a:a + block], zeros, zeros)
        results.append(score.result())
    for r in results:
        assert r["samples"] == n
        assert r["outside"] == pytest.approx(0.0455, abs=0.004) == r["outside_param"]
        assert r["noise"] == pytest.approx(1e-5, rel=0.03)
        assert r["rms_z"] == pytest.approx(1.0, abs=0.03)
        assert 3.5 < r["max_z"] < 5.5
    score = BandScore()
    score.add(np.array([np.nan, 1.0]), np.array([0.0, np.nan]), np.zeros(2), np.zeros(2))
    assert score.result()["samples"] == 0 and np.isnan(score.result()["outside"])


def test_band_score_leaves_interpolated_samples_out():
    """Samples interpolated between measurements (a straight line between two noisy frames)
    have no noise of their own: they are neither scored nor used for the noise estimate —
    with 99 interpolated samples per frame, the frames alone set σ_n and the score."""
    from app.services.band_score import BandScore

    rng = np.random.default_rng(6)
    frames = 2_000
    t_f = np.arange(frames, dtype=float)
    y_f = 1e-5 * rng.standard_normal(frames)                      # white noise on a 0 model
    t = np.arange(0.0, frames - 1.0 + 1e-9, 0.01)
    y = np.interp(t, t_f, y_f)
    measurement = np.isin(np.round(t, 9), t_f)
    assert measurement.sum() == frames
    zeros = np.zeros(t.shape[0])
    naive, honest = BandScore(), BandScore()
    for a in range(0, t.shape[0], 5000):
        part = slice(a, a + 5000)
        naive.add(y[part], zeros[part], zeros[part], zeros[part])
        honest.add(y[part], zeros[part], zeros[part], zeros[part],
                   measurement=measurement[part])
    n, h = naive.result(), honest.result()
    assert n["noise"] < 0.2e-5 and n["outside"] > 0.5               # the old blind spot
    assert h["samples"] == frames and h["noise"] == pytest.approx(1e-5, rel=0.06)
    assert h["outside"] == pytest.approx(0.0455, abs=0.012)


def test_stress_band_under_block_mean_recording_scores_the_frames(tmp_path):
    """P8 with the pressure read 20 times a second and recorded as 2 S/s block means: rows
    on the pressure clock carry the strain interpolated between frames 5 s apart; the band
    scores the frames (the strain as measured), as a default P8 does — the same samples, and
    a share outside within a few points of it (it was 50 % against 2.5 %: the interpolated
    strain's second differences made its noise look 4× smaller than the camera's)."""
    runs = {}
    for name, options in (("default", {}), ("blocks", {"record_rate": 2.0})):
        overrides = {"pressure": {"rate": 20.0}} if options else None
        rig = build_rig("sim-2d", seed=4, overrides=overrides)
        proto = protocols.standard(8, cycles=2)
        model = FittedLiveModel(resolve_model(None, "sim-2d", rig.settings.sim, proto), proto)
        runner = Runner(rig, proto, RunOptions(out_dir=tmp_path / name, live_model=model,
                                               **options))
        res = runner.run()
        rig.close()
        assert res.status == "completed", res.reason
        runs[name] = read_run(tmp_path / name)
    d, b = (runs[k].metadata["summary"] for k in ("default", "blocks"))
    assert runs["blocks"]["time"].shape[0] > 4 * runs["default"]["time"].shape[0]   # block means
    assert b["model_strain_band_samples"] == d["model_strain_band_samples"]
    assert b["strain_noise_sigma"] == pytest.approx(d["strain_noise_sigma"], rel=0.2)
    assert abs(b["strain_band_outside_fraction"] - d["strain_band_outside_fraction"]) < 0.03
    assert np.all(np.isfinite(runs["blocks"]["model_strain"][10:]))


def test_cli_flags_an_inadequate_model_and_an_extrapolation(tmp_path, capsys):
    """A literature preset on the lab-like rig: the run's summary says the model is
    inadequate since t = …, from the recorded columns as well; a fit of one protocol
    overlaid on another is flagged as an extrapolation."""
    from app.services.adequacy import flag_of_columns

    out = tmp_path / "lab"
    assert main(["run", "p1", "--rig", "sim-3d-lab", "--model", "1a", "--out", str(out),
                 "--no-figure", *SHORT_P1]) == 0
    text = capsys.readouterr().out
    run = read_run(out)
    s = run.metadata["summary"]
    assert s["model_adequate"] is False and s["model_extrapolation"] is False
    assert s["model_inadequate_since"] <= s["model_inadequate_first_flagged"]
    assert f"MODEL INADEQUATE since t = {s['model_inadequate_since']:.1f} s" in text
    flag = flag_of_columns(run["time"], run["model_adequacy"], run["model_misfit_sigma"])
    assert flag == pytest.approx((s["model_inadequate_since"],
                                  s["model_inadequate_first_flagged"],
                                  s["model_inadequate_residual_sigma"]))
    assert s["model_inadequate_residual_sigma"] > 5
    # the packing's own parameters on the SDVES rig: adequate, no extrapolation
    assert main(["run", "p1", "--out", str(tmp_path / "ok"), "--no-figure", *SHORT_P1]) == 0
    assert read_run(tmp_path / "ok").metadata["summary"]["model_adequate"] is True
    assert main(["fit", str(tmp_path / "ok"), "--model", "sdves", "--no-figure"]) == 0
    capsys.readouterr()
    assert main(["run", "p4", "--set", "cycles=2", "--out", str(tmp_path / "p4"),
                 "--model", str(tmp_path / "ok" / "fit.json"), "--no-figure"]) == 0
    s4 = read_run(tmp_path / "p4").metadata["summary"]
    assert s4["model_extrapolation"] is True and s4["model_fitted_protocols"] == ["p1"]
    assert "not p4: an extrapolation" in capsys.readouterr().out


def test_progress_line_carries_the_live_models_flag():
    """The CLI's progress printer appends the live model's adequacy message."""
    import io
    from types import SimpleNamespace

    from app.cli.run import _Progress
    from protocols.engine.events import Progress

    class Flagged:
        def message(self):
            return "MODEL INADEQUATE since t = 12 s, residuals 7.5 σ"

    stream = io.StringIO()
    progress = _Progress(protocols.standard(1), stream=stream,
                         live=SimpleNamespace(adequacy=Flagged()))
    progress.handle(Progress(100.0, fraction=0.5, value=0.1, elapsed=100.0, strain=0.02))
    assert "MODEL INADEQUATE since t = 12 s, residuals 7.5 σ" in stream.getvalue()
