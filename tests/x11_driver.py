"""Drives the softrig GUI on a real X server the way a person does: real mouse clicks and
key presses through the X server (xdotool, XTEST), screenshots of the X screen.

Run by tests/test_gui_x11.py as ``python -m tests.x11_driver OUT_DIR`` with DISPLAY set to
an Xvfb screen of 1366×768. Writes ``OUT_DIR/result.json`` (what it saw) and screenshots
``OUT_DIR/*.png``; the test checks them. Not a test module itself.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ["QT_QPA_PLATFORM"] = "xcb"

from PyQt6 import QtCore, QtWidgets  # noqa: E402

from app.gui import make_app  # noqa: E402


def wait_until(app, condition, timeout: float = 60.0, what: str = "") -> None:
    """Run the event loop until ``condition()`` holds."""
    timer = QtCore.QElapsedTimer()
    timer.start()
    while not condition():
        if timer.elapsed() > timeout * 1000:
            raise TimeoutError(f"timed out waiting for {what or condition}")
        app.processEvents(QtCore.QEventLoop.ProcessEventsFlag.AllEvents, 50)


def xdotool(*args: str) -> None:
    """One xdotool command (real input through the X server)."""
    subprocess.run(["xdotool", *args], check=True, timeout=30)


def focus(app, widget: QtWidgets.QWidget) -> None:
    """Give ``widget``'s window the X keyboard focus (there is no window manager)."""
    xdotool("windowfocus", "--sync", str(int(widget.window().winId())))
    app.processEvents()


def click(app, widget: QtWidgets.QWidget) -> None:
    """Move the pointer to the middle of ``widget`` on the X screen and click."""
    focus(app, widget)
    centre = widget.mapToGlobal(widget.rect().center())
    xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
    xdotool("click", "1")
    app.processEvents()


def type_into(app, edit: QtWidgets.QLineEdit, text: str) -> None:
    """Click into a text field, select what it holds and type ``text`` (then Enter)."""
    click(app, edit)
    xdotool("key", "ctrl+a")
    xdotool("type", "--delay", "20", text)
    xdotool("key", "Return")
    wait_until(app, lambda: edit.text() == text, 10, f"typing {text!r}")


def shot(app, path: Path) -> str:
    """The whole X screen as a PNG (what a person sees)."""
    app.processEvents()
    screen = app.primaryScreen()
    if not screen.grabWindow(0).save(str(path), "PNG"):
        raise OSError(f"could not write {path}")
    return str(path)


def main(out: Path) -> int:
    """The scenario; see the module docstring."""
    out.mkdir(parents=True, exist_ok=True)
    from app.gui.qt_check import qt_start_problem

    problem = qt_start_problem()
    if problem:
        print(problem, file=sys.stderr)
        return 3
    app = make_app([])
    from app.gui.main_window import MainWindow

    settings = QtCore.QSettings(str(out / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=3, runs_dir=out / "runs", settings=settings)
    w.show()
    result: dict = {}
    wait_until(app, lambda: w.isVisible() and all(
        r.state.text().startswith("connected") for r in w.rig_panel.rows.values()),
        what="the devices to connect")
    screen = app.primaryScreen().availableGeometry()
    frame = w.frameGeometry()
    result["screen"] = [screen.width(), screen.height()]
    result["window"] = [frame.width(), frame.height()]
    result["controls_on_screen"] = all(
        screen.contains(QtCore.QRect(b.mapToGlobal(QtCore.QPoint(0, 0)), b.size()))
        for b in (w.run_panel.start_button, w.run_panel.pause_button,
                  w.run_panel.abort_button, w.stop_button))
    shot(app, out / "idle.png")

    pp = w.protocol_panel
    pp.choose_standard("p1")
    type_into(app, pp.field("rate").edit, "3e-4 /s")
    wait_until(app, lambda: w.run_panel.start_button.isEnabled(), what="Start enabled")
    w.run_panel.select_speed("×10")
    click(app, w.run_panel.start_button)
    wait_until(app, lambda: w.run_state.name == "running" and w.store is not None
               and len(w.store) > 3000, 120, "the run to go")
    wait_until(app, lambda: w.plots.refresh(force=True) or True, 1)
    result["running_after_click"] = w.run_state.name
    result["mid_run_png"] = shot(app, out / "mid-run.png")

    # the close question is open; the stop key typed into it stops the run (a real key press)
    focus(app, w)
    xdotool("key", "ctrl+q")
    wait_until(app, lambda: w.close_question is not None and w.close_question.isVisible(), 10,
               "the close question")
    box = w.close_question
    result["close_question_modal"] = box.isModal()
    shot(app, out / "close-question.png")
    centre = box.mapToGlobal(box.rect().center())
    xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
    focus(app, box)
    xdotool("key", "F12")
    wait_until(app, lambda: w.controller is None, 60, "the run to stop")
    result["first_stop"] = [w.last_result.status, w.last_result.reason]
    result["banner"] = w.run_panel.banner.text()
    shot(app, out / "after-stop.png")

    # the cursor readout follows the real pointer: over the force–strain loop, then a time plot
    for key, name in (("loop", "readout_loop"), ("force", "readout_time")):
        plot = w.plots.plots[key]
        view = plot.getViewBox()
        widget = w.plots.loop_widget if key == "loop" else w.plots.time_widget
        scene_point = view.mapViewToScene(view.viewRect().center())
        centre = widget.mapToGlobal(widget.mapFromScene(scene_point))
        w.plots.readout.clear()
        xdotool("mousemove", "--sync", str(centre.x() + 3), str(centre.y() + 3))
        xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
        wait_until(app, lambda: w.plots.readout.text() != "", 10, f"the readout over {key}")
        result[name] = w.plots.readout.text()
    frame = w.frameGeometry()
    result["window_after_readouts"] = [frame.width(), frame.height()]

    # a second run; File ▸ Save figure dialog open; EMERGENCY STOP clicked with the mouse
    for notice in list(w.notices):
        notice.close()
    click(app, w.run_panel.start_button)
    wait_until(app, lambda: w.run_state.name == "running", 120, "the second run")
    dialog = w.save_figure_dialog()
    wait_until(app, lambda: dialog.isVisible(), 10, "the save dialog")
    result["save_dialog_modal"] = dialog.isModal()
    click(app, w.stop_button)
    wait_until(app, lambda: w.controller is None, 60, "the second stop")
    result["second_stop"] = [w.last_result.status, w.last_result.reason]
    dialog.close()
    w.shutdown()
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
