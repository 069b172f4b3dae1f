"""GUI tests (pytest-qt, offscreen): runs started from the window on the simulated rigs,
pause/resume/abort, inline validation, device faults, closing during a run, history and
re-run, the live fit, and the in-memory buffers and decimation behind the plots.

The window is driven the way a user drives it (buttons, text fields, the speed choice); the
checks read the window's widgets and, for the rig state, what the rig process (where the
devices live) answers to a poll and what the run recorded about its safe state.
"""
from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"

import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import tomllib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("PyQt6")
pytest.importorskip("pyqtgraph")
pytest.importorskip("pytestqt")

from PyQt6 import QtCore, QtWidgets  # noqa: E402

from app.gui import make_app  # noqa: E402
from app.gui.buffers import BlockInbox, ColumnStore, Envelope, chunk_size, plan_decimation  # noqa: E402
from app.gui.main_window import MainWindow  # noqa: E402
from app.gui.model_panel import FIT_UNAVAILABLE, fit_available  # noqa: E402
from app.gui.run_state import EtaEstimator, RunModel  # noqa: E402
from protocols.engine.events import (  # noqa: E402
    ContactFound,
    Failure,
    Finished,
    LimitTrip,
    Paused,
    Progress,
    Resumed,
    SafeStateStarted,
    SegmentStarted,
    SetupPhase,
    Started,
)
from protocols.engine.result import RunStatus  # noqa: E402
from rigs import builtin_rig_path  # noqa: E402
from rundata.recorder import read_run  # noqa: E402

START_POSITION = 0.0175  # sim-3d: [experiment] start_position, the safe state's position


@pytest.fixture(scope="session")
def qapp():
    """The QApplication with softrig's look (pytest-qt uses this fixture)."""
    return make_app([])


@pytest.fixture(autouse=True)
def no_modal_dialogs(monkeypatch):
    """The GUI uses no modal dialog (it would block EMERGENCY STOP, and hang an offscreen
    test): every modal shortcut of Qt fails the test."""
    def refuse(*args, **kwargs):
        """Stand-in for the modal static dialogs."""
        raise AssertionError(f"a modal dialog was opened: {args[1:3]}")

    for name in ("question", "information", "warning", "critical"):
        monkeypatch.setattr(QtWidgets.QMessageBox, name, refuse)
    for name in ("getOpenFileName", "getSaveFileName", "getExistingDirectory"):
        monkeypatch.setattr(QtWidgets.QFileDialog, name, refuse)


@pytest.fixture
def open_window(qtbot, tmp_path):
    """Factory: a main window on a rig, runs written under tmp_path; torn down safely."""
    windows = []

    def make(rig="sim-3d", settings=None):
        """A shown window on ``rig`` with its devices connected (settings kept in tmp_path,
        never the user's)."""
        w = MainWindow(rig=rig, seed=1, runs_dir=tmp_path / "runs",
                       settings=settings or temp_settings(tmp_path))
        qtbot.addWidget(w)
        w.show()
        windows.append(w)
        # the rig is built in the rig process (a fresh one per window): a timeout only
        qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                    for row in w.rig_panel.rows.values()), timeout=60000)
        return w

    yield make
    for w in windows:
        if w.controller is not None:
            w.controller.abort("test teardown")
            assert w.controller.wait(30)
            qtbot.waitUntil(lambda: w.controller is None, timeout=10000)
        w.shutdown()


def temp_settings(folder):
    """GUI settings in an ini file under ``folder`` (tests never touch the user's)."""
    return QtCore.QSettings(str(Path(folder) / "softrig-gui.ini"),
                            QtCore.QSettings.Format.IniFormat)


def wait_ready(qtbot, w, timeout=10000):
    """Wait until Start is enabled (protocol valid and checked against the rig)."""
    qtbot.waitUntil(lambda: w.run_panel.start_button.isEnabled(), timeout=timeout)


def kinds(w):
    """Kinds of the runner events the window received, in order."""
    return [e.kind for e in w.event_log]


def device_state(qtbot, w, role):
    """The rig process's answer to a fresh poll of ``role`` (no run going): its status."""
    w.devices.submit("poll", role)
    qtbot.waitUntil(lambda: w.devices.pending() == 0, timeout=10000)
    return w.devices.snapshot(role)


def stage_state(qtbot, w):
    """(position in m, moving) of the stage, polled now in the rig process."""
    st = device_state(qtbot, w, "stage")
    return st["reading"], st["moving"]


def stage_now(w):
    """(position in m, moving) of the stage as last reported (polls every 0.5 s, and after
    every job), for conditions waited on."""
    st = w.devices.snapshot("stage")
    return st.get("reading", math.nan), st.get("moving", True)


def acquisition_stopped(folder):
    """The run's safe state stopped the force acquisition (its recorded outcome)."""
    outcome = {o["device"]: o for o in read_run(folder).metadata["safe_state"]}["force"]
    return outcome["completed"] and "stop acquisition" in outcome["actions"]


def wait_finished(qtbot, w, timeout=30000):
    """Wait until the run thread ended and the window took the result; return it."""
    qtbot.waitUntil(lambda: w.controller is None, timeout=timeout)
    return w.last_result


def choose_short_p1(qtbot, w, rate="1e-3 /s", hold="10 s"):
    """P1 with a faster ramp and a shorter hold chosen, and checked against the rig."""
    pp = w.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("rate", rate)
    pp.set_param("hold", hold)
    wait_ready(qtbot, w)


def run_short_p1(qtbot, w, rate="1e-3 /s", hold="10 s"):
    """Run :func:`choose_short_p1`'s protocol from the Start button; return its result."""
    choose_short_p1(qtbot, w, rate, hold)
    w.run_panel.start_button.click()
    return wait_finished(qtbot, w)


# ============================================================================ runs
def test_p1_full_speed_pause_resume_abort_and_screenshot(qtbot, open_window, tmp_path):
    shot = tmp_path / "screenshot.png"       # (the README's comes from tests/test_gui_x11.py)
    w = open_window("sim-3d")
    assert set(w.rig_panel.rows) == {"stage", "force"}
    pp = w.protocol_panel
    pp.choose_standard("p1")            # 3000 s of rig time, 3 segments of ~2 s at full speed
    wait_ready(qtbot, w)
    qtbot.waitUntil(lambda: pp.prediction is not None, timeout=10000)
    assert pp.prediction["peak"] > 0.05          # N: the preview predicts the relaxation peak
    assert "peak force" in pp.prediction_label.text()
    assert w.run_panel.speed.currentText() == "as fast as possible"

    w.run_panel.start_button.click()
    assert w.running and not w.run_panel.start_button.isEnabled()
    assert w.run_panel.abort_button.isEnabled() and w.stop_button.isVisible()
    qtbot.waitUntil(lambda: "segment" in kinds(w), timeout=20000)
    w.run_panel.pause_button.click()            # takes effect at the next segment boundary
    assert "pausing" in w.run_panel.state_label.text()
    qtbot.waitUntil(lambda: "paused" in kinds(w), timeout=120000)
    assert w.run_panel.pause_button.text() == "Resume"
    paused_segment = [e for e in w.event_log if e.kind == "paused"][-1].segment
    assert paused_segment in ("relax", "unload")
    # the plots fill from the in-memory buffer and the live SDVES overlay follows the data
    qtbot.waitUntil(lambda: len(w.plots.curve_data("force", "measured")[0]) > 100,
                    timeout=5000)
    store = w.store
    force, model = store.column("force"), store.column("model_force")
    loaded = force > 0.5 * force.max()
    assert force.max() > 0.1 and np.all(np.isfinite(model))
    assert np.corrcoef(force, model)[0, 1] > 0.95
    assert np.max(np.abs(force[loaded] - model[loaded])) < 0.2 * force.max()
    x_meas, _ = w.plots.curve_data("force", "measured")
    x_model, _ = w.plots.curve_data("force", "SDVES (live)")
    assert len(x_meas) == len(x_model) > 100
    # time axes: time since the run started (its first sample), not absolute rig time
    assert x_meas[0] == 0.0 and store.column("time")[0] > 1.0   # set-up took rig time
    assert "time since start" in w.plots.plots["force"].getAxis("bottom").labelText
    assert len(w.plots.curve_data("loop", "measured")[0]) > 100
    rows_paused = len(store)
    qtbot.waitUntil(lambda: len(w.store) > rows_paused, timeout=5000)  # still recording
    # the pause is shaded on every time plot, from its event's rig time to the newest sample
    paused_at = [e for e in w.event_log if e.kind == "paused"][-1].t
    qtbot.waitUntil(lambda: w.plots.pause_spans
                    and w.plots.pause_spans[-1][1] > paused_at, timeout=5000)
    assert w.plots.pause_spans[-1][0] == paused_at
    time_plots = sum(1 for p in w.plots._panels() if not p.xy)
    assert len(w.plots._pause_items) == time_plots

    w.run_panel.pause_button.click()            # resume
    qtbot.waitUntil(lambda: "resumed" in kinds(w), timeout=10000)
    resumed_at = [e for e in w.event_log if e.kind == "resumed"][-1].t
    assert w.plots.pause_spans == ((paused_at, resumed_at),)
    w.run_panel.select_speed("×100")
    assert w.rig.clock.speed == 100.0
    n_progress = kinds(w).count("progress")
    qtbot.waitUntil(lambda: kinds(w).count("progress") > n_progress + 2, timeout=20000)
    assert paused_segment in w.run_panel.segment_label.text()
    log = w.run_panel.log.toPlainText().splitlines()
    assert "{" not in "".join(log) and any("set-up: " in line for line in log)
    assert w.run_panel.eta_label.text().startswith("ETA ")
    assert w.run_panel.progress.value() > 0
    w.redraw()
    w.save_screenshot(shot)
    assert shot.stat().st_size > 20_000

    w.run_panel.abort_button.click()
    result = wait_finished(qtbot, w)
    assert result.status == "aborted"
    run = read_run(result.folder)
    assert run.status == "aborted" and len(run["time"]) == len(w.store) > 0
    assert run.metadata["pauses"] == [[paused_at, resumed_at]]     # recorded for History
    position, moving = stage_state(qtbot, w)
    assert abs(position - START_POSITION) < 1e-5 and not moving
    assert acquisition_stopped(result.folder)
    assert w.run_panel.start_button.isEnabled()
    assert "finished: aborted" in w.run_panel.state_label.text()


