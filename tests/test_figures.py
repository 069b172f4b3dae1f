"""A run's figure (app.services.figures.run_figure): every peak of the full data on a decimated
envelope, the panels and legends of a run, a PNG of the stated size, without pyplot."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rundata.recorder import Recorder
from rundata.runfile import open_run

REPO = Path(__file__).resolve().parents[1]
COLUMNS = [("time", "s"), ("setpoint_strain", "1"), ("position", "m"), ("strain", "1"),
           ("force", "N"), ("model_force", "N"), ("model_force_sd", "N"), ("segment", "index")]
ROWS = 60_000
SPIKE, DIP = 31_337, 47_011        # single-sample extremes the decimation must keep


def _strain_run(folder: Path) -> dict[str, np.ndarray]:
    """A strain-controlled run folder of ROWS samples (ramp, hold, ramp back) with a
    one-sample spike and a one-sample dip in the measured force; returns its columns."""
    t = np.arange(ROWS) * 0.01
    eps = np.interp(t, [0, 200, 400, 600], [0, 0.03, 0.03, 0.0])
    model = 0.15 * (eps / 0.03) ** 4
    force = model + np.random.default_rng(3).normal(0, 1e-3, ROWS)
    force[SPIKE] = 0.4
    force[DIP] = -0.2
    cols = {"time": t, "setpoint_strain": eps, "position": 0.088 * eps, "strain": eps,
            "force": force, "model_force": model, "model_force_sd": np.full(ROWS, 2e-3),
            "segment": np.zeros(ROWS)}
    rec = Recorder(folder, COLUMNS, {"protocol": {"name": "synthetic", "control": "strain"},
                                     "rig": {"name": "bench"}})
    rec.append(np.column_stack([cols[c] for c, _ in COLUMNS]))
    rec.finish("completed")
    return cols


def _line(ax, label):
    lines = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(lines) == 1, [ln.get_label() for ln in ax.get_lines()]
    return lines[0]


def test_run_figure_keeps_every_peak_and_the_panels_of_a_run(tmp_path):
    from app.services.figures import agg_figure, draw_run

    _strain_run(tmp_path / "r")
    fig = agg_figure((9, 9), 110)
    draw_run(fig, open_run(tmp_path / "r"), max_blocks=1000)     # blocks of 60 samples
    top, mid, loop = fig.axes
    force = _line(mid, "measured force").get_ydata()
    assert len(force) == 2000                                     # 2 points a block
    assert force.max() == 0.4 and force.min() == -0.2             # the spike and the dip
    assert np.allclose(_line(top, "measured strain").get_ydata().max() / 100, 0.03)
    assert _line(mid, "live SDVES model").get_ydata().max() == pytest.approx(0.15)
    band = [c for c in mid.collections if c.get_label().startswith("model ±2σ")]
    assert len(band) == 1 and "2σ ≤ 0.004 N" in band[0].get_label()
    assert len(_line(loop, "measured").get_xdata()) == 1000       # block means
    assert "min/max of 60-sample blocks" in top.get_title()
    assert "means of 60-sample blocks" in loop.get_xlabel()
    assert [ax.get_ylabel() for ax in fig.axes] == ["strain [%]", "force [N]", "force [N]"]
    for ax in fig.axes:   # nothing drawn outside the figure: labels fit the fixed margins
        fig.canvas.draw()
        box = ax.get_tightbbox(fig.canvas.get_renderer())
        assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= 990 and box.y1 <= 990, box


def test_run_png_is_written_without_pyplot(tmp_path):
    """In a fresh interpreter: run_figure writes a 990×990 px PNG and never imports pyplot
    (no interactive back-end, no global figure state)."""
    _strain_run(tmp_path / "r")
    code = (f"import sys; sys.path.insert(0, {str(REPO)!r})\n"
            "from pathlib import Path\n"
            "from app.services.figures import run_figure\n"
            "from rundata.runfile import open_run\n"
            f"out = run_figure(open_run({str(tmp_path / 'r')!r}), Path({str(tmp_path)!r}) / "
            "'run.png')\n"
            "print('matplotlib.pyplot' in sys.modules, out)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    imported, out = res.stdout.split()
    assert imported == "False"
    png = Path(out).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    assert (width, height) == (990, 990)


@pytest.mark.parametrize("suffix", ["svg", "pdf"])
def test_run_figure_writes_other_formats_too(tmp_path, suffix):
    """The GUI's File ▸ Save figure passes any matplotlib format to run_figure."""
    from app.services.figures import run_figure

    _strain_run(tmp_path / "r")
    out = run_figure(open_run(tmp_path / "r"), tmp_path / f"figure.{suffix}", max_blocks=500)
    head = out.read_bytes()[:5]
    assert head == (b"<?xml" if suffix == "svg" else b"%PDF-")


def test_run_figure_shades_the_pauses_the_run_recorded(tmp_path):
    from app.services.figures import agg_figure, draw_run

    _strain_run(tmp_path / "r")
    meta_file = tmp_path / "r" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["pauses"] = [[150.0, 260.0], [500.0, None]]       # the second one never resumed
    meta_file.write_text(json.dumps(meta))
    fig = agg_figure((9, 9), 110)
    draw_run(fig, open_run(tmp_path / "r"), max_blocks=1000)
    top, mid, loop = fig.axes
    for ax in (top, mid):
        extents = sorted((round(p.get_x(), 6), round(p.get_x() + p.get_width(), 6))
                         for p in ax.patches)
        assert extents == [(150.0, 260.0), (500.0, 599.99)], extents
    assert "paused" in [t.get_text() for t in mid.get_legend().get_texts()]
    assert not loop.patches


# ------------------------------------------------------------------------------ the helper
def test_the_figure_helper_draws_the_same_png_as_the_cli(tmp_path):
    """app.services.figure_worker: the helper process draws FOLDER/run.png — the same image,
    pixel for pixel, as run_figure in this process — and answers with its path."""
    from PIL import Image

    from app.services.figure_worker import FigureWorker
    from app.services.figures import run_figure

    _strain_run(tmp_path / "r")
    here = run_figure(open_run(tmp_path / "r"), tmp_path / "here.png")
    with FigureWorker() as worker:
        drawn = worker.draw(tmp_path / "r")
    assert drawn == (tmp_path / "r" / "run.png").resolve() and drawn.exists()
    assert np.array_equal(np.asarray(Image.open(drawn)), np.asarray(Image.open(here)))


def test_the_figure_helper_ends_quietly_without_a_folder_and_reports_a_bad_one(tmp_path):
    """End of input (the run ended without a folder): the helper exits 0 without drawing. A
    folder that is not a run: FigureError with the reader's own message."""
    from app.services.figure_worker import FigureError, FigureWorker

    worker = FigureWorker()
    worker.close()
    assert worker._proc.returncode == 0
    (tmp_path / "empty").mkdir()
    with FigureWorker() as worker, pytest.raises(FigureError, match="metadata.json"):
        worker.draw(tmp_path / "empty")
    assert not (tmp_path / "empty" / "run.png").exists()
