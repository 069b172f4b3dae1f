"""The rig panel: which rig configuration is in use and one status row per device the rig
names — and only those — with identity, connection state, live reading and the device's
buttons (connect; reference for the stage; tare for the force sensor).

The panel never calls a device: its buttons emit ``action(action, role)``, which the main
window hands to the rig process (:class:`~app.gui.rig_host.RigHost`); statuses come back
through
:meth:`RigPanel.update_status` and, during a run, live readings through
:meth:`RigPanel.show_reading`.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from PyQt6 import QtCore, QtWidgets

from drivers.clock import VirtualClock
from rigs import BUILTIN_RIGS, RigDescription, builtin_rig_path

from .dialogs import choose_path
from .display_units import DisplayUnits
from .formatting import fmt_reading
from .widgets import ERROR_COLOUR, OK_COLOUR, clear_layout

__all__ = ["RigPanel", "DeviceRow", "available_rigs"]

_ROLE_TITLES = {"stage": "Stage", "force": "Force sensor", "pressure": "Pressure",
                "strain": "Strain sensor"}


def available_rigs() -> list[str]:
    """Built-in simulated rigs whose configuration ships, then the lab rig files."""
    out = [name for name in BUILTIN_RIGS if builtin_rig_path(name).is_file()]
    lab = Path(__file__).resolve().parents[2] / "drivers" / "rigs"
    out += [str(p) for p in sorted(lab.glob("*.toml"))]
    return out


class DeviceRow:
    """The widgets of one device's status row (attributes are public for tests)."""

    ROWS = 3  # grid rows per device

    def __init__(self, role: str, grid: QtWidgets.QGridLayout, row: int,
                 emit: Callable[[str, str], None]) -> None:
        """The row of device ``role`` on grid rows ``row``.. of ``grid``; its buttons call
        ``emit(action, role)``."""
        self.role = role
        #: the units the reading is shown in (the panel's, View ▸ Units)
        self.units = DisplayUnits()
        self.last_reading: float | None = None
        self.title = QtWidgets.QLabel(f"<b>{_ROLE_TITLES.get(role, role)}</b>")
        self.identity = QtWidgets.QLabel("—")
        self.identity.setWordWrap(True)
        self.identity.setStyleSheet("color: #444")
        self.state = QtWidgets.QLabel("not connected")
        self.reading = QtWidgets.QLabel("—")
        self.reading.setMinimumWidth(150)
        self.connect_button = QtWidgets.QPushButton("Connect")
        self.connect_button.clicked.connect(lambda: emit("connect", role))
        self.extra_button: QtWidgets.QPushButton | None = None
        if role == "stage":
            self.extra_button = QtWidgets.QPushButton("Reference")
            self.extra_button.setToolTip("home the axis (reference move)")
            self.extra_button.clicked.connect(lambda: emit("reference", role))
        elif role == "force":
            self.extra_button = QtWidgets.QPushButton("Tare")
            self.extra_button.setToolTip("average the unloaded signal for 1 s as the zero")
            self.extra_button.clicked.connect(lambda: emit("tare", role))
        grid.addWidget(self.title, row, 0)
        grid.addWidget(self.state, row, 1, 1, 3)
        grid.addWidget(self.reading, row + 1, 0, 1, 2)
        grid.addWidget(self.connect_button, row + 1, 2)
        if self.extra_button is not None:
            grid.addWidget(self.extra_button, row + 1, 3)
        grid.addWidget(self.identity, row + 2, 0, 1, 4)
        self._set_state("not connected", "gray")

    def _set_state(self, text: str, colour: str) -> None:
        self.state.setText(text)
        self.state.setStyleSheet(f"color: {colour}; font-weight: bold")

    def update(self, st: dict) -> None:
        """Show a device status dict (:class:`~app.gui.device_jobs.DeviceJobs`)."""
        info = st.get("identity")
        if info is not None:
            parts = [info.model or info.name]
            if info.serial:
                parts.append(f"serial {info.serial}")
            if info.firmware:
                parts.append(f"firmware {info.firmware}")
            self.identity.setText("  ·  ".join(parts))
        if st.get("error"):
            kind = st["error"].split(":", 1)[0]
            if st.get("connected"):
                text = f"error: {kind}"
            elif info is not None:
                text = f"connection lost: {kind}"
            else:
                text = f"not available: {kind}"
            self._set_state(text, ERROR_COLOUR)
            self.identity.setToolTip(st["error"])
            self.state.setToolTip(st["error"])
        elif st.get("connected"):
            text = "connected"
            if self.role == "stage":
                text += ", referenced" if st.get("referenced") else ", not referenced"
            self._set_state(text, OK_COLOUR)
            self.state.setToolTip("")
        else:
            self._set_state("not connected", "gray")
        self.connect_button.setText("Reconnect" if st.get("connected") else "Connect")
        if st.get("reading") is not None:
            self.show_reading(st["reading"])
        if self.role == "force" and st.get("offset") is not None:
            self.reading.setToolTip(f"tare offset {st['offset']:.6g} V")

    def show_reading(self, value: float) -> None:
        """Show a live reading (SI) in the row's display unit."""
        self.last_reading = value
        self.reading.setText(fmt_reading(self.role, value, self.units))


