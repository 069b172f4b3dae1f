"""Presses EMERGENCY STOP on a real X server with every menu, drop-down and dialog of the
GUI open, during a run or during a manual move — real clicks and key presses through the X
server (xdotool, XTEST), as a person at the bench does.

Run by tests/test_gui_x11.py as ``python -m tests.x11_stop_driver OUT_DIR MODE PRESS`` with
DISPLAY set to an Xvfb screen of 1366×768; MODE is "run" (a P1 run going) or "move" (a
manual move going), PRESS "mouse" (a click on the button's centre, whatever lies over it)
or "key" (the stop key, typed into whatever window has the keyboard). Writes
``OUT_DIR/result.json``: one record per case, with what the rig process read back from the
simulated stage afterwards; the test checks them. Not a test module itself.
"""
from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ["QT_QPA_PLATFORM"] = "xcb"

from PyQt6 import QtCore, QtWidgets  # noqa: E402

from app.gui import make_app  # noqa: E402
from tests.x11_driver import click, focus, wait_until, xdotool  # noqa: E402

#: sim-3d: the safe state's position (m)
START_POSITION = 0.0175


def stage_poll(app, w) -> dict:
    """The rig process's fresh read of the simulated stage (position m, moving)."""
    w.devices.submit("poll", "stage")
    wait_until(app, lambda: w.devices.pending() == 0, 20, "a poll")
    return w.devices.snapshot("stage")


def press_stop(app, w, press: str, target: QtWidgets.QWidget | None) -> None:
    """The stop by a real click on the button's centre, or the stop key typed into
    ``target``'s window (the popup or dialog open, else the main window)."""
    if press == "mouse":
        centre = w.stop_button.mapToGlobal(w.stop_button.rect().center())
        # from beside it (xdotool's --sync waits for a motion: none if already there)
        xdotool("mousemove", "--sync", str(centre.x() + 40), str(centre.y() + 200))
        xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
        xdotool("click", "1")
    else:
        if target is not None and not isinstance(target, QtWidgets.QMenu) \
                and QtWidgets.QApplication.activePopupWidget() is None:
            focus(app, target)               # a dialog: the key goes to it
        xdotool("key", "F12")


def popup_cases(app, w) -> list[tuple[str, Callable[[], QtWidgets.QWidget | None]]]:
    """(name, opener) of every menu of the menu bar, every drop-down enabled now and the
    plots' context menu (once there are plots); each opener opens it with real input and
    returns the popup."""
    cases: list[tuple[str, Callable[[], QtWidgets.QWidget | None]]] = []
    bar = w.menuBar()
    for action in bar.actions():
        menu = action.menu()

        def open_menu(action=action, menu=menu):
            rect = bar.actionGeometry(action)
            centre = bar.mapToGlobal(rect.center())
            focus(app, w)
            xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
            xdotool("click", "1")
            wait_until(app, lambda: menu.isVisible(), 10, f"menu {action.text()}")
            return menu
        cases.append((f"menu {action.text().replace('&', '')}", open_menu))
    for combo in w.findChildren(QtWidgets.QComboBox):
        if not (combo.isVisible() and combo.isEnabled()) or combo.visibleRegion().isEmpty():
            continue

        def open_combo(combo=combo):
            click(app, combo)
            view = combo.view()
            wait_until(app, lambda: view.isVisible(), 10, f"drop-down {combo.objectName()}")
            return QtWidgets.QApplication.activePopupWidget()
        cases.append((f"drop-down {combo.currentText()!r}", open_combo))

    def plot_menu():
        widget = w.plots.time_widget
        centre = widget.mapToGlobal(widget.rect().center())
        focus(app, w)
        xdotool("mousemove", "--sync", str(centre.x()), str(centre.y()))
        xdotool("click", "3")
        wait_until(app, lambda: QtWidgets.QApplication.activePopupWidget() is not None, 10,
                   "the plot's context menu")
        return QtWidgets.QApplication.activePopupWidget()
    if w.plots.plots:                   # the plots exist once a run is shown
        cases.append(("plot context menu", plot_menu))
    return cases


def start_run(app, w) -> None:
    """P1 (slow ramp) at ×100 from the Start button, until its first segment."""
    pp = w.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("rate", "3e-4 /s")
    wait_until(app, lambda: w.run_panel.start_button.isEnabled(), 60, "Start enabled")
    w.run_panel.select_speed("×100")
    w.run_panel.start_button.click()
    wait_until(app, lambda: any(e.kind == "segment" for e in w.event_log), 60, "the run")


