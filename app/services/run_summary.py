"""A run's summary as lines of text: what `softrig run` prints when a run ends, the GUI's
end-of-run panel and notice show, and History shows for a recorded run — one text for all.

The lines give the status and reason, the peak, final and minimum force (strain control, N)
or strain (stress control, %), the live model's RMS error, the share of samples outside its
±2σ band, the adequacy flag and extrapolation note, the safety monitor's coverage, the sample
count and duration, and the run folder.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from core.units import fmt_value
from protocols.engine import RunSummary

__all__ = ["summary_lines", "recorded_summary_lines", "figure_unit", "fmt_figure"]


def fmt_figure(value: float | None, unit: str, digits: int) -> str:
    """A run figure (SI) in display ``unit``; None as NaN, NaN and ±inf printed as they are."""
    return fmt_value(math.nan if value is None else value, unit, digits, missing=None)


def figure_unit(control: str, force_unit: str = "N") -> tuple[str, str, int]:
    """(what a run's peak, final and minimum are of, its display unit, digits) for a control
    mode: the force in ``force_unit`` under strain control, the strain in % under stress."""
    return ("force", force_unit, 6) if control == "strain" else ("strain", "%", 4)


def summary_lines(name: str, status: str, reason: str, summary: RunSummary,
                  folder: str | Path | None = None, force_unit: str = "N") -> list[str]:
    """The summary of the run of protocol ``name`` that ended with ``status`` (and
    ``reason``, "" when none): the first line "NAME: STATUS (REASON)", then one indented
    line per figure (see the module docstring; forces in ``force_unit``, "N" or "mN"); the
    folder's line last when given."""
    lines = [f"{name}: {status}" + (f" ({reason})" if reason else "")]
    s = summary
    key, unit, digits = figure_unit(s.control, force_unit)
    if not s.samples:
        lines.append("  no samples recorded")
    else:
        lines += [f"  peak {key:11s}{fmt_figure(s.peak, unit, digits)}",
                  f"  final {key:10s}{fmt_figure(s.final, unit, digits)}",
                  f"  min {key:12s}{fmt_figure(s.minimum, unit, digits)}",
                  f"  model RMS error {fmt_figure(s.model_rms_error, unit, digits)}"
                  + (" strain" if key == "strain" else "")]
    lines += _model_lines(s.model)
    if s.coverage:
        lines.append("  checked         " + ", ".join(
            f"{q} {100 * c.fraction:.4g} %" for q, c in s.coverage.items()
            if c.watched > 0) + " of the watched time (safety monitor)")
    lines.append(f"  samples {s.samples}, duration {s.duration:.1f} s")
    if folder is not None:
        lines.append(f"  run folder      {folder}")
    return lines


def _model_lines(m: Mapping[str, Any]) -> list[str]:
    """The live model's band, adequacy and extrapolation lines (none without a model; a
    figure a recorded summary lacks, e.g. of an older version, is printed as nan)."""
    def num(key: str) -> float:
        value = m.get(key)
        return float(value) if isinstance(value, (int, float)) else math.nan

    lines = []
    for prefix, what, count in (("", "force", "model_band_samples"),
                                ("strain_", "strain", "model_strain_band_samples")):
        if m.get(count):       # no band line for a run without samples
            lines.append(
                f"  outside ±2σ band {fmt_figure(num(prefix + 'band_outside_fraction'), '%', 3)}"
                f" of {m[count]} samples ({what}; σ² = σ_θ² + σ_δ² + σ_noise²), "
                f"{fmt_figure(num(prefix + 'parameter_band_outside_fraction'), '%', 3)} outside "
                f"the parameter band alone; RMS |residual|/σ "
                f"{num(prefix + 'rms_standardised_residual'):.3g}, largest "
                f"{num(prefix + 'max_standardised_residual'):.3g}")
    if m.get("model_adequate") is False:
        lines.append(f"  MODEL INADEQUATE since t = {num('model_inadequate_since'):.1f} s "
                     f"(flagged at {num('model_inadequate_first_flagged'):.1f} s), residuals "
                     f"{num('model_inadequate_residual_sigma'):.3g} σ")
    if m.get("model_extrapolation"):
        fitted = m.get("model_fitted_protocols") or []
        lines.append(f"  note: the model was fitted on {', '.join(map(str, fitted))}, not "
                     f"{m.get('model_protocol')}: an extrapolation (band: "
                     f"{m.get('model_discrepancy_scope')} discrepancy)")
    return lines


def recorded_summary_lines(metadata: Mapping[str, Any], folder: str | Path | None = None,
                           force_unit: str = "N") -> list[str]:
    """:func:`summary_lines` of a recorded run from its ``metadata.json`` (status, reason,
    protocol name and control, summary). A run without a summary (cut off by kill -9, or
    still running) gets its status line and "no summary recorded"; one whose summary cannot
    be read (edited by hand) says so instead of its figures."""
    protocol = metadata.get("protocol")
    protocol = protocol if isinstance(protocol, Mapping) else {}
    name = str(protocol.get("name") or "run")
    status, reason = str(metadata.get("status") or "unknown"), str(metadata.get("reason") or "")
    recorded = metadata.get("summary")
    if not isinstance(recorded, Mapping):
        lines = [f"{name}: {status}" + (f" ({reason})" if reason else ""),
                 "  no summary recorded (the run did not end through softrig)"]
        return lines + ([f"  run folder      {folder}"] if folder is not None else [])
    try:
        summary = RunSummary.from_dict(str(protocol.get("control") or "strain"), recorded)
    except (TypeError, ValueError, AttributeError) as exc:   # a summary edited by hand
        return [f"{name}: {status}" + (f" ({reason})" if reason else ""),
                f"  summary unreadable: {exc}"]
    return summary_lines(name, status, reason, summary, folder, force_unit)
