"""Run folders: data streamed to disk while a run goes, readable after a crash.

Layout of a run folder:
    metadata.json   protocol (all parameters), rig configuration, calibrations, model
                    parameters, software version, seed, start/end times and the status
                    ("running" while recording; "completed" / "aborted" / "failed" at the end).
                    A folder whose status is still "running" was interrupted.
    data.bin        a 1024-byte ASCII header (``SOFTRIG-F64`` line + JSON: columns, units,
                    dtype) followed by little-endian float64 records, one per sample, appended
                    block by block with a single write() each, so the file always ends on a
                    whole record, even after ``kill -9``.

Read with softrig (:func:`read_run`) or directly::

    np.fromfile("data.bin", dtype="<f8", offset=1024).reshape(-1, ncols)

``softrig export --csv RUN`` writes data.csv. Binary, not CSV, because at the DAQ's full
250 kS/s formatting text would cost more than the rest of the engine.
"""
from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HEADER_SIZE = 1024
MAGIC = "SOFTRIG-F64"
FINAL_STATUSES = ("completed", "aborted", "failed")


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("softrig")
    except Exception:  # noqa: BLE001 - not installed: running from a checkout
        return "unknown"


def _atomic_write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=2, default=_json_default)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    return str(obj)


class Recorder:
    """Append-only writer of one run folder.

    Args:
        folder: the run folder (created; must not hold a run already).
        columns: [(name, unit)] of the data records.
        metadata: everything known at start (protocol, rig, calibrations, model, seed).
    """

    def __init__(self, folder: str | Path, columns: list[tuple[str, str]], metadata: dict):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if (self.folder / "metadata.json").exists():
            raise FileExistsError(f"{self.folder} already holds a run")
        self.columns = list(columns)
        self.metadata = {**metadata, "status": "running", "reason": "",
                         "software_version": _software_version(),
                         "python": platform.python_version(),
                         "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                         "columns": [{"name": n, "unit": u} for n, u in self.columns]}
        _atomic_write_json(self.folder / "metadata.json", self.metadata)
        header = json.dumps({"columns": [n for n, _ in self.columns],
                             "units": [u for _, u in self.columns], "dtype": "<f8",
                             "layout": "row-major records", "header_bytes": HEADER_SIZE})
        text = f"{MAGIC}\n{header}\n"
        if len(text) > HEADER_SIZE - 1:
            raise ValueError("too many columns for the data header")
        self._fd = os.open(self.folder / "data.bin", os.O_WRONLY | os.O_CREAT | os.O_EXCL)
        os.write(self._fd, (text.ljust(HEADER_SIZE - 1) + "\n").encode("ascii"))
        self.rows = 0
        self.closed = False

    def append(self, block: np.ndarray) -> None:
        """Append records, shape (n, ncols) float64, in one write() call."""
        data = np.ascontiguousarray(block, dtype="<f8")
        if data.ndim != 2 or data.shape[1] != len(self.columns):
            raise ValueError(f"block must have shape (n, {len(self.columns)}), got {data.shape}")
        buf = data.tobytes()
        written = os.write(self._fd, buf)
        while written < len(buf):  # pragma: no cover - only on a full disk / odd file systems
            written += os.write(self._fd, buf[written:])
        self.rows += data.shape[0]

    def finish(self, status: str, reason: str = "", **extra) -> None:
        """Close the data stream and write the final status (idempotent)."""
        if status not in FINAL_STATUSES:
            raise ValueError(f"status must be one of {FINAL_STATUSES}, got {status!r}")
        if self.closed:
            return
        os.fsync(self._fd)
        os.close(self._fd)
        self.closed = True
        self.metadata.update(status=status, reason=reason, rows=self.rows,
                             ended_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"), **extra)
        _atomic_write_json(self.folder / "metadata.json", self.metadata)


@dataclass
class RunData:
    """A run folder read back: ``data`` maps column name → array; ``units`` name → unit."""

    folder: Path
    metadata: dict
    data: dict[str, np.ndarray]
    units: dict[str, str]

    @property
    def status(self) -> str:
        """The final status, or "interrupted" when the run never wrote one."""
        status = self.metadata.get("status", "running")
        return status if status in FINAL_STATUSES else "interrupted"

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def read_header(path: Path) -> dict:
    with open(path, "rb") as fh:
        head = fh.read(HEADER_SIZE).decode("ascii")
    magic, _, rest = head.partition("\n")
    if magic != MAGIC:
        raise ValueError(f"{path}: not a softrig data file (no {MAGIC} header)")
    return json.loads(rest.strip())


def read_run(folder: str | Path) -> RunData:
    """Read a run folder (also an interrupted one). Raises FileNotFoundError / ValueError."""
    folder = Path(folder)
    meta_path = folder / "metadata.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{folder} is not a run folder (no metadata.json)")
    metadata = json.loads(meta_path.read_text())
    header = read_header(folder / "data.bin")
    names, units = header["columns"], header["units"]
    raw = np.fromfile(folder / "data.bin", dtype="<f8", offset=HEADER_SIZE)
    rows = raw.shape[0] // len(names)
    table = raw[: rows * len(names)].reshape(rows, len(names))
    return RunData(folder=folder, metadata=metadata,
                   data={n: table[:, i] for i, n in enumerate(names)},
                   units=dict(zip(names, units)))


def export_csv(folder: str | Path, out: str | Path | None = None) -> Path:
    """Write the run's data as CSV (header row "name [unit]"); returns the CSV path."""
    run = read_run(folder)
    out = Path(out) if out else run.folder / "data.csv"
    names = list(run.data)
    table = np.column_stack([run.data[n] for n in names]) if names else np.empty((0, 0))
    header = ",".join(f"{n} [{run.units[n]}]" for n in names)
    np.savetxt(out, table, delimiter=",", header=header, comments="", fmt="%.10g")
    return out
