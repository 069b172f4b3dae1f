"""Exports of a run folder to formats other tools open: CSV and HDF5 (NeXus layout).

Both are written chunk by chunk from :meth:`rundata.runfile.RunFile.scan`, so they work on
runs larger than memory, into a temporary file renamed at the end (an interrupted export
leaves no half file behind; a device or pipe is written in place, never replaced). Neither
overwrites an existing file unless asked.

Why HDF5 (NeXus) as the self-describing format: it is what instrument data of this field
(rheometers, synchrotron and neutron beamlines, DAQ software) is stored in; MATLAB, Igor Pro,
Origin, HDFView, h5py and NeXus readers (nexusformat/NeXpy, silx) open it without softrig;
every dataset carries its unit as an attribute; datasets are chunked and compressed with
gzip and the shuffle filter (every HDF5 library has both), which shrinks a run about 9-20x
against data.bin (docs/run-format.md gives the figures); and the run's whole metadata travels
inside the same file, as browsable groups and verbatim. Parquet (columnar, excellent for
dataframes) is less common in lab analysis tools and has no place for the NeXus conventions
those tools know. pandas reads the columns through h5py (docs/run-format.md shows the three
lines); ``pandas.read_hdf`` does not: it reads PyTables' own layout only. h5py is an
optional extra: ``pip install 'softrig[hdf5]'``.

HDF5 layout (NeXus; the application definition ``NXsoftrig`` is docs/NXsoftrig.nxdl.xml)::

    /                     NXroot; attrs default="entry", creator, creator_version, file_name,
                          file_time, HDF5_Version, h5py_version
    /entry                NXentry; attr default="data"; fields definition ("NXsoftrig"),
                          title (the protocol's), start_time, end_time (ISO 8601; end_time
                          absent for an interrupted run), collection_time (s),
                          entry_identifier (run folder name), program_name ("softrig", attr
                          version), experiment_description
    /entry/data           NXdata; attrs signal (the measured response: force under strain
                          control, strain under stress control), auxiliary_signals (its live
                          model), axes="time", time_indices=0; one 1-d dataset per column in
                          record order, chunked, gzip + shuffle, float64 with attr units (SI;
                          "1" = dimensionless), segment and samples int64 without units
    /entry/fullrate       only when the run folder holds fullrate.bin: NXdata of the same
                          form holding its full-rate records; attr segments (step indices)
    /entry/instrument     NXinstrument: name (the rig's), NXcollection rig_file (path) and one
                          per rig-file section (limits with units, experiment, clock, sim),
                          one NXcollection per device role: its rig-file settings and, in
                          report, what the device reported at the start
    /entry/sample         NXsample: name, description, thickness (the packing height, m)
    /entry/protocol       NXcollection: the protocol as run (segments as segments_0, ...)
    /entry/model          NXcollection: the live model (parameters, source, band)
    /entry/run            NXcollection: status, reason, summary, safe state, seed, ... and
                          warnings (what the reader's checks found; may be empty)
    /entry/notes          NXnote: data = the run's metadata.json verbatim (type
                          application/json)

CSV: the full-rate records go to a second file named like the first with ``.fullrate``
before the extension (``data.csv`` → ``data.fullrate.csv``; for a device or pipe output, to
``RUN/data.fullrate.csv``), same header convention.

A damaged fullrate.bin (its header unreadable) stops the export before anything is written,
naming the file (``include_fullrate=False`` / ``--no-fullrate`` exports data.bin alone); a
truncated one is exported up to its last whole record, with a warning.
"""
from __future__ import annotations

import datetime as dt
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from .runfile import FULLRATE, RunFile, RunFileError, open_extra

FORMATS = ("csv", "hdf5")
#: the NeXus application definition the HDF5 export follows (``/entry/definition``): softrig's
#: own, docs/NXsoftrig.nxdl.xml (no NIAC definition covers compression rheology)
NEXUS_DEFINITION = "NXsoftrig"
NEXUS_DEFINITION_VERSION = "1.0"
NEXUS_DEFINITION_URL = "docs/NXsoftrig.nxdl.xml in the softrig repository"
_CSV_CHUNK_ROWS = 65536
_H5_CHUNK_ROWS = 65536


def default_output(run: RunFile, fmt: str) -> Path:
    """RUN/data.csv or RUN/data.h5."""
    return run.folder / ("data.csv" if fmt == "csv" else "data.h5")


def _prepare(out: Path, force: bool) -> Path | None:
    """The temporary path next to ``out`` to rename over it at the end, or None when ``out``
    is not a regular file (a device or a pipe such as /dev/stdout: written in place, never
    replaced). Refuses an existing ``out`` unless ``force``."""
    if out.is_dir():
        raise IsADirectoryError(f"{out} is a folder: give a file name")
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists: choose another --output or pass --force to "
                              "replace it")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"folder {out.parent} of {out.name} does not exist")
    if out.exists() and not out.is_file():
        return None
    return out.with_name(f".{out.name}.part")