def test_p8_on_sim_2d(qtbot, open_window):
    w = open_window("sim-2d")
    assert set(w.rig_panel.rows) == {"pressure", "strain"}
    assert w.protocol_panel.protocol.control == "stress"  # a protocol the rig can run
    w.protocol_panel.choose_standard("p8")
    w.protocol_panel.set_param("cycles", "1")   # one history cycle and one recorded cycle
    wait_ready(qtbot, w)
    w.run_panel.start_button.click()
    result = wait_finished(qtbot, w, timeout=180000)   # a timeout, not a speed check
    assert result.status == "completed", result.reason
    assert read_run(result.folder).status == "completed"
    store = w.store
    pressure, strain = store.column("pressure"), store.column("strain")
    assert 18e3 < pressure.max() < 22e3         # P(t) = Pa (1 − cos 2πft), Pa = 10 kPa
    assert strain.max() > 0.01
    model = store.column("model_strain")
    assert np.corrcoef(strain, model)[0, 1] > 0.95
    assert len(w.plots.curve_data("strain", "SDVES (live)")[0]) > 50
    assert len(w.plots.curve_data("loop", "measured")[0]) > 50
    assert device_state(qtbot, w, "pressure")["setpoint"] == 0.0   # vented at the end
    assert w.run_panel.progress.value() == 1000


def test_bad_parameters_show_inline_errors_and_disable_start(qtbot, open_window):
    w = open_window("sim-3d")
    pp = w.protocol_panel
    pp.choose_standard("p1")
    wait_ready(qtbot, w)
    pp.set_param("rate", "-2e-3 /s")
    rate = pp.field("rate")
    assert rate.error.isVisibleTo(pp) and "must be > 0" in rate.error.text()
    assert not w.run_panel.start_button.isEnabled()
    assert "rate" in w.run_panel.start_button.toolTip()
    pp.set_param("strain", "3 kPa")             # wrong kind of unit, a second inline error
    assert pp.field("strain").error.isVisibleTo(pp)
    assert "kPa" in pp.field("strain").error.text()
    assert pp.field("rate").error.isVisibleTo(pp)
    pp.set_param("strain", "-3 %")              # a strain typed in % is answered in %
    assert "must be > 0 %, got -3 %" in pp.field("strain").error.text()
    pp.set_param("rate", "3e-5 /s")
    pp.set_param("strain", "3 %")
    wait_ready(qtbot, w)
    assert not rate.error.isVisibleTo(pp)
    # beyond the rig: 60 % strain is more than the stage can travel below the contact
    pp.set_param("strain", "60 %")
    assert pp.protocol is not None and not pp.ready
    assert "limits" in pp.message.text() and not w.run_panel.start_button.isEnabled()
    # parameters that are fine alone but not together (P3: lower strain above the upper)
    pp.choose_standard("p3")
    pp.set_param("strain_low", "5 %")
    assert pp.field("strain_low").error.isVisibleTo(pp)
    assert not w.run_panel.start_button.isEnabled()
    w.run_panel.start_button.click()            # disabled: nothing starts
    assert not w.running
    # a stress protocol on the strain rig names what is missing
    pp.choose_standard("p7")
    assert "pressure" in pp.message.text() and not w.run_panel.start_button.isEnabled()


def test_protocol_files(qtbot, open_window, tmp_path):
    import protocols

    w = open_window("sim-3d")
    pp = w.protocol_panel
    example = Path(protocols.__file__).parent / "examples" / "two_step_relaxation.toml"
    pp.open_file(str(example))
    assert pp.protocol.name == "two-step-relaxation"
    assert pp.chooser.currentText() == "file: two_step_relaxation.toml"
    assert not pp.fields                        # parameters of a file are shown read-only
    wait_ready(qtbot, w)
    qtbot.waitUntil(lambda: pp.prediction is not None, timeout=10000)
    assert "peak force" in pp.prediction_label.text()
    bad = tmp_path / "bad.toml"
    bad.write_text('[protocol]\ncontrol = "strain"\nheight = "88 mm"\n\n[[segment]]\n'
                   'type = "ramp"\nto = "2 %"\nrate = "-1e-3 /s"\n')
    pp.open_file(str(bad))
    assert pp.protocol is None and not w.run_panel.start_button.isEnabled()
    assert "bad.toml:8" in pp.message.text() and "rate" in pp.message.text()


def sim3d_with_faults(folder: Path, role: str, faults: list[str]) -> Path:
    """A copy of the sim-3d rig file whose simulated ``role`` device has ``faults`` planned
    (its table is the file's last)."""
    path = folder / "sim-3d-faults.toml"
    path.write_text(builtin_rig_path("sim-3d").read_text() + f"faults = {json.dumps(faults)}\n")
    assert tomllib.loads(path.read_text())["devices"][role]["faults"] == faults
    return path


def test_device_fault_mid_run_gives_message_and_safe_state(qtbot, open_window, tmp_path):
    # the USB cable of the DAQ comes out 60 s into the run (the set-up takes about 10 s)
    w = open_window(str(sim3d_with_faults(tmp_path, "force", ["disconnect at 60 s"])))
    w.protocol_panel.choose_standard("p1")
    w.protocol_panel.set_param("rate", "3e-4 /s")
    wait_ready(qtbot, w)
    w.run_panel.select_speed("×100")
    w.run_panel.start_button.click()
    result = wait_finished(qtbot, w)
    assert result.status == "failed" and "ConnectionLost" in result.reason
    banner = w.run_panel.banner
    assert banner.isVisibleTo(w.run_panel) and "ConnectionLost" in banner.text()
    assert "safe state" in banner.text()
    position, moving = stage_state(qtbot, w)
    assert abs(position - START_POSITION) < 1e-5 and not moving
    run = read_run(result.folder)
    assert run.status == "failed" and len(run["time"]) >= 2000   # the data are kept
    qtbot.waitUntil(lambda: "ConnectionLost" in w.rig_panel.rows["force"].state.text(),
                    timeout=5000)                # the row says what is wrong with the DAQ


def start_paced_run(qtbot, w, speed="×10"):
    """Start P1 (slow ramp) at ``speed`` and wait until the protocol's first segment."""
    w.protocol_panel.choose_standard("p1")
    w.protocol_panel.set_param("rate", "3e-4 /s")
    wait_ready(qtbot, w)
    w.run_panel.select_speed(speed)
    w.run_panel.start_button.click()
    qtbot.waitUntil(lambda: "segment" in kinds(w), timeout=30000)


def assert_stopped_safely(qtbot, w):
    """The run ended aborted by the emergency stop, the stage at its safe position."""
    result = wait_finished(qtbot, w)
    assert result.status == "aborted" and "EMERGENCY STOP" in result.reason
    assert read_run(result.folder).status == "aborted"
    position, moving = stage_state(qtbot, w)
    assert abs(position - START_POSITION) < 1e-5 and not moving


