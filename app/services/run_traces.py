"""A recorded run's data as a fit trace (:class:`models.fit.Trace`).

Sits in ``app`` because it joins the two layers below it: run folders and protocols
(:mod:`rundata.runfile`, :mod:`protocols.runs`) and the models' traces.

Long runs reach the fit and the analyses in bounded memory: with ``max_samples`` (default
:data:`DEFAULT_MAX_SAMPLES`) a run of more rows is read in one pass as means of blocks of
``k = ceil(rows / max_samples)`` consecutive samples (0: every sample, memory growing with
the run). What that costs: for white noise of σ, a block mean has noise σ/√k and k times
fewer points carry the same information, so least-squares estimates and their standard
errors are those of the full data to first order; what is lost is the model's curvature
inside one block (a bias of order (k·Δt)²·F''/24, negligible while a block spans far less
than the shortest time scale of the protocol), a peak's sharpness (a peak at the end of a
ramp is averaged with its block: Protocol 2 read as 2.5·10^5 points peaks 0.16 % below its
largest sample) and any noise correlated over less than a block (the Durbin–Watson check
then sees averaged residuals). The trace's ``meta['reduction']`` and :func:`reduction_note`
say what was done.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from core.geometry import displacement_from_log_strain, displacement_from_strain_3d
from models.fit import FitError, Trace
from protocols.runs import history_flags
from rundata.recorder import RunData
from rundata.runfile import Reduced, RunFile, open_run

#: Samples a fit or an analysis reads at most before it reduces to block means (see above):
#: 2.5·10^5 keeps an SDVES fit's working set (Jacobians, residuals, model internals) near
#: 120 MB (186 MB measured at 4·10^5, benchmarks/bench_runs.py).
DEFAULT_MAX_SAMPLES = 250_000
#: ``softrig analyze``'s default: its results (cycle energies, peak forces, relaxation times,
#: minimum force) need less resolution than a fit's standard errors; 10^5 points keep the
#: analysis of Protocol 2 (5.6 M rows) near disk speed (peak 0.22 % below the largest sample).
ANALYSIS_MAX_SAMPLES = 100_000
_TRACE_COLUMNS = ("time", "strain", "force", "position", "segment")


def _history_of_segments(flags: np.ndarray, seg_lo: np.ndarray, seg_hi: np.ndarray
                         ) -> np.ndarray:
    """True where any step index in [seg_lo, seg_hi] is history-only (NaN → step 0)."""
    lo = np.clip(np.nan_to_num(seg_lo).astype(int), 0, len(flags) - 1)
    hi = np.clip(np.nan_to_num(seg_hi).astype(int), 0, len(flags) - 1)
    cum = np.concatenate([[0], np.cumsum(flags)])
    return (cum[hi + 1] - cum[lo]) > 0


def reduction_note(meta: dict) -> str:
    """One line saying how a trace was reduced ("" when every sample is used)."""
    red = meta.get("reduction")
    if not red or red["block"] <= 1:
        return ""
    return (f"{red['rows']} samples read as {red['points']} means of {red['block']} "
            f"consecutive samples ({red['block_span']:.3g} s each; bounded memory): for white "
            "noise the estimates and standard errors equal those of every sample to first "
            "order, peaks read low by up to half a block's change (see app.services.run_traces); "
            "--max-samples 0 uses every sample")


def _columns_of(run: RunFile | RunData, max_samples: int | None
                ) -> tuple[dict[str, np.ndarray], np.ndarray | None, np.ndarray | None,
                           dict[str, float], dict[str, Any], Path, list[str]]:
    """(columns dict, seg_lo, seg_hi, reduction dict, metadata, folder, warnings): the
    columns of ``run`` (shape (rows,) each, or (blocks,) of block means when reduced), the
    first and last segment of each row or block (None without a segment column)."""
    red: dict[str, float] = {}
    if isinstance(run, RunData):
        d = run.data
        seg = d.get("segment")
        red.update(block=1, rows=int(d["time"].shape[0]) if "time" in d else 0)
        return d, seg, seg, red, run.metadata, Path(run.folder), list(run.warnings)
    names = [c for c in _TRACE_COLUMNS if c in run.columns]
    if max_samples is None:
        max_samples = DEFAULT_MAX_SAMPLES
    if max_samples < 0:
        raise ValueError(f"max_samples must be >= 0 (0: every sample), got {max_samples}")
    limit = max_samples if max_samples else max(run.rows, 1)
    r: Reduced = run.reduce(limit, columns=names, extremes=())
    red.update(block=r.block, rows=run.rows, points=int(r.count.shape[0]))
    if r.block > 1 and "time" in r.first:
        red["block_span"] = float(np.median(r.last["time"] - r.first["time"])) \
            if r.count.shape[0] else 0.0
    # steps only go forward: a block's first and last step bound every step in it
    return (r.mean, r.first.get("segment"), r.last.get("segment"), red, run.metadata,
            run.folder, run.warnings)


def rig_u_c(metadata: dict) -> dict:
    """{"u_c": m, "u_c_source": text}: the characteristic displacement a fit of this run
    holds by default — the simulated packing's own (its preset or table), else that of the
    literature preset of the run's protocol (``models.PROTOCOL_PRESET``: 1.2 mm for the 2D
    protocols 7 and 8, 2.6 mm for the 3D ones). Only c·u_c^(−b) is identifiable: u_c fixes
    the units c is reported in, so that c compares with the rig's Table II set."""
    import models

    sim = ((metadata.get("rig") or {}).get("config") or {}).get("sim") or {}
    params = sim.get("params")
    try:
        if isinstance(params, str):
            return {"u_c": models.preset(params).u_c, "u_c_source": f"packing set {params}"}
        if isinstance(params, dict) and "u_c" in params:
            return {"u_c": float(params["u_c"]), "u_c_source": "the simulated packing"}
    except (KeyError, TypeError, ValueError):
        pass
    number = ((metadata.get("protocol") or {}).get("params") or {}).get("number")
    name = models.PROTOCOL_PRESET.get(number) if isinstance(number, int) else None
    if name is None:
        control = (metadata.get("protocol") or {}).get("control")
        name = "2d-6d" if control == "stress" else "1a"
    return {"u_c": models.preset(name).u_c, "u_c_source": f"literature set {name}"}


