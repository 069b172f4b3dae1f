"""Live SDVES fits while a run goes, off the acquisition path.

:class:`LiveFitter` is a block sink of the run engine: ``sink`` hands each recorded block to
a worker PROCESS through a queue and returns at once (the engine never waits for a fit). The
worker keeps the data (at most ``4 × max_samples`` rows: older samples are thinned by 2 when
it would hold more; the model is exact on any grid), and each time the run's data passes the
next multiple of ``every`` seconds it fits SDVES to all data so far (:func:`fit_snapshot`)
and appends one JSON line to ``RUN/live_fits.jsonl``:

    {"index", "time" (s, rig clock, last sample fitted), "elapsed" (s since the first sample),
     "run" (folder), "data": {"first", "last", "samples", "stride"}, "params" (SI), "free",
     "stderr", "cov", "rms", "offsets", "warnings", "success", "fit_seconds", "final"}

A worker that falls behind skips checkpoints (it always fits the latest data). ``close``
sends the end of the run, waits for a last fit over all data ("final": true) and returns the
number of records. Each line is written and flushed whole; a reader skips a line cut by a
crash.
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import queue as queue_mod
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from drivers.rig import RigSettings

if TYPE_CHECKING:
    from multiprocessing.queues import Queue

    from models import SDVESParams
    from protocols import Protocol

#: What the run sends the live-fit worker: (column names, rows of those columns) per block,
#: then None at the end of the run.
_Message = tuple[list[str], np.ndarray] | None

__all__ = ["LiveFitter", "LiveFitSettings", "fit_snapshot", "read_live_fits",
           "LIVE_FIT_MAX_SAMPLES"]


class LiveFitSettings(TypedDict):
    """The automatic refit a run asks for (the keyword arguments of
    :func:`app.services.modeling.start_live_fitter`): a fit every ``every`` s of run time,
    τ and w held at their start values when ``hold_tau_w``."""

    every: float
    hold_tau_w: bool

#: A live fit uses at most this many samples (evenly strided; the model is exact on any
#: grid, so striding only drops noise samples) to stay within seconds while a run goes.
LIVE_FIT_MAX_SAMPLES = 60_000

_KEEP = ("time", "strain", "force", "segment", "pressure")


def fit_snapshot(data: Mapping[str, np.ndarray], control: str, start: SDVESParams,
                 height: float | None, settings: RigSettings,
                 history_flags: Sequence[bool] | np.ndarray | None = None, hold_tau_w: bool = True,
                 max_samples: int = LIVE_FIT_MAX_SAMPLES,
                 offsets: bool = True) -> dict[str, Any]:
    """Fit SDVES to a snapshot of recorded data (``models.fit.fit_model``) and evaluate the
    fitted model on every sample for the overlay.

    Strain control fits the force (u = strain × height) with the force sensor's offset
    (``offsets``); stress control fits the strain through the inverse model (u from the
    global strain and the packing length, F = the recorded force = pressure × area). Samples
    of history-only steps (``history_flags`` indexed by the ``segment`` column) build the
    model's memory but are not fitted.

    Args:
        data: column name → array (``time``, ``strain``, ``force``, ``segment``).
        start: SDVESParams to start from; u_c is held at its value, and τ and w too when
            ``hold_tau_w`` (the paper holds them across its sets).
    Returns: dict with ``result`` (FitResult), ``params`` (SDVESParams), ``overlay`` (model
        force in N or strain, one per sample of ``data``), ``samples`` fitted, ``stride``,
        ``data_span`` (first, last sample time in s).
    Raises: ValueError for fewer than 20 samples or a strain-controlled run without height.
    """
    import models
    from core.geometry import displacement_from_log_strain, displacement_from_strain_3d
    from models.fit import Trace, fit_model

    from .modeling import model_overlay

    t = np.asarray(data["time"], dtype=float)
    n = t.shape[0]
    if n < 20:
        raise ValueError("too few samples to fit (fewer than 20)")
    stride = max(1, int(math.ceil(n / max(int(max_samples), 20))))
    sl = slice(None, None, stride)
    mask = None
    if history_flags is not None and "segment" in data and len(history_flags):
        seg = np.clip(np.asarray(data["segment"])[sl].astype(int), 0, len(history_flags) - 1)
        mask = ~np.asarray(history_flags, dtype=bool)[seg]
        if mask.sum() < 10:
            mask = None
    strain = np.asarray(data["strain"], dtype=float)
    force = np.asarray(data["force"], dtype=float)
    if control == "strain":
        if height is None:
            raise ValueError("the run has no packing height")
        u, target = displacement_from_strain_3d(strain, float(height)), "force"
    else:
        _, length = settings.stress_geometry()
        u, target = displacement_from_log_strain(strain, length), "strain"
    fixed = {"u_c": start.u_c}
    if hold_tau_w:
        fixed.update(tau=start.tau, w=start.w)
    p0 = {k: v for k, v in start.as_dict().items() if k not in fixed}
    trace = Trace(t[sl], u[sl], force[sl], target=target, mask=mask, u_before=0.0, name="live")
    result = fit_model("sdves", trace, fixed=fixed, p0=p0,
                       offsets=offsets and target == "force")
    params = models.SDVESParams(**{k: float(v) for k, v in result.params.items()})
    overlay = model_overlay(data, control, params, height, settings)
    return {"result": result, "params": params, "overlay": overlay,
            "samples": int(trace.n), "stride": stride, "data_span": (float(t[0]), float(t[-1]))}


def read_live_fits(path: str | Path) -> list[dict]:
    """The records of a ``live_fits.jsonl`` (a line cut by a crash is skipped); [] if the
    file does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _record(fit: dict, index: int, run: str, t: np.ndarray, seconds: float,
            final: bool) -> dict:
    res = fit["result"]
    return {"index": index, "time": float(t[-1]), "elapsed": float(t[-1] - t[0]), "run": run,
            "data": {"first": float(t[0]), "last": float(t[-1]), "samples": fit["samples"],
                     "stride": fit["stride"]},
            "params": fit["params"].as_dict(), "free": list(res.free),
            "stderr": res.stderr, "cov": res.cov, "rms": res.rms, "offsets": res.offsets,
            "warnings": res.warnings, "success": res.success, "fit_seconds": seconds,
            "final": final}


