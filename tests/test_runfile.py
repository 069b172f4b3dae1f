"""The run-folder reader: checks (damage named, warnings), bounded passes, reduction, export,
strict-JSON metadata, the documented ten-line numpy reader, and fuzzing (hypothesis)."""
from __future__ import annotations

import hashlib
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rundata.export import export_run
from rundata.recorder import HEADER_SIZE, Recorder, read_run
from rundata.runfile import FORMAT_VERSION, RunFileError, open_run

REPO = Path(__file__).resolve().parents[1]
COLUMNS = [("time", "s"), ("strain", "1"), ("force", "N"), ("segment", "index")]


def make_run(folder: Path, rows: int = 1000, status: str = "completed", seed: int = 0,
             finish: bool = True) -> np.ndarray:
    """A run folder as the Recorder writes it; returns the records."""
    rng = np.random.default_rng(seed)
    t = np.arange(rows) * 0.01
    data = np.column_stack([t, 0.01 * np.sin(t), rng.normal(0.1, 0.01, rows),
                            (t > t[-1] / 2).astype(float)])
    rec = Recorder(folder, COLUMNS, {"protocol": {"name": "demo", "control": "strain",
                                                  "height": 0.05},
                                     "rig": {"name": "test"}, "seed": seed})
    for i in range(0, rows, 128):
        rec.append(data[i:i + 128])
    if finish:
        rec.finish(status, "" if status == "completed" else "limit tripped: test")
    return data


def test_clean_run_reads_back_exactly_without_warnings(tmp_path):
    data = make_run(tmp_path / "r")
    run = open_run(tmp_path / "r")
    assert run.rows == 1000 and run.recorded_rows == 1000 and run.status == "completed"
    got = run.read()
    for j, (name, _) in enumerate(COLUMNS):
        assert np.array_equal(got[name], data[:, j])
    assert run.warnings == []
    assert run.nonfinite == {n: 0 for n, _ in COLUMNS}
    assert run.header["format_version"] == FORMAT_VERSION


def test_chunked_scan_and_reduce_match_numpy(tmp_path):
    data = make_run(tmp_path / "r", rows=1003)
    run = open_run(tmp_path / "r")
    seen = np.concatenate([b.copy() for _, b in run.scan(chunk_rows=100)])
    assert np.array_equal(seen, data)
    red = run.reduce(100)              # blocks of 11 rows, the last of 2
    k = red.block
    assert k == 11 and red.count.sum() == 1003 and red.count[-1] == 1003 - 91 * 11
    for j, (name, _) in enumerate(COLUMNS):
        col = data[:, j]
        blocks = [col[i:i + k] for i in range(0, 1003, k)]
        assert np.allclose(red.mean[name], [b.mean() for b in blocks], rtol=1e-14, atol=0)
        assert np.array_equal(red.min[name], [b.min() for b in blocks])
        assert np.array_equal(red.max[name], [b.max() for b in blocks])
        env = red.envelope()[name] if name != "time" else None
        if env is not None:   # every block's extremes, in the order they occurred
            order = [(b.min(), b.max()) if b.argmin() <= b.argmax() else (b.max(), b.min())
                     for b in blocks]
            assert np.array_equal(env, np.ravel(order))
    # a single-sample spike survives the decimation
    assert red.envelope()["force"].max() == data[:, 2].max()


def _reader_threads() -> list:
    import threading

    return [t for t in threading.enumerate() if t.name.startswith("runfile-read")]


def test_scan_reads_ahead_yet_each_chunk_holds_its_rows_until_the_next_is_asked(tmp_path):
    data = make_run(tmp_path / "r", rows=1003)
    run = open_run(tmp_path / "r")
    seen = []
    for row, block in run.scan(chunk_rows=100):
        assert np.array_equal(block, data[row:row + block.shape[0]])   # not yet overwritten
        seen.append(row)
    assert seen == list(range(0, 1003, 100)) and not _reader_threads()
    # a caller that stops early leaves no reader thread and no open file behind
    gen = run.scan(chunk_rows=100)
    next(gen), next(gen)
    gen.close()
    assert not _reader_threads()


