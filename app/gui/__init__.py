"""The softrig experiment GUI (PyQt6 + pyqtgraph): ``softrig gui [--rig sim-3d]``.

Rig panel (the devices the rig names, their identity, connection, live reading and buttons),
protocol panel (Protocols 1–8 or a file, parameters with units and inline validation, a
preview of the setpoint with the SDVES prediction and a dry run on the simulated twin), run
control (Start, Pause/Resume, Abort, an always-visible emergency Stop, progress and ETA, the
simulation speed of virtual rigs), live plots with the SDVES overlay and residual, the model
panel (Table II sets; fitting when ``models.fit`` is installed) and the run history.

The GUI never blocks: the rig's devices and runs live in a rig process
(:mod:`app.gui.rig_host`), long computations (fits, reading run folders) in worker processes
(:mod:`app.gui.workers`); the run reaches the GUI only through Qt signals, and the plots are
drawn from in-memory buffers
(:mod:`app.gui.buffers`). Panels are docks (layout and choices kept in QSettings), the File
menu saves figures and CSV from a run folder's full data, a manual-control dock moves the
stage or sets a pressure within the rig's limits, and no dialog is modal.
"""
from __future__ import annotations

import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from PyQt6.QtWidgets import QApplication

__all__ = ["run_app", "make_app", "MainWindow", "GIL_SWITCH_INTERVAL"]

#: s: how long a thread may hold the interpreter while another waits for it (GUI process)
GIL_SWITCH_INTERVAL = 5e-4


def make_app(argv: list[str] | None = None) -> QApplication:
    """The QApplication (created once) with softrig's pyqtgraph look (light background)."""
    import pyqtgraph as pg
    from PyQt6 import QtCore, QtWidgets

    existing: QtCore.QCoreApplication | None = QtWidgets.QApplication.instance()
    app = (existing if isinstance(existing, QtWidgets.QApplication)
           else QtWidgets.QApplication(list(argv) if argv is not None else sys.argv[:1]))
    app.setApplicationName("softrig")
    app.setOrganizationName("softrig")
    pg.setConfigOptions(background="w", foreground="k", antialias=False)
    # the GUI thread gets the interpreter back within 0.5 ms when a run or task thread holds
    # it (the default 5 ms, paid at every return from Qt into Python, made frames and clicks
    # wait hundreds of ms during fast virtual runs)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    return app


def run_app(rig: str | None = None, seed: int = 0, runs_dir: str | None = None,
            argv: list[str] | None = None) -> int:
    """Open the main window on ``rig`` (None: the rig of the last session, else sim-3d) and
    run the Qt event loop; returns the exit code."""
    app = make_app(argv)
    from .main_window import MainWindow

    window = MainWindow(rig=rig, seed=seed, runs_dir=runs_dir)
    window.show()
    return app.exec()


def __getattr__(name):
    if name == "MainWindow":
        from .main_window import MainWindow

        return MainWindow
    raise AttributeError(name)
