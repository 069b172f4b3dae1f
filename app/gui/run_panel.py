"""Run control: Start, Pause/Resume, Abort; progress with the segment name and the ETA; the
simulation speed of a virtual rig clock; where run folders go; the event log and the
message banner for limit trips and device errors. (The emergency Stop lives in the main
window's toolbar so that it is visible whatever panel is scrolled into view.)
"""
from __future__ import annotations

import math
import time
from collections import deque

from PyQt6 import QtCore, QtWidgets

from .formatting import fmt_duration

__all__ = ["RunPanel", "SPEEDS", "EtaEstimator"]

#: Simulation speeds offered for virtual rig clocks: label → VirtualClock.speed.
SPEEDS: tuple[tuple[str, float], ...] = (("real time", 1.0), ("×10", 10.0), ("×100", 100.0),
                                         ("as fast as possible", math.inf))


class EtaEstimator:
    """Remaining wall time of a run from its progress fractions.

    With a paced clock (real hardware, or a virtual clock at a finite speed) the rig time
    left divided by the speed; at "as fast as possible" the progress rate over the last
    ``window`` s of wall time.
    """

    def __init__(self, duration: float, window: float = 5.0):
        self.duration = float(duration)
        self.window = window
        self._samples: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        """Forget the rate history (after a pause or a speed change)."""
        self._samples.clear()

    def update(self, fraction: float, speed: float, wall: float | None = None) -> float | None:
        """Seconds of wall time left, or None while unknown."""
        wall = time.monotonic() if wall is None else wall
        self._samples.append((wall, fraction))
        while len(self._samples) > 2 and wall - self._samples[0][0] > self.window:
            self._samples.popleft()
        left = max(0.0, 1.0 - fraction) * self.duration
        if math.isfinite(speed):
            return left / speed
        (w0, f0), (w1, f1) = self._samples[0], self._samples[-1]
        if w1 - w0 <= 0 or f1 <= f0:
            return None
        return max(0.0, 1.0 - fraction) * (w1 - w0) / (f1 - f0)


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
        browse = QtWidgets.QPushButton("…")
        browse.setMaximumWidth(30)
        browse.clicked.connect(self._browse)
        out_row.addWidget(self.out_dir, 1)
        out_row.addWidget(browse)
        layout.addLayout(out_row)

        self.state_label = QtWidgets.QLabel("idle")
        self.state_label.setStyleSheet("font-weight: bold")
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setFormat("%p %")
        self.segment_label = QtWidgets.QLabel("—")
        self.segment_label.setWordWrap(True)
        self.eta_label = QtWidgets.QLabel("—")
        layout.addWidget(self.state_label)
        layout.addWidget(self.progress)
        layout.addWidget(self.segment_label)
        layout.addWidget(self.eta_label)

        self.banner = QtWidgets.QLabel()
        self.banner.setWordWrap(True)
        self.banner.setStyleSheet("background: #fde2e6; color: #8a0f24; padding: 6px; "
                                  "border: 1px solid #c81e3c; font-weight: bold")
        self.banner.hide()
        layout.addWidget(self.banner)
        self.log = QtWidgets.QPlainTextEdit()
        self.log.setReadOnly(True)
        self.log.setMaximumBlockCount(2000)
        self.log.setMinimumHeight(80)
        layout.addWidget(self.log, 1)

        self.paused = False
        self.set_state("idle", can_start=False)

    # ------------------------------------------------------------------ state
    def set_state(self, state: str, can_start: bool = False, why_not: str = "") -> None:
        """Buttons for ``state``: "idle", "running", "pausing", "paused", "stopping"."""
        running = state in ("running", "pausing", "paused", "stopping")
        self.start_button.setEnabled(not running and can_start)
        self.start_button.setToolTip("" if can_start or running else why_not)
        self.pause_button.setEnabled(state in ("running", "pausing", "paused"))
        self.abort_button.setEnabled(running and state != "stopping")
        self.out_dir.setEnabled(not running)
        self.paused = state in ("pausing", "paused")
        self.pause_button.setText("Resume" if self.paused else "Pause")
        if state != "idle":
            self.state_label.setText({"running": "running", "pausing": "pausing at the end of "
                                      "the segment…", "paused": "paused",
                                      "stopping": "stopping: going to the safe state…"}[state])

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
        """Show the red message banner (limit trips, device errors, emergency stop)."""
        self.banner.setText(text)
        self.banner.show()

    def clear_banner(self) -> None:
        """Hide the banner."""
        self.banner.clear()
        self.banner.hide()

    def add_log(self, text: str) -> None:
        """Append a line to the run log."""
        self.log.appendPlainText(text)

    def show_progress(self, fraction: float, segment: str, eta: float | None,
                      rig_left: float) -> None:
        """Progress bar, segment name and ETA (wall s) with the rig time left (s)."""
        self.progress.setValue(int(round(1000 * min(max(fraction, 0.0), 1.0))))
        self.segment_label.setText(f"segment: {segment}")
        self.eta_label.setText(f"ETA {fmt_duration(eta)}  (rig time left "
                               f"{fmt_duration(rig_left)})")

    def _pause_clicked(self) -> None:
        if self.paused:
            self.resumeRequested.emit()
        else:
            self.pauseRequested.emit()

    def _browse(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(self, "Folder for run folders",
                                                          self.out_dir.text())
        if path:
            self.out_dir.setText(path)
