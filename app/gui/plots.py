"""Plot widgets: the live run plots (with the SDVES overlay and residual) and the protocol
preview. pyqtgraph; every time curve has auto-downsampling ("peak") and clip-to-view on, and
every curve is fed decimated data from :mod:`app.gui.buffers`, so the cost of a frame does
not grow with the length of the run. The views' ranges come from the bounds of those
decimated data (:mod:`app.gui.ranges`), not from pyqtgraph's auto-range: they change only
when the data leave them, so a frame of a followed run seldom regenerates the axes.

Display units (the GUI's business, docs/architecture.md): strain in %; force and pressure in
their SI unit with the prefix pyqtgraph picks (mN, kPa); time since the run started (its first
sample) in s, min or h by the span shown. The stored data stay SI.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyqtgraph as pg
from PyQt6 import QtCore, QtGui, QtWidgets

from core.units import fmt_duration

from .buffers import ColumnStore, Envelope, plan_decimation
from .display_units import DisplayUnits
from .ranges import TIME_HEADROOM, VALUE_HEADROOM, Bounds, HoldingViewBox, data_bounds, merge_bounds

__all__ = ["LivePlots", "PreviewPlot", "LAYOUTS", "RESIDUALS", "FIT_COLUMNS", "Trace", "Panel",
           "derived_columns"]

# colours chosen to stay distinguishable in print and for the common colour-vision deficiencies
_PENS: dict[str, dict[str, Any]] = {
    "data": dict(color=(31, 119, 180), width=1),
    "model": dict(color=(230, 120, 0), width=2, style=QtCore.Qt.PenStyle.DashLine),
    "setpoint": dict(color=(110, 110, 110), width=1, style=QtCore.Qt.PenStyle.DashLine),
    "residual": dict(color=(200, 30, 60), width=1),
    "strain": dict(color=(44, 160, 44), width=1),
    "fit": dict(color=(148, 60, 189), width=2, style=QtCore.Qt.PenStyle.DashDotLine),
    "fitres": dict(color=(148, 60, 189), width=1),
    "band": dict(color=(230, 120, 0, 160), width=1),
}

#: the fill between a band's two edges (RGBA): visible under the traces it surrounds
BAND_FILL = (230, 120, 0, 55)


@dataclass(frozen=True)
class Trace:
    """One curve: ``column`` (× ``scale``) against time, or against ``x`` (× ``x_scale``).
    ``source`` is "run" (the run's data) or "fit" (the last fit's overlay, see
    :meth:`LivePlots.set_fit`)."""

    column: str
    label: str
    style: str = "data"
    scale: float = 1.0
    x: str | None = None
    x_scale: float = 1.0
    source: str = "run"


@dataclass(frozen=True)
class Panel:
    """One plot of the live layout. ``xy`` plots draw against another column, not time.
    ``yunits`` is an SI unit pyqtgraph may prefix (N → mN, Pa → kPa); None keeps the axis
    unprefixed (strains in %)."""

    key: str
    title: str
    ylabel: str
    traces: tuple[Trace, ...]
    xy: bool = False
    xlabel: str = ""
    yunits: str | None = None


#: Derived columns per control mode, in order: the live model's total band σ,
#: name → ("hypot", parameter σ, discrepancy σ); the residual, name → (measured, model); and
#: under stress control the edges of the strain band, name → (model, σ column, −2 or 2):
#: model ± 2σ.
RESIDUALS: dict[str, dict[str, tuple]] = {
    "strain": {"model_force_band": ("hypot", "model_force_sd", "model_force_discrepancy_sd"),
               "residual": ("force", "model_force")},
    "stress": {"model_strain_band": ("hypot", "model_strain_sd",
                                     "model_strain_discrepancy_sd"),
               "residual": ("strain", "model_strain"),
               "model_strain_hi": ("model_strain", "model_strain_band", -2.0),
               "model_strain_lo": ("model_strain", "model_strain_band", 2.0)}}


def derived_columns(control: str, columns: Iterable[str]) -> dict[str, tuple]:
    """The :data:`RESIDUALS` of ``control`` whose inputs are among ``columns`` (a run
    recorded before a column existed, e.g. ``model_strain_sd``, gets the others; one without
    the discrepancy columns gets the parameter band alone)."""
    have = set(columns)
    out: dict[str, tuple] = {}
    for name, spec in RESIDUALS[control].items():
        if spec[0] == "hypot":
            if spec[1] in have:
                out[name] = ("hypot", spec[1], spec[2] if spec[2] in have else None)
                have.add(name)
        elif spec[0] in have and spec[1] in have:
            out[name] = spec
            have.add(name)
    return out


#: Columns of a fit overlay (:meth:`LivePlots.set_fit`) and its derived residual.
FIT_COLUMNS = {"strain": (["time", "strain", "force", "fit_force"],
                          {"fit_residual": ("force", "fit_force")}),
               "stress": (["time", "pressure", "strain", "fit_strain"],
                          {"fit_residual": ("strain", "fit_strain")})}

#: The live plots per control mode (strain control: stage + force; stress: pressure + strain).
LAYOUTS: dict[str, tuple[Panel, ...]] = {
    "strain": (
        Panel("force", "Force", "force",
              (Trace("force", "measured"), Trace("model_force", "SDVES (live)", "model"),
               Trace("fit_force", "SDVES (fit)", "fit", source="fit")),
              yunits="N"),
        Panel("residual", "Residual", "measured − SDVES",
              (Trace("residual", "residual", "residual"),
               # the live model's ±2σ band (parameters and discrepancy of the chosen fit)
               Trace("model_force_band", "model ±2σ", "band", 2.0),
               Trace("model_force_band", "model −2σ", "band", -2.0),
               Trace("fit_residual", "measured − fit", "fitres", source="fit")), yunits="N"),
        Panel("strain", "Strain", "strain (%)",
              (Trace("strain", "measured", "strain", 100.0),
               Trace("setpoint_strain", "setpoint", "setpoint", 100.0))),
        Panel("loop", "Force against strain", "force",
              (Trace("force", "measured", "data", 1.0, "strain", 100.0),
               Trace("model_force", "SDVES", "model", 1.0, "strain", 100.0),
               Trace("fit_force", "SDVES (fit)", "fit", 1.0, "strain", 100.0, "fit")),
              xy=True, xlabel="strain (%)", yunits="N"),
    ),
    "stress": (
        Panel("pressure", "Pressure", "pressure",
              (Trace("pressure", "measured", "data"),
               Trace("setpoint_pressure", "setpoint", "setpoint")), yunits="Pa"),
        Panel("strain", "Strain", "strain (%)",
              (Trace("strain", "measured", "strain", 100.0),
               Trace("model_strain", "SDVES (live)", "model", 100.0),
               # the inverse model's ±2σ band (parameters and discrepancy of the fit)
               Trace("model_strain_hi", "model ±2σ", "band", 100.0),
               Trace("model_strain_lo", "model −2σ", "band", 100.0),
               Trace("fit_strain", "SDVES (fit)", "fit", 100.0, source="fit"))),
        Panel("residual", "Residual", "measured − SDVES (% strain)",
              (Trace("residual", "residual", "residual", 100.0),
               Trace("model_strain_band", "model ±2σ", "band", 200.0),
               Trace("model_strain_band", "model −2σ", "band", -200.0),
               Trace("fit_residual", "measured − fit", "fitres", 100.0, source="fit"))),
        Panel("loop", "Pressure against strain", "pressure",
              (Trace("pressure", "measured", "data", 1.0, "strain", 100.0),
               Trace("pressure", "SDVES", "model", 1.0, "model_strain", 100.0),
               Trace("pressure", "SDVES (fit)", "fit", 1.0, "fit_strain", 100.0, "fit")),
              xy=True, xlabel="strain (%)", yunits="Pa"),
    ),
}


#: drawing order: the band (edges and fill below them) under every trace, the setpoint and
#: the fit's residual below the data, the models over them
_Z = {"band": -4, "setpoint": -2, "fitres": -1, "model": 1, "fit": 2}
BAND_FILL_Z = -5

#: (largest span shown in s, unit, seconds per unit) for the time axes
TIME_UNITS = ((600.0, "s", 1.0), (3 * 3600.0, "min", 60.0), (math.inf, "h", 3600.0))


def time_unit(span: float) -> tuple[str, float]:
    """(unit, seconds per unit) for a time axis showing ``span`` s."""
    for limit, unit, factor in TIME_UNITS:
        if span <= limit:
            return unit, factor
    return "h", 3600.0


def _fmt_display(value: float, unit: str, units: DisplayUnits) -> str:
    """A value in a plot's unit: forces and pressures (SI ``unit`` "N", "Pa") in the unit
    chosen for them, % and bare numbers as they are."""
    if unit in ("N", "Pa"):
        return units.format(value, unit)
    return f"{value:.4g}{' ' + unit if unit else ''}"


def label_axis(plot: pg.PlotItem, side: str, text: str, units: str | None = None) -> None:
    """Label an axis. With ``units`` (an SI unit) pyqtgraph adds the prefix (mN, kPa);
    without, the tick values are shown as they are (never scaled by a prefix left over from
    what the axis showed before)."""
    axis = plot.getAxis(side)
    axis.enableAutoSIPrefix(units is not None)
    if units is None:
        axis.autoSIPrefixScale = 1.0
        axis.labelUnitPrefix = ""
    plot.setLabel(side, text, units=units)


def label_value_axis(plot: pg.PlotItem, side: str, text: str, si_unit: str | None,
                     units: DisplayUnits) -> None:
    """Label an axis of values in ``si_unit``: a force or pressure (data in N or Pa) in the
    unit chosen for it, with its ticks scaled to it ("force (mN)"; never an SI prefix that
    changes with the range); other units as :func:`label_axis`."""
    if si_unit not in ("N", "Pa"):
        label_axis(plot, side, text, si_unit)
        plot.getAxis(side).setScale(1.0)      # (the axis may have shown a force before)
        return
    label_axis(plot, side, f"{text} ({units.shown(si_unit)})")
    plot.getAxis(side).setScale(units.factor(si_unit))


#: colours of overlaid runs (distinct from the live styles)
OVERLAY_COLOURS = ((23, 190, 207), (188, 189, 34), (227, 119, 194), (127, 127, 127),
                   (140, 86, 75), (255, 152, 150))

#: per control mode: (time plot, column) and (loop plot, x column, y column) an overlay uses
OVERLAY_TRACES = {"strain": (("force", "force"), ("loop", "strain", "force")),
                  "stress": (("strain", "strain"), ("loop", "strain", "pressure"))}


def _pen(style: str) -> QtGui.QPen:
    """The pen of a curve style of :data:`_PENS`."""
    return pg.mkPen(**_PENS[style])


def _configure_curve(curve: pg.PlotDataItem, time_axis: bool = True) -> None:
    """Time curves: pyqtgraph's auto-downsampling ("peak") and clip-to-view on (they act on
    what the decimation hands over, e.g. raw samples when zoomed in). Both presume x in
    increasing order with even spacing, so x–y curves (loops) get neither: their x goes
    back and forth, and their decimation is the chunk means of :mod:`app.gui.buffers`."""
    if time_axis:
        curve.setDownsampling(auto=True, method="peak")
        curve.setClipToView(True)
    curve.setDynamicRangeLimit(None)


def _pause_tip(start: float, end: float) -> str:
    """The tooltip of a pause's shading (rig times in s)."""
    return f"paused {fmt_duration(end - start)}: the step after it started that much later"


