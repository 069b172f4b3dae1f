"""Exports of a run folder to formats other tools open: CSV and HDF5 (NeXus layout).

Both are written chunk by chunk from :meth:`rundata.runfile.RunFile.scan`, so they work on
runs larger than memory, into a temporary file renamed at the end (an interrupted export
leaves no half file behind; a device or pipe is written in place, never replaced). Neither
overwrites an existing file unless asked.

Why HDF5 (NeXus) as the self-describing format: it is what instrument data of this field
(rheometers, synchrotron and neutron beamlines, DAQ software) is stored in, MATLAB, Igor Pro,
Origin, HDFView, h5py and pandas read it without softrig, every dataset carries its unit as
an attribute, datasets are chunked and appendable (runs of any length), and the run's whole
metadata travels inside the same file. Parquet (columnar, excellent for dataframes) is less
common in lab analysis tools and has no place for the NeXus conventions those tools know.
h5py is an optional extra: ``pip install 'softrig[hdf5]'``.

HDF5 layout::

    /                     attrs: default="entry", creator, file_name
    /entry                NXentry; attrs: start_time, end_time, status, reason, title
    /entry/data           NXdata; attrs: signal="force" (or the first non-time column),
                          axes="time"; one 1-d float64 dataset per column, attr "units" (SI)
    /entry/fullrate       only when the run folder holds fullrate.bin: NXdata of the same
                          form holding its full-rate records; attr segments (step indices)
    /entry/metadata_json  the run's metadata.json, verbatim (UTF-8 string)
    /entry/warnings       what the reader's checks found (list of strings; may be empty)

CSV: the full-rate records go to a second file named like the first with ``.fullrate``
before the extension (``data.csv`` → ``data.fullrate.csv``; for a device or pipe output, to
``RUN/data.fullrate.csv``), same header convention.

A damaged fullrate.bin (its header unreadable) stops the export before anything is written,
naming the file (``include_fullrate=False`` / ``--no-fullrate`` exports data.bin alone); a
truncated one is exported up to its last whole record, with a warning.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .runfile import FULLRATE, RunFile, open_extra

FORMATS = ("csv", "hdf5")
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
    from core.jsonio import dumps

    meta = run.metadata
    with h5py.File(path, "w") as f:
        f.attrs["default"] = "entry"
        f.attrs["creator"] = "softrig"
        f.attrs["file_name"] = path.name.removeprefix(".").removesuffix(".part")
        entry = f.create_group("entry")
        entry.attrs["NX_class"] = "NXentry"
        entry.attrs["default"] = "data"
        for key in ("started_at", "ended_at"):
            if isinstance(meta.get(key), str):
                entry.attrs["start_time" if key == "started_at" else "end_time"] = meta[key]
        entry.attrs["status"] = run.status
        entry.attrs["reason"] = str(meta.get("reason") or "")
        entry.attrs["title"] = str(meta["protocol"].get("name", ""))
        entry.create_dataset("metadata_json", data=dumps(meta))
        _write_nxdata(entry.create_group("data"), run)
        if full is not None:
            group = entry.create_group("fullrate")
            group.attrs["segments"] = np.asarray(full.header.get("segments", []), dtype="<i8")
            _write_nxdata(group, full)
        # after the pass: the warnings then include the NaN/inf counts
        warnings = run.warnings + (full.warnings if full is not None else [])
        entry.create_dataset("warnings", data=np.array(warnings, dtype=object),
                             dtype=h5py.string_dtype())


def _write_nxdata(data, run: RunFile) -> None:
    """``run``'s records into the h5py group ``data`` as NXdata, chunk by chunk."""
    data.attrs["NX_class"] = "NXdata"
    others = [c for c in run.columns if c != "time"]
    data.attrs["signal"] = "force" if "force" in run.columns else (others or ["time"])[0]
    if "time" in run.columns:
        data.attrs["axes"] = "time"
    chunk = (min(_H5_CHUNK_ROWS, max(run.rows, 1)),)
    sets = {}
    for name in run.columns:
        ds = data.create_dataset(name, shape=(run.rows,), dtype="<f8", chunks=chunk)
        ds.attrs["units"] = run.units[name]
        sets[name] = ds
    for row, block in run.scan(chunk_rows=_H5_CHUNK_ROWS * 4):
        for j, name in enumerate(run.columns):
            sets[name][row:row + block.shape[0]] = block[:, j]