def fullrate_csv_path(run: RunFile, out: Path) -> Path:
    """Where the CSV export of ``run``'s fullrate.bin goes when the data go to ``out``."""
    if out.exists() and not out.is_file():          # a device or a pipe: next to the run
        out = default_output(run, "csv")
    return out.with_name(f"{out.stem}.fullrate{out.suffix or '.csv'}")


def export_run(run: RunFile, fmt: str, out: str | Path | None = None, *, force: bool = False,
               include_fullrate: bool = True) -> list[Path]:
    """Write ``run``'s data as ``fmt`` ("csv" or "hdf5") to ``out`` (default in the run
    folder), with its fullrate.bin when there is one (HDF5: ``/entry/fullrate``; CSV: the
    second file of :func:`fullrate_csv_path`) unless ``include_fullrate`` is False. Returns
    the files written, the data first. Raises RunFileError (a damaged fullrate.bin, before
    anything is written), FileExistsError (exists, no ``force``), FileNotFoundError (no such
    folder), ImportError (hdf5 without h5py), ValueError (format), OSError from the file
    system; the run folder's own files are never modified, and an export that fails leaves
    no file of its own behind."""
    if fmt not in FORMATS:
        raise ValueError(f"export format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    out = Path(out) if out else default_output(run, fmt)
    full = open_extra(run, FULLRATE) if include_fullrate else None
    targets: list[tuple[Path, RunFile]] = [(out, run)]
    if full is not None and fmt == "csv":
        targets.append((fullrate_csv_path(run, out), full))
    own = {(run.folder / n).resolve() for n in ("data.bin", "metadata.json", FULLRATE)}
    for path, _ in targets:
        if path.resolve() in own:
            raise FileExistsError(f"{path} is the run's own file: choose another --output")
    temps = [_prepare(path, force) for path, _ in targets]     # every check before writing
    try:
        for (path, source), tmp in zip(targets, temps):
            if fmt == "csv":
                _write_csv(source, tmp or path)
            else:
                _write_hdf5(source, tmp or path, full)
        for (path, _), tmp in zip(targets, temps):
            if tmp is not None:
                os.replace(tmp, path)
    except BaseException:
        for tmp in temps:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
        raise
    return [path for path, _ in targets]


def _write_csv(run: RunFile, path: Path) -> None:
    header = ",".join(f"{n} [{run.units[n]}]" for n in run.columns)
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(header + "\n")
        for _, block in run.scan(chunk_rows=_CSV_CHUNK_ROWS):
            np.savetxt(fh, block, delimiter=",", fmt="%.10g")


def _write_hdf5(run: RunFile, path: Path, full: RunFile | None = None) -> None:
    try:
        import h5py
    except ImportError as exc:
        raise ImportError("HDF5 export needs h5py: pip install 'softrig[hdf5]'") from exc
    from core.jsonio import dumps, to_jsonable

    meta = to_jsonable(run.metadata)
    name = path.name.removeprefix(".").removesuffix(".part")
    with h5py.File(path, "w", track_order=True) as f:
        f.attrs.update({"NX_class": "NXroot", "default": "entry", "creator": "softrig",
                        "creator_version": str(meta.get("software_version", "")),
                        "file_name": name, "file_time": _now_iso(),
                        "HDF5_Version": h5py.version.hdf5_version,
                        "h5py_version": h5py.version.version})
        entry = _group(f, "entry", "NXentry", default="data")
        _write_entry_fields(entry, run, meta)
        _write_nxdata(_group(entry, "data", "NXdata"), run, _default_signal(run))
        if full is not None:
            group = _group(entry, "fullrate", "NXdata")
            group.attrs["segments"] = np.asarray(full.header.get("segments", []), dtype="<i8")
            _write_nxdata(group, full, _default_signal(full, run))
        _write_instrument(_group(entry, "instrument", "NXinstrument"), meta)
        _write_sample(_group(entry, "sample", "NXsample"), meta)
        for key in ("protocol", "model"):
            if _section(meta, key):
                write_collection(_group(entry, key, "NXcollection"), meta[key])
        notes = _group(entry, "notes", "NXnote")
        notes["type"] = "application/json"
        notes["file_name"] = "metadata.json"
        notes["description"] = "the run's metadata.json, verbatim"
        notes["data"] = dumps(run.metadata)
        # after the data pass: the warnings then include the NaN/inf counts
        outcome = _group(entry, "run", "NXcollection")
        write_collection(outcome, {k: v for k, v in meta.items() if k not in _PLACED})
        warnings = run.warnings + (full.warnings if full is not None else [])
        outcome.create_dataset("warnings", data=np.array(warnings, dtype=object),
                              dtype=h5py.string_dtype())


#: metadata.json keys the export places in their own NeXus fields or groups; the rest goes
#: to /entry/run
_PLACED = frozenset({"protocol", "model", "rig", "devices", "software_version", "started_at",
                     "ended_at", "columns"})
#: columns holding whole numbers, stored as integers: the protocol step, the block's samples
INTEGER_COLUMNS = frozenset({"segment", "samples"})
#: units of data.bin that are not unit strings (the column then has no ``units`` attribute)
_NOT_UNITS = frozenset({"index", ""})
_GZIP_LEVEL = 4


def _now_iso() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def iso8601(stamp: str) -> str:
    """A metadata time stamp (``%Y-%m-%dT%H:%M:%S%z``, e.g. ``2026-12-17T08:15:00+0100``) in
    the extended ISO 8601 form NeXus' NX_DATE_TIME asks for (``...+01:00``); other text is
    returned unchanged."""
    try:
        return dt.datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%S%z").isoformat()
    except ValueError:
        return stamp


def _section(data: dict[str, Any], key: str) -> dict[str, Any]:
    """``data[key]`` when it is a dict (a metadata section), else an empty dict."""
    value = data.get(key)
    return value if isinstance(value, dict) else {}


def _group(parent: Any, name: str, nx_class: str, **attrs: Any) -> Any:
    group = parent.create_group(name, track_order=True)   # items listed in write order
    group.attrs["NX_class"] = nx_class
    group.attrs.update(attrs)
    return group


def _write_entry_fields(entry: Any, run: RunFile, meta: dict[str, Any]) -> None:
    """The NXentry fields a NeXus reader looks for."""
    protocol = _section(meta, "protocol")
    entry["definition"] = NEXUS_DEFINITION
    entry["definition"].attrs.update({"version": NEXUS_DEFINITION_VERSION,
                                      "URL": NEXUS_DEFINITION_URL})
    title = str(protocol.get("title") or protocol.get("name") or run.folder.name)
    entry["title"] = title
    entry["entry_identifier"] = run.folder.name
    for key, field in (("started_at", "start_time"), ("ended_at", "end_time")):
        if isinstance(meta.get(key), str):
            entry[field] = iso8601(meta[key])
    duration = _section(meta, "summary").get("duration")
    if isinstance(duration, (int, float)):
        entry["collection_time"] = float(duration)
        entry["collection_time"].attrs["units"] = "s"
    entry["program_name"] = "softrig"
    entry["program_name"].attrs["version"] = str(meta.get("software_version", ""))
    rig = _section(meta, "rig")
    entry["experiment_description"] = (
        f"{title} ({protocol.get('control', '?')} control) on rig "
        f"{rig.get('name', '?')}; status {run.status}"
        + (f": {meta['reason']}" if meta.get("reason") else ""))


def _write_instrument(inst: Any, meta: dict[str, Any]) -> None:
    """The rig: its name and file, each section of its rig file as an NXcollection, and one
    NXcollection per device role with the rig file's settings and what the device reported
    (``report``); the limits carry the units the run recorded for them."""
    rig = _section(meta, "rig")
    config = _section(rig, "config")
    inst["name"] = str(rig.get("name", ""))
    if rig.get("source"):
        write_collection(_group(inst, "rig_file", "NXcollection"), {"path": rig["source"]})
    for key, value in config.items():
        if key in ("name", "devices") or not isinstance(value, dict):
            continue
        group = _group(inst, _nexus_name(key), "NXcollection")
        write_collection(group, value)
        if key == "limits":
            for limit, unit in _section(meta, "limit_units").items():
                if limit in group and unit != "1":
                    group[limit].attrs["units"] = str(unit)
    devices, reports = _section(config, "devices"), _section(meta, "devices")
    for role in sorted(set(devices) | set(reports)):
        group = _group(inst, _nexus_name(role), "NXcollection")
        write_collection(group, devices.get(role) or {})
        if isinstance(reports.get(role), dict):
            write_collection(_group(group, "report", "NXcollection"), reports[role])


def _write_sample(sample: Any, meta: dict[str, Any]) -> None:
    """The packing: its height (``thickness``: the plate gap the strain refers to) and what
    is known of it."""
    protocol = _section(meta, "protocol")
    sim = _section(_section(_section(meta, "rig"), "config"), "sim")
    sample["name"] = "simulated packing" if sim else "packing"
    height = protocol.get("height")
    parts = ["soft hydrogel particle packing"
             + (f" simulated by softrig ({sim.get('kind', '?')}, truth "
                f"{sim.get('truth', 'sdves')}, params {sim.get('params')!r}; see "
                f"/entry/instrument/sim)" if sim else "")]
    if isinstance(height, (int, float)):
        sample["thickness"] = float(height)
        sample["thickness"].attrs["units"] = "m"
        parts.append(f"height {height:g} m (thickness)")
    contact = meta.get("contact_position")
    if isinstance(contact, (int, float)):
        parts.append(f"contact at stage position {contact:g} m")
    sample["description"] = "; ".join(parts)


def _nexus_name(key: str) -> str:
    """``key`` as a valid NeXus item name (``[a-z_][a-z0-9_]*`` after lower-casing)."""
    name = re.sub(r"[^a-z0-9_]", "_", str(key).lower())
    return name if name and not name[0].isdigit() else f"_{name}"


def write_collection(group: Any, data: dict[str, Any]) -> None:
    """``data`` (plain JSON: dict, list, str, number, bool, None) as NeXus items of the h5py
    ``group``: a dict → an NXcollection group, a number, bool or text → a field, a list of
    numbers (or of texts) → a 1-d field, a list of dicts → groups ``KEY_0``, ``KEY_1``, …,
    any other list → a field holding its JSON text; None is left out. A key that is not a
    valid NeXus name is written under a valid one with the key in attribute ``key``."""
    import h5py

    from core.jsonio import dumps
    for key, value in data.items():
        name = _nexus_name(key)
        if value is None:
            continue
        if isinstance(value, dict):
            item = _group(group, name, "NXcollection")
            write_collection(item, value)
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for i, v in enumerate(value):
                sub = _group(group, f"{name}_{i}", "NXcollection")
                write_collection(sub, v)
            continue
        elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            item = group.create_dataset(name, data=np.array(value, dtype=object),
                                        dtype=h5py.string_dtype())
        elif isinstance(value, list) and all(isinstance(v, (int, float)) and not
                                             isinstance(v, bool) for v in value):
            item = group.create_dataset(name, data=np.asarray(value, dtype=(
                "<i8" if all(isinstance(v, int) for v in value) else "<f8")))
        elif isinstance(value, list):
            item = group.create_dataset(name, data=dumps(value, indent=None))
        else:
            item = group.create_dataset(name, data=value)
        if name != key:
            item.attrs["key"] = str(key)


def _default_signal(run: RunFile, main: RunFile | None = None) -> str:
    """What a NeXus reader plots first: the measured response to the imposed input — the
    force under strain control, the measured strain under stress control (the force there
    is the applied pressure times the area) — else the first column after time."""
    control = _section((main or run).metadata, "protocol").get("control")
    wanted = {"strain": "force", "stress": "strain"}.get(str(control), "force")
    if wanted in run.columns:
        return wanted
    others = [c for c in run.columns if c != "time"]
    return (others or ["time"])[0]


def _write_nxdata(data: Any, run: RunFile, signal: str) -> None:
    """``run``'s records into the h5py group ``data`` as NXdata, chunk by chunk: one 1-d
    dataset per column, chunked and compressed (gzip with the shuffle filter, which every
    HDF5 reader has), float64 with a ``units`` attribute (SI), the :data:`INTEGER_COLUMNS`
    (counts) as int64 without one. Raises RunFileError when an integer column holds a value
    that is not a whole number (nothing would be lost silently)."""
    data.attrs["signal"] = signal
    model = f"model_{signal}"
    if model in run.columns:
        data.attrs["auxiliary_signals"] = np.array([model], dtype=object)
    if "time" in run.columns:
        data.attrs["axes"] = "time"
        data.attrs["time_indices"] = np.int64(0)
    chunk = (min(_H5_CHUNK_ROWS, max(run.rows, 1)),)
    sets = {}
    for name in run.columns:
        integer = name in INTEGER_COLUMNS
        ds = data.create_dataset(name, shape=(run.rows,), dtype="<i8" if integer else "<f8",
                                 chunks=chunk, compression="gzip",
                                 compression_opts=_GZIP_LEVEL, shuffle=True)
        if not integer and run.units[name] not in _NOT_UNITS:   # counts have no unit
            ds.attrs["units"] = run.units[name]
        sets[name] = ds
    for row, block in run.scan(chunk_rows=_H5_CHUNK_ROWS * 4):
        for j, name in enumerate(run.columns):
            column = block[:, j]
            if name in INTEGER_COLUMNS:
                whole = np.rint(column)
                bad = np.flatnonzero(~np.isfinite(column) | (whole != column))
                if bad.size:
                    raise RunFileError(f"{run.data_path}: column {name} holds "
                                       f"{column[bad[0]]!r} at row {row + int(bad[0])}, not a "
                                       f"whole number")
                column = whole.astype("<i8")
            sets[name][row:row + block.shape[0]] = column
