"""Force calibration (`softrig calibrate force`, app/calibrate.py) and the load-cell settings on
simulated rigs: the fit against numpy's own least squares, the procedure end to end on the
simulated rigs (it must find the simulated cell's true sensitivity), refusals, the calibration
file used and recorded by runs, and the force trip bounded by the capacity."""
from __future__ import annotations

import datetime as dt
import json
import math

import numpy as np
import pytest

import protocols
from app.cli import main
from app.services import calibrate as cal
from core.units import UnitError
from drivers.interfaces import device_report
from drivers.limits import SafetyLimits
from drivers.load_cell import read_calibration
from protocols.engine import PreflightError, Runner, RunOptions
from rigs import build_rig, load_rig_config
from rundata.recorder import read_run

G = 9.80665
LOADS = "0.5 kg, 1 kg, 1.5 kg, 2 kg"


def _points(forces, volts):
    return [cal.Point(cal.Load(f, None, f"{f} N"), v, 0.0, 100, 0.0)
            for f, v in zip(forces, volts)]


# ---------------------------------------------------------------------- pieces
def test_fit_agrees_with_numpys_least_squares():
    forces = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 0.0])
    wiggle = np.array([1e-4, -2e-4, 1.5e-4, -0.5e-4, 0.3e-4, -0.8e-4])
    volts = 0.012 + forces / 2.5 + wiggle
    fit = cal.fit_points(_points(forces, volts))
    (b, a), cov = np.polyfit(forces, volts, 1, cov=True)
    assert fit.sensitivity == pytest.approx(1 / b, rel=1e-12)
    assert fit.zero == pytest.approx(a, rel=1e-12)
    assert fit.uncertainty == pytest.approx(math.sqrt(cov[0, 0]) / b ** 2, rel=1e-9)
    assert fit.dof == 4
    # 95 % Student-t half-width, t(0.975, 4) = 2.7764451
    assert fit.expanded == pytest.approx(2.7764451 * fit.uncertainty, rel=1e-6)
    resid = (volts - (a + b * forces)) / b
    np.testing.assert_allclose(fit.residuals, resid, rtol=1e-9, atol=1e-15)
    assert fit.nonlinearity == pytest.approx(100 * np.max(np.abs(resid)) / 20.0)
    measured = (volts - a) / b
    assert fit.repeatability == pytest.approx(abs(measured[0] - measured[-1]))


def test_fit_needs_enough_points_and_a_slope():
    with pytest.raises(ValueError, match="at least 3 points"):
        cal.fit_points(_points([0.0, 1.0], [0.0, 0.5]))
    with pytest.raises(ValueError, match="two different loads"):
        cal.fit_points(_points([1.0, 1.0, 1.0], [0.1, 0.2, 0.3]))
    with pytest.raises(ValueError, match="does not change"):
        cal.fit_points(_points([0.0, 1.0, 2.0], [0.1, 0.1, 0.1]))


def test_loads_are_masses_or_forces():
    assert cal.parse_load("500 g").force == pytest.approx(0.5 * G)
    assert cal.parse_load("500 g").mass == pytest.approx(0.5)
    assert cal.parse_load("2 kg", gravity=9.81).force == pytest.approx(19.62)
    four = cal.parse_load("4.9 N")
    assert four.force == 4.9 and four.mass is None
    assert cal.parse_load("0").force == 0.0
    for bad in ("5 furlong", "-1 N", "heavy", "nan N"):
        with pytest.raises(UnitError):
            cal.parse_load(bad)


# ---------------------------------------------------------------------- end to end
def _sim_calibration(rig_name, seed, true_error=0.02, place=None, loads=LOADS):
    rig = build_rig(rig_name, seed=seed, overrides={"force": {"true_sensitivity_error":
                                                              true_error}})
    sensor = rig.force
    sensor.connect()
    try:
        points = cal.calibrate(sensor, cal.loads_from_text(loads, G), settle=1.0, average=3.0,
                               place=place or (lambda load: sensor.place_load(load.force)),
                               say=lambda _: None)
    finally:
        rig.close()
    return sensor, cal.fit_points(points)


