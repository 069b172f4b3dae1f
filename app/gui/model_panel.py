"""The model panel: the SDVES parameter set used for the live overlay and the preview (the
rig's default, one of the paper's Table II sets with its provenance, a recent fit of this rig,
or a fit file), the parameters shown with their units (and standard errors once a fit gave
them), the overlay of another set on the run shown, the live fit controls, and the traces of
the fitted parameters with their error bars over the run (each fit says which run and which
data it belongs to).

Fitting uses ``models.fit.fit_model`` (off the GUI thread, see the main window); without
that module the "Fit now" and automatic refit controls are disabled with the tooltip
"fitting not available".
"""
from __future__ import annotations

import importlib.util
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyqtgraph as pg
from PyQt6 import QtCore, QtGui, QtWidgets

import models

from ..services.live_fit import LiveFitSettings
from ..services.model_source import recent_fits
from .dialogs import choose_path
from .fit_text import fit_source_text, stderr_undetermined
from .widgets import ERROR_COLOUR

__all__ = ["ModelPanel", "fit_available", "PARAM_ROWS"]

#: (field, label, unit shown, factor from SI)
PARAM_ROWS = (("a", "a", "", 1.0), ("k", "k_N", "N/m^a", 1.0), ("c", "c_N", "N·s/m", 1.0),
              ("tau", "τ", "s", 1.0), ("w", "w", "", 1.0), ("b", "b", "", 1.0),
              ("u_c", "u_c", "mm", 1e3))

FIT_UNAVAILABLE = "fitting not available"


def fit_available() -> bool:
    """True when the fitting module (``models.fit`` with ``fit_model``) is installed."""
    try:
        if importlib.util.find_spec("models.fit") is None:
            return False
    except (ImportError, ValueError):
        return False
    module = importlib.import_module("models.fit")
    return hasattr(module, "fit_model")