def tare_sd(metadata: dict, force: np.ndarray) -> float | None:
    """Standard deviation (N) of the run's tare: the mean of ``tare_duration`` s (rig file
    [experiment], default 1 s) of full-rate samples at the force sensor's rate, each with the
    noise of the recorded force (times √N for block means of N samples). None without a
    recorded force rate."""
    from models.fit import noise_sigma

    rate = (metadata.get("devices", {}).get("force") or {}).get("rate")
    if not rate or force.shape[0] < 5:
        return None
    cfg = metadata.get("rig", {}).get("config", {}) or {}
    duration = float((cfg.get("experiment") or {}).get("tare_duration", 1.0))
    block = float((metadata.get("acquisition") or {}).get("oversample", 1) or 1)
    samples = max(1.0, round(duration * float(rate)))
    return float(noise_sigma(force) * np.sqrt(block / samples))


def trace_from_run(run: str | Path | RunFile | RunData, *, target: str | None = None,
                   use_history: bool = False, max_samples: int | None = None) -> Trace:
    """A :class:`Trace` from a run folder (path, :class:`~rundata.runfile.RunFile` or a
    ``RunData`` read whole).

    Strain control: u = strain · height (protocol height), F = measured force. Stress
    control: u = L·(1 − e^{−ε_g}) from the global strain with the packing length L of the rig
    configuration (experiment.length or sim.length, default 8 mm), F = imposed force
    (pressure × effective area as recorded). Samples of history-only steps (e.g. the first
    cycle of Protocol 8, the preparatory cycles of Protocol 5) are masked out of the residual
    (they still build the memory) unless ``use_history``. Non-finite values and
    non-increasing time stamps are dropped (counted in ``meta['dropped']``). Runs longer
    than ``max_samples`` are read as block means (module docstring; ``meta['reduction']``);
    a reduced block is masked when any of its samples belongs to a history-only step.

    Args:
        run: run folder (str or Path), an opened RunFile, or a ``RunData``.
        target: "force" or "strain" (stress control only); default "force" for
            strain-controlled runs and "strain" for stress-controlled ones (the measured strain
            carries the camera's noise: fitting it as the output through the inverse model,
            the imposed force as the input, is free of the errors-in-variables bias of a force
            fit on the noisy strain).
        use_history: also fit the samples of history-only steps.
        max_samples: most points read (None: DEFAULT_MAX_SAMPLES; 0: every sample).
    Returns:
        :class:`Trace` (t in s, u in m, F in N) named after the folder; ``meta`` holds the
        folder, control, protocol, status, the reader's warnings, the reduction and what was
        assumed or dropped.
    Raises:
        RunFileError (a ValueError) naming the file for a folder that is not a run or is
        damaged; FitError for fewer than 3 samples, no packing height or contact position
        (strain control), or target "strain" on a strain-controlled run.
    """
    if not isinstance(run, (RunData, RunFile)):
        run = open_run(run)
    d, seg_lo, seg_hi, reduction, metadata, folder, _ = _columns_of(run, max_samples)
    warnings = run.warnings  # after the pass: includes the NaN/inf counts
    proto = metadata.get("protocol", {})
    control = proto.get("control") or ("strain" if "position" in d else "stress")
    if "time" not in d or d["time"].shape[0] < 3:
        raise FitError(f"{folder}: run holds fewer than 3 samples")
    for name in ("strain", "force"):
        if name not in d:
            raise FitError(f"{folder}: run has no {name!r} column")
    t = d["time"]
    keep = np.isfinite(t)
    # a sample is kept when its time exceeds every earlier kept time
    run_max = np.fmax.accumulate(np.where(keep, t, -np.inf))
    keep[1:] &= t[1:] > run_max[:-1]
    status = metadata.get("status", "running")
    meta = {"folder": str(folder), "control": control, "protocol": proto.get("name"),
            "status": status if status in ("completed", "aborted", "failed")
            else "running", "warnings": warnings, "reduction": reduction,
            **rig_u_c(metadata)}
    if control == "strain":
        if target == "strain":
            raise FitError(f"{folder}: target 'strain' is for stress-controlled runs")
        height = proto.get("height")
        if height:
            u = displacement_from_strain_3d(d["strain"], float(height))
            meta["height"] = float(height)
        else:
            contact = metadata.get("contact_position")
            if contact is None or "position" not in d:
                raise FitError(f"{folder}: no packing height or contact position")
            u = d["position"] - float(contact)
        F = d["force"]
        tare = tare_sd(metadata, F[np.isfinite(F)])
        if tare is not None:
            meta["tare_sd"] = tare
    else:
        cfg = metadata.get("rig", {}).get("config", {}) or {}
        length = cfg.get("experiment", {}).get("length") or cfg.get("sim", {}).get("length")
        if length is None:
            length = 8e-3
            meta["length_note"] = "packing length not recorded: 8 mm assumed"
        meta["length"] = float(length)
        u = displacement_from_log_strain(d["strain"], float(length))
        F = d["force"]
    keep &= np.isfinite(u) & np.isfinite(F)
    meta["dropped"] = int((~keep).sum())
    if keep.sum() < 3:
        raise FitError(f"{folder}: fewer than 3 usable samples ({meta['dropped']} of "
                       f"{keep.shape[0]} non-finite or with non-increasing time)")
    mask = np.ones(t.shape[0], dtype=bool)
    if not use_history:
        flags, why = (None, "no segment column")
        if seg_lo is not None and seg_hi is not None:
            flags, why = history_flags(metadata)
            if flags is not None:
                hist = _history_of_segments(flags, seg_lo, seg_hi)
                mask = ~hist
                meta["history_samples"] = int(hist.sum())
        if flags is None:
            meta["history_note"] = why
    default = "strain" if control == "stress" else "force"
    return Trace(t[keep], u[keep], F[keep], target=target or default, mask=mask[keep],
                 u_before=0.0 if control == "stress" else None, name=folder.name,
                 meta=meta)
