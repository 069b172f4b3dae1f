"""Run folders: data streamed to disk while a run goes, readable after a crash.

Layout of a run folder (``docs/run-format.md`` documents every byte):
    metadata.json   protocol (all parameters), rig configuration, calibrations, model
                    parameters, software version, seed, acquisition and recording rates,
                    start/end times and the status ("running" while recording; "completed" /
                    "aborted" / "failed" at the end). Strict JSON (non-finite values as null),
                    replaced atomically. A folder whose status is still "running" was
                    interrupted.
    data.bin        a 1024-byte ASCII header (``SOFTRIG-F64`` line + JSON: format_version,
                    columns, units, dtype) followed by little-endian float64 records, one per
                    recorded sample, appended block by block with a single write() each, so
                    the file ends on a whole record unless the machine dies inside a write
                    (readers drop and report a partial trailing record).
    fullrate.bin    optional, the same format: the full-rate records of chosen segments when
                    the force is oversampled (see :mod:`rundata.oversample`).

Read with :func:`rundata.runfile.open_run` (checked, bounded memory), :func:`read_run` (a
whole short run in memory) or directly::

    np.fromfile("data.bin", dtype="<f8", offset=1024).reshape(-1, ncols)

Binary, not CSV, because at the DAQ's full 250 kS/s formatting text would cost more than the
rest of the engine; ``softrig export`` writes CSV or HDF5.
"""
from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.jsonio import to_jsonable, write_json
from core.version import VERSION

from .runfile import FINAL_STATUSES, HEADER_SIZE, MAGIC, RunFile, encode_header, open_run  # noqa: F401

#: bytes kept free in a run folder from its start for the final metadata.json (a run that
#: fills the disk can still write how it ended); released just before that write
RESERVE_BYTES = 1 << 18
RESERVE_NAME = ".final-status-reserve"


def _reserve_space(path: Path, size: int) -> None:
    """Write ``size`` bytes to ``path`` (really allocated, not a sparse hole)."""
    with open(path, "wb") as fh:
        fh.write(b"\0" * size)
        fh.flush()
        os.fsync(fh.fileno())


#: Rows of a run read whole by :func:`read_run` before it refuses (8 GB of 9-column records
#: would not fit); longer runs are read with :meth:`RunFile.reduce` / :meth:`RunFile.scan`.
READ_RUN_MAX_ROWS = 50_000_000


def _jsonable_lenient(obj: dict) -> dict:
    """``obj`` for metadata at the end of a run: values with no JSON form are written as
    their text rather than losing the final status."""
    try:
        out = to_jsonable(obj)
    except TypeError:
        out = to_jsonable(json.loads(json.dumps(obj, default=str)))
    return dict(out)


class DataWriter:
    """Append-only writer of one data file (data.bin or fullrate.bin).

    Args:
        path: the file (must not exist).
        columns: [(name, SI unit)] of the records.
        header_extra: further JSON keys of the header (e.g. rates).
    Raises FileExistsError, ValueError (header too long) before writing anything.
    """

    def __init__(self, path: Path, columns: list[tuple[str, str]],
                 header_extra: dict | None = None):
        header = encode_header([n for n, _ in columns], [u for _, u in columns],
                               to_jsonable(header_extra or {}))
        self.path = path
        self.ncols = len(columns)
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        os.write(self._fd, header)
        self.rows = 0
        self.closed = False

    def append(self, block: np.ndarray) -> None:
        """Append records, shape (n, ncols) float64, in one write() call."""
        data = np.ascontiguousarray(block, dtype="<f8")
        if data.ndim != 2 or data.shape[1] != self.ncols:
            raise ValueError(f"block must have shape (n, {self.ncols}), got {data.shape}")
        buf = data.tobytes()
        written = 0
        try:
            while written < len(buf):   # a short write happens on a full disk
                written += os.write(self._fd, buf[written:])
        except OSError:
            self._keep_whole_rows(written)
            raise
        self.rows += data.shape[0]

    def _keep_whole_rows(self, written: int) -> None:
        """After a write that failed part-way: keep and count the whole records it wrote and
        cut the partial one, so the file ends on a record boundary."""
        whole = written // (8 * self.ncols)
        self.rows += whole
        os.ftruncate(self._fd, HEADER_SIZE + 8 * self.ncols * self.rows)

    def close(self) -> None:
        """Flush to disk and close (idempotent)."""
        if not self.closed:
            self.closed = True
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)