@pytest.mark.parametrize("rig_name", ["sim-3d", "sim-3d-serial"])
def test_cli_recovers_the_simulated_true_sensitivity(tmp_path, capsys, rig_name):
    out = tmp_path / "cal.json"
    rc = main(["calibrate", "force", "--rig", rig_name, "--simulate-masses", "--points", LOADS,
               "--settle", "1 s", "--average", "4 s", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    data = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(c))  # strict
    nominal = 2.0                                             # sim rigs: calibration = 2 N/V
    true = nominal * 1.02                                     # --sim-true-error 0.02
    res = data["result"]
    assert abs(res["sensitivity_N_per_V"] - true) <= \
        res["sensitivity_expanded_uncertainty_95_N_per_V"]
    assert abs(res["sensitivity_N_per_V"] - nominal) > \
        100 * res["sensitivity_expanded_uncertainty_95_N_per_V"]
    assert res["previous_sensitivity_N_per_V"] == nominal
    assert [p["load"] for p in data["points"]] == ["0", "0.5 kg", "1 kg", "1.5 kg", "2 kg", "0"]
    assert data["device"]["serial"] == "SIM" and data["settings"]["simulated_masses"] is True
    assert dt.datetime.fromisoformat(data["date"]).tzinfo is not None
    rec = read_calibration(out)
    assert rec.sensitivity == res["sensitivity_N_per_V"]
    assert "calibration_file" in capsys.readouterr().out


def test_the_reported_uncertainty_covers_the_truth_over_seeds():
    """The 95 % interval should hold the true sensitivity in most of 20 independent
    calibrations (binomial: 17 or more of 20 with probability 0.98 when the coverage is 95 %)."""
    hits = 0
    for seed in range(20):
        sensor, fit = _sim_calibration("sim-3d", seed)
        hits += abs(fit.sensitivity - sensor.true_sensitivity) <= fit.expanded
    assert hits >= 17


def test_a_wrong_mass_is_refused_as_non_linear():
    def place(load):                               # the 1 kg entered is really 1.05 kg
        factor = 1.05 if load.text == "1 kg" else 1.0
        sensor.place_load(load.force * factor)
    rig = build_rig("sim-3d", overrides={"force": {"true_sensitivity_error": 0.02}})
    sensor = rig.force
    sensor.connect()
    points = cal.calibrate(sensor, cal.loads_from_text(LOADS, G), settle=1.0, average=2.0,
                           place=place, say=lambda _: None)
    rig.close()
    issues = cal.problems(cal.fit_points(points), 0.5, 0.5)
    assert any(i.startswith("non-linearity") and "masses entered" in i for i in issues)


def test_a_load_left_on_the_cell_is_refused_as_not_repeatable():
    def place(load):
        # a 0.2 N clamp stays on the cell after the loads (zero is not zero again)
        sensor.place_load(load.force if load.force or not measured else 0.2)
        measured.append(load)
    measured = []
    rig = build_rig("sim-3d")
    sensor = rig.force
    sensor.connect()
    points = cal.calibrate(sensor, cal.loads_from_text(LOADS, G), settle=1.0, average=2.0,
                           place=place, say=lambda _: None)
    rig.close()
    fit = cal.fit_points(points)
    assert fit.repeatability == pytest.approx(0.2, rel=0.05)
    assert any(i.startswith("repeatability") for i in cal.problems(fit, 5.0, 0.5))


def test_cli_refuses_out_of_tolerance_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = main(["calibrate", "force", "--rig", "sim-3d", "--simulate-masses", "--points", LOADS,
               "--average", "1 s", "--max-nonlinearity", "1e-9", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "refused: non-linearity" in err and "nothing written" in err
    assert not out.exists()


def test_simulated_masses_are_refused_on_a_real_rig(tmp_path, capsys):
    rc = main(["calibrate", "force", "--rig", "drivers/rigs/lab-3d.toml", "--simulate-masses",
               "--points", LOADS, "--out", str(tmp_path / "c.json")])
    assert rc == 2
    assert "simulated rigs only" in capsys.readouterr().err


def test_bad_options_are_refused(tmp_path, capsys):
    for extra in (["--points", "1 kg, lots"], ["--average", "-1 s", "--points", LOADS],
                  ["--settle", "soon", "--points", LOADS]):
        rc = main(["calibrate", "force", "--rig", "sim-3d", "--simulate-masses",
                   "--out", str(tmp_path / "c.json"), *extra])
        assert rc == 2, extra
    assert not (tmp_path / "c.json").exists()


def test_interactive_entry_one_by_one(tmp_path, capsys, monkeypatch):
    answers = iter(["500 g", "a bag of sand", "1 kg", "2 kg", ""])
    monkeypatch.setattr("builtins.input", lambda prompt="": next(answers))
    out = tmp_path / "cal.json"
    rc = main(["calibrate", "force", "--rig", "sim-3d", "--simulate-masses",
               "--average", "2 s", "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "neither a mass" in text.out and "try again" in text.out
    assert [p["load"] for p in json.loads(out.read_text())["points"]] == \
        ["0", "500 g", "1 kg", "2 kg", "0"]


def test_listed_loads_on_a_real_cell_are_asked_for_one_by_one():
    """Without simulated masses the user is asked to clear the cell before each zero and to
    place each listed load; here the 'user' places them on the simulated cell when asked."""
    rig = build_rig("sim-3d")
    sensor = rig.force
    sensor.connect()
    prompts = []

    def user(prompt):
        prompts.append(prompt)
        load = 0.0 if prompt.startswith("remove") else \
            cal.parse_load(prompt.split(" (")[0].removeprefix("place ")).force
        sensor.place_load(load)
        return ""
    points = cal.calibrate(sensor, cal.loads_from_text("1 kg, 2 kg", G), settle=0.5,
                           average=1.0, ask=user, say=lambda _: None)
    rig.close()
    assert [p.split(",")[0] for p in prompts] == [
        "remove every load from the cell", "place 1 kg (9.8066 N) on the cell",
        "place 2 kg (19.613 N) on the cell", "remove every load from the cell"]
    fit = cal.fit_points(points)
    assert abs(fit.sensitivity - sensor.true_sensitivity) <= fit.expanded


# ---------------------------------------------------------------------- use in runs
def _calibration_file(tmp_path, age_days, sensitivity=2.04):
    out = tmp_path / f"cal-{age_days}.json"
    sensor, fit = _sim_calibration("sim-3d", seed=1)
    points = [cal.Point(cal.Load(0.0, 0.0, "0"), 0.0, 0.0, 1, 0.0)] * len(fit.residuals)
    from drivers.interfaces import DeviceInfo
    data = cal.record(points, fit, rig="sim-3d", rig_source="sim-3d",
                      info=DeviceInfo("force", "sim", "SIM"), previous=2.0, settings={},
                      now=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=age_days))
    data["result"]["sensitivity_N_per_V"] = sensitivity
    from drivers.load_cell import write_calibration
    write_calibration(out, data)
    return out


def test_runs_record_the_calibration_they_used_and_warn_when_it_is_old(tmp_path, caplog):
    path = _calibration_file(tmp_path, age_days=200)
    rig = build_rig("sim-3d", overrides={"force": {"calibration_file": str(path),
                                                   "calibration_max_age": "2160 h",
                                                   "rate": 10.0, "block_size": 10}})
    assert rig.force.calibration == 2.04
    out = tmp_path / "run"
    with caplog.at_level("WARNING"):
        res = Runner(rig, protocols.standard(1, rate=3e-4, hold=100.0),   # a short P1
                     RunOptions(out_dir=out)).run()
    assert res.status == "completed", res.reason
    assert "200.0 days old" in caplog.text
    src = read_run(out).metadata["devices"]["force"]["calibration_source"]
    assert src["calibration_file"] == str(path) and src["stale"] is True
    assert src["sensitivity_N_per_V"] == 2.04 and src["serial_matches"] is True


def test_the_force_trip_defaults_to_the_capacity(tmp_path):
    config, _ = load_rig_config("sim-3d")
    config = {**config, "limits": {k: v for k, v in config["limits"].items()
                                   if k != "max_force"},
              "devices": {**config["devices"],
                          "force": {**config["devices"]["force"], "capacity": 0.05,
                                    "rate": 10.0, "block_size": 10}}}
    rig = build_rig(config)
    assert device_report(rig.force)["capacity"] == 0.05
    short_p1 = protocols.standard(1, rate=3e-4, hold=100.0)   # 3 % in 100 s: past 0.05 N
    res = Runner(rig, short_p1, RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "aborted" and "limit 0.05 N ([limits] capacity)" in res.reason
    # an explicit trip above the capacity is refused before anything moves, naming both
    rig = build_rig(config)
    with pytest.raises(PreflightError, match=r"max_force = 1000 N exceeds the load cell's "
                                             r"rated capacity 0.05 N"):
        Runner(rig, short_p1, RunOptions(out_dir=tmp_path / "r2",
                                         limits=SafetyLimits(max_force=1000.0))).run()
    assert not (tmp_path / "r2").exists()


def test_sim_load_cell_settings_mean_what_the_real_ones_mean():
    config, _ = load_rig_config("sim-3d")
    force = {k: v for k, v in config["devices"]["force"].items() if k != "calibration"}
    force.update(sensitivity=2.0, sensitivity_unit="mV/V", excitation=10.0,
                 amplifier_gain=500.0, capacity=44.48)
    rig = build_rig({**config, "limits": {**config["limits"], "max_force": 40.0},
                     "devices": {**config["devices"], "force": force}})
    assert rig.force.calibration == pytest.approx(44.48 / (2e-3 * 10.0 * 500.0))
    assert rig.force.true_sensitivity == rig.force.calibration     # unless asked otherwise
    assert rig.force.capacity == 44.48


def test_a_load_beyond_the_cell_is_refused_before_anything_is_asked(tmp_path, capsys,
                                                                     monkeypatch):
    """sim-3d's cell reads ±20 N (±10 V × 2 N/V; its rated capacity is 100 N): 3 kg (29.4 N)
    is refused, naming both numbers, before the zero is measured or any load asked for."""
    def no_questions(prompt=""):
        raise AssertionError(f"asked {prompt!r}")
    monkeypatch.setattr("builtins.input", no_questions)
    rc = main(["calibrate", "force", "--rig", "sim-3d", "--points", "1 kg, 3 kg",
               "--out", str(tmp_path / "cal.json")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "cal.json").exists()
    assert "'3 kg' = 29.42 N is beyond what the cell may carry: 19.98 N (2037.4 g" in err
    prompts = []
    answers = iter(["3 kg", "1 kg", ""])

    def answer(prompt=""):
        prompts.append(prompt)
        return next(answers)
    monkeypatch.setattr("builtins.input", answer)
    out = tmp_path / "cal2.json"
    rc = main(["calibrate", "force", "--rig", "sim-3d", "--simulate-masses", "--average", "1 s",
               "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "at most 19.98 N (2037 g)" in prompts[0]
    assert "is beyond what the cell may carry" in text.out
    assert [p["load"] for p in json.loads(out.read_text())["points"]] == ["0", "1 kg", "0"]
