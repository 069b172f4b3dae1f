"""The emergency stop that nothing can cover: an application-wide event filter watching the
EMERGENCY STOP button's place on the screen and the stop key before any widget, menu or
drop-down sees them.

Qt gives an open popup (a menu, a drop-down's list, a plot's context menu) every mouse press
of the application, also one outside it — which it swallows to close itself — and the
keyboard. An application event filter sees each event before its receiver, so
:class:`StopGuard` acts first:

- a mouse press whose screen position is inside the stop button's rectangle, while the
  button is shown, stops — whether a popup covers the button (the press lands on the popup),
  a popup is open elsewhere (the press would only close it) or nothing is open (the press
  lands on the button); neither the press nor its release goes further (a menu item under
  it is not triggered);
- the stop key (:data:`STOP_KEY`, F12: a key no dialog uses; Esc still cancels a dialog)
  stops from any window of the application, whatever has the keyboard;
- every open popup is closed by the stop (the window behind it is visible again);
- a dialog or a floating dock shown or moved over the stop button is moved below it, so no
  window of the application hides the button (a popup may lie over it: a press there
  stops, as above).

The guard reacts on the press (not on the release, as a push button does): the stop does not
wait for the finger to lift. It calls ``on_stop()`` once per press or key press (auto-repeat
ignored).
"""
from __future__ import annotations

from collections.abc import Callable

from PyQt6 import QtCore, QtGui, QtWidgets

__all__ = ["StopGuard", "STOP_KEY", "STOP_KEY_TEXT", "close_popups"]

#: the emergency-stop key, application-wide
STOP_KEY = QtCore.Qt.Key.Key_F12
#: how the key is named in tooltips, menus and the README
STOP_KEY_TEXT = "F12"

#: a dialog pushed out of the stop button's way keeps this gap below it (px)
_GAP = 8


def close_popups(limit: int = 20) -> int:
    """Close every open popup (menus, drop-down lists), innermost first; returns how many."""
    closed = 0
    while closed < limit:
        popup = QtWidgets.QApplication.activePopupWidget()
        if popup is None:
            break
        popup.close()
        closed += 1
    return closed


class StopGuard(QtCore.QObject):
    """Application event filter for one stop button (see the module docstring).

    Args:
        button: the EMERGENCY STOP button (its screen rectangle is watched).
        on_stop: called on the GUI thread for every stop (press on the button's place or
            the stop key).

    Attributes:
        stops: how many stops the guard gave (tests read it).
    """

    def __init__(self, button: QtWidgets.QAbstractButton, on_stop: Callable[[], None],
                 parent: QtCore.QObject | None = None) -> None:
        # PyQt6's stub types QObject's parent and event filters as typing.Self (the class of
        # the receiver), not QObject: the ignores below are about that stub only
        super().__init__(parent=parent)  # type: ignore[arg-type]
        self.button = button
        self.on_stop = on_stop
        self.stops = 0
        self._last_press: tuple[int, QtCore.QPoint] | None = None
        self._swallow_release = False

    def install(self) -> None:
        """Watch every event of the application (until :meth:`remove`)."""
        app: QtCore.QCoreApplication | None = QtWidgets.QApplication.instance()
        if app is not None:
            app.installEventFilter(self)  # type: ignore[arg-type]

    def remove(self) -> None:
        """Stop watching (the window closes)."""
        app: QtCore.QCoreApplication | None = QtWidgets.QApplication.instance()
        if app is not None:
            app.removeEventFilter(self)  # type: ignore[arg-type]

    def button_rect(self) -> QtCore.QRect | None:
        """The stop button's rectangle in screen coordinates (None while it is not shown)."""
        b = self.button
        try:
            if not b.isVisible():
                return None
            return QtCore.QRect(b.mapToGlobal(QtCore.QPoint(0, 0)), b.size())
        except RuntimeError:        # the button is gone (window deleted)
            return None

    def eventFilter(self, obj: QtCore.QObject | None,  # noqa: N802 - Qt's name
                    event: QtCore.QEvent | None) -> bool:
        """Stop on a press on the button's place or the stop key; keep dialogs off it."""
        if event is None:
            return False
        kind = event.type()
        if kind in (QtCore.QEvent.Type.MouseButtonPress, QtCore.QEvent.Type.MouseButtonDblClick
                    ) and isinstance(event, QtGui.QMouseEvent):
            where = event.globalPosition().toPoint()
            rect = self.button_rect()
            if rect is None or not rect.contains(where):
                return False
            press = (event.timestamp(), where)
            if press != self._last_press:   # Qt may replay a press that closed a popup
                self._last_press = press
                self._stop()
            self._swallow_release = True
            return True
        elif kind == QtCore.QEvent.Type.MouseButtonRelease and self._swallow_release:
            self._swallow_release = False   # the stop's own release triggers nothing
            return True
        elif kind == QtCore.QEvent.Type.KeyPress and isinstance(event, QtGui.QKeyEvent):
            if event.key() == STOP_KEY:
                if not event.isAutoRepeat():
                    self._stop()
                return True
        elif kind in (QtCore.QEvent.Type.Show, QtCore.QEvent.Type.Move) and isinstance(
                obj, QtWidgets.QWidget) and obj.isWindow() and obj.windowType() not in (
                QtCore.Qt.WindowType.Popup, QtCore.Qt.WindowType.ToolTip):
            self._keep_off_button(obj)
        return False

    def _stop(self) -> None:
        close_popups()
        self.stops += 1
        self.on_stop()

    def _keep_off_button(self, dialog: QtWidgets.QWidget) -> None:
        """Move ``dialog`` (a dialog, a floating dock: any window of the application but a
        popup) below the stop button when its frame would cover it."""
        rect = self.button_rect()
        if rect is None or dialog is self.button.window():
            return
        frame = dialog.frameGeometry()
        if frame.intersects(rect):
            dialog.move(frame.x(), rect.bottom() + _GAP)
