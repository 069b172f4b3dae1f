"""The protocol panel: choose Protocols 1–8 or open a protocol file, edit its parameters
with their units, see every problem inline, and preview the setpoint with the model's
prediction (and, on request or for short protocols automatically, a dry run on the rig's
simulated twin) before anything moves.

Validation has three layers, each shown where it belongs:
  1. each parameter on its own (``protocols.standard`` with only that override) → the red
     line under that field;
  2. the parameters together (e.g. a lower strain above the upper one) → under the field the
     error names, else the panel's message line;
  3. the plan against the rig (``protocols.rig_capabilities`` from the limits the devices
     reported, and the devices the protocol needs) → the panel's message line.
Any of them disables Start (:attr:`ProtocolPanel.ready` is False).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from PyQt6 import QtCore, QtWidgets

import protocols
from core.geometry import displacement_from_strain_3d
from core.units import quantity_text
from drivers.limits import SafetyLimits
from protocols import DeviceRanges, Protocol, ProtocolError
from protocols.engine import DryRunResult
from rigs import RigDescription

from ..services.modeling import (
    expected_rows,
    model_params_for,
    predict,
    prediction_warnings,
    twin_dry_run,
)
from .dialogs import choose_path
from .display_units import DisplayUnits
from .formatting import fmt_duration, fmt_value
from .plots import PreviewPlot
from .widgets import ERROR_COLOUR, WARN_COLOUR, clear_layout

__all__ = ["ProtocolPanel", "ParamField", "field_text", "AUTO_DRY_RUN_ROWS"]

#: Dry runs start by themselves when the twin has at most this many samples to simulate
#: (a few seconds of CPU); longer ones wait for the "Dry run" button.
AUTO_DRY_RUN_ROWS = 150_000

_UNIT_HINT = {"strain": "%, or a fraction", "length": "mm, m, …", "time": "s, min, h",
              "rate": "/s, %/min, …", "pressure": "kPa, Pa, mbar",
              "frequency": "Hz, mHz, 1/600 Hz", "count": "whole number",
              "rate_list": "/s each, comma-separated, slowest first"}

_ERROR_STYLE = f"color: {ERROR_COLOUR}"
_WARN_STYLE = f"color: {WARN_COLOUR}"


def field_text(value: float | Sequence[float], dim: str) -> str:
    """The text a parameter field starts with: the SI default (a number, or a list of rates
    for ``dim`` "rate_list") in the unit a scientist types."""
    if dim == "count":
        assert not isinstance(value, Sequence), "a count is one number"
        return str(int(value))
    if dim == "rate_list":
        assert isinstance(value, Sequence), "a rate list is a list"
        return ", ".join(quantity_text(float(v), "rate") for v in value)
    assert not isinstance(value, Sequence), f"a {dim} is one number"
    return quantity_text(float(value), dim)


class ParamField:
    """One parameter row: label, text field, unit hint and the inline error line."""

    def __init__(self, name: str, dim: str, doc: str, value: float | Sequence[float],
                 grid: QtWidgets.QGridLayout, row: int, on_edit: Callable[[], None]) -> None:
        self.name, self.dim = name, dim
        #: the text the field started with (the parameter's default)
        self.initial = field_text(value, dim)
        self.label = QtWidgets.QLabel(name)
        self.label.setToolTip(doc)
        self.edit = QtWidgets.QLineEdit(self.initial)
        self.edit.setToolTip(doc)
        self.edit.setObjectName(f"param_{name}")
        self.edit.textEdited.connect(lambda _text: on_edit())
        self.hint = QtWidgets.QLabel(f"<small>{_UNIT_HINT.get(dim, '')}</small>")
        self.error = QtWidgets.QLabel()
        self.error.setStyleSheet(_ERROR_STYLE)
        self.error.setWordWrap(True)
        self.error.hide()
        grid.addWidget(self.label, row, 0)
        grid.addWidget(self.edit, row, 1)
        grid.addWidget(self.hint, row, 2)
        grid.addWidget(self.error, row + 1, 1, 1, 2)

    def value(self) -> str | list[str]:
        """What ``protocols.standard`` gets for this parameter: the text with its unit (a
        list of texts for a rate list)."""
        text = self.edit.text().strip()
        if self.dim == "rate_list":
            return [part.strip() for part in text.split(",") if part.strip()]
        return text

    def set_error(self, message: str | None) -> None:
        """Show ``message`` under the field (None: clear it)."""
        if message:
            self.error.setText(message)
            self.error.show()
            self.edit.setStyleSheet(f"border: 1px solid {ERROR_COLOUR}")
        else:
            self.error.clear()
            self.error.hide()
            self.edit.setStyleSheet("")


class ProtocolPanel(QtWidgets.QGroupBox):
    """Protocol choice, parameter form, inline validation and preview.

    Signals:
        changed(): the protocol, its validity or the rig check changed (update Start).

    Attributes:
        protocol: the current valid Protocol, or None.
        error: why Start must stay disabled (None when there is no problem).
        fields: parameter name → :class:`ParamField` (standard protocols).
    """

    changed = QtCore.pyqtSignal()

    def __init__(self, tasks, parent=None):
        super().__init__("Protocol", parent)
        self.tasks = tasks
        self.rig: RigDescription | None = None
        self.protocol: Protocol | None = None
        self.param_error: str | None = "no protocol"
        self.rig_error: str | None = None
        self.limits_checked = False
        self.fields: dict[str, ParamField] = {}
        self.preset: str | None = None
        self.prediction: dict[str, Any] | None = None
        #: True from a change of the protocol until its SDVES prediction is in (on a real rig
        #: Start waits for it: the twin's word on trips is part of the check)
        self.prediction_pending = False
        self.dry_run_result: DryRunResult | None = None
        self._ranges = None
        self._standard: str | None = None
        self._external: Protocol | None = None  # from a file or a recorded run
        #: the protocol file shown (None: a standard protocol or a recorded run's)
        self.source_file: Path | None = None
        self._preview_tag = 0
        self._dry_tag = 0

        layout = QtWidgets.QVBoxLayout(self)
        layout.setSpacing(4)
        top = QtWidgets.QHBoxLayout()
        self.chooser = QtWidgets.QComboBox()
        for item in protocols.list_standard():
            self.chooser.addItem(item["title"].replace("Protocol ", "P", 1), item["name"])
        self.chooser.activated.connect(self._chosen)
        # as narrow as a short title needs (the long ones elide; the list shows them whole)
        self.chooser.setSizeAdjustPolicy(
            QtWidgets.QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
        self.chooser.setMinimumContentsLength(16)
        self.open_button = QtWidgets.QPushButton("Open file…")
        self.open_button.clicked.connect(self._open_dialog)
        top.addWidget(self.chooser, 1)
        top.addWidget(self.open_button)
        layout.addLayout(top)
        self.description = QtWidgets.QLabel()
        self.description.setWordWrap(True)
        layout.addWidget(self.description)
        self._form_box = QtWidgets.QWidget()
        self._grid = QtWidgets.QGridLayout(self._form_box)
        self._grid.setContentsMargins(0, 0, 0, 0)
        self._grid.setColumnStretch(1, 1)
        layout.addWidget(self._form_box)
        self.message = QtWidgets.QLabel()
        self.message.setWordWrap(True)
        self.message.setStyleSheet(_ERROR_STYLE)
        layout.addWidget(self.message)
        # the action and what the twin predicts above the preview, which takes the room
        # that is left (on a small screen the action stays in view)
        dry = QtWidgets.QHBoxLayout()
        self.dry_button = QtWidgets.QPushButton("Dry run on simulated twin")
        self.dry_button.setToolTip("run the protocol on the rig's simulated twin in virtual "
                                   "time: predicted peaks, duration, limit trips")
        self.dry_button.clicked.connect(self.start_dry_run)
        self.dry_label = QtWidgets.QLabel()
        self.dry_label.setWordWrap(True)
        dry.addWidget(self.dry_button)
        dry.addWidget(self.dry_label, 1)
        layout.addLayout(dry)
        self.prediction_label = QtWidgets.QLabel()
        self.prediction_label.setWordWrap(True)
        layout.addWidget(self.prediction_label)
        self.warnings_label = QtWidgets.QLabel()
        self.warnings_label.setWordWrap(True)
        self.warnings_label.setStyleSheet(_WARN_STYLE)
        self.warnings_label.hide()
        layout.addWidget(self.warnings_label)
        self.preview = PreviewPlot()
        layout.addWidget(self.preview, 1)

        self._debounce = QtCore.QTimer(self)
        self._debounce.setSingleShot(True)
        self._debounce.setInterval(250)
        self._debounce.timeout.connect(self._start_preview)
        tasks.done.connect(self._task_done)

    # ------------------------------------------------------------------ context
    def set_rig(self, rig: RigDescription) -> None:
        """A new rig: re-check and pick a protocol it can run if the current one cannot."""
        self.rig = rig
        self._ranges = None
        current = self.protocol
        if current is None or any(r not in rig.devices for r in current.required_roles):
            for item in protocols.list_standard():
                if all(r in rig.devices for r in item["roles"]):
                    self.choose_standard(item["name"])
                    return
        self._rebuild()

    def set_device_ranges(self, ranges: DeviceRanges | None) -> None:
        """Device-reported limits are in (or gone: None); re-check the plan."""
        self._ranges = ranges
        self._check_rig()
        self.changed.emit()

    def set_model_preset(self, preset: str | None) -> None:
        """Table II set for the preview's prediction (None: the rig's default model)."""
        self.preset = preset
        self._schedule_preview()

    def stop_timers(self) -> None:
        """No more previews (the window closes)."""
        self._debounce.stop()

    @property
    def error(self) -> str | None:
        """Why Start must stay disabled: a parameter or rig problem (None if there is none;
        see also :attr:`limits_checked`)."""
        return self.param_error or self.rig_error

    @property
    def ready(self) -> bool:
        """True when Start may be pressed: a valid protocol that passed the rig check and,
        on a real rig, its SDVES prediction in (or impossible). A simulated rig does not wait
        (the previews share two worker threads with dry runs and figures: on a busy machine
        the wait could be long); Start checks whatever prediction is in."""
        waits = self.prediction_pending and self.rig is not None and not self.rig.simulated
        return (self.protocol is not None and self.error is None and self.limits_checked
                and not waits)

    # ------------------------------------------------------------------ choosing
    def choose_standard(self, name: str) -> None:
        """Show standard protocol ``name`` ("p1".."p8") with its default parameters."""
        name = str(name).lower()
        if not name.startswith("p"):
            name = f"p{name}"
        index = self.chooser.findData(name)
        if index < 0:
            raise ValueError(f"unknown standard protocol {name!r}")
        self.chooser.setCurrentIndex(index)
        self._standard, self._external, self.source_file = name, None, None
        self._build_form(name)
        self._rebuild()

    def open_file(self, path: str) -> None:
        """Load a protocol file (.toml or .py); errors are shown in the panel."""
        try:
            proto = protocols.load_protocol(path)
        except (ProtocolError, OSError) as exc:
            self._show_message(f"cannot load {path}: {exc}")
            self.protocol, self.param_error = None, str(exc)
            self.changed.emit()
            return
        self.set_external(proto, f"file: {Path(path).name}", Path(path).absolute())

    def set_external(self, protocol: Protocol, label: str, source_file: Path | None = None
                     ) -> None:
        """Use a ready-made protocol (from the file ``source_file``, or the protocol of a
        recorded run); its parameters are shown read-only (edit the file to change them)."""
        index = self.chooser.findData(f"external:{label}")
        if index < 0:
            self.chooser.addItem(label, f"external:{label}")
            index = self.chooser.count() - 1
        self.chooser.setItemData(index, protocol, QtCore.Qt.ItemDataRole.UserRole + 1)
        self.chooser.setItemData(index, source_file, QtCore.Qt.ItemDataRole.UserRole + 2)
        self.chooser.setCurrentIndex(index)
        self._standard, self._external = None, protocol
        self.source_file = source_file
        self._build_readonly(protocol)
        self._rebuild()

    def _chosen(self, index: int) -> None:
        data = self.chooser.itemData(index)
        if isinstance(data, str) and data.startswith("external:"):
            proto = self.chooser.itemData(index, QtCore.Qt.ItemDataRole.UserRole + 1)
            self.set_external(proto, data[len("external:"):],
                              self.chooser.itemData(index, QtCore.Qt.ItemDataRole.UserRole + 2))
        else:
            self.choose_standard(data)

    def _open_dialog(self) -> None:
        examples = Path(protocols.__file__).resolve().parent / "examples"
        choose_path(self, "open", "Open protocol", str(examples), self.open_file,
                    "Protocols (*.toml *.py)")

    # ------------------------------------------------------------------ the form
    def _clear_form(self) -> None:
        clear_layout(self._grid)
        self.fields = {}

    def _build_form(self, name: str) -> None:
        self._clear_form()
        for i, (key, spec) in enumerate(protocols.standard_parameters(name).items()):
            self.fields[key] = ParamField(key, spec.dim, spec.doc, spec.default, self._grid,
                                          2 * i, self._rebuild)

    def _build_readonly(self, protocol: Protocol) -> None:
        self._clear_form()
        for i, (key, value) in enumerate(protocol.params.items()):
            self._grid.addWidget(QtWidgets.QLabel(key), i, 0)
            shown = (", ".join(f"{v:.4g}" for v in value) if isinstance(value, (list, tuple))
                     else f"{value:.6g}" if isinstance(value, float) else str(value))
            self._grid.addWidget(QtWidgets.QLabel(f"{shown} (SI)"), i, 1)

    def queue_source(self) -> tuple[str, dict[str, Any]]:
        """(source, settings) of the protocol shown as a queue entry has them: a standard
        protocol's name and the parameters changed from their defaults (read as ``--set``
        reads them), or a protocol file's path. ValueError saying why it cannot be queued
        (a parameter problem; a recorded run's protocol, which has no file)."""
        from protocols.quantities import parse_override

        if self.param_error is not None:
            raise ValueError(f"the protocol shown has a problem: {self.param_error}")
        if self._standard is not None:
            return self._standard, {k: parse_override(f"set {k}", f.edit.text())
                                    for k, f in self.fields.items()
                                    if f.edit.text().strip() != f.initial}
        if self.source_file is not None:
            return str(self.source_file), {}
        raise ValueError("the protocol shown is a recorded run's and has no file: a queue "
                         "takes p1 … p8 or a protocol file")

    def field(self, name: str) -> ParamField:
        """The form row of parameter ``name``."""
        return self.fields[name]

    def set_param(self, name: str, text: str) -> None:
        """Type ``text`` into a parameter field (as the user would) and re-validate."""
        self.fields[name].edit.setText(text)
        self._rebuild()

    # ------------------------------------------------------------------ validation
    def _rebuild(self) -> None:
        """Build the protocol from the form (or take the external one) and check it."""
        self.protocol, self.param_error, self.rig_error = None, None, None
        self.limits_checked = False
        self._show_message("")
        if self._external is not None:
            self.protocol = self._external
        elif self._standard is not None:
            self.protocol = self._build_standard(self._standard)
        if self.protocol is not None:
            self._describe(self.protocol)
            self._check_rig()
        else:
            self.description.setText("")
            self.preview.clear_preview()
            self.prediction_label.clear()
            self.warnings_label.clear()
            self.warnings_label.hide()
        self._schedule_preview()
        self.changed.emit()

    def _build_standard(self, name: str) -> Protocol | None:
        """The standard protocol ``name`` with the form's parameters, or None with the
        problems marked on the form."""
        values = {k: f.value() for k, f in self.fields.items()}
        field_errors: dict[str, str] = {}
        for key, value in values.items():
            if value in ("", []):
                field_errors[key] = "required"
                continue
            try:
                protocols.standard(name, **{key: value})
            except ProtocolError as exc:
                field_errors[key] = exc.reason if exc.param == key else str(exc)
        for key, f in self.fields.items():
            f.set_error(field_errors.get(key))
        if field_errors:
            first = next(iter(field_errors))
            self.param_error = f"{first}: {field_errors[first]}"
            self._show_message("fix the parameters marked in red")
            return None
        try:
            return protocols.standard(name, **values)
        except ProtocolError as exc:
            self.param_error = str(exc)
            if exc.param in self.fields:
                self.fields[exc.param].set_error(exc.reason)
                self._show_message("fix the parameters marked in red")
            else:
                self._show_message(str(exc))
            return None

    def _check_rig(self) -> None:
        """The plan against the rig: devices it needs and the limits they reported."""
        proto, rig = self.protocol, self.rig
        self.rig_error = None
        self.limits_checked = False
        if proto is None or rig is None:
            return
        missing = [r for r in proto.required_roles if r not in rig.devices]
        if missing:
            self._fail(f"{proto.name} needs {' + '.join(proto.required_roles)}; rig "
                       f"{rig.name} has {', '.join(rig.devices)} (no {', '.join(missing)})")
            return
        if self._ranges is None:
            self._show_message("connect the rig's devices to check the protocol against "
                               "their limits (Start needs that check)", warn=True)
            return
        contact = rig.settings.experiment.contact_position
        try:
            proto.validate(protocols.rig_capabilities(self._ranges, proto,
                                                contact_position=contact))
        except ProtocolError as exc:
            self._fail(f"beyond the rig's limits: {exc.reason}")
            return
        self.limits_checked = True
        self._show_message("")

    def _fail(self, message: str) -> None:
        self.rig_error = message
        self._show_message(message)

    def _show_message(self, text: str, warn: bool = False) -> None:
        self.message.setStyleSheet(_WARN_STYLE if warn else _ERROR_STYLE)
        self.message.setText(text)
        self.message.setVisible(bool(text))

    def _describe(self, proto: Protocol) -> None:
        roles = " + ".join(proto.required_roles)
        extra = ""
        if proto.control == "strain" and proto.height:
            depth = displacement_from_strain_3d(proto.peak, proto.height)
            extra = f", peak {fmt_value(proto.peak, '%', 4)} = {fmt_value(depth, 'mm', 4)}"
        elif proto.control == "stress":
            extra = (f", peak {fmt_value(proto.peak, 'kPa', 4)}, camera "
                     f"{proto.frame_rate:.3g} Hz")
        self.description.setText(
            f"<b>{proto.title}</b> — {proto.control} control ({roles}); "
            f"{len(proto.steps)} steps, {fmt_duration(proto.duration)} of rig time{extra}")

    # ------------------------------------------------------------------ preview
    def _schedule_preview(self) -> None:
        self.dry_run_result = None
        self.prediction = None              # of the protocol before: it no longer holds
        self._preview_tag = self._dry_tag = -1   # nor does a result of it still to come
        self.dry_label.clear()
        self.dry_button.setEnabled(self.protocol is not None and self.rig is not None)
        self.prediction_pending = self.protocol is not None and self.rig is not None
        if self.prediction_pending:
            self._debounce.start()

    def _no_prediction(self) -> None:
        """No prediction will come for the protocol shown: Start no longer waits for one."""
        self.prediction_pending = False
        self.changed.emit()

    def _start_preview(self) -> None:
        proto, rig = self.protocol, self.rig
        if proto is None or rig is None:
            self._no_prediction()
            return
        if any(r not in rig.devices for r in proto.required_roles):
            self._no_prediction()
            return
        self.preview.show_setpoint(*proto.preview(2000), proto.control)
        try:
            params = model_params_for(rig.settings, proto, self.preset)
        except (KeyError, ValueError) as exc:
            self.prediction_label.setText(f"no model for the prediction: {exc}")
            self._no_prediction()
            return
        self.prediction = None              # the last protocol's prediction no longer holds
        self.prediction_label.setText("computing the SDVES prediction…")
        self._preview_tag = self.tasks.submit("preview", predict, proto, params, rig.settings)
        if expected_rows(proto, rig.settings) <= AUTO_DRY_RUN_ROWS:
            self.start_dry_run()

    def start_dry_run(self) -> None:
        """Run the protocol on the rig's simulated twin (in a worker process: a fast virtual
        run never competes with the GUI thread)."""
        proto, rig = self.protocol, self.rig
        if proto is None or rig is None:
            return
        self.dry_label.setText("dry run on the simulated twin…")
        self._dry_tag = self.tasks.submit("dryrun", twin_dry_run, proto, rig.config,
                                          rig.source, self.preset, process=True)

    def _task_done(self, kind: str, tag: int, result: Any, error: BaseException | None
                   ) -> None:
        outcome = error if error is not None else result
        if kind == "preview" and tag == self._preview_tag:
            self._preview_done(outcome)
        elif kind == "dryrun" and tag == self._dry_tag:
            self._dry_done(outcome)

    def set_units(self, units: DisplayUnits) -> None:
        """Show forces and pressures in ``units`` from now on: the preview's axes, the
        prediction and the dry run's outcome (shown again)."""
        self.preview.set_units(units)
        if self.prediction is not None:
            self._preview_done(self.prediction)
        if self.dry_run_result is not None:
            self._dry_done(self.dry_run_result)

    def _preview_done(self, pred: dict[str, Any] | BaseException) -> None:
        """Show the prediction of :func:`~app.services.modeling.predict`, or why there is
        none."""
        proto = self.protocol
        if proto is None:
            self._no_prediction()
            return
        if isinstance(pred, BaseException):
            error = pred
            self.prediction = None
            self.prediction_label.setText(f"no prediction: {type(error).__name__}: {error}")
            self.preview.show_response(None, None, proto.control)
            self._no_prediction()
            return
        self.prediction = pred
        limits = self.rig.limits if self.rig else None
        limit = None if limits is None else (
            limits.max_force if proto.control == "strain" else limits.max_strain)
        shown_limit = limit if limit is not None and pred["peak"] > 0.5 * float(limit) else None
        self.preview.show_response(pred["t"], pred["response"], proto.control, shown_limit)
        if pred["quantity"] == "force":
            u = self.preview.units
            text = (f"SDVES prediction: peak force {u.format(pred['peak'], 'N')}, min "
                    f"{u.format(pred['minimum'], 'N', 3)}, final "
                    f"{u.format(pred['final'], 'N', 3)}")
        else:
            text = (f"SDVES prediction: peak strain {100 * pred['peak']:.4g} %, min "
                    f"{100 * pred['minimum']:.3g} %, final {100 * pred['final']:.3g} %")
        self.prediction_label.setText(f"{text}; duration {fmt_duration(pred['duration'])}")
        warnings = prediction_warnings(pred, proto, self.rig.limits if self.rig else
                                       SafetyLimits(), force_unit=self.preview.units.force)
        self.warnings_label.setText("\n".join(f"⚠ {w}" for w in warnings))
        self.warnings_label.setVisible(bool(warnings))
        self._no_prediction()               # in: Start may go (and checks it)

    def _dry_done(self, result: DryRunResult | BaseException) -> None:
        """Show the outcome of the dry run on the rig's twin, or why it failed."""
        if isinstance(result, BaseException):
            error = result
            self.dry_label.setText(f"dry run failed: {type(error).__name__}: {error}")
            self.dry_label.setStyleSheet(_ERROR_STYLE)
            return
        self.dry_run_result = result
        s = result.summary
        peak = math.nan if s.peak is None else s.peak
        low = math.nan if s.minimum is None else s.minimum
        if s.quantity == "force":
            u = self.preview.units
            vals = f"peak force {u.format(peak, 'N')}, min {u.format(low, 'N', 3)}"
        else:
            vals = f"peak strain {100 * peak:.4g} %, min {100 * low:.3g} %"
        trip = (f"LIMIT TRIP: {result.reason}" if result.would_trip
                else f"no limit trip ({result.status})")
        self.dry_label.setStyleSheet(_ERROR_STYLE if result.would_trip else "")
        self.dry_label.setText(f"twin: {vals}, {fmt_duration(s.duration)} incl. set-up; {trip}")
