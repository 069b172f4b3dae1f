"""The softrig main window: wires the docks (rig, manual control, protocol, run, model,
history), the menus, the rig process and the worker processes, and the live plots.

Processes and threads: the GUI thread only draws and reacts. The rig's devices live in the
rig process (:mod:`app.gui.rig_host`), which builds the rig and does every device call and
every run; it reaches the GUI only through Qt signals. Fits (in a process of their own,
cancelled when the data shown change), run folders, overlays, figures and CSV exports are
computed in worker processes, previews and dry runs on a background thread pool
(:mod:`app.gui.workers`). Every run display
renders from one :class:`~app.gui.run_state.RunModel`. No dialog is modal, and an
application event filter (:class:`~app.gui.stop_guard.StopGuard`) sees a press on EMERGENCY
STOP's place and the stop key (F12) before any menu, drop-down or dialog, so the stop acts
whatever is open. Redraws are throttled by a timer and only happen
when data arrived or the view changed.
"""
from __future__ import annotations

import functools
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PyQt6 import QtCore, QtGui, QtWidgets

from app.services.run_folders import unique_run_folder
from app.services.run_summary import summary_lines
from drivers.clock import VirtualClock
from drivers.rig import RigSettings
from protocols.engine.events import Event, LimitTrip, Paused, Progress, Resumed
from rigs import RigConfigError, RigDescription

from ..services.modeling import (
    LIVE_FIT_MAX_SAMPLES,
    expected_rows,
    fit_snapshot,
    model_overlay,
    model_params_for,
    protocol_of_run,
    recorded_settings,
    reported_ranges,
)
from .adequacy_view import AdequacyView
from .buffers import ColumnStore
from .dialogs import OPEN_DIALOGS, ask, choose_path, notify
from .display_units import CHOICES as UNIT_CHOICES
from .display_units import DisplayUnits
from .export import FIGURE_FORMATS, export_csv, read_runs, save_figure, write_run_png
from .fit_text import display_rms
from .history_panel import HistoryPanel
from .manual_panel import ManualPanel
from .model_panel import ModelPanel, live_fit_settings
from .plots import FIT_COLUMNS, LivePlots, derived_columns
from .processes import start_fork_server
from .protocol_panel import ProtocolPanel
from .queue_panel import QueuePanel
from .queue_run import QueueRun, entry_outcome, entry_spec, queue_state
from .rig_host import HANG_KILL_AFTER, RigHost, RigProcessDied, RigRun, RunSpec, describe
from .rig_panel import RigPanel
from .run_panel import RunPanel
from .run_state import RunModel, stop_outcome_text
from .start_checks import override_record, predicted_problems
from .stop_guard import STOP_KEY_TEXT, StopGuard
from .workers import BackgroundTasks

if TYPE_CHECKING:
    from drivers.rig import Rig
    from protocols import Protocol
    from protocols.engine import RunResult
    from rundata.recorder import RunData

    from ..services.queue import ItemOutcome, QueueItem
    from .rig_process import RigBuildSpec

__all__ = ["MainWindow", "REDRAW_HZ", "POLL_INTERVAL_MS"]

#: redraw timer rate: above the 30 frames/s target so a late tick does not drop below it
REDRAW_HZ = 40
#: the live readings and the status line are numbers to read: rewritten at most this often
#: (s), not every frame (each rewrite relays out and repaints its widgets)
TEXT_INTERVAL = 0.2
POLL_INTERVAL_MS = 500
HISTORY_MAX_ROWS = 400_000  # a longer run folder is shown as its min/max envelope

#: live reading per control mode: rig role → recorded column
_LIVE_READINGS = {"strain": {"stage": "position", "force": "force"},
                  "stress": {"pressure": "pressure", "strain": "strain"}}
_MODEL_COLUMN = {"strain": "model_force", "stress": "model_strain"}