class RigPanel(QtWidgets.QGroupBox):
    """Rig selection and device status rows.

    Signals:
        rigRequested(spec): the user picked another rig (built-in name or .toml path).
        action(action, role): a device button was pressed ("connect", "reference", "tare").
    """

    rigRequested = QtCore.pyqtSignal(str)
    action = QtCore.pyqtSignal(str, str)

    def __init__(self, parent=None):
        super().__init__("Rig", parent)
        layout = QtWidgets.QVBoxLayout(self)
        top = QtWidgets.QHBoxLayout()
        self.selector = QtWidgets.QComboBox()
        for spec in available_rigs():
            self.selector.addItem(Path(spec).name if spec.endswith(".toml") else spec, spec)
        self.selector.activated.connect(self._picked)
        self.open_button = QtWidgets.QPushButton("Open rig file…")
        self.open_button.clicked.connect(self._open_file)
        self.connect_all = QtWidgets.QPushButton("Connect all")
        self.connect_all.clicked.connect(lambda: self.action.emit("connect", ""))
        top.addWidget(self.selector, 1)
        top.addWidget(self.open_button)
        top.addWidget(self.connect_all)
        layout.addLayout(top)
        self.summary = QtWidgets.QLabel()
        self.summary.setWordWrap(True)
        layout.addWidget(self.summary)
        self._rows_box = QtWidgets.QWidget()
        self._grid = QtWidgets.QGridLayout(self._rows_box)
        self._grid.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self._rows_box)
        self.rows: dict[str, DeviceRow] = {}
        #: the units the readings are shown in (View ▸ Units)
        self.units = DisplayUnits()
        self.rig: RigDescription | None = None
        self._running = False

    # ------------------------------------------------------------------ rig
    def set_rig(self, rig: RigDescription) -> None:
        """Show ``rig``: its name, clock and exactly the devices it names."""
        self.rig = rig
        clear_layout(self._grid)
        self.rows = {}
        for i, role in enumerate(rig.devices):
            self.rows[role] = DeviceRow(role, self._grid, DeviceRow.ROWS * i, self.action.emit)
            self.rows[role].units = self.units
        clock = ("virtual clock (simulated time)" if isinstance(rig.clock, VirtualClock)
                 else "wall clock")
        kind = "simulated rig" if rig.simulated else "hardware rig"
        self.summary.setText(f"<b>{rig.name}</b> <small>({Path(rig.source).name})</small> — "
                             f"{kind}, {clock}")
        self.summary.setToolTip(rig.source)
        index = self.selector.findData(rig.source)
        if index < 0:
            index = self.selector.findText(rig.name)
        if index < 0:
            self.selector.addItem(Path(rig.source).name, rig.source)
            index = self.selector.count() - 1
        self.selector.setCurrentIndex(index)

    def update_status(self, role: str, st: dict) -> None:
        """Show a device status; during a run the row keeps saying the run owns it."""
        if role in self.rows:
            self.rows[role].update(st)
            if self._running:
                self.rows[role]._set_state("in use by the run", "#1f5fa8")

    def set_units(self, units: DisplayUnits) -> None:
        """Show the readings in ``units`` from now on (the last ones at once)."""
        self.units = units
        for row in self.rows.values():
            row.units = units
            if row.last_reading is not None:
                row.show_reading(row.last_reading)

    def show_reading(self, role: str, value: float) -> None:
        """Show a live reading (SI) of ``role`` (from the run's data during a run)."""
        if role in self.rows:
            self.rows[role].show_reading(value)

    def set_running(self, running: bool) -> None:
        """During a run the devices belong to the runner: no buttons, no rig change."""
        self._running = running
        for row in self.rows.values():
            row.connect_button.setEnabled(not running)
            if row.extra_button is not None:
                row.extra_button.setEnabled(not running)
            if running:
                row._set_state("in use by the run", "#1f5fa8")
        for w in (self.selector, self.open_button, self.connect_all):
            w.setEnabled(not running)

    # ------------------------------------------------------------------ user
    def _picked(self, index: int) -> None:
        spec = self.selector.itemData(index)
        if self.rig is None or not self._is_current(spec):
            self.rigRequested.emit(spec)

    def _is_current(self, spec: str) -> bool:
        """Whether the rig file ``spec`` (a built-in name or a path) is the rig shown."""
        if self.rig is None:
            return False
        if spec == self.rig.source:
            return True
        return spec in BUILTIN_RIGS and str(builtin_rig_path(spec)) == self.rig.source

    def _open_file(self) -> None:
        choose_path(self, "open", "Open rig configuration", "", self.rigRequested.emit,
                    "Rig files (*.toml)")
