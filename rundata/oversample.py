"""Oversampled acquisition: acquire a sensor at its full rate, record block summaries.

A 16-bit DAQ sampled at 250 kS/s and recorded at 100 S/s lowers the white noise of the
recorded force by √2500 = 50; recording every sample instead would cost 990 MB per minute.
The same holds for the pressure read-back of a stress-controlled run. With ``record_rate``
below the oversampled sensor's ``rate`` every recorded row summarises
``N = rate / record_rate`` consecutive full-rate rows: every column is the block's mean, and
``<q>_std`` (ddof 0), ``<q>_min``, ``<q>_max`` (in the quantity's unit) and ``samples`` (the
block's size) are appended, where ``<q>`` is the oversampled quantity: ``force`` in strain
control (the load cell), ``pressure`` in stress control (the pressure controller's
read-back). Blocks never straddle two protocol steps (a step's last block may be shorter),
so every row belongs to one segment. Limit trips and the live model see the full-rate rows
before they reach this reduction; optionally the full-rate rows of chosen steps are kept in
a separate file (``fullrate.bin``, see ``docs/run-format.md``).

Rates come from the rig file (``[devices.force] rate`` or ``[devices.pressure] rate``,
``[experiment] record_rate`` and ``full_rate_segments``) or the run options
(``softrig run --record-rate``, ``--full-rate-segments``); the run's metadata and data
header record them.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The quantity each control mode oversamples, with its SI unit.
OVERSAMPLED = {"strain": ("force", "N"), "stress": ("pressure", "Pa")}


def stat_columns(quantity: str = "force", unit: str = "N") -> list[tuple[str, str]]:
    """[(name, unit)] of the block statistics appended to the recorded rows."""
    return [(f"{quantity}_std", unit), (f"{quantity}_min", unit), (f"{quantity}_max", unit),
            ("samples", "1")]


def oversample_factor(acquire_rate: float, record_rate: float, quantity: str = "force") -> int:
    """N = acquire_rate / record_rate as an integer >= 1 (S/s both) for the ``quantity``'s
    sensor.

    Raises ValueError naming both rates when record_rate is not positive and finite, above
    the acquisition rate, or does not divide it (to 1 ppm)."""
    if not (isinstance(record_rate, (int, float)) and math.isfinite(record_rate)
            and record_rate > 0):
        raise ValueError(f"record_rate must be a positive number of samples/s, got "
                         f"{record_rate!r}")
    if record_rate > acquire_rate * (1 + 1e-9):
        raise ValueError(f"record_rate {record_rate:g} S/s is above the {quantity} "
                         f"acquisition rate {acquire_rate:g} S/s: record at most every sample")
    n = round(acquire_rate / record_rate)
    if abs(n * record_rate - acquire_rate) > 1e-6 * acquire_rate:
        raise ValueError(f"record_rate {record_rate:g} S/s does not divide the acquisition "
                         f"rate {acquire_rate:g} S/s: use {acquire_rate / n:g} or "
                         f"{acquire_rate / (n + 1):g} S/s")
    return n


@dataclass
class Oversampler:
    """Turns full-rate rows (n, len(columns)) into block summaries, carrying a partial block
    from one ``push`` to the next.

    Args:
        factor: N, full-rate rows per recorded row (>= 2).
        columns: names of the full-rate columns; must include ``quantity`` and ``segment``.
        quantity: the column whose std, min and max are recorded (``force``, ``pressure``).
    """

    factor: int
    columns: list[str]
    quantity: str = "force"

    def __post_init__(self) -> None:
        if not (isinstance(self.factor, int) and self.factor >= 2):
            raise ValueError(f"oversampling factor must be an int >= 2, got {self.factor!r}")
        for name in (self.quantity, "segment"):
            if name not in self.columns:
                raise ValueError(f"oversampling needs a {name!r} column")
        self._value = self.columns.index(self.quantity)
        self._segment = self.columns.index("segment")
        self._pending = np.empty((0, len(self.columns)))

    @property
    def out_columns(self) -> list[str]:
        return [*self.columns, *(n for n, _ in stat_columns(self.quantity))]

    def push(self, rows: np.ndarray) -> np.ndarray:
        """Summaries of every block completed by ``rows``; shape (m, len(out_columns))."""
        data = np.concatenate([self._pending, np.asarray(rows, dtype=float)])
        seg = data[:, self._segment]
        # runs of one segment: every run but the last is complete (its step has ended)
        cuts = np.nonzero(seg[1:] != seg[:-1])[0] + 1
        bounds = [0, *cuts.tolist(), data.shape[0]]
        out = []
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            last = i == len(bounds) - 2
            whole = (b - a) // self.factor * self.factor
            if whole:
                out.append(self._summarise(data[a:a + whole], self.factor))
            if not last and b - a - whole:
                out.append(self._summarise(data[a + whole:b], b - a - whole))
            if last:
                self._pending = data[a + whole:b].copy()
        if not out:
            return np.empty((0, len(self.out_columns)))
        return np.concatenate(out)

    def flush(self) -> np.ndarray:
        """The summary of the partial block still pending (at the end of a run)."""
        rest, self._pending = self._pending, self._pending[:0]
        if rest.shape[0] == 0:
            return np.empty((0, len(self.out_columns)))
        return self._summarise(rest, rest.shape[0])

    def _summarise(self, rows: np.ndarray, n: int) -> np.ndarray:
        blocks = rows.reshape(-1, n, rows.shape[1])
        value = blocks[:, :, self._value]
        return np.column_stack([blocks.mean(axis=1), value.std(axis=1), value.min(axis=1),
                                value.max(axis=1), np.full(blocks.shape[0], float(n))])


@dataclass
class RecordingPlan:
    """What the recorder gets from the runner's full-rate rows.

    ``oversampler`` None: rows recorded as they are. ``full_rate_segments``: step indices
    whose full-rate rows also go to ``fullrate.bin``. ``quantity``/``unit``: what is
    oversampled (``force`` N or ``pressure`` Pa)."""

    oversampler: Oversampler | None
    acquire_rate: float | None
    record_rate: float | None
    full_rate_segments: tuple[int, ...]
    quantity: str = "force"
    unit: str = "N"

    @property
    def stat_columns(self) -> list[tuple[str, str]]:
        """The statistics columns the recorded rows get (none without oversampling)."""
        return stat_columns(self.quantity, self.unit) if self.oversampler else []

    def describe(self) -> dict:
        """JSON for metadata.json and the data header (``acquisition``)."""
        return {f"{self.quantity}_rate": self.acquire_rate, "record_rate": self.record_rate,
                "oversample": self.oversampler.factor if self.oversampler else 1,
                "full_rate_segments": list(self.full_rate_segments)}


def recording_plan(columns: list[str], acquire_rate: float | None,
                   record_rate: float | None,
                   full_rate_segments: Iterable[int] | None = (), *,
                   quantity: str = "force", unit: str = "N") -> RecordingPlan:
    """The plan for a run recording ``columns`` with the ``quantity`` (in ``unit``) acquired
    at ``acquire_rate`` (S/s; None: no such sensor) and recorded at ``record_rate`` (None:
    every sample).

    Raises ValueError for a bad rate (see :func:`oversample_factor`), a record rate without
    the sensor, or full-rate segments that are not non-negative step indices."""
    segs = tuple(full_rate_segments or ())
    if any(not (isinstance(s, int) and not isinstance(s, bool) and s >= 0) for s in segs):
        raise ValueError(f"full_rate_segments must be protocol step indices (0, 1, …), got "
                         f"{list(segs)!r}")
    if record_rate is None:
        if segs:
            raise ValueError(f"full_rate_segments needs a record_rate below the {quantity} "
                             "acquisition rate (otherwise every sample is recorded anyway)")
        return RecordingPlan(None, acquire_rate, None, (), quantity, unit)
    if acquire_rate is None:
        raise ValueError(f"record_rate applies to the {quantity} sensor, and this rig records "
                         f"no {quantity} stream")
    factor = oversample_factor(acquire_rate, float(record_rate), quantity)
    over = Oversampler(factor, columns, quantity) if factor > 1 else None
    return RecordingPlan(over, acquire_rate, float(record_rate), segs if over else (),
                         quantity, unit)


class RecordingPipeline:
    """The runner's recording step: full-rate rows in, recorded rows out.

    Chosen steps' full-rate rows go to ``fullrate.bin``; rows are reduced when oversampling;
    what remains is appended to the run folder (when recording) and returned for the block
    sinks (the GUI's buffers).

    Args:
        columns: [(name, unit)] of the runner's full-rate rows (``segment`` last).
        plan: from :func:`recording_plan`.
        out_dir: run folder, or None (nothing written: dry runs, tests).
        metadata: the run's metadata at start (``acquisition`` is added when oversampling).
    Raises FileExistsError / OSError for the folder before anything is recorded.
    """

    def __init__(self, columns: list[tuple[str, str]], plan: RecordingPlan,
                 out_dir: str | Path | None, metadata: dict[str, Any]) -> None:
        from .recorder import Recorder

        self.plan = plan
        self.columns = list(columns) + plan.stat_columns
        self.names = [name for name, _ in self.columns]
        self._segment = [name for name, _ in columns].index("segment")
        self.recorder: Recorder | None = None
        self._fullrate = None
        if out_dir is None:
            return
        acquisition = plan.describe() if plan.record_rate else None
        extra = {"acquisition": acquisition} if acquisition else {}
        self.recorder = Recorder(out_dir, self.columns, {**metadata, **extra},
                                 header_extra=extra or None)
        if plan.full_rate_segments:
            self._fullrate = self.recorder.open_extra(
                "fullrate.bin", list(columns), {**extra, "segments":
                                                list(plan.full_rate_segments)})

    def push(self, rows: np.ndarray) -> np.ndarray:
        """Record full-rate ``rows``; returns the rows recorded (possibly none)."""
        if self._fullrate is not None:
            keep = np.isin(rows[:, self._segment], self.plan.full_rate_segments)
            if keep.any():
                self._fullrate.append(rows[keep])
        if self.plan.oversampler is not None:
            rows = self.plan.oversampler.push(rows)
        if self.recorder is not None and rows.shape[0]:
            self.recorder.append(rows)
        return rows

    def flush(self) -> np.ndarray:
        """Record the last partial block (end of the run); returns it (possibly empty)."""
        if self.plan.oversampler is None:
            return np.empty((0, len(self.names)))
        rows = self.plan.oversampler.flush()
        if self.recorder is not None and rows.shape[0]:
            self.recorder.append(rows)
        return rows
