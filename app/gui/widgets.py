"""Small widget helpers and the status colours the panels share."""
from __future__ import annotations

from PyQt6 import QtCore, QtGui, QtWidgets

__all__ = ["OK_COLOUR", "WARN_COLOUR", "ERROR_COLOUR", "clear_layout", "ElidedLabel",
           "wrap_in_place", "show_whole"]

OK_COLOUR = "#2a8a2a"
WARN_COLOUR = "#a65c00"
ERROR_COLOUR = "#c81e3c"


def clear_layout(layout: QtWidgets.QLayout) -> None:
    """Remove every item of ``layout`` and delete its widgets (a form rebuilt from scratch)."""
    while layout.count():
        item = layout.takeAt(0)
        widget = item.widget() if item is not None else None
        if widget is not None:
            widget.deleteLater()


class ElidedLabel(QtWidgets.QLabel):
    """One line of text cut with "…" at the width its layout gives it, the whole text in its
    tooltip: however long the text (a limit trip's reason, a stage fault), the label never
    asks for more width, so it cannot widen its dock. :meth:`text` is the whole text."""

    def __init__(self, text: str = "", parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self._whole = ""
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                           QtWidgets.QSizePolicy.Policy.Preferred)
        self.setText(text)

    def setText(self, text: str | None) -> None:  # noqa: N802 - Qt's name
        """Show ``text`` (elided to the width), whole in the tooltip."""
        self._whole = text or ""
        self.setToolTip(self._whole)
        self._elide()

    def text(self) -> str:
        """The whole text (not the elided one shown)."""
        return self._whole

    def resizeEvent(self, event: QtGui.QResizeEvent | None) -> None:  # noqa: N802
        """Elide again for the new width."""
        super().resizeEvent(event)
        self._elide()

    def _elide(self) -> None:
        shown = self.fontMetrics().elidedText(self._whole, QtCore.Qt.TextElideMode.ElideRight,
                                              max(self.width(), 1))
        super().setText(shown)


def wrap_in_place(label: QtWidgets.QLabel) -> QtWidgets.QLabel:
    """Make ``label`` wrap its text to the width its layout gives it and never ask for more
    (a word longer than the line, e.g. a path, is cut at the edge: :func:`show_whole` puts
    the whole text in the tooltip). Returns the label."""
    label.setWordWrap(True)
    label.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                        QtWidgets.QSizePolicy.Policy.Preferred)
    return label


def show_whole(label: QtWidgets.QLabel, text: str) -> None:
    """Set a wrapped label's text with the whole of it in its tooltip."""
    label.setText(text)
    label.setToolTip(text)
