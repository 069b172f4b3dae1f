"""Oversampled acquisition: block summaries, the σ/√N noise law on the simulated load cell and
pressure controller, trips on full-rate data, the recorded columns, rates in metadata, the
full-rate file, the highest pressure reading rate."""
from __future__ import annotations

import math

import numpy as np
import pytest

import protocols
from drivers.limits import SafetyLimits
from protocols.engine import STRAIN_COLUMNS, STRESS_COLUMNS, Runner, RunOptions
from rigs import build_rig
from rundata.oversample import Oversampler, oversample_factor, recording_plan
from rundata.runfile import decode_header, open_run

NAMES = [n for n, _ in STRAIN_COLUMNS]


def _rows(n: int, segments: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, len(NAMES)))
    rows[:, 0] = np.arange(n) * 1e-3
    rows[:, -1] = segments
    return rows


def test_block_summaries_match_a_direct_computation_across_pushes_and_steps():
    seg = np.repeat([0, 1, 2], [1234, 57, 2009])
    rows = _rows(seg.size, seg)
    over = Oversampler(100, NAMES)
    pieces = [over.push(rows[a:b]) for a, b in ((0, 333), (333, 1300), (1300, 3300))]
    got = np.concatenate(pieces + [over.flush()])
    expect = []
    for s in (0, 1, 2):          # blocks restart at every step; each step's last one is short
        part = rows[seg == s]
        for i in range(0, part.shape[0], 100):
            b = part[i:i + 100]
            f = b[:, NAMES.index("force")]
            expect.append([*b.mean(axis=0), f.std(), f.min(), f.max(), b.shape[0]])
    assert got.shape == (len(expect), len(NAMES) + 4)
    assert np.allclose(got, np.array(expect), rtol=1e-13, atol=1e-15)
    assert set(got[:, len(NAMES) + 3]) == {100.0, 34.0, 57.0, 9.0}


@pytest.mark.parametrize("rate, record, message", [
    (1000.0, 300.0, "does not divide"), (1000.0, 2000.0, "above the force acquisition"),
    (1000.0, -5.0, "positive"), (1000.0, math.nan, "positive")])
def test_bad_record_rates_are_refused_naming_both_rates(rate, record, message):
    with pytest.raises(ValueError, match=message):
        oversample_factor(rate, record)
    assert oversample_factor(250e3, 100.0) == 2500


def test_full_rate_segments_need_oversampling_and_step_indices():
    with pytest.raises(ValueError, match="needs a record_rate"):
        recording_plan(NAMES, 1000.0, None, (1,))
    with pytest.raises(ValueError, match="step indices"):
        recording_plan(NAMES, 1000.0, 100.0, (-1,))
    with pytest.raises(ValueError, match="no force stream"):
        recording_plan(NAMES, None, 100.0)


@pytest.mark.parametrize("factor", [4, 25, 100])
def test_noise_of_block_means_falls_as_sigma_over_sqrt_n_on_the_simulated_load_cell(factor):
    """Plate off the packing (force 0): the recorded force is the DAQ's noise; its standard
    deviation at full rate is σ, that of the N-sample block means must be σ/√N (±10 %)."""
    rig = build_rig("sim-3d", seed=3, overrides={"force": {"rate": 10000.0,
                                                           "block_size": 1000}})
    rig.connect()
    force = rig.force
    force.start()
    blocks = [force.read() for _ in range(400)]     # 4·10^5 samples, 40 s of rig time
    force.stop()
    rig.close()
    values = np.concatenate([b.values for b in blocks])
    rows = np.zeros((values.size, len(NAMES)))
    rows[:, NAMES.index("force")] = values
    over = Oversampler(factor, NAMES)
    rec = np.concatenate([over.push(rows[i:i + 1000]) for i in range(0, values.size, 1000)])
    sigma = values.std()
    # σ itself is the simulated chain's: amplifier noise ⊕ 16-bit quantisation of ±10 V, in N
    lsb = 20.0 / 65536
    assert sigma == pytest.approx(2.0 * math.hypot(2e-4, lsb / math.sqrt(12)), rel=0.1)
    recorded = rec[:, NAMES.index("force")]
    assert recorded.std() == pytest.approx(sigma / math.sqrt(factor), rel=0.10)
    # the recorded force_std (ddof 0) estimates σ: mean of its square is σ²·(N − 1)/N
    pooled = math.sqrt(np.mean(rec[:, len(NAMES)] ** 2) * factor / (factor - 1))
    assert pooled == pytest.approx(sigma, rel=0.10)


