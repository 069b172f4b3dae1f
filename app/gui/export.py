"""What the File menu writes, from a run folder's full-resolution data (never from the
decimated curves on screen). Module-level functions of plain arguments: they run in a
worker process (:class:`app.gui.workers.BackgroundTasks`, ``process=True``)."""
from __future__ import annotations

from pathlib import Path

__all__ = ["FIGURE_FORMATS", "save_figure", "write_run_png", "export_csv", "read_runs"]

#: figure formats offered: suffix → file dialog filter
FIGURE_FORMATS = {"png": "PNG image (*.png)", "svg": "SVG drawing (*.svg)"}


def save_figure(folder: str, out: str) -> str:
    """The run figure of ``folder`` (every sample drawn) as PNG or SVG by ``out``'s suffix.

    Raises:
        ValueError: a suffix other than .png / .svg.
        FileNotFoundError: ``folder`` is not a run folder.
    """
    from app.services.figures import run_figure
    from rundata.runfile import open_run

    suffix = Path(out).suffix.lower().lstrip(".")
    if suffix not in FIGURE_FORMATS:
        raise ValueError(f"{out}: a figure is saved as .png or .svg, not {suffix or 'nothing'}")
    run = open_run(folder)
    return str(run_figure(run, Path(out), max_blocks=max(run.rows, 1)))  # one block a row


def write_run_png(folder: str) -> str:
    """``run.png`` in the run folder, as ``softrig run`` writes it."""
    from app.services.figures import run_figure
    from rundata.runfile import open_run

    return str(run_figure(open_run(folder), Path(folder) / "run.png"))


def export_csv(folder: str, out: str) -> str:
    """The run's data as CSV (header "name [unit]"), as ``softrig export --csv``."""
    from rundata.export import export_run
    from rundata.runfile import open_run

    return str(export_run(open_run(folder), "csv", out, force=True)[0])


def read_runs(folders: list[str]) -> list:
    """Several run folders read back (``rundata.recorder.RunData``), for an overlay."""
    from rundata.recorder import read_run

    return [read_run(f) for f in folders]