def test_emergency_stop_acts_with_every_dialog_open(qtbot, open_window):
    from PyQt6 import QtCore

    from app.gui.dialogs import OPEN_DIALOGS

    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    # dialogs that would change the run's context are not offered during a run
    for button in (w.run_panel.browse_button, w.rig_panel.open_button,
                   w.protocol_panel.open_button, w.history_panel.open_button):
        assert not button.isEnabled()
    openers = dict(w.dialogs_during_run())
    assert "close the window" in openers
    presses = ("button", "key")
    for i, (name, open_dialog) in enumerate(openers.items()):
        if w.controller is None:
            start_paced_run(qtbot, w)
        dialog = open_dialog()
        assert dialog in OPEN_DIALOGS and dialog.isVisible(), name
        assert not dialog.isModal() and QtWidgets.QApplication.activeModalWidget() is None
        if presses[i % 2] == "button":
            qtbot.mouseClick(w.stop_button, QtCore.Qt.MouseButton.LeftButton)
        else:                                   # the stop key typed into the dialog itself
            qtbot.keyClick(dialog, QtCore.Qt.Key.Key_F12)
        assert w.run_state.name in ("aborting", "safe state"), name
        assert_stopped_safely(qtbot, w)
        if dialog in OPEN_DIALOGS:
            dialog.close()
    assert w.isVisible()                        # the close question went with its run


def test_emergency_stop_from_every_run_state(qtbot, open_window):
    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    w.run_panel.pause_button.click()            # pausing: waits for the segment's end
    assert w.run_state.name == "pausing"
    qtbot.keyClick(w.run_panel.log, QtCore.Qt.Key.Key_F12)
    assert_stopped_safely(qtbot, w)
    assert "EMERGENCY STOP" in w.run_panel.banner.text()

    w.protocol_panel.choose_standard("p1")
    w.protocol_panel.set_param("hold", "2 s")   # a short segment: paused quickly
    w.protocol_panel.set_param("rate", "1e-2 /s")
    wait_ready(qtbot, w)
    w.run_panel.select_speed("×10")
    w.run_panel.start_button.click()
    w.run_panel.pause_button.click()
    qtbot.waitUntil(lambda: w.run_state.name == "paused", timeout=30000)
    w.stop_button.click()
    assert_stopped_safely(qtbot, w)


def test_close_during_run_asks_without_blocking(qtbot, open_window):
    from app.gui.dialogs import OPEN_DIALOGS

    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    w.close()                                   # "No" keeps the run going
    box = w.close_question
    assert box in OPEN_DIALOGS and not box.isModal()
    box.button(QtWidgets.QMessageBox.StandardButton.No).click()
    assert w.running and w.isVisible() and w.close_question is None
    w.close()                                   # "Yes" aborts, keeps the data, then closes
    w.close_question.button(QtWidgets.QMessageBox.StandardButton.Yes).click()
    assert w.isVisible()                        # still open until the safe state is reached
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=30000)
    result = w.last_result
    assert result.status == "aborted" and "window closed" in result.reason
    assert read_run(result.folder).status == "aborted"
    assert len(read_run(result.folder)["time"]) > 0


def test_history_rerun_overlay_and_fit(qtbot, open_window):
    w = open_window("sim-3d")
    pp = w.protocol_panel
    result = run_short_p1(qtbot, w, hold="100 s")
    assert result.status == "completed"
    folder = str(result.folder)
    assert w.history_panel.folders() == [folder]

    # history: open the folder, its plots come from the file once, then from memory
    w.set_rig("sim-2d")                         # another rig: the plots switch layouts
    assert set(w.rig_panel.rows) == {"pressure", "strain"}
    w.open_run(folder)

    def opened():        # (History described the run already, when it had just finished)
        item = w.history_panel.runs.currentItem()
        return (w.plots.control == "strain" and item is not None
                and item.data(0, QtCore.Qt.ItemDataRole.UserRole) == folder)

    qtbot.waitUntil(opened, timeout=60000)
    assert w.history_panel.shown == folder
    current = w.history_panel.runs.currentItem()       # the highlighted row is that run
    assert current.data(0, QtCore.Qt.ItemDataRole.UserRole) == folder
    assert w.plots.control == "strain" and len(w.store) == len(read_run(folder)["time"])
    assert "completed" in w.history_panel.info.toPlainText()
    assert len(w.plots.curve_data("force", "measured")[0]) > 100

    # overlay another Table II set on the recorded run
    before = w.store.column("model_force").copy()
    w.model_panel.select_preset("1a-alt")
    w.model_panel.overlay_button.click()
    qtbot.waitUntil(lambda: not np.array_equal(w.store.column("model_force"), before),
                    timeout=60000)

    # live fit (when the fitting module is there) from the chosen set
    if fit_available():
        w.model_panel.select_preset("1a")
        w.model_panel.fit_button.click()
        qtbot.waitUntil(lambda: w.last_fit is not None, timeout=60000)
        res = w.last_fit["result"]
        assert res.rms < 0.01                   # N: the simulated packing is SDVES 1a
        assert abs(w.last_fit["params"].a - 4.0) < 0.2
        assert w.model_panel.table.item(0, 1).text() not in ("—", "")
        assert len(w.plots.curve_data("force", "SDVES (fit)")[0]) > 100
        # every plot's range holds every point of every curve it draws, the fit's too
        w.plots.refresh(force=True)
        for key, items in w.plots.curves.items():
            (x0, x1), (y0, y1) = w.plots.plots[key].getViewBox().viewRange()
            for tr, curve in items:
                x, y = curve.getData()
                if x is None or not len(x) or not np.isfinite(y).any():
                    continue
                assert x0 <= np.nanmin(x) and np.nanmax(x) <= x1, (key, tr.label)
                assert y0 <= np.nanmin(y) and np.nanmax(y) <= y1, (key, tr.label)
        first = w.last_fit
        w.model_panel.auto_interval.setValue(5)
        w.model_panel.auto_fit.setChecked(True)     # automatic refit every 5 s
        assert w.fit_timer.isActive() and w.fit_timer.interval() == 5000
        w.fit_timer.stop()      # the test fires it: on a busy machine a fit outlasts 5 s
        # the fit takes as long as the wall clock says, from its start to the result
        ticks = iter([100.0, 104.7])
        w.wall = lambda: next(ticks)
        w.fit_timer.timeout.emit()                  # (instead of waiting 5 s)
        qtbot.waitUntil(lambda: w.last_fit is not first, timeout=60000)
        assert "in 4.7 s" in w.model_panel.source_label.text()
        w.fit_timer.start()
        w.model_panel.auto_fit.setChecked(False)
        assert not w.fit_timer.isActive()
        status = w.model_panel.fit_status.text()
        assert "RMS" in status and " mN," in status        # the window's force unit
    else:
        assert not w.model_panel.fit_button.isEnabled()
        assert w.model_panel.fit_button.toolTip() == FIT_UNAVAILABLE

    # re-run its protocol: back on the 3D rig the recorded protocol is loaded and startable
    w.set_rig("sim-3d")
    # another rig: no display keeps the previous fit
    assert w.last_fit is None and w.model_panel.fit_status.text() == ""
    assert all(w.model_panel.table.item(i, 1).text() == "—" for i in range(7))
    assert len(w.plots.curve_data("force", "SDVES (fit)")[0]) == 0
    qtbot.waitUntil(lambda: w.rig_panel.rows["force"].state.text() == "connected",
                    timeout=60000)              # a new rig process builds the rig
    w.history_panel.rerun_button.click()
    proto = pp.protocol
    assert proto is not None and proto.params["hold"] == 100.0 and proto.params["rate"] == 1e-3
    assert pp.chooser.currentText().startswith("re-run")
    wait_ready(qtbot, w)


def test_rig_panel_buttons_run_on_the_device_thread(qtbot, open_window):
    w = open_window("sim-3d")
    row = w.rig_panel.rows["stage"]
    assert "simulated C-863" in row.identity.text()
    assert row.extra_button.text() == "Reference"
    assert w.rig_panel.rows["force"].extra_button.text() == "Tare"
    row.extra_button.click()
    qtbot.waitUntil(lambda: "referenced" in row.state.text()
                    and "not referenced" not in row.state.text(), timeout=10000)
    w.rig_panel.rows["force"].extra_button.click()
    qtbot.waitUntil(lambda: w.devices.snapshot("force").get("offset") not in (None, 0.0),
                    timeout=10000)
    assert abs(w.devices.snapshot("force")["offset"] - 0.012) < 1e-3   # the zero offset
    qtbot.waitUntil(lambda: w.rig_panel.rows["force"].reading.text().startswith("force "),
                    timeout=5000)
    assert w.rig_panel.rows["stage"].reading.text().endswith("mm")
    w.stop_button.click()                       # without a run: the stage stopped, not moved
    assert "stage stopped where it is (not retracted)" in w.run_panel.banner.text()
    qtbot.waitUntil(lambda: "read back: not moving" in w.run_panel.banner.text(),
                    timeout=10000)