def _short_run(tmp_path, **options):
    proto = protocols.standard(1, rate=1e-3, hold=20.0)
    rig = build_rig("sim-3d", seed=1, overrides={"force": {"rate": 1000.0, "block_size": 200}})
    res = Runner(rig, proto, RunOptions(out_dir=tmp_path / "run", **options)).run()
    rig.close()
    return res, open_run(tmp_path / "run")


def test_oversampled_run_records_documented_columns_and_rates(tmp_path):
    res, run = _short_run(tmp_path, record_rate=50.0, full_rate_segments=(1,))
    assert res.status == "completed", res.reason
    assert run.columns == NAMES + ["force_std", "force_min", "force_max", "samples"]
    assert run.units["force_std"] == "N" and run.units["samples"] == "1"
    acq = {"force_rate": 1000.0, "record_rate": 50.0, "oversample": 20,
           "full_rate_segments": [1]}
    assert run.metadata["acquisition"] == acq and run.header["acquisition"] == acq
    d = run.read()
    assert np.all(d["samples"] <= 20) and np.median(d["samples"]) == 20
    assert np.all(d["force_min"] <= d["force"]) and np.all(d["force"] <= d["force_max"])
    # every recorded row belongs to one step; the rows cover every full-rate sample
    assert np.array_equal(d["segment"], np.round(d["segment"]))
    assert d["samples"].sum() == res.summary.samples
    # the hold's full-rate rows are kept, and their block means are the recorded rows
    full = open_run(tmp_path / "run")
    from rundata.runfile import decode_header
    path = tmp_path / "run" / "fullrate.bin"
    header = decode_header(path, path.read_bytes()[:1024])
    raw = np.fromfile(path, dtype="<f8", offset=1024).reshape(-1, len(header["columns"]))
    assert header["columns"] == NAMES and np.all(raw[:, -1] == 1)
    hold = d["segment"] == 1
    assert raw.shape[0] == d["samples"][hold].sum()
    assert np.allclose(raw[:20, NAMES.index("force")].mean(), d["force"][hold][0], rtol=1e-12)
    assert full.metadata["extra_files"] == {"fullrate.bin": raw.shape[0]}


def test_force_trip_uses_full_rate_samples_not_block_means(tmp_path):
    """Oversampling by 1000 changes nothing about when the force trip acts: the same
    full-rate sample trips it (same seed, same data) as without oversampling."""
    _, ref = _short_run(tmp_path / "a")
    limit = 0.999 * float(np.max(ref.read(["force"])["force"]))
    plain, _ = _short_run(tmp_path / "b", limits=SafetyLimits(max_force=limit))
    over, run = _short_run(tmp_path / "c", record_rate=1.0,
                           limits=SafetyLimits(max_force=limit))
    assert plain.status == over.status == "aborted" and "force" in over.reason
    assert over.reason == plain.reason
    assert over.summary.samples == plain.summary.samples
    # the trip (a sample beyond the limit, or a crossing the full-rate force predicts) acted on
    # full-rate samples: its recorded extreme is above every block mean the run recorded
    rows = run.read(["force", "force_max"])
    assert rows["force_max"].max() > rows["force"].max()


# ---------------------------------------------------------------------- pressure (stress control)
STRESS = [n for n, _ in STRESS_COLUMNS]
FAST_PRESSURE = {"pressure": {"update_period": 0.001, "noise": 50.0}}   # 1000 readings/s


def _stress_run(folder, proto=None, overrides=FAST_PRESSURE, **options):
    proto = proto or protocols.standard(7, hold=40.0, recovery=1.0)
    rig = build_rig("sim-2d", seed=2, overrides=overrides)
    res = Runner(rig, proto, RunOptions(out_dir=folder, **options)).run()
    rig.close()
    return res, open_run(folder)


def _fullrate(folder):
    path = folder / "fullrate.bin"
    header = decode_header(path, path.read_bytes()[:1024])
    raw = np.fromfile(path, dtype="<f8", offset=1024).reshape(-1, len(header["columns"]))
    return header, raw


