"""Exports of the full-rate stream (fullrate.bin): HDF5 group and CSV second file holding
exactly its records, written in chunks, and what a truncated or damaged fullrate.bin does
(exported up to its last whole record with a warning; a damaged header stops the export
before anything is written, naming the file)."""
from __future__ import annotations

import numpy as np
import pytest

import protocols
from app.cli import main
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from rundata import export as export_mod
from rundata.export import export_run, fullrate_csv_path
from rundata.runfile import HEADER_SIZE, RunFileError, decode_header, open_extra, open_run


@pytest.fixture(scope="module")
def oversampled(tmp_path_factory):
    """A real oversampled strain run: force at 1 kS/s recorded at 50 S/s, the hold's
    full-rate rows in fullrate.bin."""
    folder = tmp_path_factory.mktemp("over") / "run"
    rig = build_rig("sim-3d", seed=1, overrides={"force": {"rate": 1000.0, "block_size": 200}})
    res = Runner(rig, protocols.standard(1, rate=1e-3, hold=20.0),
                 RunOptions(out_dir=folder, record_rate=50.0, full_rate_segments=(1,))).run()
    rig.close()
    assert res.status == "completed", res.reason
    return folder


def _raw(path):
    """(column names, records) of a data file read with numpy alone (docs/run-format.md)."""
    header = decode_header(path, path.read_bytes()[:HEADER_SIZE])
    raw = np.fromfile(path, dtype="<f8", offset=HEADER_SIZE)
    n = len(header["columns"])
    return header["columns"], raw[:raw.size // n * n].reshape(-1, n)


def _copy(folder, dest):
    dest.mkdir()
    for f in folder.iterdir():
        if f.suffix in (".bin", ".json"):
            (dest / f.name).write_bytes(f.read_bytes())
    return dest


def test_hdf5_export_holds_the_full_rate_records_in_their_own_nxdata(oversampled, tmp_path):
    h5py = pytest.importorskip("h5py")
    names, full = _raw(oversampled / "fullrate.bin")
    dnames, data = _raw(oversampled / "data.bin")
    paths = export_run(open_run(oversampled), "hdf5", tmp_path / "x.h5")
    assert paths == [tmp_path / "x.h5"]
    with h5py.File(paths[0]) as f:
        grp, main_grp = f["entry/fullrate"], f["entry/data"]
        assert grp.attrs["NX_class"] == "NXdata" and grp.attrs["axes"] == "time"
        assert list(grp.attrs["segments"]) == [1]
        assert sorted(grp) == sorted(names)
        for j, name in enumerate(names):
            assert np.array_equal(grp[name][:], full[:, j], equal_nan=True)
        assert grp["force"].attrs["units"] == "N"
        for j, name in enumerate(dnames):
            assert np.array_equal(main_grp[name][:], data[:, j], equal_nan=True)
        # no live model: the model columns are NaN by design, counted for both files
        notes = [w.decode() for w in f["entry/run/warnings"][()]]
        assert len(notes) == 2 and all("NaN/inf values per column: model_force" in w
                                       for w in notes)
        assert "fullrate.bin" in notes[1]


def test_csv_export_writes_a_second_file_for_the_full_rate_records(oversampled, tmp_path,
                                                                   monkeypatch):
    """Written in chunks (a chunk of 1000 rows forces several passes) into NAME.fullrate.csv."""
    monkeypatch.setattr(export_mod, "_CSV_CHUNK_ROWS", 1000)
    names, full = _raw(oversampled / "fullrate.bin")
    out = tmp_path / "d.csv"
    paths = export_run(open_run(oversampled), "csv", out)
    assert paths == [out, tmp_path / "d.fullrate.csv"] and full.shape[0] > 3000
    text = paths[1].read_text()
    assert text.splitlines()[0].split(",")[:2] == ["time [s]", "setpoint_strain [1]"]
    back = np.loadtxt(paths[1], delimiter=",", skiprows=1)
    assert back.shape == full.shape
    assert np.allclose(back, full, rtol=1e-9, atol=1e-300, equal_nan=True)
    # both refuse to be overwritten without --force, and neither is touched then
    before = paths[1].stat().st_mtime_ns
    with pytest.raises(FileExistsError):
        export_run(open_run(oversampled), "csv", out)
    assert paths[1].stat().st_mtime_ns == before
    out.unlink()
    with pytest.raises(FileExistsError, match="fullrate"):
        export_run(open_run(oversampled), "csv", out)
    assert not out.exists()
    assert fullrate_csv_path(open_run(oversampled), tmp_path / "x") == tmp_path / "x.fullrate.csv"


def test_truncated_fullrate_is_exported_to_its_last_whole_record_with_a_warning(oversampled,
                                                                                tmp_path):
    run_dir = _copy(oversampled, tmp_path / "run")
    path = run_dir / "fullrate.bin"
    names, full = _raw(path)
    row = 8 * len(names)
    keep = full.shape[0] // 2
    with open(path, "r+b") as fh:               # half the records and 3 bytes of the next
        fh.truncate(HEADER_SIZE + keep * row + 3)
    extra = open_extra(open_run(run_dir))
    assert extra is not None and extra.rows == keep
    text = " ".join(extra.warnings)
    assert "partial trailing record of 3 bytes" in text
    assert f"holds {keep} rows but metadata.json records {full.shape[0]}" in text
    [csv, second] = export_run(open_run(run_dir), "csv")
    back = np.loadtxt(second, delimiter=",", skiprows=1)
    assert np.allclose(back, full[:keep], rtol=1e-9, atol=1e-300, equal_nan=True)


@pytest.mark.parametrize("damage", ["magic", "json"])
def test_damaged_fullrate_stops_the_export_before_anything_is_written(oversampled, tmp_path,
                                                                      capsys, damage):
    run_dir = _copy(oversampled, tmp_path / "run")
    path = run_dir / "fullrate.bin"
    raw = bytearray(path.read_bytes())
    if damage == "magic":
        raw[:4] = b"XXXX"
    else:
        raw[12:13] = b"x"                       # the JSON no longer opens with {
    path.write_bytes(bytes(raw))
    files = sorted(p.name for p in run_dir.iterdir())
    for fmt in ("csv", "hdf5"):
        with pytest.raises(RunFileError, match="fullrate.bin"):
            export_run(open_run(run_dir), fmt)
    assert sorted(p.name for p in run_dir.iterdir()) == files       # nothing written
    assert path.read_bytes() == bytes(raw)                           # nothing changed
    code = main(["export", str(run_dir), "--csv"])
    err = capsys.readouterr().err
    assert code == 2 and "fullrate.bin" in err
    assert sorted(p.name for p in run_dir.iterdir()) == files
    # the data themselves can still be exported, leaving the full-rate stream out
    assert main(["export", str(run_dir), "--csv", "--no-fullrate"]) == 0
    assert sorted(p.name for p in run_dir.iterdir()) == sorted(files + ["data.csv"])


def test_cli_export_prints_both_files(oversampled, tmp_path, capsys):
    out = tmp_path / "e.csv"
    assert main(["export", str(oversampled), "--csv", "--output", str(out)]) == 0
    lines = capsys.readouterr().out.split()
    assert lines[-2:] == [str(out), str(tmp_path / "e.fullrate.csv")]
