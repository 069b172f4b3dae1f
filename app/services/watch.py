"""A run watched from its folder only (``softrig watch``): what another terminal, or another
computer on a shared disk, can know of a run while it goes on.

Everything comes from the run folder as the recorder writes it (``docs/run-format.md``):
metadata.json (replaced atomically: the protocol, the status and, at the end, the reason and
the summary) and data.bin (whole records appended; :func:`rundata.runfile.open_run` drops a
partial last record, so a read in the middle of an append is safe). Nothing talks to the
process that runs it, so a watcher can neither disturb the run nor be stopped by it.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Snapshot", "snapshot", "follow", "newest_run", "WatchError"]

#: rows at the end of data.bin the model error is the RMS over
MODEL_WINDOW = 200


class WatchError(ValueError):
    """Nothing to watch (no runs folder, no run in it)."""


@dataclass(frozen=True)
class Snapshot:
    """A run as its folder shows it now (SI units).

    Attributes:
        folder: the run folder.
        status: running, completed, aborted or failed; ``reason`` why it ended.
        protocol: its name; ``control``: strain or stress; ``duration``: s planned.
        rows: whole records in data.bin.
        elapsed: s of rig time from the first recorded row to the last.
        fraction: ``elapsed / duration`` (at most 1).
        step, steps, step_name: the protocol step of the last row (0-based), how many
            steps, its name ("" when the protocol cannot be rebuilt).
        latest: the last row's values by column name (time, strain, force, …).
        model_error: RMS of measured − model over the last :data:`MODEL_WINDOW` rows: N for
            the force (strain control) or 1 for the strain (stress control); NaN without a
            live model.
        adequacy: the last row's ``model_adequacy`` (≥ 1: flagged inadequate) and
            ``misfit_sigma`` its ``model_misfit_sigma``; NaN without.
        data_age: s since data.bin last grew (wall time; a running run whose data stop
            growing may have died).
        ended_at, summary: from metadata.json once the run ended.
        warnings: what the reader found (a partial last record, a count mismatch).
    """

    folder: Path
    status: str
    reason: str
    protocol: str
    control: str
    duration: float
    rows: int
    elapsed: float
    fraction: float
    step: int
    steps: int
    step_name: str
    latest: dict[str, float]
    model_error: float
    adequacy: float
    misfit_sigma: float
    data_age: float
    ended_at: str = ""
    summary: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def ended(self) -> bool:
        """The run wrote its final status."""
        return self.status in ("completed", "aborted", "failed")


def _steps(metadata: dict[str, Any]) -> list[str]:
    """The names of the recorded protocol's steps ([] when it cannot be rebuilt)."""
    from protocols.runs import protocol_of_run

    try:
        return [s.name for s in protocol_of_run(metadata).steps]
    except Exception:  # noqa: BLE001 - step names are a nicety; progress does without
        return []


def snapshot(folder: str | Path, _steps_cache: dict[str, list[str]] | None = None
             ) -> Snapshot:
    """Read ``folder`` once. Raises :class:`rundata.runfile.RunFileError` (a ValueError)
    when it is not (yet) a readable run folder."""
    from rundata.runfile import open_run

    folder = Path(folder)
    run = open_run(folder)
    meta = run.metadata
    proto = meta["protocol"]
    control = str(proto.get("control", "strain"))
    duration = float(proto.get("duration") or math.nan)
    cache = {} if _steps_cache is None else _steps_cache
    key = str(folder)
    if key not in cache:
        cache[key] = _steps(meta)
    steps = cache[key]
    latest: dict[str, float] = {}
    elapsed, step, error, adequacy, misfit = 0.0, -1, math.nan, math.nan, math.nan
    if run.rows:
        first = run.read(["time"], 0, 1)["time"][0]
        tail = run.read(None, max(0, run.rows - MODEL_WINDOW), run.rows)
        latest = {c: float(v[-1]) for c, v in tail.items()}
        elapsed = latest["time"] - float(first)
        step = int(latest["segment"]) if math.isfinite(latest.get("segment", math.nan)) \
            else -1
        measured, model = ("force", "model_force") if control == "strain" else \
            ("strain", "model_strain")
        if model in tail and measured in tail:
            diff = tail[measured] - tail[model]
            diff = diff[np.isfinite(diff)]
            error = float(np.sqrt(np.mean(diff ** 2))) if diff.size else math.nan
        adequacy = latest.get("model_adequacy", math.nan)
        misfit = latest.get("model_misfit_sigma", math.nan)
    try:
        age = time.time() - os.stat(run.data_path).st_mtime
    except OSError:
        age = math.nan
    summary = meta.get("summary") if isinstance(meta.get("summary"), dict) else {}
    return Snapshot(
        folder=folder, status=str(meta["status"]), reason=str(meta.get("reason") or ""),
        protocol=str(proto.get("name", "?")), control=control, duration=duration,
        rows=run.rows, elapsed=elapsed,
        fraction=min(1.0, elapsed / duration) if duration > 0 else math.nan,
        step=step, steps=len(steps),
        step_name=steps[step] if 0 <= step < len(steps) else "", latest=latest,
        model_error=error, adequacy=adequacy, misfit_sigma=misfit, data_age=age,
        ended_at=str(meta.get("ended_at") or ""), summary=dict(summary or {}),
        warnings=tuple(run.warnings))


def follow(folder: str | Path, *, interval: float = 1.0,
           sleep: Callable[[float], None] = time.sleep) -> Iterator[Snapshot | str]:
    """Snapshots of ``folder`` every ``interval`` s (wall time) until the run ended (the
    last one yielded has ``ended``). Before the folder is a readable run (the run is still
    in its pre-flight, or metadata.json is being replaced) the reason is yielded instead, as
    text, and the folder is tried again."""
    from rundata.runfile import RunFileError

    cache: dict[str, list[str]] = {}
    while True:
        try:
            snap = snapshot(folder, cache)
        except RunFileError as exc:
            yield str(exc)
        else:
            yield snap
            if snap.ended:
                return
        sleep(interval)


def newest_run(runs_dir: str | Path) -> Path:
    """The run folder directly under ``runs_dir`` that started last (metadata.json's
    ``started_at``, else its file time); WatchError when there is none."""
    root = Path(runs_dir)
    if not root.is_dir():
        raise WatchError(f"runs folder {root} does not exist: give the run folder to watch")
    best: tuple[float, str] | None = None
    found: Path | None = None
    for meta_path in root.glob("*/metadata.json"):
        try:
            started = json.loads(meta_path.read_text(encoding="utf-8")).get("started_at")
            when = time.mktime(time.strptime(started[:19], "%Y-%m-%dT%H:%M:%S"))
        except (OSError, ValueError, TypeError, AttributeError):
            try:
                when = meta_path.stat().st_mtime
            except OSError:
                continue
        rank = (when, meta_path.parent.name)
        if best is None or rank > best:
            best, found = rank, meta_path.parent
    if found is None:
        raise WatchError(f"no run folder in {root}: give the run folder to watch")
    return found