# ============================================================================ buffers
def test_column_store_grows_and_derives_the_residual():
    store = ColumnStore(["time", "force", "model_force"], capacity=16,
                        differences={"residual": ("force", "model_force")})
    rng = np.random.default_rng(0)
    blocks = [rng.standard_normal((int(k), 3)) for k in rng.integers(1, 500, 40)]
    for b in blocks:
        store.append(b)
    allrows = np.vstack(blocks)
    assert len(store) == allrows.shape[0] and store.capacity >= len(store)
    np.testing.assert_array_equal(store.column("force"), allrows[:, 1])
    np.testing.assert_array_equal(store.column("residual"), allrows[:, 1] - allrows[:, 2])
    assert store.column("time").flags.c_contiguous and not store.column("time").flags.writeable
    with pytest.raises(ValueError):
        store.append(np.zeros((3, 2)))
    store.replace_column("model_force", np.zeros(len(store)))
    np.testing.assert_array_equal(store.column("residual"), allrows[:, 1])


def test_inbox_notifies_once_per_drain():
    inbox = BlockInbox()
    assert inbox.put(np.zeros((2, 3))) is True
    assert inbox.put(np.zeros((4, 3))) is False
    assert [b.shape[0] for b in inbox.take()] == [2, 4]
    assert inbox.put(np.zeros((1, 3))) is True and inbox.rows_in == 7


@pytest.mark.parametrize("span", [(0, None), (1234, 250_001), (5, 900), (-100_000, None)])
def test_envelope_keeps_every_extreme_in_view(span):
    rng = np.random.default_rng(3)
    store = ColumnStore(["time", "y"])
    env = Envelope(store, "y")
    n = 0
    while n < 300_000:                          # data arriving in uneven blocks
        k = int(rng.integers(1, 5000))
        store.append(np.column_stack([np.arange(n, n + k) * 1e-3, rng.standard_normal(k)]))
        n += k
        env.update()
    y, t = store.column("y"), store.column("time")
    i0 = span[0] % n
    i1 = n if span[1] is None else span[1]
    d = plan_decimation(n, i0, i1, 1000, [env])
    ys, xs = d.envelope(env, y), d.times(t)
    assert xs.shape == ys.shape
    assert ys.max() == y[d.i0:d.i1].max() and ys.min() == y[d.i0:d.i1].min()
    assert d.i0 <= i0 and d.i1 == i1
    if i1 - i0 > 4000:
        assert d.level >= 0 and xs.shape[0] <= 2 * 4 * 1000 + 2
        means = d.means(env, y)
        assert abs(means.mean() - y[d.i0:d.i1].mean()) < 1e-3
    assert np.all(np.diff(xs) >= 0)
    assert chunk_size(2) == 256


def test_eta_from_paced_and_unpaced_progress():
    eta = EtaEstimator(duration=1000.0)
    assert eta.update(0.25, speed=10.0, wall=0.0) == pytest.approx(75.0)
    eta.reset()
    assert eta.update(0.5, speed=math.inf, wall=0.0) is None
    assert eta.update(0.6, speed=math.inf, wall=1.0) == pytest.approx(4.0)


def test_gui_subcommand_is_registered():
    from app.cli import build_parser

    args = build_parser().parse_args(["gui", "--rig", "sim-2d"])
    assert args.rig == "sim-2d" and args.func.__name__ == "cmd_gui"


def test_a_frame_with_a_million_points_draws_a_bounded_number(qtbot, qapp):
    """10^6 samples on screen: every frame hands pyqtgraph a number of points bounded by the
    pixels, not the samples, and the newest samples are drawn (the frame time itself is
    benchmarks/bench_gui.py's business)."""
    from app.gui.plots import LivePlots

    plots = LivePlots()
    qtbot.addWidget(plots)
    plots.resize(1200, 800)
    plots.show()
    n = 1_000_000
    store = ColumnStore(["time", "setpoint_strain", "setpoint_position", "position",
                         "strain", "force", "force_raw", "model_force", "segment"],
                        capacity=n + 10_000, differences={"residual": ("force", "model_force")})
    t = np.arange(n) * 1e-3
    strain = 0.03 * np.sin(t / 200.0) ** 2
    block = np.column_stack([t, strain, strain, strain, strain, 3 * strain ** 2,
                             strain, 3 * strain ** 2 * 1.01, np.zeros(n)])
    store.append(block)
    plots.attach(store, "strain")
    plots.repaint_now()
    for k in range(10):
        new = block[-33:].copy()               # 33 samples: one frame of 1 kHz data
        new[:, 0] = t[-1] + (33 * k + np.arange(1, 34)) * 1e-3
        new[:, 5] = 1.0 + k                    # a force above everything before
        store.append(new)
        assert plots.refresh()
        plots.repaint_now()
        x, y = plots.curve_data("force", "measured")
        assert len(x) < 20_000                 # bounded by the pixels
        assert y.max() == 1.0 + k              # the newest samples are on screen


# ============================================================================ run state
def test_run_model_freezes_progress_and_eta_while_paused():
    m = RunModel()
    m.begin("p1", duration=1000.0, roles=("stage", "force"), speed=10.0)
    assert m.name == "set-up" and m.fraction == 0.0
    m.on_event(SetupPhase(10.0, phase="taring the force sensor"))
    assert m.state_text() == "set-up: taring the force sensor"
    m.on_event(SegmentStarted(100.0, index=0, name="load"))
    m.on_event(Progress(250.0, elapsed=150.0, segment="load"))
    assert m.name == "running" and m.fraction == pytest.approx(0.15)
    assert m.eta == pytest.approx(85.0)         # (1000 − 150) s of rig time at ×10
    m.request_pause()
    assert m.name == "pausing"
    m.on_event(Paused(250.0, segment="relax"))
    assert m.segment_text() == "paused before segment relax"
    assert m.pauses == ((250.0, None),)
    for t in (300.0, 340.0):                    # the rig keeps time, the protocol does not
        m.on_event(Progress(t, elapsed=t - 100.0, segment="load"))
        assert m.fraction == pytest.approx(0.15) and m.eta_text().startswith("paused")
        assert m.rig_time_left == pytest.approx(850.0)
    m.on_event(Resumed(350.0, segment="relax"))
    m.on_event(SegmentStarted(350.0, index=1, name="relax"))
    m.on_event(Progress(400.0, elapsed=300.0, segment="relax"))
    assert m.paused_total == pytest.approx(100.0) and m.pauses == ((250.0, 350.0),)
    assert m.fraction == pytest.approx(0.2) and m.eta == pytest.approx(80.0)
    assert m.segment_text() == "segment: relax"


def test_run_model_banner_names_only_the_rigs_devices_and_nothing_stays_stale():
    m = RunModel()
    m.begin("p7", duration=600.0, roles=("pressure", "strain"), speed=100.0)
    m.on_event(SegmentStarted(5.0, index=0, name="step"))
    m.on_event(Progress(65.0, elapsed=60.0))
    m.request_abort(emergency=True)
    assert m.name == "aborting" and "pressure vented" in m.banner
    assert "stage" not in m.banner
    m.on_event(Finished(66.0, status=RunStatus.ABORTED, reason="EMERGENCY STOP"))
    assert m.name == "finished" and not m.active
    assert "in the safe state" in m.banner and "stage" not in m.banner
    assert m.eta_text() == "—" and m.state_text() == "finished: aborted (EMERGENCY STOP)"
    m.begin("p7", duration=600.0, roles=("pressure", "strain"), speed=100.0)
    assert m.banner == "" and m.fraction == 0.0 and m.segment == "" and m.t_origin is None
    m.request_abort()
    m.on_event(LimitTrip(1.0, message="strain 0.3 > limit 0.25"))
    assert m.name == "safe state" and "LIMIT TRIPPED" in m.banner
    assert "stage" not in m.banner