@pytest.mark.parametrize("factor", [4, 25, 100])
def test_pressure_noise_of_block_means_falls_as_sigma_over_sqrt_n(tmp_path, factor):
    """A 10 kPa creep hold on the simulated controller read 1000 times a second: after the
    step has settled (2 s ≫ the 0.15 s response), the full-rate readings (fullrate.bin) scatter
    by σ; the recorded block means of N readings must scatter by σ/√N (±10 %), and the
    recorded pressure_std must estimate σ."""
    res, run = _stress_run(tmp_path / "run", record_rate=1000.0 / factor,
                           full_rate_segments=(1,))
    assert res.status == "completed", res.reason
    header, raw = _fullrate(tmp_path / "run")
    t_full, p_full = raw[:, STRESS.index("time")], raw[:, STRESS.index("pressure")]
    settled = t_full > t_full[0] + 2.0
    sigma = p_full[settled].std()
    # σ is the simulated read-back's: noise 50 Pa ⊕ 1 Pa quantisation
    assert sigma == pytest.approx(math.hypot(50.0, 1 / math.sqrt(12)), rel=0.05)
    d = run.read()
    rec = (d["segment"] == 1) & (d["time"] > t_full[0] + 2.0) & (d["samples"] == factor)
    assert rec.sum() >= 37000 / factor        # 38 s of settled hold
    assert d["pressure"][rec].std() == pytest.approx(sigma / math.sqrt(factor), rel=0.10)
    pooled = math.sqrt(np.mean(d["pressure_std"][rec] ** 2) * factor / (factor - 1))
    assert pooled == pytest.approx(sigma, rel=0.10)


def test_oversampled_pressure_records_documented_columns_rates_and_full_rate_rows(tmp_path):
    res, run = _stress_run(tmp_path / "run", record_rate=20.0, full_rate_segments=(3,))
    assert res.status == "completed", res.reason
    assert run.columns == STRESS + ["pressure_std", "pressure_min", "pressure_max", "samples"]
    assert all(run.units[c] == "Pa" for c in ("pressure_std", "pressure_min", "pressure_max"))
    acq = {"pressure_rate": 1000.0, "record_rate": 20.0, "oversample": 50,
           "full_rate_segments": [3]}
    assert run.metadata["acquisition"] == acq and run.header["acquisition"] == acq
    assert run.metadata["devices"]["pressure"]["rate"] == 1000.0
    d = run.read()
    assert np.median(d["samples"]) == 50 and np.all(d["samples"] <= 50)
    assert np.all(d["pressure_min"] <= d["pressure"]) and np.all(d["pressure"] <= d["pressure_max"])
    assert d["samples"].sum() == res.summary.samples
    header, raw = _fullrate(tmp_path / "run")
    assert header["columns"] == STRESS and np.all(raw[:, -1] == 3)
    rec = d["segment"] == 3
    assert raw.shape[0] == d["samples"][rec].sum()
    # the full-rate rows are the readings, 1 ms apart; the recorded rows are their block means
    assert np.allclose(np.diff(raw[:50, 0]), 1e-3, atol=1e-9)
    first = raw[:50]
    assert np.allclose(d["pressure"][rec][0], first[:, 2].mean(), rtol=1e-12)
    assert np.allclose(d["strain"][rec][0], first[:, 3].mean(), rtol=1e-12)
    assert d["pressure_max"][rec][0] == first[:, 2].max()
    assert run.metadata["extra_files"] == {"fullrate.bin": raw.shape[0]}


def test_pressure_rows_carry_the_strain_interpolated_between_the_frames(tmp_path):
    """On the pressure clock each row's strain is the frames' linear interpolation; at a
    frame's own time it is that frame's strain (frame-clock run, same seed and frames)."""
    _, frames = _stress_run(tmp_path / "f", overrides={})
    _, fast = _stress_run(tmp_path / "p", overrides={}, record_rate=50.0)
    f, p = frames.read(), fast.read()
    assert np.allclose(np.diff(p["time"][:20]), 0.02, atol=1e-9)
    at_frames = np.isin(np.round(p["time"], 9), np.round(f["time"], 9))
    assert at_frames.sum() > 0.9 * f["time"].size
    assert np.allclose(p["strain"], np.interp(p["time"], f["time"], f["strain"]), atol=1e-15)
    assert p["time"][0] >= f["time"][0] and p["time"][-1] <= f["time"][-1]


