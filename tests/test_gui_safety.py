"""The GUI as a panel a lab can trust (offscreen, pytest-qt): the emergency stop that no menu,
drop-down or dialog can cover or swallow, the stop key that is not Esc, the emergency stop
outside a run saying exactly what it did, and a manual move stopped by it whatever dialog is
open. The same cases with real X input are in tests/test_gui_x11.py.

The stage's state is read from the simulated stage in the rig process (a fresh poll there),
never from the GUI's own texts.
"""
from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"

import re  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

pytest.importorskip("PyQt6")
pytest.importorskip("pytestqt")

from PyQt6 import QtCore, QtWidgets  # noqa: E402

from app.gui.dialogs import OPEN_DIALOGS  # noqa: E402
from app.gui.stop_guard import STOP_KEY, StopGuard  # noqa: E402
from tests.test_gui import (  # noqa: E402, F401 - pytest fixtures and the suite's helpers
    assert_stopped_safely,
    kinds,
    no_modal_dialogs,
    open_window,
    qapp,
    stage_state,
    start_paced_run,
)


def _press(widget: QtWidgets.QWidget, global_point: QtCore.QPoint) -> None:
    """A left-button press and release at a screen point, delivered to ``widget`` (as Qt
    delivers a press outside an open popup to the popup)."""
    from PyQt6.QtTest import QTest

    local = widget.mapFromGlobal(global_point)
    QTest.mousePress(widget, QtCore.Qt.MouseButton.LeftButton, pos=local)
    QTest.mouseRelease(widget, QtCore.Qt.MouseButton.LeftButton, pos=local)


@pytest.fixture
def guarded(qtbot):
    """A window with a stop button under a StopGuard; (window, button, stops list)."""
    window = QtWidgets.QWidget()
    layout = QtWidgets.QVBoxLayout(window)
    button = QtWidgets.QPushButton("EMERGENCY STOP")
    button.setMinimumSize(200, 44)
    layout.addWidget(button)
    layout.addWidget(QtWidgets.QLineEdit())
    qtbot.addWidget(window)
    window.show()
    qtbot.waitExposed(window)
    stops: list[float] = []
    guard = StopGuard(button, lambda: stops.append(time.monotonic()), parent=window)
    guard.install()
    yield window, button, stops
    guard.remove()


def test_a_menu_over_the_stop_button_cannot_take_its_click(qtbot, guarded):
    """A menu dropped over the button: the press on the button's place stops, the menu
    closes and the menu item under the pointer is not triggered."""
    window, button, stops = guarded
    menu = QtWidgets.QMenu(window)
    triggered: list[str] = []
    for text in ("Save figure…", "Export CSV…", "Open run folder"):
        menu.addAction(text).triggered.connect(lambda _c=False, t=text: triggered.append(t))
    menu.popup(button.mapToGlobal(QtCore.QPoint(0, 0)))
    qtbot.waitUntil(menu.isVisible, timeout=5000)
    centre = button.mapToGlobal(button.rect().center())
    assert menu.geometry().contains(centre)           # the menu does cover the button
    _press(menu, centre)
    assert len(stops) == 1 and not triggered
    assert not menu.isVisible() and QtWidgets.QApplication.activePopupWidget() is None


def test_an_open_drop_down_does_not_swallow_the_first_click(qtbot, guarded):
    window, button, stops = guarded
    combo = QtWidgets.QComboBox(window)
    combo.addItems(["real time", "×10", "×100", "as fast as possible"])
    window.layout().addWidget(combo)
    combo.showPopup()
    popup = QtWidgets.QApplication.activePopupWidget()
    assert popup is not None
    _press(popup, button.mapToGlobal(button.rect().center()))    # outside the list
    assert len(stops) == 1
    assert QtWidgets.QApplication.activePopupWidget() is None
    assert combo.currentIndex() == 0