def test_log_lines_are_sentences_with_times():
    from app.gui.run_state import event_text

    m = RunModel()
    m.begin("p1", 100.0, ("stage", "force"), 1.0)
    line = m.log_line(SetupPhase(3.0, phase="referencing the stage"))
    assert line.endswith("set-up: referencing the stage") and "{" not in line
    assert line[2] == ":" and line[5] == ":"    # HH:MM:SS first
    m.on_event(SegmentStarted(40.0, index=0, name="load"))
    assert "+      2.5 s" in m.log_line(SegmentStarted(42.5, index=1, name="relax"))
    for event in (Started(0.0, protocol="p1", duration=3000.0),
                  ContactFound(1.0, cycle=1, position=0.0182),
                  LimitTrip(2.0, message="force 3 N > limit 2 N"),
                  Failure(2.0, message="device error", traceback="Traceback ..."),
                  SafeStateStarted(2.5), Progress(3.0, segment="load", fraction=0.5),
                  Finished(4.0, status=RunStatus.COMPLETED)):
        text = event_text(event)
        assert "{" not in text and "'" not in text and "Traceback" not in text, text
    assert event_text(ContactFound(1.0, cycle=1, position=0.0182)) == \
        "contact found at 18.2000 mm (cycle 1)"
    assert event_text(Finished(4.0, status=RunStatus.ABORTED, reason="limit tripped: x")) == \
        "finished: aborted — limit tripped: x"


def test_fit_texts():
    from app.gui.fit_text import display_rms, fit_source_text, ordinal, stderr_undetermined

    assert [ordinal(n) for n in (1, 2, 3, 4, 11, 12, 13, 21, 22, 102, 111)] == \
        ["1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd", "102nd", "111th"]
    assert fit_source_text(60000, 2, 4.71) == "fit of 60000 samples, every 2nd recorded in 4.7 s"
    assert stderr_undetermined(4.0, 3e6) and stderr_undetermined(1.0, math.inf)
    assert not stderr_undetermined(4.0, 0.1) and not stderr_undetermined(4.0, None)
    measured = np.array([0.010, 0.020, 0.030, np.nan])
    fitted = np.array([0.011, 0.019, 0.031, 0.0])
    assert display_rms(measured, fitted, "stress") == (pytest.approx(0.1), "%")
    assert display_rms(measured, fitted, "strain") == (pytest.approx(1e-3), "N")
    with pytest.raises(ValueError, match="control"):
        display_rms(measured, fitted, "torque")


def test_preview_axis_rescales_when_the_control_mode_changes(qtbot, qapp):
    from app.gui.plots import PreviewPlot

    preview = PreviewPlot()
    qtbot.addWidget(preview)
    preview.resize(600, 400)
    preview.show()
    t = np.linspace(0.0, 100.0, 200)
    preview.show_setpoint(t, 0.03 * np.sin(t / 30.0) ** 2, "strain")
    preview.show_response(t, 0.2 * np.sin(t / 30.0) ** 2, "strain")   # P1: force in N
    axis, vb = preview.bottom.getAxis("left"), preview.bottom.getViewBox()
    qtbot.waitUntil(lambda: 0.15 < vb.viewRange()[1][1] < 0.25, timeout=5000)
    assert axis.scale == 1e3 and "F (mN)" in axis.labelText    # shown in mN (the default)
    preview.show_setpoint(t, 1e4 * np.sin(t / 30.0) ** 2, "stress")
    preview.show_response(t, 0.044 * np.sin(t / 30.0) ** 2, "stress")  # P7: strain, in %
    qtbot.waitUntil(lambda: 4.0 < vb.viewRange()[1][1] < 5.0, timeout=5000)
    assert axis.scale == 1.0 and axis.autoSIPrefixScale == 1.0  # about 4.4 %, not 4400


def test_fit_table_flags_absurd_standard_errors(qtbot):
    import models
    from app.gui.model_panel import ModelPanel

    panel = ModelPanel()
    qtbot.addWidget(panel)
    panel.show_params(models.preset("1a"), "test", errors={"a": 3e6, "b": 0.01})
    assert "⚠" in panel.table.item(0, 1).text()              # a ± 3e6
    assert "⚠" not in panel.table.item(5, 1).text()          # b ± 0.01


def test_log_follows_new_lines_unless_scrolled_up(qtbot):
    from app.gui.run_panel import RunPanel

    panel = RunPanel()
    qtbot.addWidget(panel)
    panel.resize(400, 600)
    panel.show()
    for i in range(300):
        panel.add_log(f"line {i}")
    bar = panel.log.verticalScrollBar()
    assert bar.maximum() > 0 and bar.value() == bar.maximum()
    bar.setValue(0)                             # the user reads older lines
    panel.add_log("one more")
    assert bar.value() == 0
    panel.clear_log()
    assert panel.log.toPlainText() == ""


def test_history_is_scanned_at_launch_with_status_and_reason(qtbot, tmp_path):
    """The history lists what the run catalog finds in the runs folder, newest first: each
    run's status and reason, a damaged folder as damaged, a foreign one not at all."""
    from app.gui.history_panel import HISTORY_COLUMNS
    from benchmarks.bench_catalog import make_tree

    runs = tmp_path / "runs"
    truth = make_tree(runs, 60)          # entries 7 and 57 "running", 50 damaged
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=runs, auto_connect=False,
                   settings=temp_settings(tmp_path))
    qtbot.addWidget(w)
    hp = w.history_panel
    keys = list(HISTORY_COLUMNS)
    try:
        qtbot.waitUntil(lambda: hp.runs.topLevelItemCount() == 60, timeout=20000)
        listed = [Path(f).name for f in hp.folders()]
        by_name = {t["name"]: t for t in truth}
        # newest first (the names begin with the start time); no start time: last
        assert listed == (sorted((t["name"] for t in truth if t["kind"] == "run"),
                                 reverse=True)
                          + [t["name"] for t in truth if t["kind"] == "damaged"])
        rows = {Path(hp.runs.topLevelItem(i).data(0, QtCore.Qt.ItemDataRole.UserRole)).name:
                hp.runs.topLevelItem(i) for i in range(60)}
        for name, item in rows.items():
            t = by_name[name]
            status = item.text(keys.index("status"))
            reason = item.text(keys.index("reason"))
            if t["kind"] == "damaged":
                assert status == "damaged"
            else:
                assert status == t["status"] and item.text(keys.index("sample")) == t["sample"]
            if t.get("status") == "running":
                assert "cut off" in reason
            elif t.get("status") in ("aborted", "failed"):
                assert reason == "limit tripped: synthetic"
    finally:
        w.shutdown()


def test_long_work_runs_in_a_worker_process(qtbot):
    """Fits, run folders and overlays go to a worker process: they never hold this
    process's interpreter while the GUI thread needs it."""
    from app.gui.workers import BackgroundTasks

    tasks = BackgroundTasks()
    try:
        with qtbot.waitSignal(tasks.done, timeout=60000) as blocker:
            tasks.submit("pid", os.getpid, process=True)
        kind, tag, result, error = blocker.args
        assert kind == "pid" and error is None and result != os.getpid()
        with qtbot.waitSignal(tasks.done, timeout=60000) as blocker:
            tasks.submit("bad", read_run, "/nonexistent/run", process=True)
        from rundata.runfile import RunFileError

        assert isinstance(blocker.args[3], RunFileError)        # errors come back too
        assert "does not exist" in str(blocker.args[3])
    finally:
        tasks.shutdown(wait=True)


