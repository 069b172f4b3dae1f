"""The HDF5 export as NeXus readers see it: every exported file is validated by independent
NeXus tools from PyPI — nexusformat (the NeXpy project's reader: its base-class validator
and its application-definition validator against docs/NXsoftrig.nxdl.xml) and punx
(NeXus' own validation utility) — and the fields a reader looks for are read back with
nexusformat: the NeXus fields of the entry, the default plot, compressed chunked columns
equal to data.bin with integer columns as integers, units that pint (an independent unit
library) parses with the column's dimension, browsable metadata groups, and the pandas
recipe of docs/run-format.md."""
from __future__ import annotations

import datetime as dt
import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest

import protocols
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from rundata.export import export_run
from rundata.runfile import open_extra, open_run

h5py = pytest.importorskip("h5py")
nexus = pytest.importorskip("nexusformat.nexus")
validate = pytest.importorskip("nexusformat.nexus.validate")
pint = pytest.importorskip("pint")

DOCS = Path(__file__).resolve().parents[1] / "docs"
NXDL = DOCS / "NXsoftrig.nxdl.xml"

#: a unit of the physical dimension each column must have, in base units (pint compares)
DIMENSIONS = {"time": "s", "strain": "1", "setpoint_strain": "1", "model_strain": "1",
              "position": "m", "setpoint_position": "m", "force": "kg * m / s**2",
              "model_force": "kg * m / s**2", "pressure": "kg / m / s**2",
              "setpoint_pressure": "kg / m / s**2", "force_raw": "kg * m**2 / A / s**3",
              "model_force_discrepancy": "kg * m / s**2", "model_strain_discrepancy": "1",
              "model_adequacy": "1", "model_misfit_sigma": "1"}