def _worker(q: Queue[_Message], path: str, run: str, control: str, start: dict[str, float],
            height: float | None, settings: RigSettings, flags: list[bool], every: float,
            max_samples: int, hold_tau_w: bool) -> None:
    """The worker process: collect blocks, fit at each checkpoint, append the records."""
    import models
    from core.jsonio import dumps

    start_params = models.SDVESParams(**start)
    chunks: list[np.ndarray] = []
    held = 0
    columns: list[str] = []
    next_fit = math.nan
    index = 0
    done = False

    def fit(final: bool) -> None:
        nonlocal index
        rows = np.concatenate(chunks)
        data = {c: rows[:, i] for i, c in enumerate(columns)}
        t0 = time.perf_counter()
        try:
            out = fit_snapshot(data, control, start_params, height, settings, flags,
                               hold_tau_w, max_samples)
        except Exception as exc:  # noqa: BLE001 - a failed fit is recorded, the run goes on
            rec = {"index": index, "time": float(rows[-1, 0]), "run": run, "error": str(exc),
                   "final": final}
        else:
            rec = _record(out, index, run, data["time"], time.perf_counter() - t0, final)
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(dumps(rec, indent=None) + "\n")
            fh.flush()
        index += 1

    while not done:
        batch = [q.get()]
        while True:
            try:
                batch.append(q.get_nowait())
            except queue_mod.Empty:
                break
        for msg in batch:
            if msg is None:
                done = True
                continue
            columns, block = msg
            chunks.append(block)
            held += block.shape[0]
        if not chunks:
            continue
        if held > 4 * max_samples:  # thin the data held: every other sample
            rows = np.concatenate(chunks)[::2]
            chunks, held = [rows], rows.shape[0]
        t_first, t_last = float(chunks[0][0, 0]), float(chunks[-1][-1, 0])
        if math.isnan(next_fit):
            next_fit = t_first + every
        if t_last >= next_fit and not done:
            fit(final=False)
            next_fit = t_first + every * (math.floor((t_last - t_first) / every) + 1)
    if chunks:   # the last fit over all data, also when a checkpoint's fit already saw it
        fit(final=True)


class LiveFitter:
    """Block sink that refits SDVES every ``every`` seconds of run time in a worker process.

    Args:
        folder: the run folder (``live_fits.jsonl`` is written there; created if missing).
        protocol: the protocol run (history-only steps are not fitted).
        start: SDVESParams to start each fit from (u_c, and τ, w with ``hold_tau_w``, held).
        every: seconds of run time between fits (> 0).
        control, height, settings: as for :func:`fit_snapshot` (the rig's settings).
    Raises: ValueError for a non-positive or non-finite ``every``.
    """

    def __init__(self, folder: str | Path, protocol: Protocol, start: SDVESParams, *,
                 every: float, control: str, height: float | None, settings: RigSettings,
                 hold_tau_w: bool = True, max_samples: int = LIVE_FIT_MAX_SAMPLES) -> None:
        if not (math.isfinite(every) and every > 0):
            raise ValueError(f"live fit interval must be a positive time in s, got {every!r}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "live_fits.jsonl"
        self._cols: list[int] | None = None
        self._names: list[str] = []
        flags = [bool(s.history_only) for s in protocol.steps]
        ctx = mp.get_context("spawn")  # the engine thread is running: no fork
        self._q = ctx.Queue()
        self._proc = ctx.Process(target=_worker, daemon=True, name="softrig-live-fit",
                                 args=(self._q, str(self.path), str(self.folder), control,
                                       start.as_dict(), height, settings, flags,
                                       float(every), int(max_samples), hold_tau_w))
        self._proc.start()
        self._closed = False

    def sink(self, columns: list[str], block: np.ndarray) -> None:
        """Runner block sink: queue the columns a fit needs and return at once."""
        if self._cols is None:
            self._cols = [columns.index(c) for c in _KEEP if c in columns]
            self._names = [columns[i] for i in self._cols]
        self._q.put((self._names, np.ascontiguousarray(block[:, self._cols])))

    def close(self, timeout: float | None = None) -> int:
        """End of the run: wait for the final fit (at most ``timeout`` s); returns the number
        of records in ``live_fits.jsonl``."""
        if not self._closed:
            self._closed = True
            self._q.put(None)
            self._proc.join(timeout)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join()
        return len(read_live_fits(self.path))