def start_move(app, w) -> float:
    """A manual move away from the packing (real time), until the stage is seen moving;
    returns its target (m)."""
    x = stage_poll(app, w)["reading"]
    target = 0.006 if x > 0.010 else 0.018
    m = w.manual_panel
    m.velocity.setText("0.5 mm/s")
    m.target.setText(f"{target * 1e3:g} mm")
    m.target.returnPressed.emit()
    wait_until(app, lambda: w.devices.snapshot("stage").get("moving") is True, 20,
               "the manual move")
    return target


def run_case(app, w, mode: str, press: str, name: str,
             opener: Callable[[], QtWidgets.QWidget | None]) -> dict:
    """One case: start the motion, open the popup or dialog, press the stop; what the
    simulated stage says afterwards."""
    from app.gui.dialogs import OPEN_DIALOGS

    target = start_move(app, w) if mode == "move" else None
    if mode == "run":
        start_run(app, w)
    dialogs_before = len(OPEN_DIALOGS)
    opened = opener()
    app.processEvents()
    record: dict = {"case": name, "open": bool(opened is not None and opened.isVisible())}
    if isinstance(opened, QtWidgets.QDialog):
        record["modal"] = opened.isModal()
        record["dialog_over_button"] = opened.frameGeometry().intersects(
            QtCore.QRect(w.stop_button.mapToGlobal(QtCore.QPoint(0, 0)), w.stop_button.size()))
    stops = w.stop_guard.stops
    t0 = time.monotonic()
    press_stop(app, w, press, opened)
    wait_until(app, lambda: w.stop_guard.stops > stops, 10, f"the stop with {name} open")
    record["stop_ms"] = 1e3 * (time.monotonic() - t0)
    record["popup_left_open"] = QtWidgets.QApplication.activePopupWidget() is not None
    # a dialog the click opened (the run's own end-of-run notice, which may already be up
    # when the run ends quickly, is not one)
    record["new_dialogs"] = [d.windowTitle() for d in OPEN_DIALOGS[dialogs_before:]
                             if d is not opened and d not in w.notices]
    if mode == "run":
        wait_until(app, lambda: w.controller is None, 60, "the run to end")
        result = w.last_result
        record["status"], record["reason"] = str(result.status), result.reason
        record["paused"] = any(e.kind == "paused" for e in w.event_log)
        from rundata.recorder import read_run

        safe = {o["device"]: o for o in read_run(result.folder).metadata["safe_state"]}
        record["safe_readback"] = safe["stage"]["readback"]
    else:
        wait_until(app, lambda: "read back" in w.run_panel.banner.text(), 20,
                   "the stop's read-back")
        record["banner"] = w.run_panel.banner.text()
        w.run_panel.clear_banner()
        record["target"] = target
    first = stage_poll(app, w)
    time.sleep(0.3)
    second = stage_poll(app, w)
    record["readback"] = [[first["reading"], first["moving"]],
                          [second["reading"], second["moving"]]]
    for d in list(OPEN_DIALOGS):
        if d.windowTitle() != "A run is in progress" or w.controller is None:
            d.close()
    from app.gui.stop_guard import close_popups

    close_popups()
    app.processEvents()
    return record


def main(out: Path, mode: str, press: str) -> int:
    """All the cases of ``mode`` with ``press``; see the module docstring."""
    out.mkdir(parents=True, exist_ok=True)
    app = make_app([])
    from app.gui.main_window import MainWindow

    settings = QtCore.QSettings(str(out / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=3, runs_dir=out / "runs", settings=settings)
    w.show()
    wait_until(app, lambda: w.isVisible() and all(
        r.state.text().startswith("connected") for r in w.rig_panel.rows.values()), 60,
        "the devices to connect")
    cases: list[dict] = []
    if mode == "move":
        w.run_panel.select_speed("real time")
        w.manual_panel.reference.click()
        wait_until(app, lambda: w.manual_panel.limits.get("stage", {}).get("referenced"),
                   60, "the reference move")
        openers = popup_cases(app, w) + w.dialogs_outside_run()
    else:
        start_run(app, w)               # popups and dialogs as they are during a run
        openers = popup_cases(app, w) + [
            (n, o) for n, o in w.dialogs_during_run()]
        w.stop_button.click()
        wait_until(app, lambda: w.controller is None, 60, "the first run to end")
    for name, opener in openers:
        cases.append(run_case(app, w, mode, press, name, opener))
    w.shutdown()
    (out / "result.json").write_text(json.dumps({"cases": cases}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), sys.argv[2], sys.argv[3]))
