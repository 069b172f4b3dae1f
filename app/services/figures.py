"""PNG figures of runs and fits (matplotlib, Agg backend; display units mm, kPa, %).

A run's figure (:func:`run_figure`) is drawn on a bare ``Figure`` with the Agg canvas: no
pyplot (no global figure manager, no interactive back-end chosen) and fixed margins (a
layout engine measures every label several times and costs more than the drawing).
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from core.units import SCALE

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from rundata.runfile import RunFile

#: Blocks of a run's min/max decimation: 2 points each per curve, whatever the run's length (a
#: run figure's panels are under 900 px wide: about two blocks a pixel keep every extreme).
FIGURE_BLOCKS = 2000
#: A run figure's size (inches) and resolution (dots per inch)
RUN_FIGURE_SIZE = (9.0, 9.0)
RUN_FIGURE_DPI = 110
#: Its fixed margins and spacing (fractions of the figure), room for the tick labels and titles
RUN_FIGURE_MARGINS = dict(left=0.085, right=0.985, bottom=0.06, top=0.965, hspace=0.3)


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def agg_figure(figsize: tuple[float, float], dpi: float) -> Any:
    """A matplotlib ``Figure`` of ``figsize`` inches at ``dpi`` on an Agg canvas (PNG without a
    display, and without importing pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def draw_band(ax: Axes, x: np.ndarray, model: np.ndarray, data: Mapping[str, np.ndarray],
              step: int, fill: bool = True, column: str = "model_force_sd",
              scale: float = 1.0, unit: str = "N") -> None:
    """The live model's ±2σ band around ``model`` (already × ``scale``) on ``ax``: σ from
    ``column`` (``model_force_sd`` in N, or ``model_strain_sd``) combined with its
    discrepancy column (``model_force_discrepancy_sd`` …) where the run has one,
    σ = √(σ_θ² + σ_δ²), drawn × ``scale`` (display ``unit``); filled over a monotonic x
    (time), as two thin lines otherwise; nothing when the run has no band (older runs, or a
    model without covariance or discrepancy)."""
    if column not in data:
        return
    sd = data[column][::step] * scale
    disc = column.replace("_sd", "_discrepancy_sd")
    parts = "fit covariance"
    if disc in data:
        sd = np.hypot(sd, data[disc][::step] * scale)
        parts = "fit covariance and model discrepancy"
    if not (sd > 0).any():
        return
    lo, hi = model - 2 * sd, model + 2 * sd
    label = f"model ±2σ ({parts}; 2σ ≤ {2 * float(np.nanmax(sd)):.2g} {unit})"
    if fill:
        ax.fill_between(x, lo, hi, alpha=0.3, linewidth=0, label=label)
    else:
        ax.plot(x, hi, lw=0.5, color="C1", alpha=0.6, label=label)
        ax.plot(x, lo, lw=0.5, color="C1", alpha=0.6)


def model_name(run: RunFile) -> str:
    """The live model of a run, as the figures name it ("SDVES", "PLM")."""
    model = run.metadata.get("model") or {}
    return str(model.get("model", "sdves")).upper() if isinstance(model, dict) else "SDVES"


def run_figure(run: RunFile, out: Path, max_blocks: int = FIGURE_BLOCKS) -> Path:
    """Measured vs live-model curves of a run folder (``rundata.runfile.RunFile``), written
    as a PNG to ``out`` (:data:`RUN_FIGURE_SIZE` at :data:`RUN_FIGURE_DPI`); returns ``out``."""
    fig = agg_figure(RUN_FIGURE_SIZE, RUN_FIGURE_DPI)
    draw_run(fig, run, max_blocks)
    # PNG: a fast zlib level (a third of the encoding time, a somewhat larger file); other
    # formats (the GUI saves SVG, PDF too) as matplotlib writes them
    png = Path(out).suffix.lower() == ".png"
    fig.savefig(out, **({"pil_kwargs": {"compress_level": 1}} if png else {}))
    return out


def draw_run(fig: Any, run: RunFile, max_blocks: int = FIGURE_BLOCKS) -> None:
    """Draw a run's three panels on the empty figure ``fig``: setpoint and measured strain
    (pressure), measured and live-model force (strain) with the model's band, and the
    force–strain loop.

    The file is read once in chunks: time series are drawn from the min/max decimation of
    every column over at most ``max_blocks`` blocks (no peak or spike of the full data is
    lost), the force–strain loop and the model's band from the block means."""
    strain_control = "position" in run.columns
    drawn = (["time", "strain", "setpoint_strain", "force", "model_force"] if strain_control
             else ["time", "pressure", "setpoint_pressure", "strain", "model_strain", "force",
                   "model_force"])
    # the live model's bands (force; under stress control also strain)
    drawn += [c for c in ("model_force_sd", "model_strain_sd", "model_force_discrepancy_sd",
                          "model_strain_discrepancy_sd") if c in run.columns]
    red = run.reduce(max_blocks, columns=drawn)
    env, mean = red.envelope(), red.mean
    t = env["time"]
    pct, kpa = SCALE["%"], SCALE["kPa"]
    note = f" (min/max of {red.block}-sample blocks)" if red.block > 1 else ""
    axes = fig.subplots(3, 1)
    fig.subplots_adjust(**RUN_FIGURE_MARGINS)
    if strain_control:  # stage + force sensor
        axes[0].plot(t, env["strain"] * pct, label="measured strain")
        axes[0].plot(t, env["setpoint_strain"] * pct, "--", label="setpoint")
        axes[0].set_ylabel("strain [%]")
        axes[1].plot(t, env["force"], label="measured force")
        axes[1].plot(t, env["model_force"], label=f"live {model_name(run)} model")
        draw_band(axes[1], mean["time"], mean["model_force"], mean, 1)
        axes[1].set_ylabel("force [N]")
        axes[2].plot(mean["strain"] * pct, mean["force"], label="measured")
        axes[2].plot(mean["strain"] * pct, mean["model_force"], label="model")
    else:
        axes[0].plot(t, env["pressure"] * kpa, label="measured pressure")
        axes[0].plot(t, env["setpoint_pressure"] * kpa, "--", label="setpoint")
        axes[0].set_ylabel("pressure [kPa]")
        axes[1].plot(t, env["strain"] * pct, label="measured strain")
        axes[1].plot(t, env["model_strain"] * pct, label=f"live {model_name(run)} (inverse)")
        draw_band(axes[1], mean["time"], mean["model_strain"] * pct, mean, 1,
                  column="model_strain_sd", scale=pct, unit="% strain")
        axes[1].set_ylabel("strain [%]")
        axes[2].plot(mean["strain"] * pct, mean["force"], label="imposed force")
        axes[2].plot(mean["strain"] * pct, mean["model_force"],
                     label=f"{model_name(run)} force from measured strain")
        draw_band(axes[2], mean["strain"] * pct, mean["model_force"], mean, 1, fill=False)
    axes[2].set_xlabel("strain [%]" + (f" (means of {red.block}-sample blocks)"
                                        if red.block > 1 else ""))
    axes[2].set_ylabel("force [N]")
    axes[0].set_title(f"{run.metadata['protocol'].get('name', '?')} on "
                      f"{run.metadata['rig'].get('name', '?')} — {run.status}{note}")
    summary = run.metadata.get("summary") or {}
    if summary.get("model_adequate") is False:   # where the live model stopped describing
        for ax in axes[:2]:
            ax.axvline(summary["model_inadequate_since"], color="C3", ls="--", lw=0.8,
                       label="model inadequate since")
            ax.axvline(summary["model_inadequate_first_flagged"], color="C3", lw=0.8)
    for i, (paused, resumed) in enumerate(run.metadata.get("pauses") or []):
        for ax in axes[:2]:   # a pause lengthens the step it came before: shaded
            ax.axvspan(paused, resumed if resumed is not None else t[-1], color="0.6",
                       alpha=0.25, lw=0, label="paused" if i == 0 else None)
    for ax in axes[:2]:
        ax.set_xlabel("time [s]")
    for ax in axes:
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
