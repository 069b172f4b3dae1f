"""A run's figure drawn by a helper process that gets matplotlib ready while the run runs.

Importing matplotlib and loading its fonts take about half a second, as long as drawing
``run.png`` itself; on a machine with a second core that time need not follow the run.
:class:`FigureWorker` starts ``python -m app.services.figure_worker`` when a run starts: the
helper imports matplotlib, draws one small figure to load its fonts, then waits for one run
folder on its standard input, draws ``FOLDER/run.png`` (:func:`app.services.figures.
run_figure`) and prints the file's path. At end of input (the run ended without a folder, or
the CLI was killed: its end of the pipe closes) the helper exits without drawing.

The helper runs in its own session: a Ctrl-C at the terminal goes to the CLI only, which
ends the helper itself (:meth:`FigureWorker.close`).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import TracebackType

#: s: the longest the CLI waits for the helper's figure before drawing it itself
DRAW_TIMEOUT = 120.0


class FigureError(RuntimeError):
    """The helper could not draw the figure (its message says why)."""


class FigureWorker:
    """The helper process of one run's figure (module docstring); a context manager that
    ends the helper on exit. Raises OSError when the process cannot be started."""

    def __init__(self) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "app.services.figure_worker"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)

    def draw(self, folder: str | Path, timeout: float = DRAW_TIMEOUT) -> Path:
        """``folder``/run.png drawn by the helper; its path. Raises FigureError when the
        helper failed or did not answer within ``timeout`` s (it is ended then)."""
        try:
            out, err = self._proc.communicate(f"{Path(folder).resolve()}\n", timeout=timeout)
        except subprocess.TimeoutExpired:
            self.close()
            raise FigureError(f"the figure helper did not answer within {timeout:g} s") \
                from None
        except OSError as exc:        # it died before reading: a broken pipe
            self.close()
            raise FigureError(f"the figure helper ended early ({exc})") from None
        if self._proc.returncode != 0 or not out.strip():
            lines = err.strip().splitlines()
            raise FigureError(lines[-1] if lines else
                              f"the figure helper exited with {self._proc.returncode}")
        return Path(out.strip())

    def close(self) -> None:
        """End the helper (end of input; killed when it does not exit within 2 s)."""
        proc = self._proc
        if proc.poll() is None:
            try:
                if proc.stdin is not None:
                    proc.stdin.close()
                proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> FigureWorker:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _warm_up() -> None:
    """Import what drawing a run takes and load matplotlib's fonts and PNG writer: a small
    figure with the artists of a run's figure (lines, a band, a legend, labels), drawn and
    encoded as a PNG in memory."""
    import io

    import app.services.figures as figures
    import rundata.runfile  # noqa: F401 - imported now: the run's folder is read with it

    fig = figures.agg_figure((2.0, 2.0), 50)
    ax = fig.subplots()
    x = [0.0, 1.0, 2.0]
    ax.plot(x, x, label="warm-up")
    ax.fill_between(x, [0.0, 0.5, 1.0], [1.0, 1.5, 3.0], alpha=0.3, linewidth=0)
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7)
    fig.savefig(io.BytesIO(), format="png", pil_kwargs={"compress_level": 1})


def main() -> int:
    """The helper: warm up, read one run folder from standard input, draw its run.png and
    print the path; nothing at end of input. Exit code 0, 1 when the figure failed (the
    error on standard error)."""
    _warm_up()
    line = sys.stdin.readline()
    if not line.strip():
        return 0
    from app.services.figures import run_figure
    from rundata.runfile import open_run

    folder = Path(line.strip())
    try:
        path = run_figure(open_run(folder), folder / "run.png")
    except Exception as exc:  # noqa: BLE001 - reported to the CLI, which draws it itself
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(path, flush=True)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # no interpreter teardown (a tenth of a second with matplotlib loaded, which the CLI
    # would wait for): the figure is written and closed, the answer flushed
    os._exit(code)
