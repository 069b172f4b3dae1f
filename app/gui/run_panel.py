"""Run control: Start, Pause/Resume, Abort; progress with the segment name and the ETA; the
simulation speed of a virtual rig clock; where run folders go; the event log and the
message banner for limit trips and device errors. (The emergency Stop lives in the main
window's toolbar so that it is visible whatever panel is scrolled into view.)
"""
from __future__ import annotations

import math

from PyQt6 import QtCore, QtWidgets

from .dialogs import choose_path
from .run_state import RunModel
from .widgets import ElidedLabel, show_whole, wrap_in_place

__all__ = ["RunPanel", "SPEEDS"]

#: Simulation speeds offered for virtual rig clocks: label → VirtualClock.speed.
SPEEDS: tuple[tuple[str, float], ...] = (("real time", 1.0), ("×10", 10.0), ("×100", 100.0),
                                         ("as fast as possible", math.inf))


class RunPanel(QtWidgets.QGroupBox):
    """Buttons, progress, speed and messages of a run.

    Signals:
        startRequested(), pauseRequested(), resumeRequested(), abortRequested(),
        speedChanged(float): the user's choice (``math.inf`` = as fast as possible).
    """

    startRequested = QtCore.pyqtSignal()
    pauseRequested = QtCore.pyqtSignal()
    resumeRequested = QtCore.pyqtSignal()
    abortRequested = QtCore.pyqtSignal()
    speedChanged = QtCore.pyqtSignal(float)

    def __init__(self, parent=None):
        super().__init__("Run", parent)
        layout = QtWidgets.QVBoxLayout(self)
        buttons = QtWidgets.QHBoxLayout()
        self.start_button = QtWidgets.QPushButton("Start")
        self.start_button.setObjectName("start")
        self.pause_button = QtWidgets.QPushButton("Pause")
        self.pause_button.setToolTip("pause at the end of the current segment (the sensors "
                                     "keep recording)")
        self.abort_button = QtWidgets.QPushButton("Abort")
        self.abort_button.setToolTip("abort now: stage back to the start position, pressure "
                                     "vented; the data are kept")
        for b in (self.start_button, self.pause_button, self.abort_button):
            buttons.addWidget(b)
        layout.addLayout(buttons)
        self.start_button.clicked.connect(self.startRequested.emit)
        self.pause_button.clicked.connect(self._pause_clicked)
        self.abort_button.clicked.connect(self.abortRequested.emit)

        speed_row = QtWidgets.QHBoxLayout()
        speed_row.addWidget(QtWidgets.QLabel("Simulation speed"))
        self.speed = QtWidgets.QComboBox()
        for label, value in SPEEDS:
            self.speed.addItem(label, value)
        self.speed.activated.connect(lambda i: self.speedChanged.emit(self.speed.itemData(i)))
        speed_row.addWidget(self.speed, 1)
        layout.addLayout(speed_row)

        out_row = QtWidgets.QHBoxLayout()
        out_row.addWidget(QtWidgets.QLabel("Run folders in"))
        self.out_dir = QtWidgets.QLineEdit("runs")
        self.out_dir.setToolTip("each run writes <this folder>/<date-time>-<protocol>/")
        self.browse_button = QtWidgets.QPushButton("…")
        self.browse_button.setMaximumWidth(30)
        self.browse_button.setToolTip("choose the folder for run folders (not during a run)")
        self.browse_button.clicked.connect(self._browse)
        out_row.addWidget(self.out_dir, 1)
        out_row.addWidget(self.browse_button)
        layout.addLayout(out_row)

        notes_row = QtWidgets.QHBoxLayout()
        self.sample = QtWidgets.QLineEdit()
        self.sample.setPlaceholderText("sample")
        self.sample.setToolTip("sample name or batch: saved in the run's metadata.json")
        self.operator = QtWidgets.QLineEdit()
        self.operator.setPlaceholderText("operator")
        self.operator.setToolTip("who runs the experiment: saved in the run's metadata.json")
        self.notes = QtWidgets.QLineEdit()
        self.notes.setPlaceholderText("notes")
        self.notes.setToolTip("free notes about this run: saved in the run's metadata.json")
        notes_row.addWidget(self.sample, 1)
        notes_row.addWidget(self.operator, 1)
        notes_row.addWidget(self.notes, 1)
        layout.addLayout(notes_row)

        # long texts (a trip's reason, a fault) are elided or wrapped, whole in the tooltip:
        # no message can widen the dock
        self.state_label = ElidedLabel("idle")
        self.state_label.setStyleSheet("font-weight: bold")
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setFormat("%p %")
        self.segment_label = wrap_in_place(QtWidgets.QLabel("—"))
        self.eta_label = ElidedLabel("—")
        layout.addWidget(self.state_label)
        layout.addWidget(self.progress)
        layout.addWidget(self.segment_label)
        layout.addWidget(self.eta_label)

        self.banner = wrap_in_place(QtWidgets.QLabel())
        #: the run model's banner last shown: shown again only when it changes, so a newer
        #: problem (a rig file refused, a device error) is never covered by an older one
        self._model_banner = ""
        self.banner.setStyleSheet("background: #fde2e6; color: #8a0f24; padding: 6px; "
                                  "border: 1px solid #c81e3c; font-weight: bold")
        self.banner.hide()
        layout.addWidget(self.banner)
        # the last run's summary (the lines `softrig run` prints), until the next run starts
        self.summary = QtWidgets.QPlainTextEdit()
        self.summary.setObjectName("run_summary")
        self.summary.setReadOnly(True)
        self.summary.setLineWrapMode(QtWidgets.QPlainTextEdit.LineWrapMode.WidgetWidth)
        self.summary.setMinimumHeight(40)      # shares the room with the log (1366×768)
        self.summary.setMaximumHeight(150)
        self.summary.hide()
        layout.addWidget(self.summary)
        self.log = QtWidgets.QPlainTextEdit()
        self.log.setReadOnly(True)
        self.log.setMaximumBlockCount(2000)
        self.log.setMinimumHeight(40)
        layout.addWidget(self.log, 1)

        self.paused = False
        self.show_state(RunModel())

    # ------------------------------------------------------------------ state
    def show_state(self, model: RunModel, can_start: bool = False, why_not: str = "") -> None:
        """Show ``model`` (the run state every widget renders from): buttons, state line,
        progress, segment, ETA and banner."""
        active = model.active
        self.start_button.setEnabled(not active and can_start)
        self.start_button.setToolTip("" if can_start or active else why_not)
        self.pause_button.setEnabled(model.name in ("set-up", "running", "pausing", "paused"))
        self.abort_button.setEnabled(active and model.name not in ("aborting", "safe state"))
        for w in (self.out_dir, self.browse_button, self.sample, self.operator, self.notes):
            w.setEnabled(not active)
        self.paused = model.name in ("pausing", "paused")
        self.pause_button.setText("Resume" if self.paused else "Pause")
        self.state_label.setText(model.state_text())
        self.progress.setValue(int(round(1000 * model.fraction)))
        self.segment_label.setText(model.segment_text())
        self.eta_label.setText(model.eta_text())
        if model.banner and model.banner != self._model_banner:
            self.show_banner(model.banner)
        self._model_banner = model.banner

    def notes_metadata(self) -> dict[str, str]:
        """``sample``, ``operator`` and ``notes`` as typed (stripped) for the metadata."""
        return {"sample": self.sample.text().strip(), "operator": self.operator.text().strip(),
                "notes": self.notes.text().strip()}

    def set_speed_available(self, available: bool, speed: float | None = None) -> None:
        """Enable the speed choice for virtual clocks and show ``speed``."""
        self.speed.setEnabled(available)
        self.speed.setToolTip("" if available else "real hardware runs in real time")
        if speed is not None:
            for i in range(self.speed.count()):
                if self.speed.itemData(i) == speed:
                    self.speed.setCurrentIndex(i)

    def select_speed(self, label: str) -> None:
        """Choose a speed by its label (as the user would)."""
        i = self.speed.findText(label)
        if i < 0:
            raise ValueError(f"no speed {label!r}")
        self.speed.setCurrentIndex(i)
        self.speedChanged.emit(self.speed.itemData(i))

    def show_banner(self, text: str) -> None:
        """Show the red message banner (limit trips, device errors, emergency stop): the
        newest message, whole in its tooltip."""
        show_whole(self.banner, text)
        self.banner.show()

    def clear_banner(self) -> None:
        """Hide the banner."""
        self.banner.clear()
        self.banner.setToolTip("")
        self.banner.hide()

    def show_summary(self, lines: list[str]) -> None:
        """Show the run's summary (:func:`app.services.run_summary.summary_lines`), wrapped
        within the dock's width."""
        self.summary.setPlainText("\n".join(lines))
        self.summary.show()

    def clear_summary(self) -> None:
        """Hide the summary (a new run starts, or the rig changes)."""
        self.summary.clear()
        self.summary.hide()

    def add_log(self, text: str) -> None:
        """Append a line to the run log; the log follows new lines unless the user
        scrolled up to read older ones."""
        bar = self.log.verticalScrollBar()
        following = bar is not None and bar.value() >= bar.maximum() - 2
        self.log.appendPlainText(text)
        if bar is not None and following:
            bar.setValue(bar.maximum())

    def clear_log(self) -> None:
        """Empty the log (a new run starts)."""
        self.log.clear()

    def _pause_clicked(self) -> None:
        if self.paused:
            self.resumeRequested.emit()
        else:
            self.pauseRequested.emit()

    def _browse(self) -> None:
        choose_path(self, "directory", "Folder for run folders", self.out_dir.text(),
                    self.out_dir.setText)