class BandFill:
    """The fill between a band's two edges on one plot, under every trace: two invisible
    curves given the drawn (decimated) edges and the fill between them (pyqtgraph's
    FillBetweenItem)."""

    def __init__(self, plot: pg.PlotItem):
        self.edges = (pg.PlotCurveItem(pen=None), pg.PlotCurveItem(pen=None))
        self.item = pg.FillBetweenItem(*self.edges, brush=pg.mkBrush(*BAND_FILL))
        self.item.setZValue(BAND_FILL_Z)
        plot.addItem(self.item, ignoreBounds=True)

    def set_edges(self, x: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> None:
        """Fill between ``upper`` and ``lower`` (display units) at ``x`` (s since the
        start; the edges as the band's curves draw them)."""
        upper_edge, lower_edge = self.edges
        upper_edge.blockSignals(True)          # the fill's path is rebuilt once, not twice
        upper_edge.setData(x, upper)
        upper_edge.blockSignals(False)
        lower_edge.setData(x, lower)

    def clear(self) -> None:
        """No fill (the run shown has no band)."""
        for edge in self.edges:
            edge.setData([], [])


class LivePlots(QtWidgets.QWidget):
    """Force (or pressure) and strain against time, the residual, and the x–y loop plot.

    Call :meth:`attach` with a :class:`ColumnStore` and the control mode, then
    :meth:`refresh` from a redraw timer; it only draws when the data or the view changed.
    The three time plots share their x axis; zooming or panning one of them stops following
    the run until the "A" button (auto-range) is pressed.
    """

    #: shown over the empty plot area before any run
    HINT = ("No run shown yet: choose a protocol and press Start, or open a run from the "
            "history.")

    def __init__(self, parent=None):
        super().__init__(parent)
        outer = QtWidgets.QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.setSpacing(2)
        self.hint = QtWidgets.QLabel(self.HINT)
        self.hint.setStyleSheet("color: #555; padding: 4px")
        self.hint.setWordWrap(True)
        outer.addWidget(self.hint)
        #: cursor readout: under the mouse in a time plot, the time and the values of every
        #: curve; in the x–y plot, the cursor's coordinates and the nearest sample
        self.readout = QtWidgets.QLabel("")
        self.readout.setStyleSheet("color: #222; padding: 2px 4px; font-family: monospace")
        self.readout.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        # a long readout is cut at the window's edge, never widens the window
        self.readout.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                                   QtWidgets.QSizePolicy.Policy.Preferred)
        outer.addWidget(self.readout)
        layout = QtWidgets.QHBoxLayout()
        layout.setContentsMargins(0, 0, 0, 0)
        outer.addLayout(layout, 1)
        self.splitter = QtWidgets.QSplitter(QtCore.Qt.Orientation.Horizontal)
        self.time_widget = pg.GraphicsLayoutWidget()
        self.loop_widget = pg.GraphicsLayoutWidget()
        for w in (self.time_widget, self.loop_widget):
            w.setBackground("w")
            self.splitter.addWidget(w)
        self.splitter.setStretchFactor(0, 3)
        self.splitter.setStretchFactor(1, 2)
        self.splitter.setSizes([600, 400])
        layout.addWidget(self.splitter)
        self.stores: dict[str, ColumnStore | None] = {"run": None, "fit": None}
        self.control: str | None = None
        self.plots: dict[str, pg.PlotItem] = {}
        self.curves: dict[str, list[tuple[Trace, pg.PlotDataItem]]] = {}
        #: per panel with a band, the fill between its two edges
        self.band_fills: dict[str, BandFill] = {}
        self.envelopes: dict[tuple[str, str], Envelope] = {}
        self._drawn_version = None
        self._view_dirty = False
        self.frames = 0
        #: unit of the time axes now ("s", "min" or "h")
        self.time_unit = "s"
        #: the units the plots show forces, pressures and times in (View ▸ Units)
        self.units = DisplayUnits()
        self.time_widget.scene().sigMouseMoved.connect(lambda pos: self._mouse_moved(pos))
        self.loop_widget.scene().sigMouseMoved.connect(
            lambda pos: self._mouse_moved(pos, xy=True))
        #: other runs overlaid: (label, store, [(plot, curve)])
        self.overlays: list[tuple[str, ColumnStore, list]] = []
        #: per plot key, the (x, y) bounds of the overlays' curves (display units)
        self.overlay_bounds: dict[str, tuple[Bounds | None, Bounds | None]] = {}
        #: the live model's inadequacy marks on the time plots: (since, flagged) rig times
        self.adequacy_marks: tuple[float, float] | None = None
        self._mark_items: list[tuple[pg.PlotItem, pg.InfiniteLine]] = []
        #: the run's pauses drawn on the time plots: (paused, resumed) rig times in s
        self.pause_spans: tuple[tuple[float, float], ...] = ()
        #: (plot, its shading, the index of the pause it shades)
        self._pause_items: list[tuple[pg.PlotItem, pg.LinearRegionItem, int]] = []

    # ------------------------------------------------------------------ set-up
    def attach(self, store: ColumnStore | None, control: str) -> None:
        """Show ``store`` (None: empty plots) laid out for ``control`` ("strain"/"stress");
        the fit overlay is cleared."""
        if control != self.control:
            self.overlays, self.overlay_bounds = [], {}
            self._build(control)
        else:
            self.set_overlays([])
        self.set_adequacy(None)
        self.set_pauses(())
        self.stores = {"run": store, "fit": None}
        self.hint.setVisible(store is None)
        self.readout.clear()
        self._index_envelopes()
        self._update_titles()
        for items in self.curves.values():
            for _, curve in items:
                curve.setData([], [])
        for plot in self.plots.values():
            plot.enableAutoRange()
        self._drawn_version = None
        self.refresh()

    def set_adequacy(self, marks: tuple[float, float] | None) -> None:
        """Mark on every time plot where the live model stopped describing the packing:
        (since, first flagged), rig times in s (:func:`app.services.adequacy
        .flag_of_columns`) — a dashed line at the change point, a solid one at the flag;
        None removes the marks."""
        for plot, line in self._mark_items:
            plot.removeItem(line)
        self._mark_items = []
        self.adequacy_marks = marks
        if marks is None or self.control is None:
            return
        t0 = self.t0
        for i, plot in enumerate(self._time_plots()):
            for t, dash, label in ((marks[0], QtCore.Qt.PenStyle.DashLine, "model inadequate"),
                                   (marks[1], QtCore.Qt.PenStyle.SolidLine, None)):
                line = pg.InfiniteLine(pos=t - t0, angle=90, movable=False,
                                       pen=pg.mkPen(color=(200, 0, 0), width=1, style=dash),
                                       label=label if i == 0 else None,
                                       labelOpts={"position": 0.9, "color": (200, 0, 0)})
                line.setZValue(3)
                plot.addItem(line, ignoreBounds=True)
                self._mark_items.append((plot, line))

    def set_pauses(self, pauses: tuple[tuple[float, float | None], ...],
                   now: float | None = None) -> None:
        """Shade every pause of the run on the time plots: (paused, resumed) rig times in s,
        resumed None for a pause still going on (shaded up to ``now``, the newest rig time;
        not drawn without it). An empty tuple removes the shading. A pause that only grew
        since the last call moves its shading's end (no items made again per data block)."""
        spans = []
        for start, end in pauses:
            end = end if end is not None else now
            if end is not None:
                spans.append((start, end))
        grown = (len(spans) == len(self.pause_spans) and spans
                 and spans[:-1] == list(self.pause_spans[:-1])
                 and spans[-1][0] == self.pause_spans[-1][0])
        self.pause_spans = tuple(spans)
        if grown:
            t0 = self.t0
            start, end = spans[-1]
            for _plot, region, index in self._pause_items:
                if index == len(spans) - 1:
                    region.setRegion((start - t0, end - t0))
                    region.setToolTip(_pause_tip(start, end))
            return
        for plot, region, _index in self._pause_items:
            plot.removeItem(region)
        self._pause_items = []
        if not self.pause_spans or self.control is None:
            return
        t0 = self.t0
        for plot in self._time_plots():
            for index, (start, end) in enumerate(self.pause_spans):
                region = pg.LinearRegionItem(values=(start - t0, end - t0), movable=False,
                                             brush=pg.mkBrush(150, 150, 150, 60),
                                             pen=pg.mkPen(None))
                region.setToolTip(_pause_tip(start, end))
                region.setZValue(-5)
                plot.addItem(region, ignoreBounds=True)
                self._pause_items.append((plot, region, index))

    def set_fit(self, fit_store: ColumnStore | None) -> None:
        """Show (or with None, remove) a fit overlay: a store with :data:`FIT_COLUMNS`."""
        self.stores["fit"] = fit_store
        self._index_envelopes(("fit",))   # the run's envelopes stay: no rebuild of 10^6 rows
        self._update_titles()
        self._drawn_version = None
        self.refresh()

    @property
    def store(self) -> ColumnStore | None:
        """The run's data shown."""
        return self.stores.get("run")

    def _panels(self) -> tuple:
        """The panels of the current control mode (none before ``attach``)."""
        return tuple(LAYOUTS.get(self.control, ())) if self.control is not None else ()

    def _time_plots(self) -> list[pg.PlotItem]:
        """The plots against time of the layout shown, top to bottom (not the x–y one)."""
        return [self.plots[panel.key] for panel in self._panels() if not panel.xy]

    def _index_envelopes(self, sources: tuple[str, ...] = ("run", "fit")) -> None:
        """(Re)build the envelopes of the stores of ``sources``; the others are kept."""
        self.envelopes = {k: env for k, env in self.envelopes.items() if k[0] not in sources}
        for panel in self._panels():
            for tr in panel.traces:
                if tr.source not in sources:
                    continue
                st = self.stores.get(tr.source)
                if st is None:
                    continue
                for col in (tr.column, tr.x):
                    if col and (tr.source, col) not in self.envelopes and st.has(col):
                        self.envelopes[(tr.source, col)] = Envelope(st, col)

    def _build(self, control: str) -> None:
        self.time_widget.clear()
        self.loop_widget.clear()
        self.plots, self.curves, self.band_fills = {}, {}, {}
        self.control = control
        first_time_plot = last_time_plot = None
        row = 0
        for panel in LAYOUTS[control]:
            if panel.xy:
                vb = HoldingViewBox((VALUE_HEADROOM, VALUE_HEADROOM), self._mark_view_dirty)
                plot = self.loop_widget.addPlot(row=0, col=0, viewBox=vb)
                label_axis(plot, "bottom", panel.xlabel)
            else:
                vb = HoldingViewBox((TIME_HEADROOM, VALUE_HEADROOM), self._mark_view_dirty)
                plot = self.time_widget.addPlot(row=row, col=0, viewBox=vb)
                row += 1
                label_axis(plot, "bottom", "time since start (s)")
                if first_time_plot is None:
                    first_time_plot = plot
                else:
                    plot.setXLink(first_time_plot)
                plot.getViewBox().sigXRangeChanged.connect(self._mark_view_dirty)
                last_time_plot = plot
            label_value_axis(plot, "left", panel.ylabel, panel.yunits, self.units)
            plot.showGrid(x=True, y=True, alpha=0.25)
            items = []
            for tr in panel.traces:
                curve = plot.plot(pen=_pen(tr.style))
                _configure_curve(curve, time_axis=not panel.xy)
                # dashed models over the data (the data show through the gaps), the
                # setpoint and the fit's residual below
                curve.setZValue(_Z.get(tr.style, 0))
                items.append((tr, curve))
            if sum(tr.style == "band" for tr, _ in items) == 2:
                self.band_fills[panel.key] = BandFill(plot)
            self.plots[panel.key] = plot
            self.curves[panel.key] = items
        # the time plots share their x axis: only the lowest draws it (one axis to redraw
        # per frame instead of three while the run is followed)
        for panel in LAYOUTS[control]:
            if not panel.xy and self.plots[panel.key] is not last_time_plot:
                self.plots[panel.key].hideAxis("bottom")

    def set_overlays(self, runs: list[tuple[str, ColumnStore]]) -> None:
        """Overlay other runs (label, store with the same control mode's columns) on the
        response plot and the loop, each in its own colour, against its own time since
        start; an empty list removes them. Drawn once, decimated like the live curves."""
        for _, _, curves in self.overlays:
            for plot, curve in curves:
                plot.removeItem(curve)
        self.overlays = []
        self.overlay_bounds = {}
        if self.control is None:
            return
        (tkey, tcol), (lkey, lx, ly) = OVERLAY_TRACES[self.control]
        scale = {"strain": 100.0}
        for k, (label, st) in enumerate(runs):
            if not len(st) or not all(st.has(c) for c in ("time", tcol, lx, ly)):
                continue
            pen = pg.mkPen(color=OVERLAY_COLOURS[k % len(OVERLAY_COLOURS)], width=1)
            envs = {c: Envelope(st, c) for c in {tcol, lx, ly}}
            for env in envs.values():
                env.update()
            n = len(st)
            t = st.column("time")
            d = plan_decimation(n, 0, n, 2000, [envs[tcol]])
            curve = self.plots[tkey].plot(pen=pen)
            curve.setData(d.times(t) - float(t[0]),
                          d.envelope(envs[tcol], st.column(tcol)) * scale.get(tcol, 1.0))
            d = plan_decimation(n, 0, n, 2000, [envs[lx], envs[ly]])
            loop = self.plots[lkey].plot(pen=pen)
            loop.setData(d.means(envs[lx], st.column(lx)) * scale.get(lx, 1.0),
                         d.means(envs[ly], st.column(ly)) * scale.get(ly, 1.0))
            for c in (curve, loop):
                c.setZValue(-3)
                c.setDynamicRangeLimit(None)
            self.overlays.append((label, st, [(self.plots[tkey], curve),
                                              (self.plots[lkey], loop)]))
            for key, item in ((tkey, curve), (lkey, loop)):
                x, y = item.getData()
                have = self.overlay_bounds.get(key, (None, None))
                self.overlay_bounds[key] = (merge_bounds(have[0], data_bounds([x])),
                                            merge_bounds(have[1], data_bounds([y])))
        self._drawn_version = None   # the views' ranges take them in at the next refresh
        self._update_titles()

    def _update_titles(self) -> None:
        """Each plot's title is its legend (outside the data, so it never covers a curve):
        the name, then a coloured line and label per curve shown."""
        for panel in self._panels():
            keys, listed = [], set()
            for tr in panel.traces:
                st = self.stores.get(tr.source)
                key = "band" if tr.style == "band" else (tr.column, tr.style)
                if st is None or not st.has(tr.column) or key in listed:
                    continue  # (the ±2σ band's two curves are one key)
                listed.add(key)
                r, g, b = _PENS[tr.style]["color"][:3]
                dash = ("▮" if tr.style == "band" else
                        "┅" if "style" in _PENS[tr.style] else "━")
                keys.append(f'<span style="color: rgb({r},{g},{b})">{dash}</span> {tr.label}')
            if self.control is not None and panel.key in (
                    OVERLAY_TRACES[self.control][0][0], OVERLAY_TRACES[self.control][1][0]):
                for k, (label, _, _) in enumerate(self.overlays):
                    r, g, b = OVERLAY_COLOURS[k % len(OVERLAY_COLOURS)]
                    keys.append(f'<span style="color: rgb({r},{g},{b})">━</span> {label}')
            # the x–y plot is narrow: its keys go on a line of their own
            sep = "<br>" if panel.xy else "&nbsp;&nbsp;&nbsp;"
            self.plots[panel.key].setTitle(
                f"<b>{panel.title}</b>{sep}" + "&nbsp;&nbsp;".join(keys), size="9pt")

    def title_text(self, panel: str) -> str:
        """The title (legend) of a plot as HTML."""
        return self.plots[panel].titleLabel.text

    def readout_at(self, t: float) -> str:
        """The cursor readout at ``t`` s since the run started: the time and, for each
        time plot, the value of every run curve at the sample nearest ``t``, in the plot's
        display unit."""
        st = self.stores.get("run")
        if st is None or not len(st) or self.control is None:
            return ""
        times = st.column("time") - self.t0
        i = int(np.clip(np.searchsorted(times, t), 0, len(st) - 1))
        if i > 0 and abs(times[i - 1] - t) < abs(times[i] - t):
            i -= 1
        parts = [f"t = {times[i]:.4g} s"]
        for panel in LAYOUTS[self.control]:
            if panel.xy:
                continue
            for tr in panel.traces:
                if tr.source != "run" or not st.has(tr.column):
                    continue
                value = float(st.column(tr.column)[i]) * tr.scale
                unit = panel.yunits or ("%" if "%" in panel.ylabel else "")
                parts.append(f"{panel.title.lower()} {tr.label}: "
                             f"{_fmt_display(value, unit, self.units)}")
        return "   ".join(parts)

    def readout_xy(self, key: str, x: float, y: float) -> str:
        """The cursor readout of the x–y plot ``key`` at (``x``, ``y``) in its display units
        (e.g. strain in %, force in N): the cursor's coordinates, then the recorded sample
        nearest to it on screen (distances in fractions of the visible ranges) with its
        time since the run started."""
        panel = next((p for p in self._panels() if p.key == key and p.xy), None)
        st = self.stores.get("run")
        if panel is None:
            raise ValueError(f"{key!r} is not an x–y plot of the layout shown")
        tr = panel.traces[0]                    # the measured curve
        xname, yname = panel.xlabel.split(" (")[0], panel.ylabel
        xunit = "%" if tr.x_scale == 100.0 else ""
        yunit = panel.yunits or ("%" if tr.scale == 100.0 else "")
        cursor = (f"{xname} {_fmt_display(x, xunit, self.units)}, {yname} "
                  f"{_fmt_display(y, yunit, self.units)}")
        if st is None or not len(st) or tr.x is None or not (st.has(tr.x) and st.has(tr.column)):
            return cursor
        xs = st.column(tr.x) * tr.x_scale
        ys = st.column(tr.column) * tr.scale
        (x0, x1), (y0, y1) = self.plots[key].getViewBox().viewRange()
        dist = ((xs - x) / max(x1 - x0, 1e-300)) ** 2 + ((ys - y) / max(y1 - y0, 1e-300)) ** 2
        if not np.isfinite(dist).any():
            return cursor
        i = int(np.nanargmin(dist))
        t = float(st.column("time")[i]) - self.t0
        return (f"{cursor}   nearest sample: t = {t:.4g} s, {xname} "
                f"{_fmt_display(float(xs[i]), xunit, self.units)}, {yname} "
                f"{_fmt_display(float(ys[i]), yunit, self.units)}")

    def _mouse_moved(self, pos: QtCore.QPointF, xy: bool = False) -> None:
        """Mouse moved over the time plots' scene (or, ``xy``, the x–y plot's)."""
        if self.stores.get("run") is None:
            return
        for panel in self._panels():
            plot = self.plots[panel.key]
            if panel.xy != xy or not plot.sceneBoundingRect().contains(pos):
                continue
            point = plot.getViewBox().mapSceneToView(pos)
            if panel.xy:
                self.readout.setText(self.readout_xy(panel.key, float(point.x()),
                                                     float(point.y())))
            else:   # view x is in s since the start, whatever unit the axis labels show
                self.readout.setText(self.readout_at(float(point.x())))
            return

    def repaint_now(self) -> None:
        """Paint both plot views synchronously (benchmarks, screenshots)."""
        self.time_widget.viewport().repaint()
        self.loop_widget.viewport().repaint()

    def _mark_view_dirty(self, *_args: object) -> None:
        self._view_dirty = True

    # ------------------------------------------------------------------ drawing
    @property
    def t0(self) -> float:
        """Rig time of the run's first sample: the zero of the time axes (s)."""
        st = self.stores.get("run")
        return float(st.column("time")[0]) if st is not None and len(st) else 0.0

    def set_units(self, units: DisplayUnits) -> None:
        """Show forces, pressures and times in ``units`` from now on (axes relabelled, the
        curves redrawn; the data stay SI)."""
        self.units = units
        for panel in self._panels():
            label_value_axis(self.plots[panel.key], "left", panel.ylabel, panel.yunits, units)
        self.time_unit = ""                       # relabel the time axes at the next frame
        vb = self.time_view()
        if vb is not None:
            self._update_time_unit(vb)
        self.refresh(force=True)

    def _update_time_unit(self, vb: pg.ViewBox) -> None:
        """Ticks in the chosen time unit, or in s, min or h by the span shown ("auto")."""
        lo, hi = vb.viewRange()[0]
        unit, factor = self.units.time_factor() or time_unit(hi - lo)
        if unit == self.time_unit:
            return
        self.time_unit = unit
        for panel in self._panels():
            if not panel.xy:
                plot = self.plots[panel.key]
                plot.getAxis("bottom").setScale(1.0 / factor)
                label_axis(plot, "bottom", f"time since start ({unit})")

    def time_view(self) -> pg.ViewBox | None:
        """The view box the time plots share (None before ``attach``)."""
        for panel in self._panels():
            if not panel.xy:
                return self.plots[panel.key].getViewBox()
        return None

    def refresh(self, force: bool = False) -> bool:
        """Redraw if the data or the visible range changed (or ``force``); True if drawn."""
        if self.control is None or self.stores.get("run") is None:
            return False
        version = tuple(None if st is None else (id(st), st.version)
                        for st in self.stores.values())
        if not force and version == self._drawn_version and not self._view_dirty:
            return False
        self._drawn_version = version
        self._view_dirty = False
        for env in self.envelopes.values():
            env.update()
        vb = self.time_view()
        view = None
        if vb is not None and not vb.autoRangeEnabled()[0]:
            view = vb.viewRange()[0]
        pixels = int(vb.width()) if vb is not None else 800
        plans = {}
        t0 = self.t0
        for source, st in self.stores.items():
            if st is None or not len(st):
                continue
            n = len(st)
            i0, i1 = 0, n
            if view is not None:
                t = st.column("time")
                i0 = max(0, int(np.searchsorted(t, t0 + view[0])) - 1)
                i1 = min(n, int(np.searchsorted(t, t0 + view[1])) + 1)
            plans[source] = (i0, i1)
        drawn = {panel.key: self._draw_panel(panel, plans, pixels, t0)
                 for panel in LAYOUTS[self.control]}
        self._hold_ranges(drawn)
        # the views' auto-range now, not while painting: a range changed inside a paint
        # asks for another paint (two paints per view and frame, each redrawing axes)
        for plot in self.plots.values():
            plot.getViewBox().prepareForPaint()
        if vb is not None:
            self._update_time_unit(vb)
        self.frames += 1
        return True

    def _hold_ranges(self, drawn: dict[str, tuple[Bounds | None, Bounds | None]]) -> None:
        """Hand each view the bounds of what it draws (the run, the fit, the overlays):
        the time plots' shared x to the view the others link to, each plot's own y."""
        drawn = dict(drawn)
        for key, bounds in self.overlay_bounds.items():
            drawn[key] = (merge_bounds(drawn[key][0], bounds[0]),
                          merge_bounds(drawn[key][1], bounds[1]))
        master = self.time_view()
        time_x = merge_bounds(*(drawn[p.key][0] for p in self._panels() if not p.xy))
        for panel in self._panels():
            vb = self.plots[panel.key].getViewBox()
            x = drawn[panel.key][0] if panel.xy else (time_x if vb is master else None)
            vb.hold(x, drawn[panel.key][1])

    def _draw_panel(self, panel: Panel, plans: dict, pixels: int,
                    t0: float) -> tuple[Bounds | None, Bounds | None]:
        """Draw one panel's curves; returns the (x, y) bounds of the data drawn."""
        items = self.curves[panel.key]
        xs: list[np.ndarray] = []
        ys: list[np.ndarray] = []
        for source in ("run", "fit"):
            mine = [(tr, c) for tr, c in items if tr.source == source]
            st = self.stores.get(source)
            if st is not None:  # curves of columns this run does not have (older runs) stay empty
                for tr, curve in mine:
                    if not st.has(tr.column):
                        curve.setData([], [])
                mine = [(tr, c) for tr, c in mine if st.has(tr.column)]
            if not mine:
                continue
            if st is None or source not in plans:
                for tr, curve in mine:
                    curve.setData([], [])
                continue
            n = len(st)
            envs = [self.envelopes[(source, col)] for tr, _ in mine
                    for col in (tr.column, tr.x) if col]
            if panel.xy:
                px = int(self.plots[panel.key].getViewBox().width())
                d = plan_decimation(n, 0, n, 2 * px, envs)
                for tr, curve in mine:
                    assert tr.x is not None, "the traces of an xy panel name their x column"
                    x = d.means(self.envelopes[(source, tr.x)], st.column(tr.x)) * tr.x_scale
                    y = d.means(self.envelopes[(source, tr.column)],
                                st.column(tr.column)) * tr.scale
                    curve.setData(x, y)
                    xs.append(x)
                    ys.append(y)
            else:
                i0, i1 = plans[source]
                d = plan_decimation(n, i0, i1, pixels, envs)
                x = d.times(st.column("time")) - t0
                xs.append(x)
                edges = []
                for tr, curve in mine:
                    y = d.envelope(self.envelopes[(source, tr.column)],
                                   st.column(tr.column)) * tr.scale
                    curve.setData(x, y)
                    ys.append(y)
                    if tr.style == "band":
                        edges.append(y)
                fill = self.band_fills.get(panel.key)
                if fill is not None:
                    fill.set_edges(x, *edges) if len(edges) == 2 else fill.clear()
        return data_bounds(xs), data_bounds(ys)

    def curve_data(self, panel: str, label: str) -> tuple[np.ndarray, np.ndarray]:
        """The (x, y) arrays a curve currently shows (for tests and exports)."""
        for tr, curve in self.curves[panel]:
            if tr.label == label:
                x, y = curve.getData()
                return (np.asarray(x) if x is not None else np.empty(0),
                        np.asarray(y) if y is not None else np.empty(0))
        raise KeyError(f"no curve {label!r} in plot {panel!r}")