def test_a_file_that_shrinks_while_scanned_is_an_error_naming_it(tmp_path):
    make_run(tmp_path / "r", rows=1000)
    run = open_run(tmp_path / "r")
    gen = run.scan(chunk_rows=100)
    next(gen)
    with open(run.data_path, "r+b") as fh:         # another process truncates the file
        fh.truncate(HEADER_SIZE + 450 * 32)
    with pytest.raises(RunFileError, match=r"data.bin: ended at row 450 .*changed while read"):
        for _ in gen:
            pass
    assert not _reader_threads()


@pytest.mark.parametrize("n, k", [(1003, 11), (1000, 10), (7, 1), (5, 9)])
def test_block_sums_equal_reduceat_and_propagate_nan_and_inf(n, k):
    from rundata.runfile import _block_sums

    block = np.random.default_rng(n).normal(size=(n, 4))
    block[3, 1] = np.nan
    block[min(n - 1, 4), 2] = np.inf
    block[n - 1, 3] = -np.inf
    ref = np.add.reduceat(block, np.arange(0, n, k), axis=0)
    got = _block_sums(block, k)
    assert got.shape == ref.shape
    assert np.allclose(got, ref, rtol=1e-14, atol=1e-14, equal_nan=True)
    assert np.array_equal(np.isnan(got), np.isnan(ref))


def test_truncated_file_reports_both_counts_and_drops_the_partial_record(tmp_path):
    make_run(tmp_path / "r", rows=1000)
    path = tmp_path / "r" / "data.bin"
    keep = HEADER_SIZE + 500 * 32 + 13            # 500 whole rows + 13 bytes of the next
    path.write_bytes(path.read_bytes()[:keep])
    run = open_run(tmp_path / "r")
    assert run.rows == 500
    text = "\n".join(run.warnings)
    assert "partial trailing record of 13 bytes" in text
    assert "holds 500 rows but metadata.json records 1000" in text and "truncated" in text
    assert read_run(tmp_path / "r")["time"].shape == (500,)


def test_nan_and_inf_are_counted_per_column(tmp_path):
    data = make_run(tmp_path / "r", rows=400)
    raw = bytearray((tmp_path / "r" / "data.bin").read_bytes())
    bad = data.copy()
    bad[10:30, 2] = np.nan
    bad[50, 1] = np.inf
    bad[60, 1] = -np.inf
    raw[HEADER_SIZE:] = bad.astype("<f8").tobytes()
    (tmp_path / "r" / "data.bin").write_bytes(bytes(raw))
    for reader in ("read", "reduce"):
        run = open_run(tmp_path / "r")
        run.read() if reader == "read" else run.reduce(37)
        assert run.nonfinite == {"time": 0, "strain": 2, "force": 20, "segment": 0}
        assert any("strain 2, force 20" in w for w in run.warnings)


@pytest.mark.parametrize("status", ["aborted", "failed"])
def test_status_other_than_completed_is_a_warning_with_the_reason(tmp_path, status):
    make_run(tmp_path / "r", status=status)
    w = open_run(tmp_path / "r").warnings
    assert len(w) == 1 and f"status {status!r}" in w[0] and "limit tripped: test" in w[0]


def test_interrupted_run_is_read_with_a_warning(tmp_path):
    make_run(tmp_path / "r", rows=300, finish=False)
    run = open_run(tmp_path / "r")
    assert run.status == "running" and run.rows == 300 and run.recorded_rows is None
    assert any("status 'running'" in w and "kill -9" in w for w in run.warnings)