def test_pressure_trip_acts_on_a_single_reading_not_on_block_means(tmp_path):
    """Readings scatter by 400 Pa around a 10 kPa hold whose trip level is 10.6 kPa: a single
    reading trips it. Recording block means of 100 readings (σ 40 Pa, never near the level)
    changes nothing: the same reading trips at the same time as when every reading is
    recorded."""
    noisy = {"pressure": {"update_period": 0.001, "noise": 400.0}}
    args = dict(overrides=noisy, limits=SafetyLimits(max_pressure=10e3))
    every, _ = _stress_run(tmp_path / "a", record_rate=1000.0, **args)
    blocks, run = _stress_run(tmp_path / "b", record_rate=10.0, **args)
    assert every.status == blocks.status == "aborted"
    assert blocks.reason == every.reason and "pressure" in blocks.reason
    assert blocks.summary.duration == every.summary.duration
    tripped = float(blocks.reason.split("pressure ")[1].split(" Pa")[0])
    assert tripped > 10e3 * 1.05 + 100.0 > run.read(["pressure"])["pressure"].max()


@pytest.mark.parametrize("overrides, message", [
    ({"pressure": {"rate": 100.0}}, "refreshes its data every 20 ms, so at most 50"),
    ({"pressure": {"update_period": 0.001, "rate": 2000.0}}, "at most 1000"),
])
def test_pressure_faster_than_the_controller_refreshes_is_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        build_rig("sim-2d", overrides=overrides)


def test_fluigent_driver_refuses_a_rate_above_the_lineup_refresh():
    from drivers.clock import MonotonicClock
    from drivers.fluigent import REFRESH_PERIOD, FluigentPressureController

    assert REFRESH_PERIOD == 0.020          # HARDWARE.md: the LineUP refreshes every 20 ms
    with pytest.raises(ValueError, match="at most 50 readings/s"):
        FluigentPressureController("pressure", clock=MonotonicClock(), rate=60.0)
    assert FluigentPressureController("pressure", clock=MonotonicClock()).rate == 50.0
    assert FluigentPressureController("pressure", clock=MonotonicClock(), rate=10.0).rate == 10.0


def test_rig_file_chooses_the_pressure_rates(tmp_path):
    from rigs import builtin_rig_path

    text = builtin_rig_path("sim-2d").read_text()
    text = text.replace("[devices.pressure]\n", "[devices.pressure]\nupdate_period = 0.005\n"
                        "rate = 200.0\n")
    text = text.replace("[sim]\n", "[experiment]\nrecord_rate = 10.0\n\n[sim]\n")
    path = tmp_path / "fast-2d.toml"
    path.write_text(text)
    rig = build_rig(path, seed=1)
    proto = protocols.standard(7, hold=5.0, recovery=1.0)
    res = Runner(rig, proto, RunOptions(out_dir=tmp_path / "run")).run()
    rig.close()
    assert res.status == "completed", res.reason
    run = open_run(tmp_path / "run")
    assert run.header["acquisition"]["pressure_rate"] == 200.0
    assert run.header["acquisition"]["oversample"] == 20


def test_cli_acquire_and_record_rates_reach_the_run_and_a_too_fast_rate_is_refused(tmp_path,
                                                                                  capsys):
    from app.cli import main

    out = tmp_path / "run"
    code = main(["run", "p7", "--rig", "sim-2d", "--out", str(out), "--no-figure",
                 "--set", "hold=10 s", "--set", "recovery=5 s",
                 "--acquire-rate", "25", "--record-rate", "5"])
    assert code == 0, capsys.readouterr().err
    acq = open_run(out).header["acquisition"]
    assert acq["pressure_rate"] == 25.0 and acq["oversample"] == 5
    code = main(["run", "p7", "--rig", "sim-2d", "--out", str(tmp_path / "fast"),
                 "--no-figure", "--acquire-rate", "100"])
    err = capsys.readouterr().err
    assert code == 2 and "at most 50 readings/s" in err
    assert not (tmp_path / "fast" / "data.bin").exists()
