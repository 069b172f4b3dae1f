"""The engine's recording: rows assembled by column name, recorded through the run-data
pipeline (:class:`rundata.oversample.RecordingPipeline`: full-rate file, block means, the
run folder), handed to the block sinks, and summed up for the run's summary.

A full disk is a run failure, not a crash: :class:`DiskFull` ends the run with status
``failed``; the rows that fitted stay, and the room the recorder reserved at the start
(:data:`rundata.recorder.RESERVE_BYTES`) takes the final status.
"""
from __future__ import annotations

import errno
import math
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rundata.oversample import RecordingPipeline, RecordingPlan
from rundata.recorder import RESERVE_BYTES

from ..live import MODEL_COLUMNS

__all__ = ["STRAIN_COLUMNS", "STRESS_COLUMNS", "columns_for", "DiskFull", "RunRecording",
           "BlockSink", "disk_problem"]

#: the data columns of a strain-controlled run, (name, SI unit), in file order
STRAIN_COLUMNS: list[tuple[str, str]] = [
    ("time", "s"), ("setpoint_strain", "1"), ("setpoint_position", "m"), ("position", "m"),
    ("strain", "1"), ("force", "N"), ("force_raw", "V"), *MODEL_COLUMNS["strain"],
    ("segment", "index")]
#: the data columns of a stress-controlled run
STRESS_COLUMNS: list[tuple[str, str]] = [
    ("time", "s"), ("setpoint_pressure", "Pa"), ("pressure", "Pa"), ("strain", "1"),
    ("force", "N"), *MODEL_COLUMNS["stress"], ("segment", "index")]

#: ``sink(column names, recorded rows)``, called on the engine thread; must not block
BlockSink = Callable[[list[str], np.ndarray], None]


def columns_for(control: str) -> list[tuple[str, str]]:
    """The data columns of a run of ``control`` ("strain" or "stress")."""
    return STRAIN_COLUMNS if control == "strain" else STRESS_COLUMNS


class DiskFull(Exception):
    """The run folder's disk is full: recording cannot go on."""


def disk_problem(folder: Path, expected_bytes: float) -> str | None:
    """Why a run expected to write ``expected_bytes`` cannot start in ``folder`` (None when
    the disk has room for it and for the final status)."""
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return None
    need = expected_bytes + 2 * RESERVE_BYTES
    if need > free:
        return (f"the run would write about {_size(expected_bytes)} but {probe} has only "
                f"{_size(free)} free: free some space, record fewer rows (--record-rate) or "
                f"choose another --out")
    return None


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} TB"  # pragma: no cover


class _Stats:
    """Peak, final and minimum of the measured quantity and the model's RMS error."""

    def __init__(self) -> None:
        self.peak = -math.inf
        self.minimum = math.inf
        self.final = math.nan
        self.sq_err = 0.0
        self.n_model = 0

    def add(self, measured: np.ndarray, model: np.ndarray) -> None:
        good = np.isfinite(measured)
        if not good.all():
            measured, model = measured[good], model[good]
        if measured.shape[0] == 0:
            return
        self.peak = max(self.peak, float(measured.max()))
        self.minimum = min(self.minimum, float(measured.min()))
        self.final = float(measured[-1])
        err = measured - model
        fitted = np.isfinite(err)
        self.sq_err += float(np.dot(err[fitted], err[fitted]))
        self.n_model += int(fitted.sum())

    @property
    def rms(self) -> float:
        return math.sqrt(self.sq_err / self.n_model) if self.n_model else math.nan


class RunRecording:
    """One run's rows: built by name, recorded, sent to the sinks, summed up.

    Args:
        control: "strain" or "stress".
        plan: the recording plan (rates, block means, full-rate steps).
        out_dir: the run folder (None: nothing written — dry runs).
        metadata: the run's metadata at start.
        sinks: called with every recorded block.
    Raises FileExistsError / OSError for the folder before anything is recorded.
    """

    def __init__(self, control: str, plan: RecordingPlan, out_dir: Path | None,
                 metadata: Mapping[str, Any], sinks: Sequence[BlockSink] = ()) -> None:
        self.control = control
        self.columns = columns_for(control)
        self._index = {name: i for i, (name, _) in enumerate(self.columns)}
        self.pipeline = RecordingPipeline(self.columns, plan, out_dir, dict(metadata))
        self.recorder = self.pipeline.recorder
        self.names = self.pipeline.names
        self.sinks = list(sinks)
        self.stats = _Stats()
        #: full-rate rows recorded so far (before any block means)
        self.samples = 0
        self._measured = "force" if control == "strain" else "strain"
        self._model = "model_force" if control == "strain" else "model_strain"

    def rows(self, n: int, values: Mapping[str, np.ndarray | float]) -> np.ndarray:
        """Rows (n, columns) filled by column name; every column must be given. ValueError
        naming a missing or unknown column."""
        if set(values) != set(self._index):
            missing = sorted(set(self._index) - set(values))
            unknown = sorted(set(values) - set(self._index))
            raise ValueError(f"rows need every column: missing {missing}, unknown {unknown}")
        out = np.empty((n, len(self.columns)))
        for name, value in values.items():
            out[:, self._index[name]] = value
        return out

    def record(self, rows: np.ndarray) -> None:
        """Record full-rate ``rows`` (reduced to block means when oversampling), count them
        in the summary and hand what was recorded to the sinks. DiskFull when the disk is
        full (what fitted before stays)."""
        self.stats.add(rows[:, self._index[self._measured]], rows[:, self._index[self._model]])
        self.samples += rows.shape[0]
        try:
            recorded = self.pipeline.push(rows)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFull(f"disk full: {exc.filename or self.recorder_folder}") from exc
            raise
        self._to_sinks(recorded)

    @property
    def recorder_folder(self) -> str:
        return str(self.recorder.folder) if self.recorder is not None else "run folder"

    def flush(self) -> None:
        """Record the last partial block mean (end of the run); never raises for a full disk
        (the rows that fitted stay)."""
        try:
            self._to_sinks(self.pipeline.flush())
        except OSError:
            pass

    def _to_sinks(self, rows: np.ndarray) -> None:
        if rows.shape[0]:
            for sink in self.sinks:
                sink(self.names, rows)

    def finish(self, status: str, reason: str, **extra: Any) -> None:
        """Write the final status (and ``extra`` metadata) into the run folder."""
        if self.recorder is not None:
            self.recorder.finish(status, reason, **extra)
