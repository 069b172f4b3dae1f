"""A shown main window on a simulated rig for the GUI tests: its settings in the test's
folder (never the user's), runs under it, the devices connected before it is handed over."""
from __future__ import annotations

from pathlib import Path


def connected_window(qtbot, tmp_path: Path, rig: str = "sim-3d",
                     size: tuple[int, int] | None = None):
    """A :class:`~app.gui.main_window.MainWindow` on ``rig`` (``size`` px, else its own),
    shown, every device row "connected"; the caller calls ``shutdown()`` at the end."""
    from PyQt6 import QtCore

    from app.gui.main_window import MainWindow

    w = MainWindow(rig=rig, seed=1, runs_dir=tmp_path / "runs",
                   settings=QtCore.QSettings(str(tmp_path / "gui.ini"),
                                             QtCore.QSettings.Format.IniFormat))
    qtbot.addWidget(w)
    if size is not None:
        w.resize(*size)
    w.show()
    qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                for row in w.rig_panel.rows.values()), timeout=60000)
    return w