#: px: the protocol preview's least (and preferred) height; it grows into the room left.
#: Room for a line and a half of text more than the panel needs at 1366×768: the left dock
#: comes out a few px narrower on some starts, the description then wraps to a third line
#: (with 130 the form scrolled by 3 px then)
PREVIEW_MIN_HEIGHT = 108


class PreviewPlot(pg.GraphicsLayoutWidget):
    """The protocol preview: the setpoint and the predicted response, sharing time.

    ``show_preview(t, setpoint, response, control, limit)`` with SI arrays; ``limit`` draws
    the rig's safety limit on the response plot (max force or max strain) when finite.
    """

    def __init__(self, parent=None):
        super().__init__(parent=parent)
        self.setBackground("w")
        self.setMinimumHeight(PREVIEW_MIN_HEIGHT)
        self.top = self.addPlot(row=0, col=0)
        self.bottom = self.addPlot(row=1, col=0)
        self.bottom.setXLink(self.top)
        self.top.hideAxis("bottom")            # the plots share their time axis
        self.ci.layout.setSpacing(0)
        self.ci.setContentsMargins(0, 2, 4, 0)
        self.top.showGrid(x=True, y=True, alpha=0.25)
        self.bottom.showGrid(x=True, y=True, alpha=0.25)
        label_axis(self.bottom, "bottom", "time (s)")
        self.setpoint_curve = self.top.plot(pen=_pen("setpoint"))
        self.response_curve = self.bottom.plot(pen=_pen("model"))
        self.limit_line = pg.InfiniteLine(angle=0, movable=False,
                                          pen=pg.mkPen((200, 30, 60), width=1,
                                                       style=QtCore.Qt.PenStyle.DotLine))
        self.bottom.addItem(self.limit_line)
        self.limit_line.hide()
        for c in (self.setpoint_curve, self.response_curve):
            _configure_curve(c)
        #: cursor readout: time, setpoint and prediction under the mouse
        self.readout = self.addLabel("", row=2, col=0, justify="left", size="8pt")
        #: what the two plots show (the readout's text while the mouse is elsewhere): the
        #: axes carry only symbols, the preview being small
        self.legend = ""
        self._units = ("", "")
        #: the units forces and pressures are shown in (View ▸ Units)
        self.units = DisplayUnits()
        self.scene().sigMouseMoved.connect(self._mouse_moved)

    def set_units(self, units: DisplayUnits) -> None:
        """Show forces and pressures in ``units`` from now on (the axes relabelled)."""
        self.units = units
        if self._units[0] == "Pa":
            label_value_axis(self.top, "left", "p", "Pa", units)
        if self._units[1] == "N":
            label_value_axis(self.bottom, "left", "F", "N", units)

    def sizeHint(self) -> QtCore.QSize:
        """Small by default: the form around the preview never scrolls for its sake (it
        grows into the room the dock has)."""
        return QtCore.QSize(300, PREVIEW_MIN_HEIGHT)

    def readout_at(self, t: float) -> str:
        """The readout at ``t`` s of the plan: the setpoint and the prediction there (linear
        between the points drawn), in the axes' units; "" before a preview."""
        parts = [f"t = {t:.4g} s"]
        for name, curve, unit in (("setpoint", self.setpoint_curve, self._units[0]),
                                  ("predicted", self.response_curve, self._units[1])):
            x, y = curve.getData()
            if x is None or not len(x):
                continue
            if t < x[0] or t > x[-1]:
                parts.append(f"{name} —")
            else:
                parts.append(f"{name} "
                             f"{_fmt_display(float(np.interp(t, x, y)), unit, self.units)}")
        return "   ".join(parts) if len(parts) > 1 else ""

    def _mouse_moved(self, pos: QtCore.QPointF) -> None:
        """The readout of the time under the mouse (scene position ``pos``)."""
        for plot in (self.top, self.bottom):
            if plot.sceneBoundingRect().contains(pos):
                t = float(plot.getViewBox().mapSceneToView(pos).x())
                self.readout.setText(self.readout_at(t) or self.legend)
                return
        self.readout.setText(self.legend)

    def clear_preview(self) -> None:
        """Remove the setpoint, the prediction and the limit line."""
        self.setpoint_curve.setData([], [])
        self.response_curve.setData([], [])
        self.limit_line.hide()
        self.legend = ""
        self.readout.setText("")

    def show_setpoint(self, t: np.ndarray, setpoint: np.ndarray, control: str) -> None:
        """Draw the planned setpoint (strain or Pa, SI) against time."""
        if control == "strain":
            label_value_axis(self.top, "left", "ε (%)", None, self.units)
            self.setpoint_curve.setData(t, setpoint * 100.0)
        else:
            label_value_axis(self.top, "left", "p", "Pa", self.units)
            self.setpoint_curve.setData(t, setpoint)
        self._units = ("%" if control == "strain" else "Pa", self._units[1])
        self.top.enableAutoRange()

    def show_response(self, t: np.ndarray | None, response: np.ndarray | None, control: str,
                      limit: float | None = None) -> None:
        """Draw the predicted force (N, strain control) or strain (stress control); ``limit``
        in the same SI unit draws the rig's safety limit."""
        if control == "strain":
            scale = 1.0
            label_value_axis(self.bottom, "left", "F", "N", self.units)
        else:
            scale = 100.0
            label_value_axis(self.bottom, "left", "ε (%)", None, self.units)
        self._units = (self._units[0], "N" if control == "strain" else "%")
        self.legend = (f"above: the setpoint {'strain ε' if control == 'strain' else 'pressure p'}"
                       f"; below: the predicted {'force F' if control == 'strain' else 'strain ε'}"
                       f" (SDVES)")
        self.readout.setText(self.legend)
        if response is None or t is None:
            self.response_curve.setData([], [])
        else:
            self.response_curve.setData(t, response * scale)
        if limit is not None and np.isfinite(limit):
            self.limit_line.setValue(limit * scale)
            self.limit_line.show()
        else:
            self.limit_line.hide()
        self.bottom.enableAutoRange()