@pytest.mark.parametrize("damage, expect", [
    (lambda d: (d / "metadata.json").write_text('{"protocol": {"name": "x'),
     r"metadata\.json: damaged metadata: not valid JSON"),
    (lambda d: (d / "metadata.json").write_bytes(b"\xff\xfe{}"),
     r"metadata\.json: not UTF-8 text"),
    (lambda d: (d / "metadata.json").write_text('{"hello": 1}'),
     r"metadata\.json: not a softrig run's metadata: missing 'protocol', 'rig', 'status'"),
    (lambda d: (d / "metadata.json").write_text("[1, 2]"),
     r"metadata\.json: damaged metadata: a JSON list"),
    (lambda d: (d / "metadata.json").unlink(), r"is not a run folder \(no metadata\.json\)"),
    (lambda d: (d / "data.bin").unlink(), r"no data\.bin"),
    (lambda d: (d / "data.bin").write_bytes(b"\xff" * 2000), r"data\.bin: header is not ASCII"),
    (lambda d: (d / "data.bin").write_bytes(b"SOFTRIG-F64\n{"), r"data\.bin: 13 bytes, shorter"),
    (lambda d: _patch_header(d, '"columns": []'), r"data\.bin: damaged header: 'columns'"),
    (lambda d: _patch_header(d, '"format_version": 99'), r"format version 99 is newer"),
    (lambda d: _patch_header(d, '"units": ["s"]'), r"'units' must list one unit per column"),
    (lambda d: _patch_header(d, '"dtype": "<f4"'), r"dtype '<f4' is not '<f8'"),
])
def test_damage_is_an_error_naming_the_file(tmp_path, damage, expect):
    make_run(tmp_path / "r")
    damage(tmp_path / "r")
    with pytest.raises(RunFileError, match=expect):
        open_run(tmp_path / "r")


def _patch_header(folder: Path, replacement: str) -> None:
    """Replace one key of data.bin's header JSON (keeping 1024 bytes)."""
    path = folder / "data.bin"
    raw = path.read_bytes()
    head = raw[:HEADER_SIZE].decode("ascii")
    key = replacement.split(":")[0]
    pattern = re.escape(key) + r': (\[[^\]]*\]|"[^"]*"|\d+)'
    new = re.sub(pattern, replacement, head, count=1) if key in head else \
        head.replace("{", "{" + replacement + ", ", 1)
    new = (new.rstrip().ljust(HEADER_SIZE - 1) + "\n").encode("ascii")
    path.write_bytes(new + raw[HEADER_SIZE:])


def test_metadata_is_strict_json_even_without_samples(tmp_path):
    rec = Recorder(tmp_path / "r", COLUMNS, {"protocol": {"name": "x"}, "rig": {},
                                             "value": math.nan})
    rec.finish("failed", "nothing recorded", summary={"peak_force": -math.inf,
                                                      "final_force": math.nan,
                                                      "np": np.float64(1.5)})
    text = (tmp_path / "r" / "metadata.json").read_text()
    meta = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert meta["summary"] == {"peak_force": None, "final_force": None, "np": 1.5}
    assert meta["value"] is None and meta["rows"] == 0


def test_old_metadata_with_nan_is_read_with_a_warning(tmp_path):
    make_run(tmp_path / "r")
    path = tmp_path / "r" / "metadata.json"
    path.write_text(path.read_text().replace('"seed": 0', '"seed": NaN'))
    run = open_run(tmp_path / "r")
    assert math.isnan(run.metadata["seed"]) and any("NaN/Infinity" in w for w in run.warnings)