# ============================================================================ bench features
def test_bench_features_of_a_run(qtbot, open_window, tmp_path):
    """Shortcuts, sample/operator/notes into the metadata, the end-of-run notification,
    run.png, File ▸ Save figure / Export CSV from the full-resolution data, open folder."""
    import json

    from PyQt6 import QtGui

    w = open_window("sim-3d")
    choose_short_p1(qtbot, w, hold="20 s")
    w.run_panel.sample.setText("batch 7, 2 mm beads")
    w.run_panel.operator.setText("A. Person")
    w.run_panel.notes.setText("fresh packing")
    qtbot.keyClick(w, QtCore.Qt.Key.Key_F5)                 # F5 starts
    assert w.running
    result = wait_finished(qtbot, w)
    assert result.status == "completed"
    meta = json.loads((result.folder / "metadata.json").read_text())
    assert (meta["sample"], meta["operator"], meta["notes"]) == \
        ("batch 7, 2 mm beads", "A. Person", "fresh packing")
    notice = w.notices[-1]
    assert notice.isVisible() and not notice.isModal() and "completed" in notice.text()
    # the run's summary in the Run panel and the notice, read against metadata.json
    shown = w.run_panel.summary.toPlainText()
    assert w.run_panel.summary.isVisible() and shown in notice.text()
    lines = shown.splitlines()
    assert lines[0] == f"{meta['protocol']['name']}: completed"
    figures = meta["summary"]
    peak = re.search(r"peak force\s+(\S+) mN", shown)      # the window's force unit
    assert peak and 1e-3 * float(peak.group(1)) == pytest.approx(figures["peak_force"],
                                                                 rel=1e-5)
    outside = re.search(r"outside ±2σ band (\S+) % of (\d+) samples", shown)
    assert outside and int(outside.group(2)) == figures["model_band_samples"]
    assert float(outside.group(1)) == pytest.approx(100 * figures["band_outside_fraction"],
                                                    rel=1e-2)
    assert f"samples {figures['samples']}," in shown and lines[-1].endswith(str(result.folder))
    # History describes the run just finished the same way, and Re-run loads its protocol
    hp = w.history_panel
    assert hp.shown == str(result.folder) and hp.info.toPlainText() == shown
    assert hp.rerun_button.isEnabled()
    hp.rerun_button.click()
    assert w.protocol_panel.chooser.currentText().startswith("re-run")
    assert w.protocol_panel.protocol.params["hold"] == 20.0
    qtbot.waitUntil(lambda: (result.folder / "run.png").is_file(), timeout=60000)
    # full resolution: the CSV has every recorded row
    csv = tmp_path / "export.csv"
    w.export_csv(str(csv))
    qtbot.waitUntil(lambda: csv.is_file() and "CSV written" in w.run_panel.log.toPlainText(),
                    timeout=60000)
    rows = len(read_run(result.folder)["time"])
    assert len(csv.read_text().splitlines()) == rows + 1
    for suffix in ("png", "svg"):
        fig = tmp_path / f"figure.{suffix}"
        w.save_figure(str(fig))
        qtbot.waitUntil(lambda: fig.is_file() and fig.stat().st_size > 1000, timeout=60000)
    assert (tmp_path / "figure.svg").read_text().lstrip().startswith("<?xml")
    w.save_figure(str(tmp_path / "figure.gif"))             # a format it cannot write
    qtbot.waitUntil(lambda: "figure not written" in w.run_panel.log.toPlainText(),
                    timeout=60000)
    opened = []
    w.open_url = opened.append
    w.open_folder_action.trigger()
    assert opened and Path(opened[0].toLocalFile()) == result.folder.resolve()
    # F6 pauses (and resumes), F8 aborts
    assert result.folder.name in w.run_panel.log.toPlainText()
    qtbot.keyClick(w, QtCore.Qt.Key.Key_F5)
    assert w.running
    assert result.folder.name not in w.run_panel.log.toPlainText()   # a new run, a new log
    qtbot.keyClick(w, QtCore.Qt.Key.Key_F6)
    assert w.run_state.name == "pausing"
    qtbot.keyClick(w, QtCore.Qt.Key.Key_F6)
    assert w.run_state.name in ("running", "set-up")
    qtbot.keyClick(w, QtCore.Qt.Key.Key_F8)
    assert w.run_state.name == "aborting"
    assert wait_finished(qtbot, w).status == "aborted"
    del QtGui


def test_layout_docks_and_settings_persist(qtbot, open_window, tmp_path):
    settings = temp_settings(tmp_path / "persist")
    w = open_window("sim-3d", settings=settings)
    assert set(w.docks) == {"rig", "manual", "protocol", "run", "model", "history", "queue"}
    screen = w.screen().availableGeometry()
    assert w.width() <= screen.width() and w.height() <= screen.height()
    w.docks["history"].toggleViewAction().trigger()         # the user hides the history
    assert not w.docks["history"].isVisible()
    w.protocol_panel.choose_standard("p2")
    w.run_panel.select_speed("×100")
    w.run_panel.sample.setText("S-12")
    w.close()
    w2 = open_window("sim-3d", settings=temp_settings(tmp_path / "persist"))
    assert not w2.docks["history"].isVisible()
    assert w2.protocol_panel.protocol.name == "p2"
    assert w2.run_panel.speed.currentText() == "×100" and w2.rig.clock.speed == 100.0
    assert w2.run_panel.sample.text() == "S-12"
    view = next(a for a in w2.menuBar().actions() if a.text() == "&View").menu()
    next(a for a in view.actions() if a.text() == "Restore default layout").trigger()
    assert w2.docks["history"].isVisible() or w2.docks["model"].isVisible()
    assert not w2.docks["history"].isFloating()


def test_without_a_rig_the_window_opens_the_rig_of_the_last_session(qtbot, open_window,
                                                                     tmp_path):
    """``softrig gui`` without --rig: the rig the last session closed on, else sim-3d."""
    w = open_window(None, settings=temp_settings(tmp_path / "first"))
    assert w.rig is not None and w.rig.name == "sim-3d"
    w2 = open_window("sim-2d", settings=temp_settings(tmp_path / "session"))
    w2.close()
    w3 = open_window(None, settings=temp_settings(tmp_path / "session"))
    assert w3.rig is not None and w3.rig.name == "sim-2d"
    assert set(w3.rig_panel.rows) == {"pressure", "strain"}


def test_usable_at_1366x768_with_legends_outside_the_data(qtbot, open_window):
    w = open_window("sim-3d")
    w.resize(1366, 768)
    qtbot.waitUntil(lambda: w.width() <= 1366 and w.height() <= 768, timeout=5000)
    for button in (w.run_panel.start_button, w.run_panel.pause_button,
                   w.run_panel.abort_button, w.stop_button):
        top_left = button.mapTo(w, QtCore.QPoint(0, 0))
        assert button.isVisible()
        assert w.rect().contains(QtCore.QRect(top_left, button.size())), button.text()
    assert w.plots.hint.isVisible()                         # idle: a hint, not a blank
    run_short_p1(qtbot, w)
    assert not w.plots.hint.isVisible()
    for key, plot in w.plots.plots.items():
        assert plot.legend is None                          # no legend box inside a plot
    assert "measured" in w.plots.title_text("force") and "SDVES" in w.plots.title_text("force")
    # cursor readout: the time and the values of the sample under the cursor
    store = w.store
    i = len(store) // 2
    t = float(store.column("time")[i] - store.column("time")[0])
    text = w.plots.readout_at(t)
    assert text.startswith(f"t = {t:.4g} s")
    assert f"{100 * store.column('strain')[i]:.4g} %" in text


def test_readable_message_when_qt_cannot_start():
    from app.gui.qt_check import qt_start_problem

    present = {"libxcb-cursor.so.0": False}
    loads = lambda so: present.get(so, True)                # noqa: E731 - a fake loader
    msg = qt_start_problem({"DISPLAY": ":0"}, "linux", loads)
    assert "libxcb-cursor.so.0" in msg and "apt-get install libxcb-cursor0" in msg
    assert qt_start_problem({"DISPLAY": ":0"}, "linux", lambda so: True) is None
    assert "DISPLAY" in qt_start_problem({}, "linux", loads)
    assert qt_start_problem({"QT_QPA_PLATFORM": "offscreen"}, "linux", loads) is None
    assert qt_start_problem({}, "darwin", loads) is None


def test_manual_control_enforces_the_rigs_limits(qtbot, open_window):
    w = open_window("sim-3d")
    m = w.manual_panel
    qtbot.waitUntil(lambda: "travel_limits" in m.limits.get("stage", {})
                    and m.position is not None, timeout=10000)
    lo, hi = m.limits["stage"]["travel_limits"]
    vmax = m.limits["stage"]["max_velocity"]
    start, _ = stage_state(qtbot, w)
    target = round(start - 1e-3, 6)             # 1 mm up from where it is
    m.target.setText(f"{target * 1e3:g} mm")
    m.target.returnPressed.emit()
    assert "not referenced" in m.message.text()
    m.reference.click()
    qtbot.waitUntil(lambda: m.limits["stage"].get("referenced") is True, timeout=30000)
    m.velocity.setText(f"{0.5 * vmax * 1e3:g} mm/s")
    m.target.returnPressed.emit()
    qtbot.waitUntil(lambda: abs(stage_now(w)[0] - target) < 1e-6 and not stage_now(w)[1],
                    timeout=30000)
    m.target.setText(f"{(hi + 1e-3) * 1e3:g} mm")            # beyond the travel
    m.target.returnPressed.emit()
    assert "outside the stage's travel" in m.message.text()
    m.target.setText("47 mm")                    # inside the stage's travel, beyond [limits]
    m.target.returnPressed.emit()
    assert "outside the stage's travel window 5 mm … 45 mm" in m.message.text()
    m.target.setText(f"{target * 1e3:g} mm")
    m.velocity.setText(f"{2 * vmax * 1e3:g} mm/s")           # faster than the stage can
    m.target.returnPressed.emit()
    assert "above the stage's maximum" in m.message.text()
    m.velocity.setText("-1 mm/s")
    m.target.returnPressed.emit()
    assert "must be > 0" in m.message.text()
    m.target.setText("12 kPa")                               # not a length
    m.target.returnPressed.emit()
    assert "length" in m.message.text()
    assert abs(stage_state(qtbot, w)[0] - target) < 1e-6            # none of those moved it
    m.velocity.setText(f"{0.5 * vmax * 1e3:g} mm/s")
    m.jog_step.setText("0.2 mm")
    qtbot.waitUntil(lambda: m.position is not None and abs(m.position - target) < 1e-6,
                    timeout=10000)
    m.jog_down.click()                          # down = into the packing = +0.2 mm
    qtbot.waitUntil(lambda: abs(stage_now(w)[0] - (target + 2e-4)) < 1e-6
                    and not stage_now(w)[1], timeout=30000)
    # the worker checks again, whatever the panel let through
    w.devices.submit("move", "stage", (hi + 1.0, 1e-4))
    qtbot.waitUntil(lambda: "not moved" in w.run_panel.log.toPlainText(), timeout=10000)
    assert abs(stage_state(qtbot, w)[0] - (target + 2e-4)) < 1e-6
    assert not {"pressure", "vent"} & {b.text().lower() for b in m.widgets
                                       if isinstance(b, QtWidgets.QPushButton)}
    # disabled during a run
    start_paced_run(qtbot, w)
    assert not any(widget.isEnabled() for widget in m.widgets)
    w.stop_button.click()
    wait_finished(qtbot, w)
    assert all(widget.isEnabled() for widget in m.widgets)
    assert lo < hi


