"""Time to draw a run's figure (``run.png``, app.services.figures.run_figure) for the README's
main job, against a baseline measured in the same benchmark run (issue 28: <= 0.5 s).

    python -m benchmarks.bench_figure [--run RUN_DIR] [--repeat 5]

The run is ``softrig run p1 --rig sim-3d`` (300 000 samples; made in a temporary folder
unless ``--run`` names one). Figures, wall and CPU time of this process:

    first figure    run_figure in a process that has imported matplotlib but drawn nothing
                    yet (what ``softrig run`` pays: fonts and caches are loaded then)
    figure          run_figure again, median of ``--repeat``
    read + decimate the run's min/max decimation alone (RunFile.reduce), median
    empty figure    a Figure of the same size and resolution with nothing on it, saved as a
                    PNG the same way (the floor of any figure), median: the baseline

and, in a fresh interpreter, the import of matplotlib's Figure and Agg canvas (paid once per
process, before the first figure; not part of drawing it).
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.timing import interleaved, timed

TARGET_S = 0.5


def import_time() -> float:
    """Wall time of importing matplotlib's Figure and Agg canvas in a fresh interpreter (the
    child reads the clock itself: it imports nothing before matplotlib)."""
    code = ("import time; t = time.perf_counter(); import matplotlib.figure, "
            "matplotlib.backends.backend_agg; print(time.perf_counter() - t)")
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                check=True).stdout)


def make_p1_run(folder: Path) -> Path:
    """``softrig run p1 --rig sim-3d --out FOLDER`` in a child process; returns FOLDER."""
    subprocess.run([sys.executable, "-m", "app.cli", "run", "p1", "--rig", "sim-3d", "--out",
                    str(folder)], check=True, capture_output=True)
    return folder


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, help="a run folder (default: a fresh P1 run)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.run or make_p1_run(Path(tmp) / "p1")
        t_import = import_time()
        import matplotlib.backends.backend_agg  # noqa: F401  (before timing, as in a run)
        import matplotlib.figure  # noqa: F401

        from app.services.figures import (
            FIGURE_BLOCKS,
            RUN_FIGURE_DPI,
            RUN_FIGURE_SIZE,
            agg_figure,
            run_figure,
        )
        from rundata.runfile import open_run

        run = open_run(folder)
        out = Path(tmp) / "run.png"

        def empty() -> None:
            agg_figure(RUN_FIGURE_SIZE, RUN_FIGURE_DPI).savefig(Path(tmp) / "empty.png")

        first = timed(lambda: run_figure(run, out))
        # interleaved rounds: all three see the same load
        rows = interleaved({"figure": lambda: run_figure(run, out),
                            "read + decimate": lambda: run.reduce(FIGURE_BLOCKS),
                            "empty figure": empty}, args.repeat, timed, warm_up=False)
    med = {k: (statistics.median(x.wall for x in v), statistics.median(x.cpu for x in v))
           for k, v in rows.items()}
    base_w, base_c = med["empty figure"]
    print(f"# run.png of a {run.rows}-sample run ({run.metadata['protocol'].get('name')} on "
          f"{run.metadata['rig'].get('name')}), {RUN_FIGURE_SIZE[0]:g}×{RUN_FIGURE_SIZE[1]:g} "
          f"in at {RUN_FIGURE_DPI} dpi; median of {args.repeat}")
    print("| step | wall s | CPU s | wall / empty figure | target |")
    print("|---|---|---|---|---|")
    entries = [("first figure (fresh process)", (first.wall, first.cpu))] + list(med.items())
    for name, (w, c) in entries:
        target = ""
        if "figure" in name and name != "empty figure":
            target = f"<= {TARGET_S} s: " + ("ok" if w <= TARGET_S else "MISSED")
        print(f"| {name} | {w:.3f} | {c:.3f} | {w / base_w:.2f} | {target} |")
    print(f"| import matplotlib Figure + Agg (fresh interpreter, once) | {t_import:.3f} | | "
          f"{t_import / base_w:.2f} | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
