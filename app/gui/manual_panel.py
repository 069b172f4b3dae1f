"""Manual control of the rig outside runs, as in the vendors' own tools: move the stage to a
position or jog it by a step, stop it, reference it; tare the force sensor; set a pressure or
vent. Only the devices the rig has are offered.

Every value is checked against what the device reported (travel range, maximum velocity,
pressure range and limits) before anything is sent; a value outside is refused with the
reason in the panel. The panel never calls a device: ``command(action, role, value)`` goes
to the rig process (:class:`~app.gui.rig_host.RigHost`), which checks again. During a run
the panel is disabled: the run owns the devices.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from PyQt6 import QtCore, QtWidgets

from core.units import parse_quantity

from .manual_checks import check_move, check_pressure, check_velocity
from .widgets import ERROR_COLOUR

if TYPE_CHECKING:
    from rigs import RigDescription

__all__ = ["ManualPanel", "check_move", "check_velocity", "check_pressure"]


class ManualPanel(QtWidgets.QGroupBox):
    """Manual control of the rig's devices (outside runs).

    Signals:
        command(action, role, value): "move" (stage, (position m, velocity m/s)),
            "stop" (stage), "reference" (stage), "tare" (force), "pressure" (pressure, Pa),
            "vent" (pressure); sent only after the checks passed.
    """

    command = QtCore.pyqtSignal(str, str, object)

    def __init__(self, parent=None):
        super().__init__("Manual control", parent)
        self._layout = QtWidgets.QGridLayout(self)
        self.limits: dict[str, dict] = {}
        self.position: float | None = None
        self.roles: tuple[str, ...] = ()
        self.message = QtWidgets.QLabel()
        self.message.setWordWrap(True)
        self.message.setStyleSheet(f"color: {ERROR_COLOUR}")
        self.widgets: list[QtWidgets.QWidget] = []
        self._running = False

    # ------------------------------------------------------------------ building
    def set_rig(self, rig: RigDescription) -> None:
        """Offer controls for exactly the devices ``rig`` has."""
        while self._layout.count():
            item = self._layout.takeAt(0)
            widget = item.widget() if item is not None else None
            if widget is not None and widget is not self.message:
                widget.deleteLater()
        self.widgets, self.limits, self.position = [], {}, None
        self.roles = tuple(rig.devices)
        row = 0
        if "stage" in rig.devices:
            self.target = self._field("position", "e.g. 17.5 mm", row, ("Move to", self._move))
            self.velocity = self._field("velocity", "e.g. 0.5 mm/s", row + 1)
            self.velocity.setText("0.5 mm/s")
            self.jog_step = self._field("jog step", "e.g. 0.1 mm", row + 2)
            self.jog_step.setText("0.1 mm")
            jogs = QtWidgets.QHBoxLayout()
            self.jog_up = self._button("▲ up", lambda: self._jog(-1.0))
            self.jog_up.setToolTip("one jog step up, away from the packing")
            self.jog_down = self._button("▼ down", lambda: self._jog(1.0))
            self.jog_down.setToolTip("one jog step down, into the packing")
            self.stop = self._button("Stop", lambda: self.command.emit("stop", "stage", None))
            self.reference = self._button("Reference",
                                          lambda: self.command.emit("reference", "stage", None))
            for b in (self.jog_up, self.jog_down, self.stop, self.reference):
                jogs.addWidget(b)
            self._layout.addLayout(jogs, row + 3, 0, 1, 3)
            row += 4
        if "force" in rig.devices:
            self.tare = self._button("Tare the force sensor",
                                     lambda: self.command.emit("tare", "force", None))
            self._layout.addWidget(self.tare, row, 0, 1, 3)
            row += 1
        if "pressure" in rig.devices:
            self.setpoint = self._field("pressure", "e.g. 5 kPa", row, ("Set", self._set_pressure))
            self.vent = self._button("Vent", lambda: self.command.emit("vent", "pressure", None))
            self._layout.addWidget(self.vent, row + 1, 0, 1, 3)
            row += 2
        self._layout.addWidget(self.message, row, 0, 1, 3)
        self.message.clear()
        self.set_running(self._running)

    def _button(self, text: str, slot: Callable[[], None]) -> QtWidgets.QPushButton:
        b = QtWidgets.QPushButton(text)
        b.clicked.connect(slot)
        self.widgets.append(b)
        return b

    def _field(self, label: str, hint: str, row: int,
               action: tuple[str, Callable[[], None]] | None = None) -> QtWidgets.QLineEdit:
        """A labelled entry on grid ``row``; with ``action`` (button text, slot) a button
        beside it, and Return in the entry, run the slot."""
        edit = QtWidgets.QLineEdit()
        edit.setPlaceholderText(hint)
        self._layout.addWidget(QtWidgets.QLabel(label), row, 0)
        self._layout.addWidget(edit, row, 1)
        self.widgets.append(edit)
        if action is not None:
            text, slot = action
            self._layout.addWidget(self._button(text, slot), row, 2)
            edit.returnPressed.connect(slot)
        return edit

    # ------------------------------------------------------------------ state
    def set_limits(self, role: str, limits: dict) -> None:
        """What ``role`` reported (device status ``limits``)."""
        self.limits[role] = dict(limits)

    def set_position(self, position: float | None) -> None:
        """The stage's last reading (m): the base of a jog."""
        self.position = position

    def set_running(self, running: bool) -> None:
        """Disabled during a run (the run owns the devices)."""
        self._running = running
        for w in self.widgets:
            w.setEnabled(not running)
        self.setToolTip("disabled during a run: the run owns the devices" if running else "")

    # ------------------------------------------------------------------ actions
    def _refuse(self, why: str) -> None:
        self.message.setText(why)

    def _read(self, edit: QtWidgets.QLineEdit, dim: str) -> float | None:
        try:
            return parse_quantity(edit.text().strip(), dim)
        except (ValueError, ArithmeticError) as exc:
            self._refuse(str(exc))
            return None

    def _send_move(self, target: float) -> None:
        lim = self.limits.get("stage", {})
        v = self._read(self.velocity, "velocity")
        if v is None:
            return
        why = check_move(target, lim) or check_velocity(v, lim)
        if why:
            self._refuse(f"not moved: {why}")
            return
        self.message.clear()
        self.command.emit("move", "stage", (target, v))

    def _move(self) -> None:
        target = self._read(self.target, "length")
        if target is not None:
            self._send_move(target)

    def _jog(self, direction: float) -> None:
        step = self._read(self.jog_step, "length")
        if step is None:
            return
        if not step > 0:
            self._refuse("the jog step must be > 0")
            return
        if self.position is None:
            self._refuse("not moved: the stage position is not known yet (connect it)")
            return
        self._send_move(self.position + direction * step)

    def _set_pressure(self) -> None:
        p = self._read(self.setpoint, "pressure")
        if p is None:
            return
        why = check_pressure(p, self.limits.get("pressure", {}))
        if why:
            self._refuse(f"not set: {why}")
            return
        self.message.clear()
        self.command.emit("pressure", "pressure", p)
