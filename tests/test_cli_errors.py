"""The CLI's answer to the user's situation: one or two lines naming the thing and what to do,
exit code 1 (failure at run time) or 2 (bad input), a traceback only with --debug."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from app.cli import main
from tests.test_fit import _write_strain_run

REPO = Path(__file__).resolve().parents[1]
LAB_3D = str(REPO / "drivers" / "rigs" / "lab-3d.toml")
LAB_2D = str(REPO / "drivers" / "rigs" / "lab-2d.toml")


def _call(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:           # argparse refuses an option
        code = int(exc.code)
    out, err = capsys.readouterr()
    return code, out, err


def _short(err: str, code: int, expected: int) -> list[str]:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == expected, err
    assert "Traceback" not in err
    assert 1 <= len(lines) <= 2, err
    return lines


def test_absent_stage_is_two_lines_and_exit_1(capsys):
    code, _, err = _call(capsys, "run", "p1", "--rig", LAB_3D, "--no-figure")
    lines = _short(err, code, 1)
    assert lines[0].startswith("softrig: error: device not available: stage:")
    assert "/dev/ttyUSB0" in lines[0] and f"softrig rig check {LAB_3D}" in lines[1]


def test_absent_pressure_sdk_is_two_lines_and_exit_1(capsys, monkeypatch):
    monkeypatch.setattr("sys.modules", {**__import__("sys").modules, "Fluigent": None})
    code, _, err = _call(capsys, "run", "p7", "--rig", LAB_2D, "--no-figure")
    lines = _short(err, code, 1)
    assert "device not available: pressure" in lines[0]


def test_debug_shows_the_traceback(capsys):
    code, _, err = _call(capsys, "run", "p1", "--rig", LAB_3D, "--debug")
    assert code == 1 and "Traceback" in err and "ConnectionLost" in err


@pytest.mark.parametrize("make_out, message", [
    (lambda tmp: tmp / "file.txt" / "sub", r"file.txt is a file, not a folder"),
    (lambda tmp: tmp / "file.txt", r"file.txt is a file, not a folder"),
])
def test_run_output_that_is_a_file(tmp_path, capsys, make_out, message):
    (tmp_path / "file.txt").write_text("x")
    code, _, err = _call(capsys, "run", "p1", "--out", str(make_out(tmp_path)))
    (line,) = _short(err, code, 2)
    assert "run folder" in line and "file.txt is a file, not a folder" in line


def test_unwritable_output_is_refused_before_work(tmp_path, capsys, monkeypatch):
    """The check asks the OS (os.access); as root every folder is writable, so the answer
    for a read-only folder is stood in for."""
    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    monkeypatch.setattr("app.services.outputs.os.access",
                        lambda p, mode: False if Path(p) == locked else real(p, mode))
    code, _, err = _call(capsys, "run", "p1", "--out", str(locked / "run"))
    (line,) = _short(err, code, 2)
    assert f"no permission to write in {locked}" in line


def test_fit_checks_its_output_before_fitting(tmp_path, capsys):
    run = _write_strain_run(tmp_path / "run1")
    (tmp_path / "f").write_text("")
    code, out, err = _call(capsys, "fit", str(run), "--model", "kv", "--out", str(tmp_path / "f"))
    _short(err, code, 2)
    assert "=== fit of" not in out                  # nothing was computed
    assert not (run / "fit.json").exists()


def test_full_disk_is_exit_1_naming_the_file(tmp_path, capsys):
    run = _write_strain_run(tmp_path / "run1")
    code, _, err = _call(capsys, "export", str(run), "--csv", "--output", "/dev/full", "--force")
    (line,) = _short(err, code, 1)
    assert "the disk is full" in line


def test_export_refuses_to_overwrite_without_force(tmp_path, capsys):
    run = _write_strain_run(tmp_path / "run1")
    target = tmp_path / "out.csv"
    target.write_text("precious")
    code, _, err = _call(capsys, "export", str(run), "--csv", "--output", str(target))
    (line,) = _short(err, code, 2)
    assert "already exists; use --force" in line and target.read_text() == "precious"
    assert _call(capsys, "export", str(run), "--csv", "--output", str(target), "--force")[0] == 0
    assert target.read_text().startswith("time [s]")
    code, _, err = _call(capsys, "export", str(run), "--csv", "--output",
                         str(tmp_path / "nope" / "x.csv"))
    assert "does not exist; create it first" in _short(err, code, 2)[0]
    code, _, err = _call(capsys, "export", str(run), "--csv", "--output", str(tmp_path))
    assert "is a folder; give a file name" in _short(err, code, 2)[0]


def test_report_output_that_is_a_file(tmp_path, capsys):
    (tmp_path / "r").write_text("")
    code, _, err = _call(capsys, "report", "numerics", "--out", str(tmp_path / "r" / "x"))
    assert "is a file, not a folder" in _short(err, code, 2)[0]


@pytest.mark.parametrize("argv, message", [
    (["--bound", "tau=10s:1s"], "--bound tau: lower bound 10 s is not below upper bound 1 s"),
    (["--bound", "u_c=3mm:2 mm"], "lower bound 3 mm is not below upper bound 2 mm"),
    (["--bound", "tau=1s:1s"], "lower bound 1 s is not below upper bound 1 s"),
    (["--bound", "tau=10"], "--bound expects NAME=LOW:HIGH"),
    (["--fix", "u_c=2.6parsec"], "unknown unit 'parsec'"),
    (["--multistart", "-5"], "argument --multistart: must be >= 0, got -5"),
    (["--multistart", "two"], "argument --multistart: must be a whole number >= 0"),
    (["--seed", "-1"], "argument --seed: must be >= 0, got -1"),
])
def test_fit_options_in_the_users_units(tmp_path, capsys, argv, message):
    run = _write_strain_run(tmp_path / "run1")
    code, _, err = _call(capsys, "fit", str(run), "--model", "kv", *argv)
    assert code == 2 and message in err and "Traceback" not in err


def test_joint_fit_of_3d_and_2d_runs_is_refused(tmp_path, capsys):
    strain = _write_strain_run(tmp_path / "s")
    stress = _write_strain_run(tmp_path / "p")
    meta = json.loads((stress / "metadata.json").read_text())
    meta["protocol"]["control"] = "stress"
    (stress / "metadata.json").write_text(json.dumps(meta))
    code, out, err = _call(capsys, "fit", str(strain), str(stress), "--joint")
    (line,) = _short(err, code, 2)
    assert "--joint needs runs of one kind" in line and "fit them separately" in line
    assert "=== fit of" not in out


@pytest.mark.parametrize("content", [b"\xff\xfe\x00garbage", b"[segment\nrate = ", b"x = 1\n"])
def test_damaged_protocol_and_rig_files(tmp_path, capsys, content):
    proto = tmp_path / "p.toml"
    proto.write_bytes(content)
    code, _, err = _call(capsys, "run", str(proto))
    assert str(proto) in _short(err, code, 2)[0]
    rig = tmp_path / "rig.toml"
    rig.write_bytes(content)
    code, _, err = _call(capsys, "run", "p1", "--rig", str(rig))
    # a rig file's schema problems are listed all at once, one line each, under a heading
    lines = err.splitlines()
    assert code == 2 and "Traceback" not in err and str(rig) in lines[0]
    assert all(ln.strip().startswith(str(rig)) for ln in lines[1:])


def test_rig_check_reports_limits_and_schema_errors(tmp_path, capsys):
    code, out, _ = _call(capsys, "rig", "check", "sim-3d")
    assert code == 0 and "limits: max_force = 15 N, travel_min = 5 mm, travel_max = 45 mm" in out
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(REPO / "sim_hardware" / "rigs" / "sim-3d.toml").read_text()
                   .replace("max_force", "max_froce"))
    code, _, err = _call(capsys, "rig", "check", str(bad))
    assert code == 2 and "did you mean `max_force`?" in err


def test_set_without_equals_is_a_usage_error(capsys):
    code, _, err = _call(capsys, "run", "p1", "--set", "rate")
    assert "--set expects key=value" in _short(err, code, 2)[0]


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe", b"[1, 2]"])
def test_damaged_parameter_file_for_analyze(tmp_path, capsys, content):
    run = _write_strain_run(tmp_path / "run1")
    params = tmp_path / "params.json"
    params.write_bytes(content)
    code, _, err = _call(capsys, "analyze", str(run), "--params", str(params), "--no-figure")
    assert str(params) in _short(err, code, 2)[0]


def test_dry_run_of_a_real_rig_needs_no_hardware(tmp_path, capsys):
    """The dry run uses the rig file's one check and the simulated twin only."""
    code, out, err = _call(capsys, "run", "p3", "--rig", LAB_3D, "--dry-run")
    assert code == 0, err
    assert "dry run of p3 on the simulated twin of lab-3d" in out and "limit trip           no" \
        in out
    bad = tmp_path / "lab.toml"
    bad.write_text(Path(LAB_3D).read_text().replace("travel_max", "travel_mx"))
    code, _, err = _call(capsys, "run", "p3", "--rig", str(bad), "--dry-run")
    assert code == 2 and "travel_mx: unknown key; did you mean `travel_max`?" in err


def test_rerun_of_a_run_recorded_with_old_style_limits(tmp_path, capsys):
    """A configuration recorded before [limits] existed is refused with the fix, naming the
    run's metadata.json."""
    run = tmp_path / "run"
    assert _call(capsys, "run", "p3", "--out", str(run), "--no-figure")[0] == 0
    meta = json.loads((run / "metadata.json").read_text())
    config = meta["rig"]["config"]
    config["experiment"]["max_force"] = config.pop("limits")["max_force"]
    (run / "metadata.json").write_text(json.dumps(meta))
    code, _, err = _call(capsys, "rerun", str(run), "--out", str(tmp_path / "again"),
                         "--no-figure")
    (line,) = _short(err, code, 2)
    assert f"{run / 'metadata.json'} (the recorded rig): [experiment] max_force: moved to " \
           f"[limits]" in line