def test_documented_ten_line_numpy_reader_reads_the_file(tmp_path):
    """The snippet in docs/run-format.md, executed as written, on a recorded file."""
    data = make_run(tmp_path / "r", rows=777)
    doc = (REPO / "docs" / "run-format.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    assert len(snippet.strip().splitlines()) <= 10
    assert set(re.findall(r"^\s*(?:import|from)\s+(\w+)", snippet, re.M)) == {"json", "numpy"}
    env: dict = {}
    exec(compile(snippet, "run-format.md", "exec"), env)
    table, names = env["read_data"](str(tmp_path / "r" / "data.bin"))
    assert names == [n for n, _ in COLUMNS]
    assert np.array_equal(table, data)


def test_csv_and_hdf5_exports_hold_every_row_and_refuse_to_overwrite(tmp_path):
    h5py = pytest.importorskip("h5py")
    data = make_run(tmp_path / "r", rows=3000)
    run = open_run(tmp_path / "r")
    [csv] = export_run(run, "csv")
    back = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert csv.read_text().splitlines()[0] == "time [s],strain [1],force [N],segment [index]"
    assert np.allclose(back, data, rtol=1e-9, atol=0)
    [h5] = export_run(run, "hdf5", tmp_path / "x.h5")
    with h5py.File(h5) as f:
        grp = f["entry/data"]
        assert f["entry"].attrs["NX_class"] == "NXentry" and grp.attrs["signal"] == "force"
        for j, (name, unit) in enumerate(COLUMNS):
            assert np.array_equal(grp[name][:], data[:, j])
            # the protocol step is a count: stored as an integer, without a unit
            assert grp[name].attrs.get("units") == (None if name == "segment" else unit)
        meta = json.loads(f["entry/notes/data"][()])
        assert meta["status"] == "completed"
    with pytest.raises(FileExistsError, match="--force"):
        export_run(run, "csv")
    export_run(run, "csv", force=True)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == \
        ["data.bin", "data.csv", "metadata.json"]


def test_cli_warns_and_writes_warnings_into_fit_json(tmp_path):
    """A truncated, aborted run: fit says so on stdout and in fit.json."""
    folder = tmp_path / "r"
    t = np.linspace(0, 200, 2001)
    u = 1e-3 * np.minimum(t / 100, 1.0)
    F = 50 * u ** 1.5 + np.random.default_rng(1).normal(0, 1e-5, t.size)
    rec = Recorder(folder, [("time", "s"), ("strain", "1"), ("force", "N")],
                   {"protocol": {"name": "x", "control": "strain", "height": 0.01},
                    "rig": {"name": "t"}})
    rec.append(np.column_stack([t, u / 0.01, F]))
    rec.finish("aborted", "limit tripped: force")
    path = folder / "data.bin"
    path.write_bytes(path.read_bytes()[:HEADER_SIZE + 1500 * 24])
    out = subprocess.run([sys.executable, "-m", "app.cli", "fit", str(folder), "--model", "kv",
                          "--no-figure"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "warning: " in out.stdout and "holds 1500 rows but metadata.json records 2001" \
        in out.stdout and "status 'aborted'" in out.stdout
    fit = json.loads((folder / "fit.json").read_text())
    assert any("truncated" in w for w in fit["warnings"]["r"])


# ------------------------------------------------------------------ fuzzing
def _digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir()}


def _read_everything(folder: Path) -> None:
    """What every command does with a run folder; only RunFileError may come out."""
    try:
        run = open_run(folder)
        run.read()
        run.reduce(7)
        _ = run.warnings
    except RunFileError:
        pass


FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@FUZZ
@given(meta=st.binary(max_size=400), data=st.binary(max_size=3000))
def test_fuzz_arbitrary_bytes(tmp_path_factory, meta, data):
    folder = tmp_path_factory.mktemp("fz")
    (folder / "metadata.json").write_bytes(meta)
    (folder / "data.bin").write_bytes(data)
    before = _digest(folder)
    _read_everything(folder)
    assert _digest(folder) == before


@FUZZ
@given(which=st.sampled_from(["metadata.json", "data.bin"]),
       edits=st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 255)), max_size=8),
       cut=st.one_of(st.none(), st.integers(0, 40000)))
def test_fuzz_mutated_valid_runs(tmp_path_factory, which, edits, cut):
    folder = tmp_path_factory.mktemp("fz")
    make_run(folder / "r", rows=1000)
    path = folder / "r" / which
    raw = bytearray(path.read_bytes())
    for pos, byte in edits:
        if raw:
            raw[pos % len(raw)] = byte
    path.write_bytes(bytes(raw[:cut] if cut is not None else raw))
    before = _digest(folder / "r")
    _read_everything(folder / "r")
    assert _digest(folder / "r") == before


@FUZZ
@given(header=st.dictionaries(st.sampled_from(["columns", "units", "dtype", "header_bytes",
                                               "format_version", "layout"]),
                              st.one_of(st.none(), st.integers(-5, 5), st.text(max_size=5),
                                        st.lists(st.text(max_size=3), max_size=4))))