def test_manual_pressure_on_the_2d_rig(qtbot, open_window):
    w = open_window("sim-2d")
    m = w.manual_panel
    qtbot.waitUntil(lambda: "pressure_range" in m.limits.get("pressure", {}), timeout=10000)
    m.setpoint.setText("5 kPa")
    m.setpoint.returnPressed.emit()
    qtbot.waitUntil(lambda: w.devices.snapshot("pressure").get("setpoint") == 5000.0,
                    timeout=10000)
    lo, hi = m.limits["pressure"]["pressure_range"]
    m.setpoint.setText(f"{(hi + 1000.0) / 1e3:g} kPa")
    m.setpoint.returnPressed.emit()
    assert "outside the controller's range" in m.message.text()
    m.vent.click()
    qtbot.waitUntil(lambda: w.devices.snapshot("pressure").get("setpoint") == 0.0,
                    timeout=10000)
    assert not hasattr(m, "jog_up") or m.jog_up not in m.widgets   # no stage on this rig


def test_overlay_of_several_runs(qtbot, open_window):
    w = open_window("sim-3d")
    pp = w.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("hold", "10 s")
    folders = []
    for rate in ("1e-3 /s", "2e-3 /s", "3e-3 /s"):
        pp.set_param("rate", rate)
        wait_ready(qtbot, w)
        w.run_panel.start_button.click()
        folders.append(str(wait_finished(qtbot, w).folder))
    hp = w.history_panel
    for i in range(hp.runs.topLevelItemCount()):    # select the two earlier runs
        item = hp.runs.topLevelItem(i)
        item.setSelected(item.data(0, QtCore.Qt.ItemDataRole.UserRole) in folders[:2])
    assert sorted(hp.selected_folders()) == sorted(folders[:2])
    hp.overlay_button.click()
    qtbot.waitUntil(lambda: len(w.plots.overlays) == 2, timeout=60000)
    for label, st, curves in w.plots.overlays:
        folder = next(f for f in folders[:2] if label.split()[-1] == Path(f).name)
        assert Path(folder).name in w.plots.title_text("force")
        x, y = curves[0][1].getData()
        run = read_run(folder)
        assert x[0] == 0.0 and y.max() == pytest.approx(run["force"].max())
        assert x[-1] == pytest.approx(run["time"][-1] - run["time"][0], rel=1e-3)
    # the slower the ramp, the longer the run: the overlays differ from the run shown
    assert w.plots.overlays[0][1].column("time").size != len(w.store)
    hp.clear_overlay_button.click()
    assert w.plots.overlays == [] and Path(folders[0]).name not in w.plots.title_text("force")


def test_rig_switch_does_not_wait_for_the_old_rig_to_close(qtbot, open_window):
    import signal

    w = open_window("sim-3d")
    old = w.devices
    os.kill(old.pid, signal.SIGSTOP)            # the old rig cannot close (a hung port)
    try:
        w.set_rig("sim-2d")                     # returns while the old rig still closes
        assert set(w.rig_panel.rows) == {"pressure", "strain"}
        new = w.devices
        assert new is not old and new.pid is None     # waits for the old one, not the GUI
        assert not old.join(0)
    finally:
        os.kill(old.pid, signal.SIGCONT)
    qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                for row in w.rig_panel.rows.values()), timeout=30000)
    assert old.join(0) and old.exitcode == 0    # it closed its devices and ended by itself
    assert new.pid is not None and new.pid != old.pid


def test_column_store_from_recorded_columns():
    rng = np.random.default_rng(5)
    data = {"time": np.arange(1000.0), "force": rng.standard_normal(1000),
            "model_force": rng.standard_normal(1000)}
    store = ColumnStore.from_columns(data, differences={"residual": ("force", "model_force")})
    assert len(store) == 1000 and store.version == 1
    np.testing.assert_array_equal(store.column("force"), data["force"])
    np.testing.assert_array_equal(store.column("residual"), data["force"] - data["model_force"])
    store.append(np.ones((3, 3)))               # still growable after
    assert len(store) == 1003 and store.last("residual") == 0.0
    with pytest.raises(ValueError, match="values"):
        ColumnStore.from_columns({"time": np.arange(3.0), "force": np.arange(2.0)})
    assert len(ColumnStore.from_columns({"time": np.empty(0)})) == 0


def test_stress_plots_draw_the_inverse_models_strain_band(qtbot):
    """Stress control: model_strain ± 2·model_strain_sd in the strain plot, ±2σ around 0 in
    the residual plot; a run recorded before the column existed still shows."""
    from app.gui.plots import LivePlots, derived_columns

    plots = LivePlots()
    qtbot.addWidget(plots)
    plots.resize(1000, 700)
    plots.show()
    names = ["time", "setpoint_pressure", "pressure", "strain", "force", "model_strain",
             "model_strain_sd", "model_force", "model_force_sd", "segment"]
    n = 500
    t = np.arange(n, dtype=float)
    model = 0.05 * np.sin(t / 80.0) ** 2
    sd = 1e-4 * (1 + t / n)
    data = {c: np.zeros(n) for c in names}
    data.update(time=t, strain=model + 3e-5, model_strain=model, model_strain_sd=sd)
    store = ColumnStore.from_columns(data, names, differences=derived_columns("stress", names))
    plots.attach(store, "stress")
    plots.repaint_now()
    _, hi = plots.curve_data("strain", "model ±2σ")
    _, lo = plots.curve_data("strain", "model −2σ")
    assert len(hi) == n                         # few samples: drawn as they are
    np.testing.assert_allclose(hi, 100 * (model + 2 * sd), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lo, 100 * (model - 2 * sd), rtol=1e-12, atol=1e-15)
    _, res_hi = plots.curve_data("residual", "model ±2σ")
    np.testing.assert_allclose(res_hi, 200 * sd, rtol=1e-12)
    assert plots.title_text("strain").count("model ±2σ") == 1   # one legend key per band
    old = [c for c in names if c != "model_strain_sd"]
    assert set(derived_columns("stress", old)) == {"residual"}
    store = ColumnStore.from_columns({c: data[c] for c in old}, old,
                                     differences=derived_columns("stress", old))
    plots.attach(store, "stress")
    assert len(plots.curve_data("strain", "model ±2σ")[1]) == 0
    assert len(plots.curve_data("strain", "SDVES (live)")[1]) == n


# ============================================================================ processes
def test_a_killed_rig_process_is_shown_and_replaced(qtbot, open_window):
    """The rig process dies mid-run (kill -9): the run ends at once as failed with a banner
    and a notification saying the safe state is not confirmed, never a hang; a new rig
    process takes the rig and runs again."""
    import signal

    from app.gui.rig_host import RigProcessDied

    w = open_window("sim-3d")
    start_paced_run(qtbot, w)
    old = w.devices
    os.kill(old.pid, signal.SIGKILL)
    result = wait_finished(qtbot, w)
    assert isinstance(result, RigProcessDied) and "killed by signal 9" in str(result)
    assert "RIG PROCESS LOST" in w.run_panel.banner.text()
    assert "not confirmed" in w.run_panel.banner.text()
    assert w.run_panel.state_label.text().startswith("finished: failed")
    assert any("RIG PROCESS LOST" in box.windowTitle() for box in w.notices)
    assert w.devices is not old and w.run_panel.eta_label.text() == "—"
    qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                for row in w.rig_panel.rows.values()), timeout=30000)
    start_paced_run(qtbot, w)                   # the new rig process runs
    w.stop_button.click()
    assert_stopped_safely(qtbot, w)


