"""Outputs in one documented place (issue 25): without --out every command writes under the
data folder ($SOFTRIG_DATA, else the platform's user data location), in the sub-folder of its
kind, created when missing; a design never opens a device."""
from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main
from app.services.data_folder import KINDS, data_folder, default_folder

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("environ, platform, expected", [
    ({"SOFTRIG_DATA": "/data/x", "HOME": "/h"}, "linux", "/data/x"),
    ({"HOME": "/h"}, "linux", "/h/.local/share/softrig"),
    ({"HOME": "/h", "XDG_DATA_HOME": "/xdg"}, "linux", "/xdg/softrig"),
    ({"HOME": "/h"}, "darwin", "/h/Library/Application Support/softrig"),
    ({"HOME": "/h", "LOCALAPPDATA": "/appdata"}, "win32", "/appdata/softrig"),
    ({"HOME": "/h", "SOFTRIG_DATA": ""}, "freebsd14", "/h/.local/share/softrig"),
])
def test_the_data_folder_by_platform_and_environment(environ, platform, expected):
    assert data_folder(environ, platform) == Path(expected)


@pytest.fixture
def data(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "not-yet" / "data"
    monkeypatch.setenv("SOFTRIG_DATA", str(folder))
    monkeypatch.chdir(tmp_path)           # nothing may land in the current folder
    return folder


def test_default_folders_are_created_when_missing(data):
    for kind in KINDS:
        assert default_folder(kind) == data / kind and (data / kind).is_dir()
    with pytest.raises(ValueError, match="unknown kind of output 'films'"):
        default_folder("films")


def _only_in(data: Path, kind: str, tmp_path: Path) -> list[Path]:
    """The entries of the data folder's ``kind`` but the runs' catalog index
    (``catalog.sqlite``, beside the run folders); and nothing written beside the data
    folder."""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not-yet"]
    return sorted(p for p in (data / kind).iterdir() if not p.name.startswith("catalog.sqlite"))


def test_run_and_commission_without_out_write_into_the_data_folder(data, tmp_path, capsys):
    assert main(["run", "p1", "--set", "hold=5 s", "--no-figure"]) == 0
    [run] = _only_in(data, "runs", tmp_path)
    assert run.name.endswith("-p1") and (run / "data.bin").is_file()
    assert f"run folder      {run}" in capsys.readouterr().out
    assert main(["rig", "commission", "sim-3d", "--skip", "force-drift"]) == 0
    [report] = _only_in(data, "commissioning", tmp_path)
    assert report.name.startswith("sim-3d-") and (report / "commissioning.txt").is_file()


def test_calibration_without_out_and_its_advice_for_a_built_in_rig(data, tmp_path, capsys):
    assert main(["calibrate", "force", "--rig", "sim-3d", "--simulate-masses", "--points",
                 "100 g, 200 g", "--settle", "0", "--average", "1"]) == 0
    [cal] = _only_in(data, "calibrations", tmp_path)
    out = capsys.readouterr().out
    assert cal.name.startswith("sim-3d-force-") and f"wrote {cal}" in out
    assert "sim-3d.toml is a built-in rig (inside the installed package): copy it to a file "\
           "of your own" in out and "pass --rig my-rig.toml" in out


def test_design_without_out_twice_and_on_a_real_rig_without_opening_it(data, tmp_path,
                                                                       capsys, monkeypatch):
    args = ["design", "--model", "1a", "--protocol", "p1", "--vary", "rate=2e-5,3e-5",
            "--show", "2"]
    assert main(args) == 0
    assert main(args) == 0                      # the next design does not refuse (no --force)
    assert len(_only_in(data, "designs", tmp_path)) == 2

    import serial

    def no_port(*a, **k):
        raise AssertionError("design opened a serial port")
    monkeypatch.setattr(serial, "serial_for_url", no_port)
    monkeypatch.setattr(serial, "Serial", no_port)
    lab = str(REPO / "drivers" / "rigs" / "lab-3d.toml")
    assert main(args + ["--rig", lab, "--sigma", "0.5 mN"]) == 0, capsys.readouterr().err
    assert main(args + ["--rig", lab]) == 2
    assert "give the force noise with --sigma" in capsys.readouterr().err


# ------------------------------------------------------------------ messages that agree
def test_eta_waits_for_the_pace_of_the_protocol_itself(monkeypatch):
    """A long set-up before the first progress report (here 1000 s of wall time, a contact
    search say) must not enter the estimate: the pace is measured from the first report."""
    import io

    import protocols
    from app.cli import run as cli_run
    from protocols.engine.events import Progress

    now = [1000.0]
    monkeypatch.setattr(cli_run.time, "monotonic", lambda: now[0])
    stream = io.StringIO()
    progress = cli_run._Progress(protocols.standard(1), stream=stream)
    now[0] = 2000.0                          # the set-up took 1000 s
    seen = []
    for frac, wall in ((0.001, 2000.0), (0.006, 2000.5), (0.02, 2001.9), (0.101, 2010.0)):
        now[0] = wall
        progress.handle(Progress(0.0, fraction=frac, value=0.0, elapsed=0.0, strain=0.0))
        seen.append(stream.getvalue().rsplit("\r", 1)[-1])
    assert all("ETA    … s" in line for line in seen[:2])       # < 1 s, then < 1 % measured
    # 0.019 of the protocol in 1.9 s: 0.98 left takes 98 s; then 0.1 in 10 s: 89.9 s left
    assert "ETA 1 min 38 s" in seen[2] and "ETA 1 min 30 s" in seen[3]


def test_protocols_show_lists_only_the_protocols_parameters(capsys):
    assert main(["protocols", "show", "p3"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "parameters" in ln)
    assert "cycles=10" in line and "number" not in line


def test_a_fit_of_block_means_says_so(tmp_path, capsys):
    from tests.test_fit import _write_strain_run

    run = _write_strain_run(tmp_path / "run1")
    assert main(["fit", str(run), "--model", "kv", "--no-figure", "--max-samples",
                 "1000"]) == 0
    out = capsys.readouterr().out
    assert "means of" in out and "no decimation" not in out
    assert "run1 are block means" in out and "RSS and RMS are of the means" in out
    assert main(["fit", str(run), "--model", "kv", "--no-figure", "--max-samples", "0"]) == 0
    assert "no decimation: every sample enters the fit" in capsys.readouterr().out


def test_a_sweep_points_time_counts_its_fit(tmp_path):
    """The time a point reports is its run and its fit (the fit was left out)."""
    import concurrent.futures as cf

    from app.services.sweep import plan_sweep, run_sweep

    sweep = plan_sweep("p4", "sim-3d", vary=["cycles=1"], out=tmp_path / "s", fit="kv")
    with cf.ThreadPoolExecutor(1) as ex:
        [row] = run_sweep(sweep, ex)
    assert row["status"] == "completed" and "fit_k" in row
    assert row["wall_time"] >= row["run_wall_time"] + row["fit_wall_time"] > row["run_wall_time"]