def test_fuzz_header_json(tmp_path_factory, header):
    folder = tmp_path_factory.mktemp("fz")
    make_run(folder / "r", rows=10)
    path = folder / "r" / "data.bin"
    text = "SOFTRIG-F64\n" + json.dumps(header) + "\n"
    if len(text) < HEADER_SIZE:
        path.write_bytes(text.ljust(HEADER_SIZE).encode() + path.read_bytes()[HEADER_SIZE:])
    _read_everything(folder / "r")


# ------------------------------------------------------------------ long runs reach the fit
def _sdves_run(folder: Path, n: int, sigma: float, seed: int = 4) -> None:
    """A strain-controlled run folder: SDVES (Table II set 1a) force of a ramp–hold–ramp
    with white noise σ (N), n samples."""
    import models
    from core.geometry import displacement_from_strain_3d

    height = 0.08815
    t = np.linspace(0.0, 600.0, n)
    eps = np.interp(t, [0, 200, 400, 600], [0, 0.03, 0.03, 0.0])
    u = displacement_from_strain_3d(eps, height)
    F = models.sdves_force(t, u, models.preset("1a"), u_before=0.0)
    F = F + np.random.default_rng(seed).normal(0.0, sigma, n)
    rec = Recorder(folder, [("time", "s"), ("strain", "1"), ("force", "N"),
                            ("segment", "index")],
                   {"protocol": {"name": "synthetic", "control": "strain", "height": height},
                    "rig": {"name": "none"}})
    rec.append(np.column_stack([t, eps, F, np.zeros(n)]))
    rec.finish("completed")


@pytest.mark.slow   # a statistical check: two SDVES fits, one of 200 000 samples
def test_block_means_keep_the_estimates_and_standard_errors_of_every_sample(tmp_path):
    """The reduction app.services.run_traces documents: fitting means of k = 20 samples gives the
    parameters and standard errors of the fit of every sample (white noise): estimates
    within 0.3 standard errors, standard errors within 10 %."""
    from app.services.run_traces import reduction_note, trace_from_run
    from models.fit import fit_model

    _sdves_run(tmp_path / "r", 200_000, 2e-3)
    full = trace_from_run(tmp_path / "r", max_samples=0)
    reduced = trace_from_run(tmp_path / "r", max_samples=10_000)
    assert full.n == 200_000 and reduced.n == 10_000
    assert reduced.meta["reduction"]["block"] == 20 and "means of 20" in reduction_note(
        reduced.meta) and reduction_note(full.meta) == ""
    fixed = {"u_c": 2.6e-3}
    a = fit_model("sdves", [full], fixed=fixed)
    b = fit_model("sdves", [reduced], fixed=fixed)
    for name in a.free:
        se = a.stderr[name]
        assert abs(a.params[name] - b.params[name]) < 0.3 * se, name
        assert b.stderr[name] == pytest.approx(se, rel=0.10), name


def test_export_to_a_pipe_writes_into_it_and_never_replaces_it(tmp_path):
    """A device or pipe given as --output (with --force) is written in place: the export
    must not rename its temporary file over it (as root that would replace /dev/full)."""
    import os
    import stat
    import threading

    data = make_run(tmp_path / "r", rows=500)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    export_run(open_run(tmp_path / "r"), "csv", fifo, force=True)
    reader.join()
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    lines = got[0].decode().splitlines()
    assert lines[0].startswith("time [s]") and len(lines) == 1 + data.shape[0]


def test_a_run_records_the_installed_softrig_version(tmp_path):
    """metadata.json's software_version is the version pip installed (the package metadata,
    which pyproject.toml takes from core/version.py), without importlib.metadata at run
    time."""
    from importlib.metadata import version

    make_run(tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "metadata.json").read_text())
    assert meta["software_version"] == version("softrig")
    assert re.fullmatch(r"\d+\.\d+\.\d+", meta["software_version"])