def test_the_stop_key_acts_in_any_window_and_esc_is_left_to_dialogs(qtbot, guarded):
    """F12 stops with the keyboard in a menu or in a dialog; Esc in a dialog cancels the
    dialog and does not stop."""
    window, button, stops = guarded
    dialog = QtWidgets.QDialog(window)
    dialog.setModal(False)
    dialog.show()
    qtbot.keyClick(dialog, QtCore.Qt.Key.Key_Escape)
    assert not dialog.isVisible() and not stops
    dialog.show()
    qtbot.keyClick(dialog, STOP_KEY)
    assert len(stops) == 1 and dialog.isVisible()
    menu = QtWidgets.QMenu(window)
    menu.addAction("Quit")
    menu.popup(QtCore.QPoint(10, 10))
    qtbot.waitUntil(menu.isVisible, timeout=5000)
    qtbot.keyClick(menu, STOP_KEY)
    assert len(stops) == 2 and not menu.isVisible()
    qtbot.keyClick(window, QtCore.Qt.Key.Key_Escape)
    assert len(stops) == 2


@pytest.mark.parametrize("kind", ["dialog", "floating tool window"])
def test_a_window_moved_over_the_stop_button_is_put_below_it(qtbot, guarded, kind):
    window, button, stops = guarded
    other = (QtWidgets.QDialog(window) if kind == "dialog"
             else QtWidgets.QWidget(window, QtCore.Qt.WindowType.Tool))
    other.resize(300, 200)
    other.show()
    other.move(button.mapToGlobal(QtCore.QPoint(0, 0)))
    rect = QtCore.QRect(button.mapToGlobal(QtCore.QPoint(0, 0)), button.size())
    qtbot.waitUntil(lambda: not other.frameGeometry().intersects(rect), timeout=5000)
    assert other.frameGeometry().top() > rect.bottom()
    other.close()


def test_the_window_has_no_esc_stop_and_names_its_stop_key(qtbot, open_window):  # noqa: F811
    """Esc typed into a dialog during a run cancels the dialog and the run goes on; the
    button's tooltip and the Run menu name F12, which stops."""
    w = open_window("sim-3d")
    assert "F12" in w.stop_button.toolTip() and "Esc" not in w.stop_button.toolTip()
    run_menu = [a.menu() for a in w.menuBar().actions() if "Run" in a.text()][0]
    assert any("EMERGENCY STOP (F12)" == a.text() for a in run_menu.actions())
    start_paced_run(qtbot, w)
    dialog = w.export_csv_dialog()
    qtbot.keyClick(dialog, QtCore.Qt.Key.Key_Escape)
    assert dialog not in OPEN_DIALOGS and w.running
    assert w.run_state.name == "running" and "abort" not in kinds(w)
    qtbot.keyClick(w.run_panel.log, QtCore.Qt.Key.Key_Escape)
    assert w.run_state.name == "running"
    qtbot.keyClick(w.run_panel.log, STOP_KEY)
    assert_stopped_safely(qtbot, w)


def _move_stage(qtbot, w) -> tuple[float, float]:
    """A manual move away from the packing at 0.5 mm/s in real time, until the simulated
    stage moves; returns (where it left from, its target), m."""
    start, _ = stage_state(qtbot, w)
    target = 0.006 if start > 0.010 else 0.018
    m = w.manual_panel
    m.velocity.setText("0.5 mm/s")
    m.target.setText(f"{target * 1e3:g} mm")
    m.target.returnPressed.emit()
    qtbot.waitUntil(lambda: w.devices.snapshot("stage").get("moving") is True, timeout=10000)
    return start, target


def test_emergency_stop_ends_a_manual_move_with_any_dialog_open(qtbot, open_window):  # noqa: F811
    """A manual move going on and each dialog open in turn (none of them modal): the stop
    key typed into the dialog, or a click on the button, stops the stage where it is; the
    banner says stopped, not retracted, with the position the stage reads back."""
    w = open_window("sim-3d")
    w.run_panel.select_speed("real time")
    w.manual_panel.reference.click()
    qtbot.waitUntil(lambda: w.manual_panel.limits.get("stage", {}).get("referenced") is True,
                    timeout=30000)
    for i, (name, opener) in enumerate(w.dialogs_outside_run()):
        start, target = _move_stage(qtbot, w)
        dialog = opener()
        assert dialog in OPEN_DIALOGS and dialog.isVisible() and not dialog.isModal(), name
        assert QtWidgets.QApplication.activeModalWidget() is None
        if i % 2:
            qtbot.mouseClick(w.stop_button, QtCore.Qt.MouseButton.LeftButton)
        else:
            qtbot.keyClick(dialog, STOP_KEY)
        qtbot.waitUntil(lambda: "read back" in w.run_panel.banner.text(), timeout=10000)
        first, moving = stage_state(qtbot, w)
        time.sleep(0.3)                              # real time: a moving stage would move
        second, still_moving = stage_state(qtbot, w)
        # still: the same place within the read-back noise (moving, 150 µm in 0.3 s)
        assert not moving and not still_moving and abs(first - second) < 1e-6, name
        assert min(start, target) + 1e-3 < first < max(start, target) - 1e-4, name
        banner = w.run_panel.banner.text()
        assert banner.startswith("EMERGENCY STOP (no run): stage stopped at "), banner
        assert "not retracted" in banner and "stopped and retracted" not in banner
        assert f"{first * 1e3:.3f}"[:4] in banner   # the position read back, in mm
        w.run_panel.clear_banner()
        dialog.close()


