"""Drives the GUI's History dock and Queue dock on a real X server with real input
(xdotool, XTEST): the History search typed, a column sorted by a click on its header and
one hidden from the header's context menu; a queue built with clicks and typing (two short
P1 runs and a rest), an entry moved up, the queue saved through the Save… dialog and run
with "Run queue".

Run by tests/test_gui_x11.py as ``python -m tests.x11_queue_driver OUT_DIR`` with DISPLAY
set to an Xvfb screen. Writes ``OUT_DIR/result.json`` (what it saw); the test checks it
against the synthetic runs' truth and the queue's state file. Not a test module itself.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ["QT_QPA_PLATFORM"] = "xcb"

from PyQt6 import QtCore, QtWidgets  # noqa: E402

from app.gui import make_app  # noqa: E402
from tests.x11_driver import click, focus, shot, type_into, wait_until, xdotool  # noqa: E402


def reveal(widget: QtWidgets.QWidget) -> None:
    """Scroll the dock holding ``widget`` (when it scrolls) so that it is on the screen."""
    parent = widget.parentWidget()
    while parent is not None and not isinstance(parent, QtWidgets.QScrollArea):
        parent = parent.parentWidget()
    if isinstance(parent, QtWidgets.QScrollArea):
        parent.ensureWidgetVisible(widget)


def press(app, widget: QtWidgets.QWidget) -> None:
    """A real click on ``widget`` (scrolled into view first)."""
    reveal(widget)
    app.processEvents()
    click(app, widget)


def type_text(app, edit: QtWidgets.QLineEdit, text: str) -> None:
    """Real typing into a field (scrolled into view first; Enter at the end)."""
    reveal(edit)
    app.processEvents()
    type_into(app, edit, text)


def click_at(app, widget: QtWidgets.QWidget, point: QtCore.QPoint, button: str = "1") -> None:
    """A real click at ``point`` (``widget``'s coordinates)."""
    focus(app, widget)
    where = widget.mapToGlobal(point)
    xdotool("mousemove", "--sync", str(where.x()), str(where.y()))
    xdotool("click", button)
    app.processEvents()


def main(out: Path) -> int:
    """The scenario; see the module docstring."""
    out.mkdir(parents=True, exist_ok=True)
    from app.gui.qt_check import qt_start_problem

    problem = qt_start_problem()
    if problem:
        print(problem, file=sys.stderr)
        return 3
    from benchmarks.bench_catalog import make_tree

    runs = out / "runs"
    truth = make_tree(runs, 20)
    app = make_app([])
    from app.gui.history_panel import HISTORY_COLUMNS
    from app.gui.main_window import MainWindow

    settings = QtCore.QSettings(str(out / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=3, runs_dir=runs, settings=settings)
    w.show()
    result: dict = {"truth": truth}
    hp, qp, pp = w.history_panel, w.queue_panel, w.protocol_panel
    wait_until(app, lambda: w.isVisible() and all(
        r.state.text().startswith("connected") for r in w.rig_panel.rows.values()),
        what="the devices to connect")
    wait_until(app, lambda: len(hp.folders()) == 20, 60, "the history")

    # History: the search typed, a header clicked, a column hidden from the header's menu
    w.docks["history"].raise_()
    app.processEvents()
    type_text(app, hp.search, "sample:HG-batch-8")
    wait_until(app, lambda: len(hp.folders()) < 20, 30, "the search to filter")
    result["searched"] = [Path(f).name for f in hp.folders()]
    header = hp.runs.header()
    keys = list(HISTORY_COLUMNS)
    peak = keys.index("peak")
    scroll = hp.runs.horizontalScrollBar()           # the column scrolled into the dock
    scroll.setValue(min(scroll.maximum(), header.sectionPosition(peak)))
    app.processEvents()
    section = QtCore.QPoint(header.sectionViewportPosition(peak)
                            + header.sectionSize(peak) // 2, header.height() // 2)
    click_at(app, header.viewport(), section)
    result["sorted_by_peak"] = [Path(f).name for f in hp.folders()]
    result["sort_column"] = keys[hp.runs.sortColumn()]
    click_at(app, header.viewport(), section, "3")            # the header's context menu
    wait_until(app, lambda: hp.column_menu is not None and hp.column_menu.isVisible(), 10,
               "the column menu")
    menu = hp.column_menu
    action = next(a for a in menu.actions() if a.text() == HISTORY_COLUMNS["operator"])
    click_at(app, menu, menu.actionGeometry(action).center())
    wait_until(app, lambda: not hp.column_visible("operator"), 10, "the column hidden")
    result["operator_hidden"] = not hp.column_visible("operator")
    result["menu_modal"] = menu.isModal()

    # Queue: two short P1 runs and a rest, built with clicks and typing
    w.docks["queue"].raise_()
    w.docks["protocol"].raise_()
    app.processEvents()
    pp.choose_standard("p1")
    type_text(app, pp.field("rate").edit, "2e-3 /s")
    type_text(app, pp.field("hold").edit, "10 s")
    type_text(app, w.run_panel.sample, "HG-x11")
    press(app, qp.add_button)
    type_text(app, qp.rest_edit, "2 min")
    press(app, qp.rest_button)
    type_text(app, pp.field("hold").edit, "5 s")
    press(app, qp.add_button)
    wait_until(app, lambda: len(qp.entries) == 3, 10, "three entries")
    row = qp.list.visualItemRect(qp.list.item(2))
    reveal(qp.list)
    click_at(app, qp.list.viewport(), row.center())           # the third entry selected …
    press(app, qp.up_button)                                  # … and moved up
    result["order"] = [e.get("set", {}).get("hold", e.get("rest")) for e in qp.entries]
    result["list"] = [qp.list.item(i).text() for i in range(qp.list.count())]
    result["schedule"] = qp.schedule_label.text()
    press(app, qp.save_button)                                # Save…: a real file dialog
    dialog = w.findChildren(QtWidgets.QFileDialog)[-1]
    wait_until(app, dialog.isVisible, 10, "the save dialog")
    result["save_dialog_modal"] = dialog.isModal()
    name = dialog.findChild(QtWidgets.QLineEdit, "fileNameEdit")
    target = out / "x11-queue.toml"
    click(app, name)                          # the dialog closes (and goes) on Return
    xdotool("key", "ctrl+a")
    xdotool("type", "--delay", "20", str(target))
    xdotool("key", "Return")
    wait_until(app, lambda: qp.path == target, 10, "the queue saved")
    w.run_panel.select_speed("as fast as possible")
    press(app, qp.run_button)
    wait_until(app, lambda: w.queue_run is not None, 10, "the queue to start")
    wait_until(app, lambda: w.queue_run is None, 300, "the queue to end")
    result["queue_file"] = str(target)
    result["status"] = qp.status.toPlainText()
    shot(app, out / "queue.png")
    w.shutdown()
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