class ModelPanel(QtWidgets.QGroupBox):
    """Parameter set choice and display, overlay and fit controls.

    Signals:
        presetChanged(object): the model source — a Table II set name, a fit.json path — or
            None for the rig's default model.
        overlayRequested(): recompute the overlay of the shown (finished) run with the set.
        fitRequested(): "Fit now" (only emitted when fitting is available).
    """

    presetChanged = QtCore.pyqtSignal(object)
    overlayRequested = QtCore.pyqtSignal()
    fitRequested = QtCore.pyqtSignal()

    def __init__(self, parent=None):
        super().__init__("Model (SDVES)", parent)
        layout = QtWidgets.QVBoxLayout(self)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("Parameter set"))
        self.preset_box = QtWidgets.QComboBox()
        self.preset_box.addItem("rig default", None)
        for name, info in models.PRESET_INFO.items():
            label = f"Table II {name}" + (" ⚠ suspect" if info.suspect else "")
            self.preset_box.addItem(label, name)
            self.preset_box.setItemData(self.preset_box.count() - 1, info.describe(),
                                        QtCore.Qt.ItemDataRole.ToolTipRole)
        self._n_fixed_items = self.preset_box.count()
        self.preset_box.setToolTip("the set used by the live overlay of the next run, the "
                                   "preview, and as the starting point of a fit: rig default, "
                                   "a Table II set, a recent fit of this rig or a fit file")
        self.preset_box.activated.connect(
            lambda i: self.presetChanged.emit(self.preset_box.itemData(i)))
        row.addWidget(self.preset_box, 1)
        layout.addLayout(row)
        # the actions first, so they stay in view on a small screen (tests/test_gui_layout.py)
        actions = QtWidgets.QHBoxLayout()
        self.fit_button = QtWidgets.QPushButton("Fit now")
        self.fit_button.setToolTip("fit SDVES to the run shown (in a worker process)")
        self.fit_button.clicked.connect(self.fitRequested.emit)
        self.file_button = QtWidgets.QPushButton("Fit file…")
        self.file_button.setToolTip("use the SDVES fit of a fit.json (softrig fit)")
        self.file_button.clicked.connect(self._choose_file)
        self.overlay_button = QtWidgets.QPushButton("Overlay")
        self.overlay_button.setToolTip("overlay this parameter set on the run shown")
        self.overlay_button.clicked.connect(self.overlayRequested.emit)
        for button in (self.fit_button, self.file_button, self.overlay_button):
            actions.addWidget(button)
        actions.addStretch(1)
        layout.addLayout(actions)

        self.source_label = QtWidgets.QLabel()
        self.source_label.setWordWrap(True)
        layout.addWidget(self.source_label)
        #: the live model's adequacy flag (hidden while the model describes the packing)
        self.adequacy_banner = QtWidgets.QLabel()
        self.adequacy_banner.setWordWrap(True)
        self.adequacy_banner.setStyleSheet("background: #fdd; color: #900; font-weight: bold; "
                                           "padding: 4px; border: 1px solid #c66")
        self.adequacy_banner.setToolTip("a sequential test (CUSUM) on the standardised "
                                        "residuals of the live model against its total band "
                                        "(parameters, discrepancy, noise): the model no "
                                        "longer describes the packing")
        self.adequacy_banner.hide()
        layout.addWidget(self.adequacy_banner)
        self.table = QtWidgets.QTableWidget(len(PARAM_ROWS), 3)
        self.table.setHorizontalHeaderLabels(["value", "± std. error", "unit"])
        self.table.setVerticalHeaderLabels([label for _, label, _, _ in PARAM_ROWS])
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        header = _header(self.table.horizontalHeader())
        header.setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        header.setStretchLastSection(True)
        _header(self.table.verticalHeader()).setSectionResizeMode(
            QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        self.table.setVerticalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        # no horizontal scrollbar over the last (u_c) row: the columns share the width
        self.table.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        header.setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.Stretch)
        self._fit_table_height()

        fit_row = QtWidgets.QHBoxLayout()
        self.auto_fit = QtWidgets.QCheckBox("refit every")
        self.auto_interval = QtWidgets.QSpinBox()
        self.auto_interval.setRange(5, 3600)
        self.auto_interval.setValue(30)
        self.auto_interval.setSuffix(" s")
        self.hold_tau_w = QtWidgets.QCheckBox("hold τ, w")
        self.hold_tau_w.setChecked(True)
        self.hold_tau_w.setToolTip("keep τ and w at the set's values (the paper holds them "
                                   "across its Table II sets; a short run cannot determine "
                                   "them); u_c is always held: only c·u_c^(−b) is "
                                   "identifiable")
        fit_row.addWidget(self.hold_tau_w)
        fit_row.addWidget(self.auto_fit)
        fit_row.addWidget(self.auto_interval)
        fit_row.addStretch(1)
        layout.addLayout(fit_row)
        self.fit_status = QtWidgets.QLabel()
        self.fit_status.setWordWrap(True)
        self.fit_status.setMinimumHeight(2 * self.fit_status.fontMetrics().lineSpacing() + 4)
        self.fit_status.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop
                                     | QtCore.Qt.AlignmentFlag.AlignLeft)
        layout.addWidget(self.fit_status)
        layout.addWidget(self.table)

        # the parameters fitted over the run: shown once there are fits (the room is the
        # table's before)
        self.traces = QtWidgets.QWidget()
        trace_layout = QtWidgets.QVBoxLayout(self.traces)
        trace_layout.setContentsMargins(0, 0, 0, 0)
        trace_row = QtWidgets.QHBoxLayout()
        trace_row.addWidget(QtWidgets.QLabel("Fitted over the run"))
        self.trace_param = QtWidgets.QComboBox()
        for name, label, _, _ in PARAM_ROWS:
            self.trace_param.addItem(label, name)
        self.trace_param.currentIndexChanged.connect(lambda _i: self._draw_traces())
        trace_row.addWidget(self.trace_param)
        trace_row.addStretch(1)
        trace_layout.addLayout(trace_row)
        self.trace_plot = pg.PlotWidget()
        self.trace_plot.setMinimumHeight(120)
        self.trace_plot.setLabel("bottom", "data up to (s)")
        self._trace_curve = self.trace_plot.plot([], [], pen=None, symbol="o", symbolSize=5)
        self._trace_bars = pg.ErrorBarItem()
        self._set_trace_bars(np.zeros(0), np.zeros(0), np.zeros(0))
        self.trace_plot.addItem(self._trace_bars)
        trace_layout.addWidget(self.trace_plot)
        self.traces.hide()
        layout.addWidget(self.traces)
        #: (time of the last sample fitted in s, params dict SI, stderr dict SI) per fit
        self.fit_points: list[tuple[float, dict, dict]] = []
        self._fits_of: Path | None = None
        self._rig_name = ""
        self._runs_dir = "runs"

        self.fitting = fit_available()
        if not self.fitting:
            for w in (self.fit_button, self.auto_fit, self.auto_interval, self.hold_tau_w):
                w.setEnabled(False)
                w.setToolTip(FIT_UNAVAILABLE)
        else:
            self.fit_button.setToolTip("fit SDVES to the data shown (off the GUI thread), "
                                       "starting from the chosen set")

    def show_adequacy(self, flag: tuple[float, float, float] | None, t0: float = 0.0) -> None:
        """The banner for a flagged live model: (since, first flagged, residuals σ) with the
        times in rig time (shown since ``t0``, the run's start); None hides it."""
        if flag is None:
            self.adequacy_banner.hide()
            return
        since, flagged, sigma = flag
        self.adequacy_banner.setText(
            f"MODEL INADEQUATE since t = {since - t0:.0f} s (flagged at {flagged - t0:.0f} s), "
            f"residuals {sigma:.3g} σ: the model no longer describes the packing")
        self.adequacy_banner.show()

    @property
    def preset(self) -> str | None:
        """The chosen model source (a Table II set name or a fit.json path), or None (the
        rig's default model)."""
        return self.preset_box.currentData()

    #: the same: what ``app.services.model_source.resolve_model`` takes
    source = preset

    def describe_choice(self) -> str:
        """One line about the chosen source: a preset's provenance, a fit's file."""
        src = self.preset
        if src is None:
            return "rig default (live overlay): the simulated packing, or the latest fit of "\
                   "this rig, else the protocol's literature preset"
        if src in models.PRESET_INFO:
            return f"Table II set {src}: {models.PRESET_INFO[src].describe()}"
        return f"fit {src}"

    def set_rig(self, rig_name: str, runs_dir: str | Path = "runs") -> None:
        """Offer the recent fits of this rig (``fit.json`` under ``runs_dir``) as sources."""
        self._rig_name, self._runs_dir = rig_name, str(runs_dir)
        current = self.preset
        while self.preset_box.count() > self._n_fixed_items:
            self.preset_box.removeItem(self._n_fixed_items)
        for rec in recent_fits(rig_name, runs_dir, limit=10):
            self._add_fit_item(rec.path, f"fit of {rec.run.name}")
        i = self.preset_box.findData(current)
        self.preset_box.setCurrentIndex(max(i, 0))

    def _add_fit_item(self, path: Path, label: str) -> int:
        i = self.preset_box.findData(str(path))
        if i < 0:
            self.preset_box.addItem(label, str(path))
            i = self.preset_box.count() - 1
            self.preset_box.setItemData(i, str(path), QtCore.Qt.ItemDataRole.ToolTipRole)
        return i

    def use_fit_file(self, path: str | Path) -> None:
        """Choose a fit.json as the source (as the file button does)."""
        i = self._add_fit_item(Path(path), f"fit file {Path(path).name}")
        self.preset_box.setCurrentIndex(i)
        self.presetChanged.emit(str(path))

    def _choose_file(self) -> QtWidgets.QFileDialog:
        """The "Fit file…" dialog, non-modal (a modal one would block EMERGENCY STOP
        during a manual move); returns it (tests open it)."""
        return choose_path(self, "open", "SDVES fit", str(self._runs_dir),
                           self.use_fit_file, "fit files (*.json)")

    def select_preset(self, name: str | None) -> None:
        """Choose a set (as the user would)."""
        i = self.preset_box.findData(name)
        if i < 0:
            raise ValueError(f"no parameter set {name!r}")
        self.preset_box.setCurrentIndex(i)
        self.presetChanged.emit(name)

    def show_params(self, params: models.SDVESParams, source: str,
                    errors: Mapping[str, float | None] | None = None) -> None:
        """Show a parameter set (SDVESParams) and, after a fit, its standard errors."""
        self.source_label.setText(source)
        values = params.as_dict()
        for i, (name, _, unit, factor) in enumerate(PARAM_ROWS):
            self.table.setItem(i, 0, QtWidgets.QTableWidgetItem(f"{values[name] * factor:.5g}"))
            err = (errors or {}).get(name)
            cell = QtWidgets.QTableWidgetItem("—" if err is None else f"{err * factor:.3g}")
            if stderr_undetermined(values[name], err):
                cell.setText(f"{cell.text()} ⚠")
                cell.setForeground(QtGui.QColor(ERROR_COLOUR))
                cell.setToolTip("larger than the value: these data do not determine "
                                f"{name}")
            self.table.setItem(i, 1, cell)
            self.table.setItem(i, 2, QtWidgets.QTableWidgetItem(unit))
        self._fit_table_height()

    def _fit_table_height(self) -> None:
        """Make the table exactly as tall as its seven rows (no empty space, no scrolling)."""
        self.table.resizeRowsToContents()
        rows = sum(self.table.rowHeight(i) for i in range(self.table.rowCount()))
        header = _header(self.table.horizontalHeader())
        self.table.setFixedHeight(rows + header.sizeHint().height()
                                  + 2 * self.table.frameWidth())

    def show_fit(self, fit: dict, run: str | Path | None = None,
                 seconds: float | None = None, rms: tuple[float, str] | None = None) -> None:
        """Show a live-fit outcome (:func:`app.services.live_fit.fit_snapshot`): which run and which
        data it belongs to, the parameters with their standard errors (flagged when larger
        than the value), the RMS in the unit of the residual plot (``rms`` = (value, unit);
        by default the fit's own RMS), how long the fit took (``seconds``, from the click to
        the result; by default the fit's own time) and its warnings in full; the fit is
        added to the parameter traces."""
        res = fit["result"]
        errors = {k: v for k, v in res.stderr.items() if v is not None}
        span = fit.get("data_span")
        when = f", t = {span[0]:.4g}–{span[1]:.4g} s" if span else ""
        of_run = f" of run {Path(run).name}" if run is not None else " of the data shown"
        took = fit_source_text(fit["samples"], fit["stride"],
                               res.time if seconds is None else seconds)
        self.show_params(fit["params"], f"{took.replace('fit of ', f'fit{of_run}: ', 1)}{when}",
                         errors=errors)
        if span:
            if run is not None and (self._fits_of is None or Path(run) != self._fits_of):
                self.clear_traces(run)
            self.add_fit_point(span[1], fit["params"].as_dict(), errors)
        if rms is None:
            target = res.traces[0].get("target") if res.traces else "force"
            rms = (res.rms, "N") if target == "force" else (res.rms, "(fit units)")
        values = fit["params"].as_dict()
        vague = [k for k, v in errors.items() if k in values and stderr_undetermined(values[k], v)]
        head = (f"RMS {rms[0]:.3g} {rms[1]}, {res.n_evaluations} model evaluations"
                + ("" if res.success else ", NOT CONVERGED"))
        lines = [head] + [f"⚠ standard error of {', '.join(vague)} larger than the value: "
                          f"not determined by these data"] * bool(vague)
        self.fit_status.setText("\n".join(lines + [f"⚠ {w}" for w in res.warnings]))
        self.fit_status.setToolTip("\n\n".join(res.warnings + res.notes))

    # ------------------------------------------------------------- parameter traces
    def clear_traces(self, run: str | Path | None = None) -> None:
        """Forget the fits shown (a new run: ``run`` is its folder)."""
        self.fit_points = []
        self._fits_of = None if run is None else Path(run)
        self._draw_traces()

    def add_fit_point(self, time: float, params: dict, stderr: dict) -> None:
        """One fit: the time of its last sample (s), its parameters and standard errors."""
        self.fit_points.append((float(time), dict(params), dict(stderr)))
        self._draw_traces()

    def load_live_fits(self, folder: str | Path) -> int:
        """Show the fits a run recorded (``live_fits.jsonl`` of ``softrig run --live-fit``);
        returns how many."""
        from ..services.live_fit import read_live_fits

        self.clear_traces(folder)
        for rec in read_live_fits(Path(folder) / "live_fits.jsonl"):
            if "params" in rec:
                self.fit_points.append((float(rec["time"]), rec["params"],
                                        {k: v for k, v in (rec.get("stderr") or {}).items()
                                         if v is not None}))
        self._draw_traces()
        return len(self.fit_points)

    def trace_data(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times s, values, standard errors; NaN where not fitted) of one parameter, SI."""
        t = np.array([p[0] for p in self.fit_points])
        v = np.array([p[1][name] for p in self.fit_points])
        e = np.array([p[2].get(name, math.nan) for p in self.fit_points])
        return t, v, e

    def _set_trace_bars(self, x: np.ndarray, y: np.ndarray, height: np.ndarray) -> None:
        """Error bars at (x, y), ``height`` tall, with their path built now: pyqtgraph's
        ErrorBarItem otherwise builds it lazily in ``boundingRect``, which then calls
        ``prepareGeometryChange`` — on an item whose scene is being destroyed that raised
        "wrapped C/C++ object … has been deleted" and aborted the process (seen once in
        the test suite, a panel torn down before it was ever painted)."""
        self._trace_bars.setData(x=x, y=y, height=height)
        self._trace_bars.drawPath()

    def _draw_traces(self) -> None:
        name = self.trace_param.currentData()
        factor = {n: f for n, _, _, f in PARAM_ROWS}[name]
        t, v, e = self.trace_data(name)
        v, e = v * factor, np.nan_to_num(e * factor)
        self._trace_curve.setData(t, v)
        self._set_trace_bars(t, v, 2 * e)
        self.traces.setVisible(bool(self.fit_points))
        run = f" — run {self._fits_of.name}" if self._fits_of is not None else ""
        unit = {n: u for n, _, u, _ in PARAM_ROWS}[name]
        self.trace_plot.setLabel("left", f"{self.trace_param.currentText()} ± 1σ"
                                 + (f" ({unit})" if unit else "") + run)

    def set_running(self, running: bool) -> None:
        """During a run the live overlay belongs to the runner's model: the set cannot
        change (fits still run, shown as their own curve)."""
        self.overlay_button.setEnabled(not running)
        self.preset_box.setEnabled(not running)
        self.file_button.setEnabled(not running)


def _header(view: QtWidgets.QHeaderView | None) -> QtWidgets.QHeaderView:
    """A table's header (Qt's stub allows None; a QTableWidget always has both)."""
    if view is None:
        raise RuntimeError("the parameter table has no header")
    return view


def live_fit_settings(panel: ModelPanel) -> LiveFitSettings | None:
    """The automatic refit the model panel asks for: ``{"every": s of run time,
    "hold_tau_w": bool}`` (the keyword arguments of :func:`start_live_fitter`), or None when
    it is off or fitting is not available."""
    if not (panel.fitting and panel.auto_fit.isChecked()):
        return None
    return {"every": float(panel.auto_interval.value()),
            "hold_tau_w": bool(panel.hold_tau_w.isChecked())}