# ============================================================================ start vs twin
def test_predicted_problems_name_trips_saturations_and_the_dry_run():
    from types import SimpleNamespace

    from app.gui.start_checks import override_record, predicted_problems
    from drivers.limits import SafetyLimits

    pred = {"quantity": "force", "peak": 28.8, "minimum": -0.4}
    limits = SafetyLimits(max_force=50.0)
    assert predicted_problems(pred, None, limits, {}) == []
    saturated = predicted_problems(pred, None, limits, {"force": (-19.98, 19.98)})
    assert len(saturated) == 1 and "28.8 N" in saturated[0] and "saturate" in saturated[0]
    assert "-19.98 … 19.98 N" in saturated[0]
    tripped = predicted_problems(pred, None, SafetyLimits(max_force=15.0), {})
    assert tripped == ["the SDVES preview predicts a peak force of 28.8 N, beyond the rig's "
                       "max_force 15 N: the run would trip"]
    stress = {"quantity": "strain", "peak": 0.25, "minimum": 0.0}
    assert "25 %" in predicted_problems(stress, None, SafetyLimits(max_strain=0.2), {})[0]
    dry = SimpleNamespace(would_trip=True, reason="force 15.2 N above max_force 15 N")
    assert predicted_problems(None, dry, limits, {}) == [
        "the dry run on the simulated twin trips: force 15.2 N above max_force 15 N"]
    record = override_record(tripped, "ana", wall=0.0)
    assert record == {"predicted": tripped, "by": "user", "operator": "ana",
                      "t": "1970-01-01T00:00:00Z"}


def _choose_tripping_p1(qtbot, w):
    """P1 to 20 % strain (sim-3d: the preview's peak force far above max_force 15 N),
    checked against the rig, with the twin's prediction in."""
    pp = w.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("strain", "20 %")
    pp.set_param("rate", "1e-2 /s")
    pp.set_param("hold", "5 s")
    qtbot.waitUntil(lambda: w.run_panel.start_button.isEnabled(), timeout=10000)
    qtbot.waitUntil(lambda: pp.prediction is not None, timeout=20000)
    assert pp.prediction["peak"] > w.rig.limits.max_force


def test_start_against_a_predicted_trip_asks_and_records_the_override(
        qtbot, open_window):  # noqa: F811
    import json

    w = open_window("sim-3d")
    w.run_panel.operator.setText("ana")
    _choose_tripping_p1(qtbot, w)
    w.run_panel.start_button.click()
    box = w.start_question
    assert box is not None and box.isVisible() and not box.isModal() and not w.running
    assert "max_force 15 N" in box.text()
    box.button(QtWidgets.QMessageBox.StandardButton.No).click()
    assert not w.running and w.start_question is None
    w.run_panel.start_button.click()
    asked = w.start_question.text()
    w.start_question.button(QtWidgets.QMessageBox.StandardButton.Yes).click()
    assert w.running
    qtbot.waitUntil(lambda: w.controller is None, timeout=30000)
    meta = json.loads((w.last_result.folder / "metadata.json").read_text())
    override = meta["override"]
    assert override["by"] == "user" and override["operator"] == "ana"
    assert override["predicted"] and all(p in asked for p in override["predicted"])
    assert any("max_force 15 N" in p for p in override["predicted"])
    assert override["t"].endswith("Z") and override["t"][:2] == "20"