class Recorder:
    """Append-only writer of one run folder.

    Args:
        folder: the run folder (created; must not hold a run already).
        columns: [(name, unit)] of the data records.
        metadata: everything known at start (protocol, rig, calibrations, model, seed).
        header_extra: further keys of data.bin's header (acquisition and recording rates).
    Raises FileExistsError for a folder holding a run before any data is written, OSError
    when the folder has no room for the :data:`RESERVE_BYTES` kept for the final status.
    Metadata values with no JSON form are recorded as their text.
    """

    def __init__(self, folder: str | Path, columns: list[tuple[str, str]], metadata: dict,
                 header_extra: dict | None = None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if (self.folder / "metadata.json").exists():
            raise FileExistsError(f"{self.folder} already holds a run")
        self._reserve = self.folder / RESERVE_NAME
        _reserve_space(self._reserve, RESERVE_BYTES)
        self.columns = list(columns)
        self.metadata = _jsonable_lenient(
            {**metadata, "status": "running", "reason": "",
             "software_version": VERSION, "python": platform.python_version(),
             "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
             "columns": [{"name": n, "unit": u} for n, u in self.columns]})
        self._data = DataWriter(self.folder / "data.bin", self.columns, header_extra)
        write_json(self.folder / "metadata.json", self.metadata)
        self.extra_files: dict[str, DataWriter] = {}
        self.closed = False

    @property
    def rows(self) -> int:
        return self._data.rows

    def append(self, block: np.ndarray) -> None:
        """Append records, shape (n, ncols) float64, in one write() call."""
        self._data.append(block)

    def open_extra(self, name: str, columns: list[tuple[str, str]],
                   header_extra: dict | None = None) -> DataWriter:
        """A further data file of the folder (e.g. ``fullrate.bin``), closed by finish."""
        writer = DataWriter(self.folder / name, columns, header_extra)
        self.extra_files[name] = writer
        return writer

    def finish(self, status: str, reason: str = "", **extra: object) -> None:
        """Close the data files and write the final status (idempotent); ``extra`` items are
        added to the metadata (values with no JSON form as their text)."""
        if status not in FINAL_STATUSES:
            raise ValueError(f"status must be one of {FINAL_STATUSES}, got {status!r}")
        if self.closed:
            return
        self.closed = True
        for writer in (self._data, *self.extra_files.values()):
            try:
                writer.close()
            except OSError:   # a full disk: what was written stays; the status must follow
                pass
        self._reserve.unlink(missing_ok=True)   # the room kept for this final write
        self.metadata.update(_jsonable_lenient({
            "status": status, "reason": reason, "rows": self.rows,
            "ended_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **({"extra_files": {n: w.rows for n, w in self.extra_files.items()}}
               if self.extra_files else {}), **extra}))
        write_json(self.folder / "metadata.json", self.metadata)


@dataclass
class RunData:
    """A run folder read whole: ``data`` maps column name → array; ``units`` name → unit;
    ``warnings`` what the checks of :func:`rundata.runfile.open_run` found."""

    folder: Path
    metadata: dict
    data: dict[str, np.ndarray]
    units: dict[str, str]
    warnings: list[str] = field(default_factory=list)

    @property
    def status(self) -> str:
        """The final status, or "running" when the run never wrote one (cut off by
        ``kill -9``, a crash or a power loss: :class:`protocols.engine.RunStatus`)."""
        status = self.metadata.get("status", "running")
        return status if status in FINAL_STATUSES else "running"

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def read_run(folder: str | Path | RunFile, *, max_rows: int | None = None) -> RunData:
    """Read a run folder (also an interrupted one) into memory, checked.

    With ``max_rows``, a longer run is read as the min/max envelope of at most
    ``max_rows // 2`` blocks (2 rows per block, see
    :meth:`rundata.runfile.Reduced.envelope`: every peak kept, memory bounded); a warning
    says so. Raises RunFileError (a ValueError) naming the file for a damaged or missing
    run, and for a run longer than ``READ_RUN_MAX_ROWS`` read whole."""
    run = folder if isinstance(folder, RunFile) else open_run(folder)
    if max_rows is not None and run.rows > max_rows:
        red = run.reduce(max(1, max_rows // 2))
        data = red.envelope()
        note = (f"{run.rows} rows shown as the min/max envelope of {red.block}-row blocks "
                f"({data['time'].shape[0]} points)")
        return RunData(folder=run.folder, metadata=run.metadata, data=data, units=run.units,
                       warnings=[*run.warnings, note])
    if run.rows > READ_RUN_MAX_ROWS:
        from .runfile import RunFileError

        raise RunFileError(f"{run.data_path}: {run.rows} rows are too many to read whole "
                           f"(limit {READ_RUN_MAX_ROWS}): use open_run(...).reduce or scan")
    data = run.read()
    return RunData(folder=run.folder, metadata=run.metadata, data=data, units=run.units,
                   warnings=run.warnings)