def slow_fit(*args, **kwargs):
    """Stands in for the fit in the cancellation test: it never ends by itself."""
    import time

    time.sleep(600)


def test_fit_now_runs_in_a_process_cancelled_when_the_data_shown_change(qtbot, open_window,
                                                                        monkeypatch):
    import app.gui.main_window as main_window

    assert fit_available()
    w = open_window("sim-3d")
    result = run_short_p1(qtbot, w)
    monkeypatch.setattr(main_window, "fit_snapshot", slow_fit)
    w.model_panel.fit_button.click()
    assert f"samples of run {result.folder.name}" in w.model_panel.fit_status.text()
    qtbot.waitUntil(lambda: w.tasks.busy("fit"), timeout=30000)
    w.set_rig("sim-2d")                         # another rig: the fit is not wanted any more
    assert f"fit of run {result.folder.name} cancelled" in w.run_panel.log.toPlainText()
    qtbot.waitUntil(lambda: not w.tasks.busy("fit"), timeout=30000)   # its process ended
    assert w.last_fit is None and w.model_panel.fit_status.text() == ""


def test_cursor_readout_in_the_xy_plot_and_the_preview(qtbot):
    from app.gui.plots import LivePlots, PreviewPlot

    plots = LivePlots()
    qtbot.addWidget(plots)
    n = 1000
    t = 5.0 + 0.01 * np.arange(n)
    strain = 0.03 * np.arange(n) / n
    force = 2.0 * strain ** 2
    store = ColumnStore.from_columns({"time": t, "strain": strain, "force": force,
                                      "model_force": force, "setpoint_strain": strain},
                                     ["time", "strain", "force", "model_force",
                                      "setpoint_strain"])
    plots.attach(store, "strain")
    plots.refresh(force=True)
    i = 700
    text = plots.readout_xy("loop", 100 * strain[i], force[i] + 1e-6)
    assert text.startswith(f"strain {100 * strain[i]:.4g} %, force ")
    assert f"nearest sample: t = {t[i] - t[0]:.4g} s, strain {100 * strain[i]:.4g} %" in text
    with pytest.raises(ValueError, match="not an x–y plot"):
        plots.readout_xy("force", 0.0, 0.0)

    preview = PreviewPlot()
    qtbot.addWidget(preview)
    assert preview.readout_at(1.0) == ""
    times = np.array([0.0, 10.0, 20.0])
    preview.show_setpoint(times, np.array([0.0, 0.02, 0.02]), "strain")
    preview.show_response(times, np.array([0.0, 1.0, 0.5]), "strain")
    assert preview.readout_at(5.0) == "t = 5 s   setpoint 1 %   predicted 500 mN"
    assert preview.readout_at(25.0) == "t = 25 s   setpoint —   predicted —"


def test_dry_run_on_the_twin_runs_in_a_worker_process(qtbot, open_window):
    """The dry run (a fast virtual run) goes to a worker process; its report is the one the
    runner gives for the same twin and live model run here."""
    from app.services.modeling import live_model_for
    from protocols.engine import RunOptions, dry_run
    from rigs import twin_factory

    w = open_window("sim-3d")
    pp = w.protocol_panel
    choose_short_p1(qtbot, w)
    pp.dry_button.click()
    assert pp.dry_label.text() == "dry run on the simulated twin…"
    qtbot.waitUntil(lambda: pp.dry_run_result is not None, timeout=120000)
    assert pp.dry_label.text().startswith("twin: peak force ")
    ref = dry_run(pp.protocol, RunOptions(live_model=live_model_for(w.rig, pp.protocol, None)),
                  twin_factory=twin_factory(w.rig))
    got = pp.dry_run_result
    assert (got.status, got.summary.peak, got.summary.samples) == (
        ref.status, ref.summary.peak, ref.summary.samples)


def test_status_line_is_rewritten_at_most_every_text_interval(open_window):
    """Frames come at REDRAW_HZ; the status line (and the live readings) are rewritten only
    when TEXT_INTERVAL has passed on the window's clock (here a virtual one), and then
    show the newest value."""
    from app.gui.main_window import TEXT_INTERVAL

    w = open_window()
    clock = [w.text_clock() + 10.0]            # after every frame the timer drew
    w.text_clock = lambda: clock[0]
    w.rig_time = 1.0
    w.redraw()
    assert "rig time        1.0 s" in w.status_label.text()
    w.rig_time = 2.0
    clock[0] += 0.5 * TEXT_INTERVAL
    w.redraw()                                   # a frame, too soon for the text
    assert "rig time        1.0 s" in w.status_label.text()
    clock[0] += 0.6 * TEXT_INTERVAL
    w.redraw()
    assert "rig time        2.0 s" in w.status_label.text()


def test_live_models_two_part_band_and_its_inadequacy_flag(qtbot):
    """The residual plot's band is ±2√(sd² + discrepancy_sd²); a run whose live model was
    flagged shows the banner on the model panel (since, flagged, residuals N σ) and marks the
    change point and the flag on the time plots, also when the flag comes with rows
    arriving; another run shown clears them."""
    from app.gui.adequacy_view import AdequacyView
    from app.gui.model_panel import ModelPanel
    from app.gui.plots import LivePlots, derived_columns
    from protocols.live import MODEL_COLUMNS

    plots, panel = LivePlots(), ModelPanel()
    for widget in (plots, panel):
        qtbot.addWidget(widget)
        widget.show()
    view = AdequacyView(plots, panel)
    names = ["time", "setpoint_strain", "setpoint_position", "position", "strain", "force",
             "force_raw", *[c for c, _ in MODEL_COLUMNS["strain"]], "segment"]
    n = 2000
    t = 100.0 + 0.5 * np.arange(n)
    data = {c: np.zeros(n) for c in names}
    adequacy = np.zeros(n)
    adequacy[800:] = np.linspace(0.05, 3.0, n - 800)   # the excursion from row 800 on
    data.update(time=t, strain=0.01 * np.ones(n), force=0.1 * np.ones(n),
                model_force=0.1 * np.ones(n), model_force_sd=1e-4 * np.ones(n),
                model_force_discrepancy_sd=3e-4 * np.ones(n), model_adequacy=adequacy,
                model_misfit_sigma=np.where(adequacy > 0, 4.2, 0.0))
    store = ColumnStore([c for c in names], differences=derived_columns("strain", names))
    plots.attach(store, "strain")
    view.reset()
    block = np.column_stack([data[c] for c in names])
    for a in range(0, n, 250):          # rows arrive as a live run's do
        store.append(block[a:a + 250])
        view.update(store)
    plots.repaint_now()
    _, hi = plots.curve_data("residual", "model ±2σ")
    np.testing.assert_allclose(hi, 2 * np.hypot(1e-4, 3e-4), rtol=1e-12)
    # the band is filled between its edges, under the residual trace
    plots.refresh(force=True)             # as the window's redraw timer does
    fill = plots.band_fills["residual"]
    box = fill.item.path().boundingRect()
    assert box.top() == pytest.approx(-2 * np.hypot(1e-4, 3e-4), rel=1e-9)
    assert box.bottom() == pytest.approx(2 * np.hypot(1e-4, 3e-4), rel=1e-9)
    assert fill.item.brush().color().alpha() > 0 and fill.item.parentItem() is not None
    assert box.left() == 0.0 and box.right() == pytest.approx(t[-1] - t[0])
    residual = next(c for tr, c in plots.curves["residual"] if tr.style == "residual")
    assert fill.item.zValue() < residual.zValue()
    assert all(c.zValue() < residual.zValue()
               for tr, c in plots.curves["residual"] if tr.style == "band")
    first = int(np.argmax(adequacy >= 1.0))
    assert plots.adequacy_marks == (t[800], t[first])
    banner = panel.adequacy_banner
    assert banner.isVisible() and "MODEL INADEQUATE since t = 400 s" in banner.text()
    assert f"flagged at {t[first] - t[0]:.0f} s" in banner.text() and "4.2 σ" in banner.text()
    plain = {**data, "model_adequacy": np.zeros(n)}
    other = ColumnStore.from_columns(plain, names, differences=derived_columns("strain", names))
    plots.attach(other, "strain")
    view.reset()
    view.update(other)
    assert not banner.isVisible() and plots.adequacy_marks is None