def test_start_against_a_predicted_trip_is_refused_on_a_real_rig(
        qtbot, open_window):  # noqa: F811
    """The same protocol on a rig described as real hardware (sim-3d's description with
    ``simulated`` False: the decision reads only that): refused, no question, no run."""
    import dataclasses

    w = open_window("sim-3d")
    _choose_tripping_p1(qtbot, w)
    w.rig = dataclasses.replace(w.rig, simulated=False)
    w.run_panel.start_button.click()
    assert not w.running and w.start_question is None
    banner = w.run_panel.banner.text()
    assert banner.startswith("Start refused on a real rig: ") and "max_force 15 N" in banner
    w.start_run(override={"predicted": w.predicted_problems(), "by": "user"})
    assert not w.running                        # no override gets past it on real hardware


# ============================================================================ rig process life
def _connected(w) -> bool:
    return all(row.state.text().startswith("connected") for row in w.rig_panel.rows.values())


def _banner_within(qtbot, w, text: str, seconds: float) -> float:
    """Wait until the banner says ``text``; returns the wall seconds it took (fails past
    ``seconds``)."""
    t0 = time.monotonic()
    qtbot.waitUntil(lambda: text in w.run_panel.banner.text(), timeout=int(1000 * seconds))
    return time.monotonic() - t0


def test_the_rig_process_is_named_for_process_lists(qtbot, open_window):  # noqa: F811
    w = open_window("sim-3d")
    with open(f"/proc/{w.devices.pid}/comm") as fh:
        assert fh.read().strip() == "softrig-rig"


def test_a_terminated_rig_process_is_reported_and_replaced(qtbot, open_window):  # noqa: F811
    """SIGTERM mid-run: reported at once (before the safe state is reached), the run ends
    aborted with the stage retracted, a new rig process takes the rig; Start, E-STOP and
    Close work afterwards."""
    import signal

    from rundata.recorder import read_run

    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    old = w.devices
    os.kill(old.pid, signal.SIGTERM)
    took = _banner_within(qtbot, w, "RIG PROCESS ENDING", 2.0)
    qtbot.waitUntil(lambda: w.controller is None, timeout=30000)
    result = w.last_result
    assert result.status == "aborted" and "asked to terminate" in result.reason
    safe = {o["device"]: o for o in read_run(result.folder).metadata["safe_state"]}
    assert safe["stage"]["completed"] and safe["stage"]["readback"]["retracted"]
    qtbot.waitUntil(lambda: w.devices is not old, timeout=10000)
    assert "ended by itself" in w.run_panel.log.toPlainText()
    assert "SIGTERM" in w.run_panel.log.toPlainText()
    qtbot.waitUntil(lambda: _connected(w), timeout=30000)
    start_paced_run(qtbot, w)                   # Start works on the new rig process
    qtbot.keyClick(w.run_panel.log, STOP_KEY)
    assert_stopped_safely(qtbot, w)
    w.close()
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=10000)
    print(f"SIGTERM reported in {took:.2f} s")


def test_a_hung_rig_process_is_reported_and_the_stop_kills_it(qtbot, open_window):  # noqa: F811
    """SIGSTOP mid-run (the process hangs, its heartbeat stops): reported as not answering
    within 2 s; EMERGENCY STOP kills it at once, the run ends as lost, a new rig process
    connects the devices and sends them to the safe state; Start works again."""
    import signal

    from app.gui.rig_host import HEARTBEAT_TIMEOUT, RigProcessDied

    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    old = w.devices
    os.kill(old.pid, signal.SIGSTOP)
    try:
        took = _banner_within(qtbot, w, "RIG PROCESS NOT ANSWERING", 2.0 + 1.0)
        assert took >= HEARTBEAT_TIMEOUT - 0.3          # not before the documented timeout
        assert w.running                                # reported, not yet killed
        w.stop_button.click()
        qtbot.waitUntil(lambda: w.controller is None, timeout=5000)
        result = w.last_result
    finally:
        if old.pid is not None and old._process.is_alive():
            os.kill(old.pid, signal.SIGKILL)
    assert isinstance(result, RigProcessDied) and "did not answer" in str(result)
    assert "not confirmed" in str(result)
    qtbot.waitUntil(lambda: w.devices is not old and _connected(w), timeout=30000)
    qtbot.waitUntil(lambda: "sent to the safe state" in w.run_panel.log.toPlainText(),
                    timeout=10000)
    start_paced_run(qtbot, w)
    w.stop_button.click()
    assert_stopped_safely(qtbot, w)
    print(f"hang reported in {took:.2f} s")