class MainWindow(QtWidgets.QMainWindow):
    """The experiment window (``softrig gui``).

    Args:
        rig: a built-in rig name, a rig .toml path, or a built :class:`drivers.rig.Rig`.
        seed: seed of simulated rigs and runs.
        runs_dir: where run folders are created.
        auto_connect: connect simulated rigs' devices at once (hardware waits for Connect).
        settings: where the window keeps its layout and choices (runs folder, speed, last
            protocol and rig, sample and operator); by default the user's softrig settings.
            ``rig`` and ``runs_dir`` given here win over the saved ones.
    """

    def __init__(self, rig: str | Path | Rig | None = None, seed: int = 0,
                 runs_dir: str | Path | None = None, auto_connect: bool = True,
                 settings: QtCore.QSettings | None = None) -> None:
        super().__init__()
        self.seed = int(seed)
        #: wall time source (s) for durations shown, e.g. how long a fit took
        self.wall = time.monotonic
        #: clock (s) of the live readings' rewrites (:data:`TEXT_INTERVAL`)
        self.text_clock = time.monotonic
        self.auto_connect = auto_connect
        #: the rig shown (what its configuration says; its devices live in the rig process)
        self.rig: RigDescription | None = None
        self._rig_spec: RigBuildSpec | None = None  # what the rig process builds the rig from
        #: the rig process (devices, device jobs, runs)
        self.devices: RigHost | None = None
        self.reported: dict[str, dict] = {}
        self.controller: RigRun | None = None
        #: the queue running (None: none), and the entry of it the controller runs
        self.queue_run: QueueRun | None = None
        self._queue_item: QueueItem | None = None
        self._resting = False                # a queue's rest is going on in the rig process
        #: s: the latest rig time reported (device statuses, run events and data)
        self.rig_time: float | None = None
        self.store: ColumnStore | None = None
        self.store_control = ""          # "strain"/"stress" of the run shown ("" before one)
        self.store_height: float | None = None
        #: the settings of the rig the data shown were taken on (RigSettings)
        self.store_settings = RigSettings()
        self.store_protocol: Protocol | None = None
        self.store_folder: Path | None = None
        self.last_fit: dict | None = None
        #: the run folder whose automatic refit (live-fit worker) is going, if any
        self.live_fit_folder: Path | None = None
        self._fit_run: Path | None = None    # the run the fit going on belongs to
        #: the one source of truth for the run's state; every run display renders from it
        self.run_state = RunModel()
        self.last_result: RunResult | BaseException | None = None
        #: the protocol's name and the result of the run whose summary the Run panel shows
        self.last_summary: tuple[str, RunResult] | None = None
        #: the units forces, pressures and time axes are shown in (View ▸ Units)
        self.units = DisplayUnits()
        self.unit_actions: dict[tuple[str, str], QtGui.QAction] = {}
        self.last_folder: Path | None = None
        #: (kind, rig time, data) of every runner event of the last runs, newest last
        self.event_log: deque[Event] = deque(maxlen=20000)
        self._close_pending = False
        #: the next rig process connects its devices and sends them to the safe state (the
        #: stop was pressed while the last one did not answer)
        self._safe_on_next_host = False
        #: the emergency stop outside a run: each device's read-back text (None: none asked)
        self._stop_outcome: dict[str, str] | None = None
        self._stop_roles: tuple[str, ...] = ()
        #: the non-modal "abort the run and close?" question while it is open
        self.close_question: QtWidgets.QMessageBox | None = None
        #: the non-modal "start against the twin's prediction?" question while it is open
        self.start_question: QtWidgets.QMessageBox | None = None
        self._closed = False
        self._readings_version = -1
        self._text_shown_at = -math.inf      # wall time the readings were last rewritten
        self._fit_store_source: ColumnStore | None = None   # the data the fit going on is of
        start_fork_server()       # before any thread or widget: the children's fork server
        self.tasks = BackgroundTasks(workers=2, parent=self)
        self.tasks.done.connect(self._task_done)
        self.tasks.warm_up()
        self.settings = settings if settings is not None else QtCore.QSettings(
            "softrig", "softrig-gui")
        rig = rig if rig is not None else self.settings.value("rig", "sim-3d")
        if runs_dir is None:        # the last session's, else the data folder's (README)
            from app.services.data_folder import data_folder

            runs_dir = self.settings.value("runs_dir", str(data_folder() / "runs"))
        #: the run folder the File menu acts on (the run shown: last run or from history)
        self.shown_folder: Path | None = None
        #: notifications shown (end of a run, limit trips), newest last
        self.notices: list[QtWidgets.QMessageBox] = []
        #: opens a folder in the desktop's file manager (tests replace it)
        self.open_url = QtGui.QDesktopServices.openUrl
        self._build_ui(runs_dir)
        self.redraw_timer = QtCore.QTimer(self)
        self.redraw_timer.setInterval(int(1000 / REDRAW_HZ))
        self.redraw_timer.timeout.connect(self.redraw)
        self.redraw_timer.start()
        self.poll_timer = QtCore.QTimer(self)
        self.poll_timer.setInterval(POLL_INTERVAL_MS)
        self.poll_timer.timeout.connect(self._poll_devices)
        self.poll_timer.start()
        self.fit_timer = QtCore.QTimer(self)
        self.fit_timer.timeout.connect(lambda: self.fit_now(auto=True))
        self.set_rig(rig)
        self._restore_settings()
        self.set_units(DisplayUnits.load(self.settings))
        self.scan_history()

    # ------------------------------------------------------------------ layout
    def _build_ui(self, runs_dir: str | Path | None) -> None:
        self.setWindowTitle("softrig")
        toolbar = QtWidgets.QToolBar("Safety")
        toolbar.setObjectName("toolbar_safety")
        toolbar.setMovable(False)
        toolbar.setFloatable(False)
        self.addToolBar(QtCore.Qt.ToolBarArea.TopToolBarArea, toolbar)
        self.stop_button = QtWidgets.QPushButton("EMERGENCY STOP")
        self.stop_button.setObjectName("emergency_stop")
        self.stop_button.setMinimumHeight(44)
        self.stop_button.setStyleSheet("QPushButton { background: #c81e3c; color: white; "
                                       "font-weight: bold; font-size: 16px; padding: 4px 24px;}")
        self.stop_button.setToolTip(
            f"{STOP_KEY_TEXT}, from any window of softrig. During a run: abort now and bring "
            "the rig to the safe state (stage stopped and retracted, pressure vented). "
            "Outside a run: stop the stage where it is (a manual move too) and vent the "
            "pressure. Acts on the press, also over an open menu or drop-down.")
        self.stop_button.clicked.connect(self.emergency_stop)   # keyboard activation, tests
        # application-wide: a press on the button's place or the stop key, before any popup
        # or dialog sees it (Esc is left to dialogs: it cancels them)
        self.stop_guard = StopGuard(self.stop_button, self.emergency_stop, parent=self)
        self.stop_guard.install()
        toolbar.addWidget(self.stop_button)
        self.status_label = QtWidgets.QLabel()
        toolbar.addWidget(self.status_label)

        self.rig_panel = RigPanel()
        self.protocol_panel = ProtocolPanel(self.tasks)
        self.run_panel = RunPanel()
        self.run_panel.out_dir.setText(str(runs_dir))
        self.model_panel = ModelPanel()
        self.history_panel = HistoryPanel()
        self.history_panel.runs_dir = str(runs_dir)
        self.queue_panel = QueuePanel()
        self.queue_panel.runs_dir = str(runs_dir)
        self.manual_panel = ManualPanel()
        self.plots = LivePlots()
        #: the live model's inadequacy flag of the data shown (banner and plot marks)
        self.adequacy = AdequacyView(self.plots, self.model_panel)
        self.setCentralWidget(self.plots)
        self.setDockOptions(QtWidgets.QMainWindow.DockOption.AnimatedDocks
                            | QtWidgets.QMainWindow.DockOption.AllowTabbedDocks)
        #: dock name → QDockWidget (moved, hidden and restored by the user; View menu)
        self.docks: dict[str, QtWidgets.QDockWidget] = {}
        left, right = (QtCore.Qt.DockWidgetArea.LeftDockWidgetArea,
                       QtCore.Qt.DockWidgetArea.RightDockWidgetArea)
        for name, title, widget, scroll in (
                ("rig", "Rig", self.rig_panel, False),
                ("manual", "Manual control", self.manual_panel, True),
                ("protocol", "Protocol", self.protocol_panel, True),
                ("run", "Run", self.run_panel, False),
                ("model", "Model", self.model_panel, True),
                ("history", "History", self.history_panel, False),
                ("queue", "Queue", self.queue_panel, True)):
            dock = QtWidgets.QDockWidget(title, self)
            dock.setObjectName(f"dock_{name}")       # saveState needs the names
            widget.setTitle("")                       # the dock's title says it already
            widget.setFlat(True)
            if scroll:                                # long forms scroll; controls never do
                area = QtWidgets.QScrollArea()
                area.setWidgetResizable(True)
                area.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
                area.setWidget(widget)
                dock.setWidget(area)
            else:
                dock.setWidget(widget)
            self.docks[name] = dock
        self._default_layout(left, right)
        self._build_menus()
        self._fit_screen()

        self.rig_panel.rigRequested.connect(self.set_rig)
        self.rig_panel.action.connect(self._device_action)
        self.manual_panel.command.connect(self._manual_command)
        self.protocol_panel.changed.connect(self._update_start)
        self.run_panel.startRequested.connect(self.start_run)
        self.run_panel.pauseRequested.connect(self.pause_run)
        self.run_panel.resumeRequested.connect(self.resume_run)
        self.run_panel.abortRequested.connect(self.abort_run)
        self.run_panel.speedChanged.connect(self.set_speed)
        self.model_panel.presetChanged.connect(self._preset_changed)
        self.model_panel.overlayRequested.connect(self.recompute_overlay)
        self.model_panel.fitRequested.connect(self.fit_now)
        self.model_panel.auto_fit.toggled.connect(self._auto_fit_changed)
        self.model_panel.auto_interval.valueChanged.connect(
            lambda _v: self._auto_fit_changed(self.model_panel.auto_fit.isChecked()))
        self.history_panel.openRequested.connect(self.open_run)
        self.history_panel.rerunRequested.connect(self.rerun)
        self.history_panel.overlayRequested.connect(self.overlay_runs)
        self.history_panel.searchRequested.connect(self.search_history)
        self.queue_panel.addRequested.connect(self.add_to_queue)
        self.queue_panel.gridRequested.connect(self.add_grid_to_queue)
        self.queue_panel.runRequested.connect(self.start_queue)
        self.queue_panel.stopRequested.connect(lambda: self.stop_queue("queue stopped by user"))

    def _default_layout(
            self, left: QtCore.Qt.DockWidgetArea = QtCore.Qt.DockWidgetArea.LeftDockWidgetArea,
            right: QtCore.Qt.DockWidgetArea = QtCore.Qt.DockWidgetArea.RightDockWidgetArea
    ) -> None:
        """Rig (the live readings) over protocol on the left, manual control a tab beside the
        protocol (so the readings stay in view while jogging); run controls on the right with
        model and history as tabs below them; every dock shown. Every action fits a
        1366×768 screen without scrolling (tests/test_gui_layout.py)."""
        d = self.docks
        for dock in d.values():
            dock.setFloating(False)
            dock.show()
        self.addDockWidget(left, d["rig"])
        self.addDockWidget(left, d["protocol"])
        self.splitDockWidget(d["rig"], d["protocol"], QtCore.Qt.Orientation.Vertical)
        self.tabifyDockWidget(d["protocol"], d["manual"])
        d["protocol"].raise_()
        self.addDockWidget(right, d["run"])
        self.addDockWidget(right, d["model"])
        self.splitDockWidget(d["run"], d["model"], QtCore.Qt.Orientation.Vertical)
        self.tabifyDockWidget(d["model"], d["history"])
        self.tabifyDockWidget(d["history"], d["queue"])
        d["model"].raise_()
        # the plots get the room: side docks as narrow as their forms allow
        self.resizeDocks([d["rig"], d["run"]], [400, 330], QtCore.Qt.Orientation.Horizontal)
        self.resizeDocks([d["run"], d["model"]], [300, 430], QtCore.Qt.Orientation.Vertical)

    def _fit_screen(self) -> None:
        """Open at most at the available screen size (1600×1000 when it fits)."""
        screen = self.screen() or QtGui.QGuiApplication.primaryScreen()
        if screen is None:
            self.resize(1600, 1000)
            return
        avail = screen.availableGeometry()
        self.resize(min(1600, avail.width()), min(1000, avail.height()))

    def _build_menus(self) -> None:
        """File, Run and View menus; the run shortcuts (F5 start, F6 pause/resume, F8 abort;
        the emergency stop's key, F12, is watched by :attr:`stop_guard`, application-wide)."""
        bar = self.menuBar()
        file_menu = _add_menu(bar, "&File")
        self.save_figure_action = _add_action(file_menu, "Save figure…", self.save_figure_dialog)
        self.export_csv_action = _add_action(file_menu, "Export CSV…", self.export_csv_dialog)
        self.open_folder_action = _add_action(file_menu, "Open run folder",
                                              self.open_run_folder)
        file_menu.addSeparator()
        _add_action(file_menu, "Quit", self.close,
                    QtGui.QKeySequence(QtGui.QKeySequence.StandardKey.Quit))
        run_menu = _add_menu(bar, "&Run")
        self.start_action = _add_action(run_menu, "Start", self.start_run,
                                        QtGui.QKeySequence("F5"))
        self.pause_action = _add_action(run_menu, "Pause / resume", self.toggle_pause,
                                        QtGui.QKeySequence("F6"))
        self.abort_action = _add_action(run_menu, "Abort",
                                        lambda: self.abort_run("aborted by user"),
                                        QtGui.QKeySequence("F8"))
        _add_action(run_menu, f"EMERGENCY STOP ({STOP_KEY_TEXT})", self.emergency_stop)
        for action in (self.start_action, self.pause_action, self.abort_action):
            # also while a notification or another of the GUI's windows is active
            action.setShortcutContext(QtCore.Qt.ShortcutContext.ApplicationShortcut)
        view = _add_menu(bar, "&View")
        for dock in self.docks.values():
            view.addAction(dock.toggleViewAction())
        view.addSeparator()
        units_menu = _add_menu_in(view, "Units")
        for quantity, title in (("force", "Force"), ("pressure", "Pressure"),
                                ("time", "Time axes")):
            sub = _add_menu_in(units_menu, title)
            group = QtGui.QActionGroup(sub)
            group.setExclusive(True)
            for unit in UNIT_CHOICES[quantity]:
                action = _add_action(sub, "chosen by the span" if unit == "auto" else unit,
                                     functools.partial(self.choose_unit, quantity, unit))
                action.setCheckable(True)
                group.addAction(action)
                self.unit_actions[(quantity, unit)] = action
        view.addSeparator()
        _add_action(view, "Restore default layout", self._default_layout)

    def choose_unit(self, quantity: str, unit: str) -> None:
        """Show ``quantity`` ("force", "pressure", "time") in ``unit`` from now on."""
        self.set_units(replace(self.units, **{quantity: unit}))

    def set_units(self, units: DisplayUnits) -> None:
        """Show every force, pressure and time axis of the window in ``units`` (View ▸
        Units), kept in the settings: the plots, the rig panel's readings, the protocol
        preview and prediction, History and the last run's summary."""
        self.units = units
        units.save(self.settings)
        for (quantity, unit), action in self.unit_actions.items():
            action.setChecked(getattr(units, quantity) == unit)
        self.plots.set_units(units)
        self.protocol_panel.set_units(units)
        self.rig_panel.set_units(units)
        self.history_panel.set_units(units)
        if self.last_summary is not None and not self.run_panel.summary.isHidden():
            name, result = self.last_summary
            self.run_panel.show_summary(summary_lines(
                name, result.status, result.reason, result.summary, result.folder,
                units.force))

    # ------------------------------------------------------------------ settings
    def _restore_settings(self) -> None:
        """Layout, speed, protocol, sample and operator as the user left them."""
        st = self.settings
        geometry, state = st.value("geometry"), st.value("state")
        if geometry is not None:
            self.restoreGeometry(geometry)
            self._fit_screen_keep()
        if state is not None:
            self.restoreState(state)
        speed = st.value("speed")
        if speed is not None and self.run_panel.speed.isEnabled():
            i = self.run_panel.speed.findText(str(speed))
            if i >= 0:
                self.run_panel.select_speed(str(speed))
        protocol = st.value("protocol")
        if isinstance(protocol, str) and self.protocol_panel.chooser.findData(protocol) >= 0:
            proto = self.protocol_panel.protocol
            try:
                self.protocol_panel.choose_standard(protocol)
            except ValueError:
                pass
            if (self.protocol_panel.protocol is None and proto is not None
                    and self.rig is not None):
                self.protocol_panel.set_rig(self.rig)  # not runnable here: the rig's choice
        columns = st.value("history_columns")
        if columns is not None:
            self.history_panel.restore_columns(columns)
        for key in ("sample", "operator"):
            value = st.value(key)
            if isinstance(value, str):
                getattr(self.run_panel, key).setText(value)

    def save_settings(self) -> None:
        """Keep layout and choices for the next start."""
        st = self.settings
        st.setValue("geometry", self.saveGeometry())
        st.setValue("state", self.saveState())
        st.setValue("runs_dir", self.run_panel.out_dir.text())
        st.setValue("speed", self.run_panel.speed.currentText())
        if self.rig is not None:
            st.setValue("rig", self.rig.source)
        data = self.protocol_panel.chooser.currentData()
        if isinstance(data, str) and not data.startswith("external:"):
            st.setValue("protocol", data)
        st.setValue("history_columns", self.history_panel.saved_columns())
        st.setValue("sample", self.run_panel.sample.text())
        st.setValue("operator", self.run_panel.operator.text())
        st.sync()

    def _fit_screen_keep(self) -> None:
        """A restored size never exceeds the available screen."""
        screen = self.screen() or QtGui.QGuiApplication.primaryScreen()
        if screen is not None:
            avail = screen.availableGeometry()
            self.resize(min(self.width(), avail.width()), min(self.height(), avail.height()))

    # ------------------------------------------------------------------ File menu
    def _need_folder(self, what: str) -> Path | None:
        if self.shown_folder is None:
            self._error(f"{what}: no run shown (run a protocol or open one from the history)")
        return self.shown_folder

    def save_figure_dialog(self) -> QtWidgets.QFileDialog | None:
        """File ▸ Save figure…: PNG or SVG of the run shown, from every recorded sample."""
        folder = self._need_folder("save figure")
        if folder is None:
            return None
        return choose_path(self, "save", "Save figure", str(folder / "figure.png"),
                           lambda path: self.save_figure(path), ";;".join(
                               FIGURE_FORMATS.values()), default_suffix="png")

    def save_figure(self, path: str) -> None:
        """Write the figure of the run shown to ``path`` (.png/.svg), in the background."""
        folder = self._need_folder("save figure")
        if folder is not None:
            self.tasks.submit("figure", save_figure, str(folder), str(path), process=True)
            self.run_panel.add_log(f"saving the figure to {path}…")

    def export_csv_dialog(self) -> QtWidgets.QFileDialog | None:
        """File ▸ Export CSV…: every sample of the run shown."""
        folder = self._need_folder("export CSV")
        if folder is None:
            return None
        return choose_path(self, "save", "Export CSV", str(folder / "data.csv"),
                           lambda path: self.export_csv(path), "CSV (*.csv)",
                           default_suffix="csv")

    def export_csv(self, path: str) -> None:
        """Write the run shown as CSV to ``path``, in the background."""
        folder = self._need_folder("export CSV")
        if folder is not None:
            self.tasks.submit("csv", export_csv, str(folder), str(path), process=True)
            self.run_panel.add_log(f"exporting CSV to {path}…")

    def open_run_folder(self) -> None:
        """File ▸ Open run folder: the run shown, in the desktop's file manager."""
        folder = self._need_folder("open run folder")
        if folder is not None:
            self.open_url(QtCore.QUrl.fromLocalFile(str(folder.resolve())))

    def _notify(self, title: str, text: str, warning: bool = False) -> None:
        """A visible, non-modal notification (and the window flashes in the taskbar)."""
        self.notices.append(notify(self, title, text, warning))

    # ------------------------------------------------------------------ rig
    def set_rig(self, spec: str | Path | Rig | RigDescription) -> None:
        """Use another rig (built-in name, .toml path or Rig); only while no run goes. The
        rig is built in its own process (:class:`~app.gui.rig_host.RigHost`): the GUI thread
        only reads the configuration."""
        if self.running or self.queue_run is not None:
            self.run_panel.add_log("the rig cannot change during a run or a queue")
            return
        try:
            rig, build_spec = describe(spec)
        except (ValueError, OSError, RigConfigError) as exc:
            self._error(f"cannot use rig {spec}: {exc}")
            return
        self.rig, self._rig_spec = rig, build_spec
        self.rig_time = None
        self._forget_shown_run(f"rig {rig.name} chosen")
        self._start_host()
        self.rig_panel.set_rig(rig)
        self.manual_panel.set_rig(rig)
        clock = rig.clock
        speed = clock.speed if isinstance(clock, VirtualClock) else None
        self.run_panel.set_speed_available(speed is not None, speed)
        self.protocol_panel.set_rig(rig)
        self.model_panel.set_rig(rig.name, self.run_panel.out_dir.text() or "runs")
        self._cancel_fit(f"rig {rig.name} chosen")
        self._reset_fit()
        self.setWindowTitle(f"softrig — {rig.name}")
        self.run_panel.add_log(f"rig {rig.name}: {', '.join(rig.devices)}")

    def _forget_shown_run(self, why: str) -> None:
        """Another rig: nothing of the run shown stays — plots, run state, banner, the
        folder the File menu acts on, a fit going on."""
        if self.store is None and self.run_state.name == "idle":
            return
        self._cancel_fit(why)
        self.store, self.store_folder, self.shown_folder = None, None, None
        self.store_control, self.store_protocol = "", None
        self.plots.attach(None, self.plots.control or "strain")
        self.adequacy.reset()
        self.run_state.reset()
        self.run_panel.clear_banner()
        self.run_panel.clear_summary()
        self._render_run()

    def _start_host(self) -> None:
        """A rig process for the rig shown; the previous one closes its devices first, on
        its own (the GUI never waits for it)."""
        rig, build_spec = self.rig, self._rig_spec
        assert rig is not None and build_spec is not None     # set_rig sets both
        previous = self.devices
        if previous is not None:
            previous.retire()
        self.reported = {}
        speed = rig.clock.speed if isinstance(rig.clock, VirtualClock) else None
        host = RigHost(build_spec, seed=self.seed, speed=speed, parent=self,
                       after=previous)
        # a late message of a previous rig's process must not reach the new rig's rows
        host.status.connect(
            lambda role, st, h=host: self._device_status(role, st) if h is self.devices
            else None)
        host.failed.connect(
            lambda role, action, msg, h=host: self._device_failed(role, action, msg)
            if h is self.devices else None)
        host.died.connect(lambda msg, h=host: self._host_died(msg) if h is self.devices
                          else None)

        def ending(message: str) -> None:
            if host is self.devices:
                self._error(f"RIG PROCESS ENDING (pid {host.pid}): {message}")

        def silent(quiet: float) -> None:
            if host is self.devices:
                self._host_silent(host, quiet)

        def answers(quiet: float) -> None:
            if host is self.devices:
                self._error(f"the rig process (pid {host.pid}) answers again after "
                            f"{quiet:.1f} s of silence")

        host.ending.connect(ending)
        host.unresponsive.connect(silent)
        host.responsive.connect(answers)
        host.liveFit.connect(self._live_fit_done)
        host.rested.connect(lambda left, h=host: self._rest_done(left) if h is self.devices
                            else None)
        self.devices = host
        host.start()
        if (self.auto_connect and rig.simulated) or self._safe_on_next_host:
            host.submit("connect")
        if self._safe_on_next_host:          # the stop pressed while the last one hung
            self._safe_on_next_host = False
            host.submit("safe")
            self.run_panel.add_log("new rig process: devices connected and sent to the "
                                   "safe state (EMERGENCY STOP)")

    def _host_silent(self, host: RigHost, quiet: float) -> None:
        """The rig process has not answered for ``quiet`` s (its heartbeat stopped): say so,
        with what that means for the rig; it is killed and replaced at HANG_KILL_AFTER."""
        text = (f"RIG PROCESS NOT ANSWERING (pid {host.pid}) for {quiet:.1f} s: its safety "
                f"monitor and the devices' state are unknown. It is killed and replaced if "
                f"silent for {HANG_KILL_AFTER:g} s; EMERGENCY STOP kills it now and sends "
                f"the new one's devices to the safe state.")
        self._error(text)
        self._notify("softrig: RIG PROCESS NOT ANSWERING", text, warning=True)

    def _host_died(self, message: str) -> None:
        """The rig process ended unexpectedly: say so and start a new one (a run going on
        ends through its ``finished``, a queue's rest here)."""
        self._error(message)
        self._rest_done(None, message.splitlines()[0])
        if self.controller is None and not self._closed and self.rig is not None:
            self.run_panel.add_log("starting a new rig process")
            self._start_host()
            self._render_run()

    def _device_action(self, action: str, role: str) -> None:
        if self.running or self.queue_run is not None or self.devices is None:
            return
        self.devices.submit(action, role or None)

    def _manual_command(self, action: str, role: str, value: Any) -> None:
        if self.running or self.queue_run is not None or self.devices is None:
            return  # the panel is disabled during a run; a late click changes nothing
        self.devices.submit(action, role, value)
        self.run_panel.add_log(f"manual: {action} {role}"
                               + (f" {value}" if value is not None else ""))

    def _device_status(self, role: str, st: dict) -> None:
        if st.get("job") == "safe":
            self._stop_read_back(role, st)
        if st.get("time") is not None:
            self.rig_time = float(st["time"])
        self.rig_panel.update_status(role, st)
        self.manual_panel.set_limits(role, st.get("limits") or {})
        if role == "stage":
            self.manual_panel.set_position(st.get("reading"))
        if st.get("connected") and st.get("limits"):
            self.reported[role] = st["limits"]
        elif not st.get("connected"):
            self.reported.pop(role, None)
        if self.rig is not None:
            self.protocol_panel.set_device_ranges(reported_ranges(self.rig.devices,
                                                                  self.reported))

    def _device_failed(self, role: str, action: str, message: str) -> None:
        if action == "poll":
            return  # shown in the device's row
        self.run_panel.add_log(f"{role}: {action} failed: {message}")
        self.run_panel.show_banner(f"{role}: {action} failed — {message}")

    def _poll_devices(self) -> None:
        if self.devices is not None and not self.running and self.devices.pending() == 0:
            self.devices.submit("poll")

    # ------------------------------------------------------------------ run control
    @property
    def running(self) -> bool:
        """True while a run is in progress (until its result came back)."""
        return self.controller is not None

    def _update_start(self) -> None:
        self._render_run()

    def _render_run(self) -> None:
        """Every run display from the one run state (:attr:`run_state`)."""
        ready = self.protocol_panel.ready and self.queue_run is None
        why = self.protocol_panel.error or (
            "" if ready else "a queue is running (Stop queue in the Queue dock)"
            if self.queue_run is not None
            else "computing the twin's prediction (Start checks it)…"
            if self.protocol_panel.prediction_pending
            else "the protocol is not checked against the rig yet")
        self.run_panel.show_state(self.run_state, can_start=ready, why_not=why)

    def _speed(self) -> float:
        clock = getattr(self.rig, "clock", None)
        return clock.speed if isinstance(clock, VirtualClock) else 1.0

    def predicted_problems(self) -> list[str]:
        """The trips and sensor saturations the preview and the dry run on the twin predict
        for the protocol shown (:func:`app.gui.start_checks.predicted_problems`)."""
        pp = self.protocol_panel
        if self.rig is None:
            return []
        measurable = {role: tuple(rep["measurable_range"])
                      for role, rep in self.reported.items() if "measurable_range" in rep}
        return predicted_problems(pp.prediction, pp.dry_run_result, self.rig.limits,
                                  measurable)

    def start_run(self, override: dict | None = None) -> None:
        """Start the protocol shown in the protocol panel (when it is ready) in the rig
        process. When the twin predicts a trip or a saturation (:meth:`predicted_problems`)
        Start is refused on a real rig and asks first on a simulated one; "Yes" starts
        with ``override`` (what was predicted, by whom, when) in the run's metadata. Not
        while a queue runs (its entries start here one after another)."""
        rig, host, proto = self.rig, self.devices, self.protocol_panel.protocol
        if self.queue_run is not None:
            self.run_panel.add_log("a queue is running: Start waits until it ended")
            return
        if (self.running or not self.protocol_panel.ready or rig is None or host is None
                or proto is None):
            return
        problems = self.predicted_problems()
        if problems and (not rig.simulated or override is None
                         or override["predicted"] != problems):
            self._ask_override(problems, rig.simulated)
            return
        out = unique_run_folder(self.run_panel.out_dir.text() or "runs", proto.name)
        self._launch(RunSpec(
            protocol=proto, out_dir=out, seed=self.seed,
            progress_interval=max(proto.duration / 1000.0, 0.05),
            metadata={"protocol_source": proto.source(), "started_from": "softrig gui",
                      "model_choice": self.model_panel.source or "rig default",
                      **self.run_panel.notes_metadata(),
                      **({"override": override} if problems and override else {})},
            model_source=self.model_panel.source, runs_dir=str(out.parent),
            live_fit=live_fit_settings(self.model_panel)))

    def _launch(self, spec: RunSpec) -> None:
        """Start ``spec`` in the rig process and show it (the one start path: Start and each
        run of a queue; the engine's pre-flight runs in the rig process)."""
        from protocols.engine.recording import STRAIN_COLUMNS, STRESS_COLUMNS

        rig, host, proto, out = self.rig, self.devices, spec.protocol, spec.out_dir
        assert rig is not None and host is not None and out is not None   # callers check
        columns = STRAIN_COLUMNS if proto.control == "strain" else STRESS_COLUMNS
        self._set_store(ColumnStore([c for c, _ in columns],
                                    capacity=expected_rows(proto, rig.settings),
                                    differences=derived_columns(proto.control,
                                                                [c for c, _ in columns])),
                        proto.control, proto.height, rig.settings, proto, folder=out)
        self.live_fit_folder = out if spec.live_fit is not None else None
        controller = host.start_run(spec, parent=self)
        controller.runEvent.connect(self._run_event)
        controller.dataReady.connect(self._take_data)
        controller.finished.connect(self._run_finished)
        self.controller = controller
        self.last_folder = out
        self.shown_folder = Path(out)
        self.event_log.clear()
        self.run_state.begin(proto.name, proto.duration, rig.devices, self._speed())
        self.run_panel.clear_banner()
        self.run_panel.clear_summary()
        self.run_panel.clear_log()
        self.run_panel.add_log(f"{QtCore.QTime.currentTime().toString('HH:mm:ss')}  "
                               f"start {proto.name} on {rig.name} → {out}")
        self._set_running_ui(True)
        self._render_run()

    def _ask_override(self, problems: list[str], simulated: bool) -> None:
        """Start pressed against the twin's prediction: refused on a real rig; on a
        simulated one a (non-modal) question whose "Yes" starts with the override recorded."""
        listed = "\n".join(f"• {p}" for p in problems)
        if not simulated:
            self._error("Start refused on a real rig: " + "; ".join(problems)
                        + " — change the protocol (or the rig's limits) first")
            return
        if self.start_question is not None:
            self.start_question.raise_()
            return
        operator = self.run_panel.operator.text().strip()
        asked_for = self.protocol_panel.protocol

        def yes() -> None:
            self.start_question = None
            if self.protocol_panel.protocol is not asked_for:
                self.run_panel.add_log("the protocol changed since the question: not "
                                       "started (press Start again)")
                return
            self.run_panel.add_log("start against the prediction: override recorded")
            self.start_run(override=override_record(problems, operator))

        def gone(*_args: object) -> None:
            self.start_question = None

        self.start_question = ask(
            self, "The twin predicts a trip",
            f"The twin predicts that this run will not go as planned:\n{listed}\n\n"
            "Start anyway on this simulated rig? The override is recorded in the run's "
            "metadata.", yes)
        self.start_question.finished.connect(gone)

    def pause_run(self) -> None:
        """Pause at the next segment boundary (Pause button)."""
        if self.controller is not None:
            self.controller.pause()
            self.run_state.request_pause()
            self._render_run()

    def resume_run(self) -> None:
        """Resume a paused (or pausing) run."""
        if self.controller is not None:
            self.controller.resume()
            self.run_state.request_resume()
            self._render_run()

    def toggle_pause(self) -> None:
        """Pause, or resume when paused (the shortcut)."""
        if self.run_state.name in ("pausing", "paused"):
            self.resume_run()
        else:
            self.pause_run()

    def abort_run(self, reason: str = "aborted by user") -> None:
        """Abort the run: safe state within one block, the data are kept; a queue running
        stops (no entry starts after this one)."""
        if self.queue_run is not None:
            self.queue_run.request_stop()
        if self.controller is not None:
            self.controller.abort(reason)
            self.run_state.request_abort(emergency=reason == "EMERGENCY STOP")
            self._render_run()
            self.run_panel.add_log(f"abort requested: {reason}")

    def emergency_stop(self) -> None:
        """Abort the run at once (safe state within one block), whatever the run's state and
        whatever dialog is open; without a run, bring every device to its safe state in
        the rig process (a queue's rest ends with it). A queue running stops."""
        if self.queue_run is not None:
            self.queue_run.request_stop()
        if self.devices is not None and not self.devices.answering:
            # a hung rig process cannot stop anything: end it; the next one makes it safe
            self._safe_on_next_host = True
            self.run_panel.add_log("EMERGENCY STOP: the rig process does not answer: killed")
            self.devices.kill_hung()
            if self.controller is not None:
                self.run_state.request_abort(emergency=True)
                self._render_run()
        elif self.controller is not None:
            self.abort_run("EMERGENCY STOP")
        elif self.devices is not None and self.rig is not None:
            self.devices.submit("safe")
            self._stop_outcome = {}
            self._stop_roles = tuple(self.rig.devices)
            self.run_panel.show_banner(
                f"EMERGENCY STOP (no run): {self._stop_request_text()} — waiting for the "
                "rig's read-back…")
        self.run_panel.add_log("EMERGENCY STOP pressed")

    def _stop_request_text(self) -> str:
        """What the emergency stop outside a run asks of the rig's devices (no retraction:
        outside a run the stage is stopped where it is)."""
        asked = {"stage": "stage stopped where it is (not retracted)",
                 "pressure": "pressure vented", "force": "force acquisition stopped",
                 "strain": "strain camera stopped"}
        return ", ".join(asked[r] for r in asked if r in self._stop_roles)

    def _stop_read_back(self, role: str, st: dict) -> None:
        """The rig process's read-back after the emergency stop outside a run: the banner
        says exactly what it did, device by device, once every device answered."""
        if role not in self._stop_roles or self._stop_outcome is None:
            return
        self._stop_outcome[role] = stop_outcome_text(role, st)
        done = [self._stop_outcome[r] for r in self._stop_roles if r in self._stop_outcome]
        if len(done) == len(self._stop_roles):
            self.run_panel.show_banner("EMERGENCY STOP (no run): " + "; ".join(done))
            self.run_panel.add_log("EMERGENCY STOP: " + "; ".join(done))
            self._stop_outcome = None

    def set_speed(self, speed: float) -> None:
        """Simulation speed of a virtual rig clock (``math.inf`` = as fast as possible)."""
        clock = self.rig.clock if self.rig is not None else None
        if isinstance(clock, VirtualClock):
            clock.speed = speed
            if self.devices is not None:
                self.devices.set_speed(speed)
            self.run_state.set_speed(speed)
            label = "as fast as possible" if math.isinf(speed) else f"×{speed:g}"
            self.run_panel.add_log(f"simulation speed {label}")

    def _set_running_ui(self, running: bool) -> None:
        running = running or self.queue_run is not None     # between a queue's entries too
        self.rig_panel.set_running(running)
        self.manual_panel.set_running(running)
        self.protocol_panel.setEnabled(not running)
        self.model_panel.set_running(running)
        self.history_panel.set_running(running)

    def dialogs_during_run(self) -> list[tuple[str, object]]:
        """(name, opener) of every dialog the window offers during a run; each opener shows
        its (non-modal) dialog and returns it."""
        def close_question():
            self.close()
            return self.close_question

        return [("close the window", close_question),
                ("save figure", self.save_figure_dialog),
                ("export CSV", self.export_csv_dialog)]

    def dialogs_outside_run(self) -> list[tuple[str, Callable[[], QtWidgets.QDialog]]]:
        """(name, opener) of every dialog the window offers outside a run (e.g. during a
        manual move); each opener shows its (non-modal) dialog and returns it. Save figure
        and Export CSV need a run shown."""
        def newest(opener: Callable[[], object]) -> Callable[[], QtWidgets.QDialog]:
            def show() -> QtWidgets.QDialog:
                opener()
                return OPEN_DIALOGS[-1]
            return show

        out = [("fit file", newest(self.model_panel._choose_file)),
               ("open protocol", newest(self.protocol_panel._open_dialog)),
               ("open rig file", newest(self.rig_panel._open_file)),
               ("folder for run folders", newest(self.run_panel._browse)),
               ("open run folder", newest(self.history_panel._browse)),
               ("load queue", newest(self.queue_panel._open_dialog)),
               ("save queue", newest(self.queue_panel._save_dialog))]
        if self.shown_folder is not None:
            out += [("save figure", newest(self.save_figure_dialog)),
                    ("export CSV", newest(self.export_csv_dialog))]
        return out

    # ------------------------------------------------------------------ run signals
    def _run_event(self, event: Event) -> None:
        self.event_log.append(event)
        line = self.run_state.on_event(event)
        if not isinstance(event, Progress):
            self.run_panel.add_log(line)
        if isinstance(event, Paused | Resumed):
            self.plots.set_pauses(self.run_state.pauses, self.rig_time)
        if isinstance(event, LimitTrip):
            self._notify("softrig: LIMIT TRIPPED", f"{event.message}\n\nThe rig "
                         f"goes to the safe state; the data are kept.", warning=True)
        self._render_run()

    def _take_data(self) -> None:
        if self.controller is None or self.store is None:
            return
        blocks = self.controller.take_blocks()
        if blocks:
            self.store.extend(blocks)
            self.rig_time = self.store.last("time")
            if self.run_state.pauses and self.run_state.pauses[-1][1] is None:
                self.plots.set_pauses(self.run_state.pauses, self.rig_time)  # growing
            self.adequacy.update(self.store)

    def _run_finished(self, result: RunResult | BaseException) -> None:
        controller = self.controller
        self._take_data()
        self.controller = None
        self.last_result = result
        self._set_running_ui(False)
        if isinstance(result, RigProcessDied):
            self.run_state.engine_lost(str(result))
        else:
            self.run_state.thread_ended(result if isinstance(result, BaseException) else None)
        self._render_run()
        if isinstance(result, RigProcessDied):
            self._notify("softrig: RIG PROCESS LOST", str(result), warning=True)
            if not self._closed and self.rig is not None and not self._close_pending:
                self.run_panel.add_log("starting a new rig process")
                self._start_host()
        if isinstance(result, BaseException):
            self.run_panel.add_log(self.run_state.banner)
        else:
            if result.folder is not None:
                self.history_panel.add_run(str(result.folder), result.status,
                                           controller.protocol.name if controller else "",
                                           result.reason)
                # run.png beside the data, as `softrig run` writes it
                self.tasks.submit("runpng", write_run_png, str(result.folder), process=True)
                self.scan_history()               # the run's catalog columns (peak, …)
            name = controller.protocol.name if controller else "the run"
            lines = summary_lines(name, result.status, result.reason, result.summary,
                                  result.folder, self.units.force)
            self.last_summary = (name, result)
            self.run_panel.show_summary(lines)
            if result.folder is not None:         # History describes it, Re-run loads it
                self.history_panel.show_finished(str(result.folder), lines)
            if not self._close_pending:
                self._notify(f"softrig: {name} {result.status}", "\n".join(lines),
                             warning=result.status != "completed")
        self.plots.refresh(force=True)
        self._update_start()
        if self.devices is not None:
            self.devices.submit("poll")
        if self.close_question is not None:  # the run it asked about is over
            self.close_question.close()
            self.close_question = None
        if self._queue_item is not None:
            self._queue_entry_ended(result)
        if self._close_pending:
            self.close()

    # ------------------------------------------------------------------ drawing
    def _set_store(self, store: ColumnStore, control: str, height: float | None,
                   settings: RigSettings, protocol: Protocol | None = None,
                   folder: Path | None = None) -> None:
        """Show ``store`` (its run's control mode, packing height in m, rig settings,
        protocol and folder when known): the plots, overlays and fits then use it."""
        if store is not self.store:
            self._cancel_fit(f"now showing {self._run_name(folder)}")
        self.store, self.store_control = store, control
        self.store_folder = folder  # the run the data shown belong to (fits say so)
        self.store_height, self.store_settings = height, settings
        self.store_protocol = protocol
        self._reset_fit()
        self.plots.attach(store, control)
        self.adequacy.reset()
        self.adequacy.update(store)

    def _reset_fit(self) -> None:
        """Forget the last fit (a new run, another rig, another run from the history): its
        parameters, errors, status line and curves are gone from every display."""
        self.last_fit = None
        self._fit_store_source = None
        self.model_panel.fit_status.clear()
        self.model_panel.fit_status.setToolTip("")
        self.plots.set_fit(None)
        self._show_model_params()

    def redraw(self) -> None:
        """One throttled frame: plots (if anything changed) and, at most every
        :data:`TEXT_INTERVAL`, the live readings and the status line."""
        self.plots.refresh()
        now = self.text_clock()
        if now - self._text_shown_at < TEXT_INTERVAL:
            return
        self._text_shown_at = now
        store = self.store
        if self.running and store is not None and len(store) and \
                store.version != self._readings_version:
            self._readings_version = store.version
            for role, col in _LIVE_READINGS[self.store_control].items():
                self.rig_panel.show_reading(role, store.last(col))
        rig_time = "—" if self.rig_time is None else f"{self.rig_time:10.1f} s"
        text = (f"   rig time {rig_time}   "
                f"{len(store) if store is not None else 0} samples shown")
        if text != self.status_label.text():
            self.status_label.setText(text)

    # ------------------------------------------------------------------ model
    def _preset_changed(self, preset: str | None) -> None:
        self.protocol_panel.set_model_preset(preset)
        self._show_model_params()

    def _show_model_params(self) -> None:
        proto = self.protocol_panel.protocol
        preset = self.model_panel.preset
        if self.rig is None:
            return
        try:
            if proto is None and not preset:
                spec = self.rig.settings.sim.params if self.rig.settings.sim else None
                if not isinstance(spec, str):
                    return
                preset = spec
            params = model_params_for(self.rig.settings, proto, preset)
        except (KeyError, ValueError, TypeError) as exc:
            self.model_panel.source_label.setText(f"no model: {exc}")
            return
        self.model_panel.show_params(params, self.model_panel.describe_choice())

    def recompute_overlay(self) -> None:
        """Overlay the chosen parameter set on the run shown (finished or from history)."""
        store = self.store
        if self.running or store is None or not len(store):
            self.run_panel.add_log("overlay: no finished run shown")
            return
        preset = self.model_panel.preset
        proto = self.protocol_panel.protocol
        try:
            params = model_params_for(self.store_settings, proto, preset)
        except (KeyError, ValueError) as exc:
            self._error(f"overlay: {exc}")
            return
        data = {c: store.column(c) for c in ("time", "strain", "force")}
        self._overlay_store = store
        self.tasks.submit("overlay", model_overlay, data, self.store_control, params,
                          self.store_height, self.store_settings, process=True)
        self.run_panel.add_log(f"overlay with {preset or 'the rig default'}…")

    # ------------------------------------------------------------------ live fit
    def _auto_fit_changed(self, on: bool) -> None:
        if on and self.model_panel.fitting:
            self.fit_timer.start(1000 * self.model_panel.auto_interval.value())
        else:
            self.fit_timer.stop()

    def fit_now(self, auto: bool = False) -> bool:
        """Fit SDVES to the data shown in a process of its own (also during a run, on a
        snapshot); False when no fit was started (no fitting module, too few data, an
        automatic refit while a fit is still going). "Fit now" supersedes a fit going on:
        that one is cancelled."""
        store = self.store
        if auto and self.live_fit_folder is not None:  # the live-fit worker fits: its records
            n = self.model_panel.load_live_fits(self.live_fit_folder)
            self.model_panel.fit_status.setText(f"live fit in a worker process: {n} fit(s) of "
                                                f"run {self.live_fit_folder.name}")
            return False
        if not self.model_panel.fitting or store is None or len(store) < 20:
            if not auto:
                self.run_panel.add_log("fit: no data to fit")
            return False
        if self.tasks.busy("fit"):
            if auto:
                return False
            self.tasks.cancel("fit")
        try:
            start = model_params_for(self.store_settings, self.store_protocol,
                                     self.model_panel.preset)
        except (KeyError, ValueError, TypeError) as exc:
            self._error(f"fit: no starting parameters: {exc}")
            return False
        cols = ["time", "strain", "force", "segment"] + (
            ["pressure"] if self.store_control == "stress" else [])
        # the samples the fit uses, strided here as fit_snapshot would: only those go to the
        # worker process and come back with the overlay (the model is exact on any grid)
        stride = max(1, math.ceil(len(store) / LIVE_FIT_MAX_SAMPLES))
        data = {c: store.column(c)[::stride].copy() for c in cols if store.has(c)}
        self._fit_snapshot, self._fit_stride = data, stride
        proto = self.store_protocol
        flags = (np.array([s.history_only for s in proto.steps]) if proto is not None
                 else None)
        self._fit_store_source = store
        self._fit_run = self.store_folder
        self._fit_started = self.wall()
        self.tasks.submit("fit", fit_snapshot, data, self.store_control, start,
                          self.store_height, self.store_settings, flags,
                          self.model_panel.hold_tau_w.isChecked(), cancellable=True)
        self.model_panel.fit_status.setText(f"fitting {len(store)} samples of "
                                            f"{self._run_name(self.store_folder)}…")
        return True

    @staticmethod
    def _run_name(folder: str | Path | None) -> str:
        """"run NAME" of a run folder (or "the data shown" without one)."""
        return f"run {Path(folder).name}" if folder is not None else "the data shown"

    def _cancel_fit(self, why: str) -> None:
        """End a fit going on (its data are no longer shown) and say so in the fit panel."""
        if self.tasks.busy("fit") and self.tasks.cancel("fit"):
            self.run_panel.add_log(f"fit of {self._run_name(self._fit_run)} cancelled: {why}")

    def _fit_done(self, out: dict) -> None:
        control = self.store_control
        names, diffs = FIT_COLUMNS[control]
        out = dict(out, stride=self._fit_stride * out["stride"])
        snap = self._fit_snapshot
        cols = {c: snap[c] for c in names if c != names[-1]}
        cols[names[-1]] = out["overlay"]
        self.last_fit = out
        self.plots.set_fit(ColumnStore.from_columns(cols, names, differences=diffs))
        measured = names[2]                     # force (strain control) or strain (stress)
        rms = display_rms(cols[measured], out["overlay"], control)
        if rms[1] == "N":                       # in the force unit chosen
            rms = (rms[0] * self.units.factor("N"), self.units.shown("N"))
        seconds = self.wall() - self._fit_started
        self.model_panel.show_fit(out, run=self._fit_run, seconds=seconds, rms=rms)
        self.run_panel.add_log(f"fit: RMS {rms[0]:.3g} {rms[1]} over {out['samples']} "
                               f"samples in {seconds:.1f} s")

    # ------------------------------------------------------------------ queue
    def add_to_queue(self) -> None:
        """Add the protocol panel's protocol (its settings as the panel has them) to the
        queue, with the run panel's sample, operator and notes; why it cannot be added is
        shown in the queue panel."""
        try:
            source, settings = self.protocol_panel.queue_source()
        except ValueError as exc:
            self.queue_panel.show_problem(str(exc))
            return
        entry: dict[str, Any] = {"protocol": source}
        if settings:
            entry["set"] = settings
        entry.update({k: v for k, v in self.run_panel.notes_metadata().items() if v})
        self.queue_panel.add_entry(entry)

    def add_grid_to_queue(self, axes: list[str], rest: str) -> None:
        """Add the protocol panel's protocol over a grid of settings to the queue, as
        ``softrig queue build`` makes one (:func:`app.services.queue.grid_runs`; ``axes``
        ``key=v1,v2,…`` lines read as its ``--vary``): one run per combination, the panel's
        other changed settings fixed (a varied parameter's field is not), a rest of
        ``rest`` between runs ("": none), the run panel's sample, operator and notes on
        each. Problems are shown in the queue panel."""
        from app.services.queue import grid_runs
        from app.services.sweep import parse_axis

        try:
            if not axes:
                raise ValueError("grid: give at least one line key=value,value,…")
            source, settings = self.protocol_panel.queue_source()
            grid = [parse_axis(line, "grid") for line in axes]
            varied = {key for key, _ in grid}
            runs = grid_runs(source, grid, {k: v for k, v in settings.items()
                                            if k not in varied}, rest or None,
                             option="grid", fixed_option="the protocol panel")
        except ValueError as exc:
            self.queue_panel.show_problem(str(exc))
            return
        notes = {k: v for k, v in self.run_panel.notes_metadata().items() if v}
        self.queue_panel.add_entries([{**run, **notes} if "protocol" in run else run
                                      for run in runs])

    def start_queue(self) -> None:
        """Run the queue panel's queue on this rig: saved first (its file is the queue's
        truth, its state file beside it), then its entries not completed yet, one after
        another, each run through the one start path (:meth:`_launch`). A state saved
        before (by the GUI or ``softrig queue``) is continued, never repeating a completed
        run; a state of another rig is refused. Problems are shown in the queue panel."""
        from app.services.queue import QueueError, pending, state_path

        qp = self.queue_panel
        if self.running or self.queue_run is not None or self.rig is None:
            qp.show_problem("the queue starts when no run is going on")
            return
        if qp.path is None:
            qp.show_problem("save the queue first (Save…): its state is kept beside the file")
            return
        if not qp.saved and not qp.save(qp.path):
            return
        queue = qp.queue
        assert queue is not None                 # saved: it checked
        spath = state_path(queue.path)
        try:
            state = queue_state(queue, self.rig)
        except QueueError as exc:
            qp.show_problem(str(exc))
            return
        todo = pending(queue, state)
        if not todo:
            qp.status.setPlainText(f"nothing to do: every entry of {queue.path.name} "
                                   f"completed (state {spath})")
            return
        done_before = len(queue.items) - len(todo)
        qp.show_problem("")
        qp.status.setPlainText(f"queue {queue.path.name} on {self.rig.name}: "
                               f"{len(todo)} entries to run"
                               + (f", {done_before} completed earlier" if done_before else "")
                               + f"; state in {spath}")
        run = QueueRun(queue, state, parent=self)
        queued = QtCore.Qt.ConnectionType.QueuedConnection     # emitted on the queue's thread
        run.entryRequested.connect(self._queue_entry, queued)
        run.ended.connect(self._queue_ended, queued)
        self.queue_run = run
        qp.set_running(True)
        self._set_running_ui(True)
        self._render_run()
        run.start()

    def stop_queue(self, reason: str) -> None:
        """Stop the queue: the run going on is aborted (safe state), a rest ended, no entry
        starts after it."""
        run = self.queue_run
        if run is None:
            return
        run.request_stop()
        if self.controller is not None:
            self.abort_run(reason)
        elif self.devices is not None and run.current is not None:   # a rest: ended
            has_stage = self.rig is not None and "stage" in self.rig.devices
            if has_stage:
                self.devices.submit("stop", "stage")
            else:
                self.devices.submit("safe")
        self.queue_panel.status.appendPlainText(f"stopping: {reason}")

    def _queue_entry(self, item: QueueItem) -> None:
        """Start one entry of the queue running (its thread waits for the outcome)."""
        from app.services.queue import ItemOutcome

        run = self.queue_run
        if run is None:
            return
        where = f"[{item.index + 1}/{len(run.queue.items)}] {item.describe()}"
        self.queue_panel.status.appendPlainText(f"{where}…")
        if run.stop_requested:
            run.finish(ItemOutcome("aborted", "the queue was stopped", interrupted=True))
        elif item.kind == "rest":
            self._rest(item)
        else:
            self._start_entry(item)

    def _rest(self, item: QueueItem) -> None:
        """A rest in the rig process (nothing moves, the rig clock runs); it ends in
        :meth:`_rest_done`, or as failed when the rig process dies (:meth:`_host_died`)."""
        from app.services.queue import ItemOutcome

        run = self.queue_run
        assert run is not None
        if self.devices is None:
            run.finish(ItemOutcome("failed", "no rig process"))
            return
        self._resting = True
        self.devices.submit("rest", None, item.rest)

    def _rest_done(self, left: float | None, why: str = "") -> None:
        """The queue's rest ended: waited in full (``left`` 0), stopped with ``left`` s to
        go, or (None) the rig process died, ``why``."""
        from app.services.queue import ItemOutcome

        run = self.queue_run
        if not self._resting or run is None:
            return
        self._resting = False
        if left is None:
            run.finish(ItemOutcome("failed", f"rest: {why}", interrupted=True))
        elif left > 0:
            run.finish(ItemOutcome("aborted", f"rest interrupted with {left:.0f} s left",
                                   interrupted=True))
        else:
            run.finish(ItemOutcome("completed"))

    def _start_entry(self, item: QueueItem) -> None:
        """A run of the queue through :meth:`_launch`, its folder named in the state before
        it starts (as ``softrig queue`` does)."""
        import protocols
        from app.services.queue import ItemOutcome, mark_folder

        run, rig = self.queue_run, self.rig
        assert run is not None and item.protocol is not None
        if rig is None or self.devices is None:
            run.finish(ItemOutcome("refused", "no rig"))
            return
        try:
            proto = protocols.load_protocol(item.protocol, dict(item.settings))
        except ValueError as exc:
            run.finish(ItemOutcome("refused", str(exc)))
            return
        runs_dir = self.run_panel.out_dir.text() or "runs"
        out = unique_run_folder(runs_dir, proto.name).absolute()
        mark_folder(run.state, item, str(out))
        hold = (bool(self.model_panel.hold_tau_w.isChecked()) if self.model_panel.fitting
                else None)
        self._queue_item = item
        self._launch(entry_spec(item, run.queue, proto, out, seed=self.seed,
                                runs_dir=runs_dir, live_fit_hold=hold))

    def _queue_entry_ended(self, result: RunResult | BaseException) -> None:
        """The queue's run ended: its outcome (:func:`entry_outcome`) to the queue's
        thread."""
        item, run = self._queue_item, self.queue_run
        self._queue_item = None
        if run is None or item is None:
            return
        run.finish(entry_outcome(result, run.state.items[item.index].folder,
                                 run.stop_requested))

    def _queue_ended(self, done: list[tuple[QueueItem, ItemOutcome]], error: str) -> None:
        """The queue completed or stopped: say how, in the queue panel and a notice."""
        run = self.queue_run
        self.queue_run = None
        self.queue_panel.set_running(False)
        self._set_running_ui(self.running)
        self._render_run()
        if run is None:
            return
        if error:
            self.queue_panel.show_problem(error)
            return
        lines = [f"[{r.index}] {r.describe}: {r.status}"
                 + (f" ({r.reason})" if r.reason else "") for r in run.state.items]
        stopped = run.state.stopped
        verdict = (f"queue stopped: {stopped}" if stopped
                   else f"queue completed: {len(done)} entries")
        self.queue_panel.status.setPlainText("\n".join([verdict, *lines]))
        self.run_panel.add_log(verdict)
        self._notify(f"softrig: {verdict}", "\n".join(lines), warning=bool(stopped))

    # ------------------------------------------------------------------ history
    def scan_history(self) -> None:
        """List the runs the run catalog of the runs folder holds (brought up to date, in
        the background)."""
        from app.services.catalog import list_runs

        self.tasks.submit("scan", list_runs, self.run_panel.out_dir.text() or "runs")

    def search_history(self, text: str) -> None:
        """Filter the history by a search of the run catalog (in the background)."""
        from app.services.catalog import search_runs

        if not text:
            self.history_panel.filter_runs(None)
            return
        self.tasks.submit("search", search_runs, self.run_panel.out_dir.text() or "runs", text)

    def open_run(self, folder: str) -> None:
        """Read a run folder in the background and show it (not during a run)."""
        if self.running:
            self.run_panel.add_log("a run folder can be opened after the run")
            return
        from functools import partial

        from rundata.recorder import read_run

        self.tasks.submit("history", partial(read_run, max_rows=HISTORY_MAX_ROWS), folder,
                          process=True)
        self.run_panel.add_log(f"opening {folder}…")

    def show_run(self, run: RunData) -> None:
        """Plot a run folder read back (RunData)."""
        meta = run.metadata
        proto = meta.get("protocol", {})
        control = proto.get("control") or ("strain" if "setpoint_strain" in run.data
                                           else "stress")
        store = ColumnStore.from_columns(run.data, list(run.data),
                                         differences=derived_columns(control, run.data))
        settings = recorded_settings(meta, self.rig.settings if self.rig else RigSettings())
        try:
            recorded = protocol_of_run(meta)
        except (ValueError, KeyError, TypeError):
            recorded = None  # shown all the same; fits then use every sample
        self._set_store(store, control, proto.get("height"), settings, recorded,
                        folder=run.folder)
        self.shown_folder = Path(run.folder)
        self.history_panel.show_run(run)
        self.model_panel.load_live_fits(run.folder)
        self.run_panel.add_log(f"showing {run.folder} ({run.status}, {len(store)} samples)")

    def overlay_runs(self, folders: list[str]) -> None:
        """Overlay other run folders on the run shown (read in the background); an empty
        list removes the overlays."""
        if not folders:
            self.plots.set_overlays([])
            return
        self.tasks.submit("overlays", read_runs, list(folders), process=True)
        self.run_panel.add_log(f"overlaying {len(folders)} run(s)…")

    def _show_overlays(self, runs: list) -> None:
        control = self.store_control
        shown, skipped = [], []
        for run in runs:
            ctl = run.metadata.get("protocol", {}).get("control") or (
                "strain" if "setpoint_strain" in run.data else "stress")
            if ctl != control or not run.data:
                skipped.append(Path(run.folder).name)
                continue
            label = f"{run.metadata.get('protocol', {}).get('name', '?')} {Path(run.folder).name}"
            shown.append((label, ColumnStore.from_columns(run.data, list(run.data))))
        self.plots.set_overlays(shown)
        if skipped:
            self.run_panel.add_log(f"not overlaid (another control mode, or empty): "
                                   f"{', '.join(skipped)}")

    def rerun(self, folder: str) -> None:
        """Load the protocol a run recorded into the protocol panel (from its metadata.json:
        the data are not read again)."""
        from rundata.runfile import load_metadata

        try:
            metadata, _ = load_metadata(Path(folder) / "metadata.json")
            proto = protocol_of_run(metadata)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self._error(f"cannot re-run {folder}: {exc}")
            return
        self.protocol_panel.set_external(proto, f"re-run: {proto.name} ({Path(folder).name})")
        self.run_panel.add_log(f"protocol of {folder} loaded: check the preview, then Start")

    # ------------------------------------------------------------------ background results
    def _task_done(self, kind: str, tag: int, result: Any, error: BaseException | None
                   ) -> None:
        if kind == "fit":
            if not self.tasks.is_current(kind, tag):
                return                  # cancelled or superseded: not the data shown
            if error is not None:
                self.model_panel.fit_status.setText(
                    f"fit failed: {type(error).__name__}: {error}")
            elif getattr(self, "_fit_store_source", None) is self.store:
                self._fit_done(result)
        elif kind == "overlays":
            if error is not None:
                self._error(f"cannot overlay: {type(error).__name__}: {error}")
            elif self.store_control is not None:
                self._show_overlays(result)
        elif kind in ("figure", "csv", "runpng"):
            what = {"figure": "figure", "csv": "CSV", "runpng": "run.png"}[kind]
            if error is not None:
                self._error(f"{what} not written: {type(error).__name__}: {error}")
            else:
                self.run_panel.add_log(f"{what} written: {result}")
        elif kind == "scan":
            if error is not None:
                self.run_panel.add_log(f"cannot list the runs folder: {error}")
            else:
                self.history_panel.list_runs(result)
        elif kind == "search":
            if error is not None:
                self.history_panel.info.setPlainText(f"search: {error}")
            elif self.tasks.is_current(kind, tag):
                self.history_panel.filter_runs(result)
        elif kind == "history":
            if error is not None:
                self._error(f"cannot open the run folder: {error}")
            elif not self.running:
                self.show_run(result)
        elif kind == "overlay":
            if error is not None:
                self._error(f"overlay failed: {type(error).__name__}: {error}")
            elif (getattr(self, "_overlay_store", None) is self.store and not self.running
                  and (store := self.store) is not None):
                store.replace_column(_MODEL_COLUMN[self.store_control], np.asarray(result))
                self.plots.attach(store, self.store_control)
                self.run_panel.add_log("overlay updated")

    def _live_fit_done(self, folder: Path) -> None:
        """The last automatic refit of a run is written: show its records (when that run is
        still the one shown)."""
        if self.live_fit_folder == folder:
            self.live_fit_folder = None
        if self.store_folder is not None and Path(self.store_folder) == Path(folder):
            n = self.model_panel.load_live_fits(folder)
            self.model_panel.fit_status.setText(f"live fit: {n} fit(s) of run {folder.name} "
                                                "(worker process)")

    def _error(self, message: str) -> None:
        self.run_panel.show_banner(message)
        self.run_panel.add_log(message)

    # ------------------------------------------------------------------ closing
    def save_screenshot(self, path: str | Path) -> Path:
        """Write the window as a PNG (works offscreen)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.grab().save(str(path), "PNG"):
            raise OSError(f"could not write {path}")
        return path

    def _close_confirmed(self) -> None:
        """"Yes" in the close question: abort, then close once the safe state is reached."""
        self.close_question = None
        if self.controller is not None and not self._close_pending:
            self._close_pending = True
            self.abort_run("window closed during the run")
        elif self.controller is None:
            self.close()

    def _close_question_gone(self, *_args: object) -> None:
        self.close_question = None

    def closeEvent(self, event: QtGui.QCloseEvent | None) -> None:
        """During a run: ask (a non-modal question: the window, EMERGENCY STOP included,
        keeps working meanwhile), then abort and close once the engine reached the safe
        state. Otherwise stop the workers and close the devices in the rig process."""
        if event is None:                # Qt always passes one (the stub allows None)
            return
        if self.controller is not None:
            event.ignore()
            if self._close_pending:
                return
            if self.close_question is None:
                self.close_question = ask(
                    self, "A run is in progress",
                    "Abort the run and close? The rig goes to the safe state and the data "
                    "recorded so far are kept in the run folder.", self._close_confirmed)
                self.close_question.finished.connect(self._close_question_gone)
            else:
                self.close_question.raise_()
            return
        self.save_settings()
        self.shutdown()
        event.accept()

    def shutdown(self) -> None:
        """Stop timers and workers, close the devices (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.stop_guard.remove()
        self.redraw_timer.stop()
        self.poll_timer.stop()
        self.fit_timer.stop()
        self.protocol_panel.stop_timers()
        self.tasks.shutdown(wait=False)
        if self.queue_run is not None:          # its entry ends with the rig process
            from app.services.queue import ItemOutcome

            self.queue_run.cancel(ItemOutcome("aborted", "the window closed",
                                              interrupted=True))
            self.queue_run.wait(10.0)           # its state saved before the process ends
        if self.devices is not None:
            self.devices.shutdown(close_devices=True, timeout=10.0)


def _add_menu(bar: QtWidgets.QMenuBar | None, title: str) -> QtWidgets.QMenu:
    """A menu of the window's menu bar (Qt always makes both; its stub allows None)."""
    menu = bar.addMenu(title) if bar is not None else None
    if menu is None:
        raise RuntimeError(f"Qt made no {title!r} menu")
    return menu


def _add_menu_in(menu: QtWidgets.QMenu, title: str) -> QtWidgets.QMenu:
    """A sub-menu of ``menu`` (its stub allows None)."""
    sub = menu.addMenu(title)
    if sub is None:
        raise RuntimeError(f"Qt made no {title!r} menu")
    return sub


def _add_action(menu: QtWidgets.QMenu, text: str, slot: Callable[[], object],
                shortcut: QtGui.QKeySequence | None = None) -> QtGui.QAction:
    """An action of ``menu`` calling ``slot()`` (with ``shortcut`` if given)."""
    action = QtGui.QAction(text, menu)
    if shortcut is not None:
        action.setShortcut(shortcut)
    action.triggered.connect(lambda _checked=False: slot())
    menu.addAction(action)
    return action