def _run(folder, rig_name, protocol, **options):
    rig = build_rig(rig_name, seed=3, overrides=options.pop("overrides", None))
    try:
        res = Runner(rig, protocol, RunOptions(out_dir=folder, seed=3, **options)).run()
    finally:
        rig.close()
    assert res.status == "completed", res.reason
    return folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Short real runs of each kind: strain control, strain control oversampled (block
    means with a `samples` column, the hold's full-rate records in fullrate.bin), stress
    control (sim-2d)."""
    root = tmp_path_factory.mktemp("nexus")
    return {
        "strain": _run(root / "strain", "sim-3d", protocols.standard(1, rate=2e-3, hold=10.0)),
        "oversampled": _run(root / "over", "sim-3d", protocols.standard(1, rate=2e-3,
                                                                          hold=10.0),
                            overrides={"force": {"rate": 1000.0, "block_size": 200}},
                            record_rate=50.0, full_rate_segments=(1,)),
        "stress": _run(root / "stress", "sim-2d", protocols.standard(
            8, cycles=1, history_cycles=0, frequency=0.01, frames_per_cycle=40)),
    }


@pytest.fixture(scope="module")
def exported(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("h5")
    return {kind: export_run(open_run(folder), "hdf5", out / f"{kind}.h5")[0]
            for kind, folder in runs.items()}


KINDS = ("strain", "oversampled", "stress")


class _Counter(logging.Handler):
    """Collects nexusformat's validation messages by level."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records = []

    def emit(self, record):
        self.records.append((record.levelno, record.getMessage()))


def _nexusformat_problems(run_validation):
    """Warnings and errors nexusformat's validator logs while ``run_validation()`` runs."""
    handler = _Counter()
    validate.logger.addHandler(handler)
    level = validate.logger.level
    validate.logger.setLevel(logging.WARNING)
    try:
        run_validation()
    finally:
        validate.logger.removeHandler(handler)
        validate.logger.setLevel(level)
    # (its headers and totals are logged at CRITICAL)
    return [msg.strip() for lvl, msg in handler.records
            if lvl in (logging.WARNING, logging.ERROR)]


@pytest.mark.parametrize("kind", KINDS)
def test_nexusformat_finds_no_warning_or_error_against_the_base_classes(exported, kind):
    problems = _nexusformat_problems(lambda: validate.validate_file(str(exported[kind])))
    assert problems == []


@pytest.mark.parametrize("kind", KINDS)
def test_the_file_conforms_to_the_definition_it_names(exported, kind):
    with nexus.nxopen(str(exported[kind])) as root:
        assert root.entry.definition.nxvalue == "NXsoftrig"
    problems = _nexusformat_problems(lambda: validate.validate_application(
        str(exported[kind]), application=str(NXDL)))
    assert problems == []
    assert validate.lint_nxdl(str(NXDL)) == []             # the definition itself is sound


def test_the_definition_catches_a_file_without_its_fields(exported, tmp_path):
    """The application validation can fail: the same file without title and with segment as
    float is refused."""
    broken = tmp_path / "broken.h5"
    broken.write_bytes(exported["strain"].read_bytes())
    with h5py.File(broken, "a") as f:
        del f["entry/title"]
        seg = f["entry/data/segment"][()]
        del f["entry/data/segment"]
        f["entry/data/segment"] = seg.astype(float)
    problems = _nexusformat_problems(lambda: validate.validate_application(
        str(broken), application=str(NXDL)))
    assert any("required field" in p for p in problems)
    assert any("NX_INT" in p for p in problems)


@pytest.mark.parametrize("kind", KINDS)
def test_punx_finds_nothing_but_softrigs_own_definition_and_collections(exported, kind):
    """punx (0.3.5, NeXus definitions v2018.5) knows only NIAC definitions (an ERROR
    "unrecognized NXDL specification" for NXsoftrig) and flags everything inside an
    NXcollection — the NeXus base class meant for non-NeXus content — as a WARN; nothing
    else may be found."""
    punx_validate = pytest.importorskip("punx.validate")
    validator = punx_validate.Data_File_Validator()
    validator.validate(str(exported[kind]))
    bad = [(f.h5_address, f.test_name, str(f.status), f.comment)
           for f in validator.validations if str(f.status) in ("ERROR", "WARN")]
    expected_error = [b for b in bad if b[0] == "/entry" and "unrecognized NXDL" in b[3]]
    collections = [b for b in bad if b[2] == "WARN"
                   and b[3] == "NXcollection contains non-NeXus content"]
    assert len(expected_error) == 1
    assert sorted(bad) == sorted(expected_error + collections)
    assert collections                                # the metadata groups are there


@pytest.mark.parametrize("kind", KINDS)
def test_the_entry_has_the_fields_a_nexus_reader_looks_for(runs, exported, kind):
    meta = open_run(runs[kind]).metadata
    with nexus.nxopen(str(exported[kind])) as root:
        entry = root.entry
        assert root.attrs["default"] == "entry" and entry.attrs["default"] == "data"
        assert entry.title.nxvalue == meta["protocol"]["title"]
        start = dt.datetime.fromisoformat(entry.start_time.nxvalue)
        end = dt.datetime.fromisoformat(entry.end_time.nxvalue)
        assert start == dt.datetime.strptime(meta["started_at"], "%Y-%m-%dT%H:%M:%S%z")
        assert end == dt.datetime.strptime(meta["ended_at"], "%Y-%m-%dT%H:%M:%S%z")
        assert start.utcoffset() is not None and start <= end
        assert entry.program_name.nxvalue == "softrig"
        assert entry.program_name.attrs["version"] == meta["software_version"]
        assert entry.collection_time.nxvalue == pytest.approx(meta["summary"]["duration"])
        assert entry.collection_time.attrs["units"] == "s"
        for old_attr in ("start_time", "end_time", "title"):     # fields, not attributes
            assert old_attr not in entry.attrs


@pytest.mark.parametrize("kind,signal", [("strain", "force"), ("oversampled", "force"),
                                         ("stress", "strain")])
def test_the_default_plot_is_the_measured_response_against_time(exported, kind, signal):
    """What a NeXus reader plots first (NXroot@default → NXentry@default → NXdata@signal
    against @axes): the force under strain control, the measured strain under stress
    control (not the force: there it is the applied pressure times the area)."""
    with nexus.nxopen(str(exported[kind])) as root:
        plot = root.plottable_data
        assert plot.nxpath == "/entry/data"
        assert plot.nxsignal.nxname == signal
        assert [a.nxname for a in plot.nxaxes] == ["time"]
    with h5py.File(exported[kind]) as f:
        assert [x.decode() if isinstance(x, bytes) else x for x in
                f["entry/data"].attrs["auxiliary_signals"]] == [f"model_{signal}"]


@pytest.mark.parametrize("kind", KINDS)
def test_columns_are_compressed_chunks_equal_to_data_bin_with_integers_as_integers(
        runs, exported, kind):
    run = open_run(runs[kind])
    data = run.read()
    with h5py.File(exported[kind]) as f:
        group = f["entry/data"]
        assert list(group) == run.columns                        # in record order
        for name in run.columns:
            ds = group[name]
            assert ds.chunks is not None and ds.compression == "gzip" and ds.shuffle
            if name in ("segment", "samples"):
                assert ds.dtype.kind == "i"
                assert np.array_equal(ds[()], data[name].astype(np.int64))
            else:
                assert ds.dtype == np.float64
                assert np.array_equal(ds[()], data[name], equal_nan=True)
    assert ("samples" in run.columns) == (kind == "oversampled")


@pytest.mark.parametrize("kind", KINDS)
def test_units_are_unit_strings_of_the_right_dimension_or_absent(runs, exported, kind):
    ureg = pint.UnitRegistry()
    run = open_run(runs[kind])
    with h5py.File(exported[kind]) as f:
        for group in ("entry/data", "entry/fullrate"):
            if group not in f:
                continue
            for name, ds in f[group].items():
                units = ds.attrs.get("units")
                if name in ("segment", "samples"):
                    assert units is None                         # counts: no unit
                    continue
                parsed = ureg.parse_units(units)                 # raises for "index" etc.
                base = re.sub(r"_(sd|std|min|max)$", "", name)
                assert parsed.dimensionality == ureg.parse_units(
                    DIMENSIONS[base]).dimensionality, (name, units)
                assert units == run.units.get(name, units)


def test_the_full_rate_records_have_their_own_nxdata(runs, exported):
    full = open_extra(open_run(runs["oversampled"]))
    data = full.read()
    with h5py.File(exported["oversampled"]) as f:
        group = f["entry/fullrate"]
        assert group.attrs["NX_class"] == "NXdata" and group.attrs["signal"] == "force"
        assert list(group.attrs["segments"]) == [1]
        for name in full.columns:
            assert np.array_equal(group[name][()], data[name].astype(group[name].dtype),
                                  equal_nan=True)
            assert group[name].compression == "gzip"


@pytest.mark.parametrize("kind", KINDS)
def test_rig_devices_limits_protocol_and_version_are_browsable_groups(runs, exported, kind):
    meta = open_run(runs[kind]).metadata
    config = meta["rig"]["config"]
    with nexus.nxopen(str(exported[kind])) as root:
        entry = root.entry
        inst = entry.instrument
        assert inst.nxclass == "NXinstrument" and inst.name.nxvalue == meta["rig"]["name"]
        assert inst.rig_file.path.nxvalue == meta["rig"]["source"]
        assert inst.limits.nxclass == "NXcollection"
        for key, value in config["limits"].items():
            assert inst.limits[key].nxvalue == pytest.approx(value)
        if "max_force" in config["limits"]:
            assert inst.limits.max_force.attrs["units"] == "N"
        for role, settings in config["devices"].items():
            device = inst[role]
            assert device.nxclass == "NXcollection"
            assert device.backend.nxvalue == settings["backend"]
            for key, value in meta["devices"][role].items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    assert device.report[key].nxvalue == pytest.approx(value)
        assert entry.sample.nxclass == "NXsample"
        if meta["protocol"]["height"] is not None:
            assert entry.sample.thickness.nxvalue == pytest.approx(meta["protocol"]["height"])
            assert entry.sample.thickness.attrs["units"] == "m"
        protocol = entry.protocol
        assert protocol.nxclass == "NXcollection"
        assert protocol.title.nxvalue == meta["protocol"]["title"]
        segments = meta["protocol"]["source"]["segments"]
        for i, segment in enumerate(segments):
            assert protocol.source[f"segments_{i}"].type.nxvalue == segment["type"]
        if meta["model"] is None:                         # no live model in this run
            assert "model" not in entry
        else:
            for key, value in meta["model"]["params"].items():
                assert entry.model.params[key].nxvalue == pytest.approx(value)
        assert entry.run.status.nxvalue == "completed"
        assert entry.run.summary.samples.nxvalue == meta["summary"]["samples"]
        assert entry.notes.type.nxvalue == "application/json"
        assert json.loads(entry.notes.data.nxvalue) == meta
        run = open_run(runs[kind])
        for _ in run.scan():                      # the reader's checks, NaN counts included
            pass
        full = open_extra(run)
        if full is not None:
            for _ in full.scan():
                pass
        expected = run.warnings + (full.warnings if full is not None else [])
        assert list(np.atleast_1d(entry.run.warnings.nxvalue)) == expected


def test_an_interrupted_run_has_no_end_time_and_says_so(runs, exported, tmp_path):
    """A run folder whose status is still "running": no end_time, the status and the
    reader's warning in /entry/run; still valid NeXus and NXsoftrig."""
    folder = tmp_path / "interrupted"
    folder.mkdir()
    (folder / "data.bin").write_bytes((runs["strain"] / "data.bin").read_bytes())
    meta = json.loads((runs["strain"] / "metadata.json").read_text())
    meta["status"] = "running"
    for key in ("ended_at", "rows", "summary"):
        meta.pop(key)
    (folder / "metadata.json").write_text(json.dumps(meta))
    [path] = export_run(open_run(folder), "hdf5", tmp_path / "i.h5")
    with nexus.nxopen(str(path)) as root:
        assert "end_time" not in root.entry and "start_time" in root.entry
        assert root.entry.run.status.nxvalue == "running"
        assert any("running" in w for w in np.atleast_1d(root.entry.run.warnings.nxvalue))
    assert _nexusformat_problems(lambda: validate.validate_file(str(path))) == []
    assert _nexusformat_problems(lambda: validate.validate_application(
        str(path), application=str(NXDL))) == []


def test_the_pandas_recipe_of_the_docs_gives_the_recorded_columns(runs, exported):
    """docs/run-format.md's three lines, executed on an export (and pandas' read_hdf,
    which the export used to claim, indeed cannot read it)."""
    pd = pytest.importorskip("pandas")
    text = (DOCS / "run-format.md").read_text()
    snippet = re.search(r"three lines.*?```python\n(.*?)```", text, re.S).group(1)
    assert len(snippet.strip().splitlines()) == 3
    env = {}
    exec(compile(snippet.replace("RUN/data.h5", str(exported["oversampled"])),
                 "run-format.md", "exec"), env)
    df = env["df"]
    run = open_run(runs["oversampled"])
    data = run.read()
    assert list(df.columns) == run.columns and len(df) == run.rows
    for name in run.columns:
        assert np.array_equal(df[name].to_numpy(), data[name], equal_nan=True)
    assert df["segment"].dtype.kind == "i"
    with pytest.raises((TypeError, ValueError, ImportError, KeyError)):
        pd.read_hdf(exported["oversampled"])
