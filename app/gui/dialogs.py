"""The GUI's dialogs, all non-modal: while any of them is open the main window keeps taking
input, so EMERGENCY STOP (button and F12) always acts.

A modal dialog (``QFileDialog.getOpenFileName``, ``QMessageBox.question``) blocks input to
every other window of the application until it closes; none is used anywhere in the GUI.
Each function here shows its dialog and returns at once; the answer arrives through the
callback. Every dialog shown is kept in :data:`OPEN_DIALOGS` while it is open (tests open
each one and press the stop).
"""
from __future__ import annotations

from typing import Callable

from PyQt6 import QtCore, QtWidgets

__all__ = ["choose_path", "ask", "notify", "OPEN_DIALOGS", "PATH_MODES"]

#: Dialogs currently shown (non-modal), oldest first.
OPEN_DIALOGS: list[QtWidgets.QDialog] = []

#: mode → (QFileDialog file mode, accept mode)
PATH_MODES = {
    "open": (QtWidgets.QFileDialog.FileMode.ExistingFile,
             QtWidgets.QFileDialog.AcceptMode.AcceptOpen),
    "save": (QtWidgets.QFileDialog.FileMode.AnyFile,
             QtWidgets.QFileDialog.AcceptMode.AcceptSave),
    "directory": (QtWidgets.QFileDialog.FileMode.Directory,
                  QtWidgets.QFileDialog.AcceptMode.AcceptOpen),
}


def _track(dialog: QtWidgets.QDialog) -> QtWidgets.QDialog:
    """Show ``dialog`` non-modally and keep it in :data:`OPEN_DIALOGS` until it closes."""
    dialog.setWindowModality(QtCore.Qt.WindowModality.NonModal)
    dialog.setModal(False)
    dialog.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose, True)
    OPEN_DIALOGS.append(dialog)

    def forget(*_args: object) -> None:
        if dialog in OPEN_DIALOGS:
            OPEN_DIALOGS.remove(dialog)

    dialog.finished.connect(forget)
    dialog.destroyed.connect(forget)
    dialog.show()
    dialog.raise_()
    return dialog


def choose_path(parent: QtWidgets.QWidget, mode: str, title: str, directory: str,
                on_chosen: Callable[[str], None], name_filter: str = "",
                default_suffix: str = "") -> QtWidgets.QFileDialog:
    """A non-modal file dialog; ``on_chosen(path)`` runs when the user accepts.

    Args:
        mode: "open" (an existing file), "save" (a file to write) or "directory".
        name_filter: e.g. "Rig files (*.toml)"; several separated by ";;".
        default_suffix: appended to a saved name without one ("png").
    Raises:
        ValueError: an unknown ``mode``.
    """
    if mode not in PATH_MODES:
        raise ValueError(f"unknown file dialog mode {mode!r} (one of {', '.join(PATH_MODES)})")
    file_mode, accept = PATH_MODES[mode]
    dialog = QtWidgets.QFileDialog(parent, title, directory, name_filter)
    # Qt's own dialog: a platform's native one may be modal whatever we ask for
    dialog.setOption(QtWidgets.QFileDialog.Option.DontUseNativeDialog, True)
    dialog.setFileMode(file_mode)
    dialog.setAcceptMode(accept)
    if mode == "directory":
        dialog.setOption(QtWidgets.QFileDialog.Option.ShowDirsOnly, True)
    if default_suffix:
        dialog.setDefaultSuffix(default_suffix)

    def accepted() -> None:
        files = dialog.selectedFiles()
        if files:
            on_chosen(files[0])

    dialog.accepted.connect(accepted)
    _track(dialog)
    return dialog


def ask(parent: QtWidgets.QWidget, title: str, text: str,
        on_yes: Callable[[], None]) -> QtWidgets.QMessageBox:
    """A non-modal Yes/No question (No is the default); ``on_yes()`` runs on Yes."""
    box = QtWidgets.QMessageBox(QtWidgets.QMessageBox.Icon.Question, title, text,
                                QtWidgets.QMessageBox.StandardButton.Yes
                                | QtWidgets.QMessageBox.StandardButton.No, parent)
    box.setDefaultButton(QtWidgets.QMessageBox.StandardButton.No)

    def clicked(button: QtWidgets.QAbstractButton) -> None:
        if box.standardButton(button) == QtWidgets.QMessageBox.StandardButton.Yes:
            on_yes()

    box.buttonClicked.connect(clicked)
    _track(box)
    return box


def notify(parent: QtWidgets.QWidget, title: str, text: str,
           warning: bool = False) -> QtWidgets.QMessageBox:
    """A non-modal message (end of a run, a limit trip) that also asks the window system to
    draw attention to the window (taskbar flash) when it is not active."""
    icon = (QtWidgets.QMessageBox.Icon.Warning if warning
            else QtWidgets.QMessageBox.Icon.Information)
    box = QtWidgets.QMessageBox(icon, title, text, QtWidgets.QMessageBox.StandardButton.Ok,
                                parent)
    _track(box)
    QtWidgets.QApplication.alert(parent.window() if parent is not None else box, 0)
    return box