@pytest.mark.parametrize("how", ["SIGSTOP", "SIGSEGV"])
def test_a_rig_process_hung_or_crashed_outside_a_run_is_replaced(
        qtbot, open_window, how):  # noqa: F811
    """No run: a hang is reported, then killed after HANG_KILL_AFTER; a crash is reported
    at once; either way a new rig process takes the rig."""
    import signal

    from app.gui.rig_host import HANG_KILL_AFTER

    w = open_window("sim-3d")
    old = w.devices
    os.kill(old.pid, getattr(signal, how))
    try:
        if how == "SIGSTOP":
            _banner_within(qtbot, w, "RIG PROCESS NOT ANSWERING", 3.0)
            qtbot.waitUntil(lambda: w.devices is not old, timeout=int(1000 * HANG_KILL_AFTER)
                            + 5000)
            said = re.search(r"did not answer for ([0-9.]+) s", w.run_panel.log.toPlainText())
            assert said and HANG_KILL_AFTER <= float(said.group(1)) < HANG_KILL_AFTER + 1.0
        else:
            _banner_within(qtbot, w, "killed by signal 11", 2.0)
            assert w.devices is not old
    finally:
        if old._process.is_alive():
            os.kill(old.pid, signal.SIGKILL)
    qtbot.waitUntil(lambda: _connected(w), timeout=30000)
    assert w.devices.answering


# ============================================================================ never stale
LONG_REASON = ("limit tripped: stage motion error at /dev/serial/by-id/"
               "usb-PI_C-863.12_0123456789_with_a_very_long_device_path_that_has_no_spaces"
               + "_x" * 120 + " — " + "the controller reported error 1024 " * 8)


def test_a_long_status_line_cannot_resize_the_docks(qtbot, open_window):  # noqa: F811
    """A very long state line and banner (a trip's reason, an unbreakable device path):
    elided or wrapped, the whole text on hover; the docks and the plots keep their width."""
    w = open_window("sim-3d")
    qtbot.wait(200)
    before = (w.docks["run"].width(), w.docks["rig"].width(), w.plots.width())
    w.run_state.thread_ended(RuntimeError(LONG_REASON))
    w._render_run()
    w._error(f"stage: motion error — {LONG_REASON}")
    qtbot.wait(200)                                  # the layout settles
    after = (w.docks["run"].width(), w.docks["rig"].width(), w.plots.width())
    assert after == before
    state = w.run_panel.state_label
    assert LONG_REASON in state.text() and LONG_REASON in state.toolTip()
    assert state.width() <= w.docks["run"].width()
    assert LONG_REASON in w.run_panel.banner.toolTip()
    assert w.run_panel.banner.width() <= w.docks["run"].width()


def test_the_banner_shows_the_newest_problem(qtbot, open_window):  # noqa: F811
    """An old run's banner (an emergency stop) never covers a newer message, also when the
    run panel is drawn again (a protocol edited, a device status)."""
    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    w.stop_button.click()
    qtbot.waitUntil(lambda: w.controller is None, timeout=30000)
    assert "EMERGENCY STOP" in w.run_panel.banner.text()
    w.set_rig(str(w.rig.source) + ".missing.toml")      # refused: the newest problem
    newest = w.run_panel.banner.text()
    assert newest.startswith("cannot use rig ")
    w.protocol_panel.set_param("hold", "20 s")           # redraws the run panel
    w._render_run()
    assert w.run_panel.banner.text() == newest


def test_a_rig_switch_clears_the_old_runs_plots_and_state(qtbot, open_window):  # noqa: F811
    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    w.stop_button.click()
    qtbot.waitUntil(lambda: w.controller is None, timeout=30000)
    w.plots.refresh(force=True)
    assert len(w.plots.curve_data("force", "measured")[0]) > 0
    assert w.run_panel.state_label.text().startswith("finished")
    w.set_rig("sim-2d")
    qtbot.waitUntil(lambda: _connected(w) and set(w.rig_panel.rows) == {"pressure",
                                                                       "strain"},
                    timeout=30000)
    w.plots.refresh(force=True)
    assert w.store is None and w.shown_folder is None
    assert all(len(curve.getData()[0] if curve.getData()[0] is not None else []) == 0
               for items in w.plots.curves.values() for _, curve in items)
    assert w.run_panel.state_label.text() == "idle" and w.run_panel.banner.isHidden()
    assert w.run_panel.eta_label.text() == "—"
    assert w.export_csv_dialog() is None                 # no run shown to export
