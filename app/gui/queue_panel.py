"""The queue panel: a queue of runs and rests set up in the GUI — the current protocol added
with its settings, entries reordered, removed and edited (settings, sample, operator, notes,
rests), a queue file loaded and saved — with each entry's end and the queue's as clock time.

The panel holds the entries as the ``[[run]]`` tables of a queue file; the file format, its
checks (every bad entry with the services' own message), its writer and the schedule are
:mod:`app.services.queue`'s (:func:`~app.services.queue.queue_text`,
:func:`~app.services.queue.parse_queue`, :func:`~app.services.queue.load_queue`,
:func:`~app.services.queue.schedule`, :func:`~app.services.queue.clock_time`): the panel
checks the text it would save after every change. Running the queue is the main window's
(:mod:`app.gui.queue_run`): "Run queue" asks for it, "Stop queue" (or Abort, or EMERGENCY
STOP) stops it.
"""
from __future__ import annotations

import datetime as dt
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from PyQt6 import QtCore, QtGui, QtWidgets

from protocols import ProtocolError
from protocols.quantities import parse_override

from ..services.queue import (
    Queue,
    QueueError,
    clock_time,
    load_queue,
    parse_queue,
    queue_text,
    schedule,
)
from .dialogs import choose_path
from .formatting import fmt_duration
from .widgets import ERROR_COLOUR

__all__ = ["QueuePanel", "UNSAVED_NAME", "settings_text", "read_settings"]

#: the name the queue's messages use before it is saved (in the runs folder)
UNSAVED_NAME = "unsaved-queue.toml"
#: the keys the editor shows for a run (the others an entry has are kept as they are)
_RUN_FIELDS = ("sample", "operator", "notes")


def settings_text(settings: Mapping[str, Any]) -> str:
    """A run's ``set`` table as the editor shows it: one ``key = value`` per line."""
    def shown(v: Any) -> str:
        return ("true" if v else "false") if isinstance(v, bool) else str(v)

    return "\n".join(f"{k} = {shown(v)}" for k, v in settings.items())


def read_settings(text: str) -> dict[str, Any]:
    """The editor's settings text → a ``set`` table: one ``key = value`` per line (blank
    lines skipped), each value read as ``softrig run --set`` reads it (a bare number is SI,
    else a text with its unit). ValueError naming the line that is not ``key = value``."""
    out: dict[str, Any] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = (part.strip() for part in line.partition("="))
        if not sep or not key:
            raise ValueError(f"settings line {number}: expected key = value, got {line!r}")
        try:
            out[key] = parse_override(f"set {key}", value)
        except ProtocolError as exc:
            raise ValueError(f"settings line {number}: {exc}") from None
    return out


class QueuePanel(QtWidgets.QGroupBox):
    """A queue of entries (``[[run]]`` tables) with its check and its schedule.

    Signals:
        addRequested(): "Add protocol" pressed (the main window adds the protocol panel's
            protocol with :meth:`add_entry`).
        changed(): the entries or their check changed.
        gridRequested(axes, rest): "Add grid" pressed: ``axes`` the grid's lines
            (``key=v1,v2,…``, as ``softrig queue build --vary``), ``rest`` the rest between
            its runs ("" for none).
        runRequested(): "Run queue" pressed.
        stopRequested(): "Stop queue" pressed.

    Attributes:
        entries: the ``[[run]]`` tables, in order (as :func:`queue_text` writes them).
        queue: the checked queue of the entries (None: empty or a problem).
        problems: the services' messages about the entries ("" when none).
        path: the queue file loaded or saved (None: not saved yet).
        runs_dir: where an unsaved queue is said to be (the runs folder).
        now: the present as an aware datetime (the schedule's start; tests replace it).
    """

    addRequested = QtCore.pyqtSignal()
    changed = QtCore.pyqtSignal()
    gridRequested = QtCore.pyqtSignal(list, str)
    runRequested = QtCore.pyqtSignal()
    stopRequested = QtCore.pyqtSignal()

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__("Queue", parent)
        self.entries: list[dict[str, Any]] = []
        self.queue: Queue | None = None
        self.problems = ""
        self.path: Path | None = None
        self.runs_dir = "runs"
        self.now: Callable[[], dt.datetime] = lambda: dt.datetime.now().astimezone()
        self._running = False
        layout = QtWidgets.QVBoxLayout(self)
        top = QtWidgets.QHBoxLayout()
        self.add_button = QtWidgets.QPushButton("Add protocol")
        self.add_button.setToolTip("add the protocol panel's protocol with its settings, "
                                   "and the run panel's sample, operator and notes")
        self.add_button.clicked.connect(self.addRequested.emit)
        self.rest_edit = QtWidgets.QLineEdit("1 h")
        self.rest_edit.setToolTip("a wait at zero strain: nothing moves, nothing is recorded")
        self.rest_edit.setMaximumWidth(80)
        self.rest_button = QtWidgets.QPushButton("Add rest")
        self.rest_button.clicked.connect(lambda: self.add_entry({"rest":
                                                                 self.rest_edit.text()}))
        self.load_button = QtWidgets.QPushButton("Load…")
        self.load_button.clicked.connect(self._open_dialog)
        self.save_button = QtWidgets.QPushButton("Save…")
        self.save_button.clicked.connect(self._save_dialog)
        for widget in (self.add_button, self.rest_edit, self.rest_button, self.load_button,
                       self.save_button):
            top.addWidget(widget)
        top.addStretch(1)
        layout.addLayout(top)
        middle = QtWidgets.QHBoxLayout()
        self.list = QtWidgets.QListWidget()
        self.list.currentRowChanged.connect(self._show_entry)
        middle.addWidget(self.list, 1)
        side = QtWidgets.QVBoxLayout()
        self.up_button = QtWidgets.QPushButton("Up")
        self.up_button.clicked.connect(lambda: self.move_entry(self.list.currentRow(), -1))
        self.down_button = QtWidgets.QPushButton("Down")
        self.down_button.clicked.connect(lambda: self.move_entry(self.list.currentRow(), 1))
        self.remove_button = QtWidgets.QPushButton("Remove")
        self.remove_button.clicked.connect(lambda: self.remove(self.list.currentRow()))
        for widget in (self.up_button, self.down_button, self.remove_button):
            side.addWidget(widget)
        side.addStretch(1)
        middle.addLayout(side)
        layout.addLayout(middle, 1)
        grid = QtWidgets.QHBoxLayout()
        self.grid_edit = QtWidgets.QPlainTextEdit()
        self.grid_edit.setPlaceholderText("rate=1e-3,2e-3\nhold=500 s,1000 s")
        self.grid_edit.setToolTip("a grid of settings for the protocol shown: one "
                                  "`parameter=value,value,…` per line (as `softrig queue "
                                  "build --vary`); one run per combination, in order")
        self.grid_edit.setMaximumHeight(54)
        self.grid_rest = QtWidgets.QLineEdit()
        self.grid_rest.setPlaceholderText("rest between")
        self.grid_rest.setMaximumWidth(100)
        self.grid_button = QtWidgets.QPushButton("Add grid")
        self.grid_button.clicked.connect(lambda: self.gridRequested.emit(
            [line for line in self.grid_edit.toPlainText().splitlines() if line.strip()],
            self.grid_rest.text().strip()))
        grid.addWidget(self.grid_edit, 1)
        grid.addWidget(self.grid_rest)
        grid.addWidget(self.grid_button)
        layout.addLayout(grid)
        self.editor = QtWidgets.QWidget()
        form = QtWidgets.QFormLayout(self.editor)
        form.setContentsMargins(0, 0, 0, 0)
        self.settings_edit = QtWidgets.QPlainTextEdit()
        self.settings_edit.setPlaceholderText("rate = 1e-3 /s\nhold = 500 s")
        self.settings_edit.setMaximumHeight(70)
        self.settings_edit.setToolTip("one `key = value` per line, as `softrig run --set`")
        self.rest_field = QtWidgets.QLineEdit()
        self.fields = {key: QtWidgets.QLineEdit() for key in _RUN_FIELDS}
        form.addRow("settings", self.settings_edit)
        form.addRow("rest", self.rest_field)
        for key, edit in self.fields.items():
            form.addRow(key, edit)
        self.apply_button = QtWidgets.QPushButton("Apply to the entry")
        self.apply_button.clicked.connect(self.apply_edit)
        form.addRow(self.apply_button)
        layout.addWidget(self.editor)
        self.problems_view = QtWidgets.QPlainTextEdit()   # any length: never widens the dock
        self.problems_view.setReadOnly(True)
        self.problems_view.setMaximumHeight(80)
        self.problems_view.setStyleSheet(f"color: {ERROR_COLOUR}")
        layout.addWidget(self.problems_view)
        self.schedule_label = QtWidgets.QLabel()
        self.schedule_label.setWordWrap(True)
        layout.addWidget(self.schedule_label)
        run_row = QtWidgets.QHBoxLayout()
        self.run_button = QtWidgets.QPushButton("Run queue")
        self.run_button.setToolTip("save the queue, then run its entries not completed yet on "
                                   "this rig, one after another (the state is kept beside "
                                   "the queue file: `softrig queue FILE --resume` continues "
                                   "it); a run that fails or trips stops the queue")
        self.run_button.clicked.connect(self.runRequested.emit)
        self.stop_button = QtWidgets.QPushButton("Stop queue")
        self.stop_button.setToolTip("abort the run going on (safe state) and start no "
                                    "other entry")
        self.stop_button.setEnabled(False)
        self.stop_button.clicked.connect(self.stopRequested.emit)
        run_row.addWidget(self.run_button)
        run_row.addWidget(self.stop_button)
        run_row.addStretch(1)
        layout.addLayout(run_row)
        self.status = QtWidgets.QPlainTextEdit()       # the queue's progress and outcome
        self.status.setReadOnly(True)
        self.status.setMaximumHeight(90)
        layout.addWidget(self.status)
        self.refresh()

    # ------------------------------------------------------------------ entries
    def add_entry(self, table: Mapping[str, Any]) -> None:
        """Append an entry (a ``[[run]]`` table) and select it."""
        self.add_entries([table])

    def add_entries(self, tables: Sequence[Mapping[str, Any]]) -> None:
        """Append entries (``[[run]]`` tables) and select the last."""
        self.entries.extend(dict(t) for t in tables)
        self.refresh()
        self.list.setCurrentRow(len(self.entries) - 1)

    def move_entry(self, row: int, delta: int) -> None:
        """Move entry ``row`` by ``delta`` places (-1: up); at an end nothing moves."""
        to = row + delta
        if not (0 <= row < len(self.entries) and 0 <= to < len(self.entries)):
            return
        self.entries.insert(to, self.entries.pop(row))
        self.refresh()
        self.list.setCurrentRow(to)

    def remove(self, row: int) -> None:
        """Remove entry ``row`` (out of range: nothing)."""
        if 0 <= row < len(self.entries):
            del self.entries[row]
            self.refresh()
            self.list.setCurrentRow(min(row, len(self.entries) - 1))

    def apply_edit(self) -> None:
        """The editor's fields into the selected entry (an empty field removes its key); a
        settings line that is not ``key = value`` is shown as a problem, nothing changed."""
        row = self.list.currentRow()
        if not 0 <= row < len(self.entries):
            return
        entry = dict(self.entries[row])
        if "rest" in entry:
            entry["rest"] = self.rest_field.text().strip()
            keys: tuple[str, ...] = ("notes",)
        else:
            try:
                settings = read_settings(self.settings_edit.toPlainText())
            except ValueError as exc:
                self.show_problem(str(exc))
                return
            entry.pop("set", None)
            if settings:
                entry = {"protocol": entry.pop("protocol"), "set": settings, **entry}
            keys = _RUN_FIELDS
        for key in keys:
            text = self.fields[key].text().strip()
            if text:
                entry[key] = text
            else:
                entry.pop(key, None)
        self.entries[row] = entry
        self.refresh()
        self.list.setCurrentRow(row)

    # ------------------------------------------------------------------ files
    def load(self, path: str | Path) -> bool:
        """Read the queue file ``path`` (:func:`load_queue`): its entries replace the
        panel's (``[defaults]`` applied to each). False, with the services' message shown
        and the entries kept, when it cannot be read."""
        try:
            queue = load_queue(path)
        except QueueError as exc:
            self.show_problem(str(exc))
            return False
        self.entries = [item.table() for item in queue.items]
        self.path = Path(path)
        self.refresh()
        return True

    def save(self, path: str | Path) -> bool:
        """Write the entries to the queue file ``path`` (:func:`queue_text`) and read it
        back (:func:`load_queue`). False, with the problems shown and nothing written,
        when the entries do not check; False with the error when the file cannot be
        written."""
        path = Path(path)
        self.refresh()
        if self.queue is None:
            return False
        try:
            path.write_text(self.text(), encoding="utf-8")
        except OSError as exc:
            self.show_problem(f"{path}: not saved: {exc.strerror or exc}")
            return False
        self.path = path
        return self.load(path)

    def text(self) -> str:
        """The queue file's text of the entries."""
        return queue_text(self.entries, header="a queue made in softrig gui")

    @property
    def saved(self) -> bool:
        """True when the queue file (loaded or saved) holds the panel's entries: it reads
        back (:func:`load_queue`) to the same checked entries."""
        if self.path is None or self.queue is None:
            return False
        try:
            return load_queue(self.path).items == self.queue.items
        except QueueError:
            return False

    def _where(self) -> Path:
        """The file the queue's messages name: its file, or :data:`UNSAVED_NAME` in the
        runs folder."""
        return self.path if self.path is not None else Path(self.runs_dir) / UNSAVED_NAME

    def _open_dialog(self) -> None:
        choose_path(self, "open", "Load queue", str(self.path or self.runs_dir),
                    self._load_chosen,
                    "Queues (*.toml)")

    def _save_dialog(self) -> None:
        choose_path(self, "save", "Save queue", str(self.path or self._where()),
                    self._save_chosen,
                    "Queues (*.toml)", default_suffix="toml")

    def _load_chosen(self, path: str) -> None:
        self.load(path)             # a problem is shown in the panel

    def _save_chosen(self, path: str) -> None:
        self.save(path)

    # ------------------------------------------------------------------ the check
    def refresh(self) -> None:
        """Check the entries (:func:`parse_queue` of the text they save as) and show them
        with their ends ("ends 03:15") or their problems."""
        self.queue, self.problems = None, ""
        if self.entries:
            try:
                self.queue = parse_queue(self.text(), self._where())
            except QueueError as exc:
                self.problems = str(exc)
        bad = {int(m) for m in re.findall(r"\brun\[(\d+)\]", self.problems)}
        now = self.now()
        ends = schedule(self.queue.items, now) if self.queue is not None else []
        row = self.list.currentRow()
        self.list.blockSignals(True)
        self.list.clear()
        for i, entry in enumerate(self.entries):
            text = f"{i + 1}. {_describe(entry)}"
            if ends:
                text += f"  — ends {clock_time(ends[i], now)}"
            item = QtWidgets.QListWidgetItem(text)
            if i in bad:
                item.setForeground(QtGui.QColor(ERROR_COLOUR))
            self.list.addItem(item)
        self.list.blockSignals(False)
        if 0 <= row < len(self.entries):
            self.list.setCurrentRow(row)
        self._show_entry(self.list.currentRow())
        self.show_problem(self.problems)
        if self.queue is not None and ends:
            self.schedule_label.setText(
                f"{len(self.entries)} entries, {fmt_duration(self.queue.duration)} of "
                f"protocol time and rests: the queue ends {clock_time(ends[-1], now)} "
                f"(set-up, contact search and safe states add a little to each run)")
        else:
            self.schedule_label.setText("no entries" if not self.entries else
                                        "no schedule until the problems are fixed")
        self.changed.emit()

    def show_problem(self, text: str) -> None:
        """Show ``text`` (the services' messages, or why an action did not happen) in the
        panel's problem box; "" hides it."""
        self.problems_view.setPlainText(text)
        self.problems_view.setVisible(bool(text))

    def _show_entry(self, row: int) -> None:
        """The editor shows entry ``row`` (its kind's fields only)."""
        entry = self.entries[row] if 0 <= row < len(self.entries) else None
        self.editor.setEnabled(entry is not None and not self._running)
        rest = entry is not None and "rest" in entry
        self.settings_edit.setEnabled(not rest)
        self.rest_field.setEnabled(rest)
        for key in ("sample", "operator"):
            self.fields[key].setEnabled(not rest)
        entry = entry or {}
        self.settings_edit.setPlainText(settings_text(entry.get("set", {})))
        self.rest_field.setText(_rest_text(entry.get("rest")))
        for key, edit in self.fields.items():
            edit.setText(str(entry.get(key, "")))

    def set_running(self, running: bool) -> None:
        """While the queue runs its entries are not edited."""
        self._running = running
        for widget in (self.add_button, self.rest_button, self.load_button, self.up_button,
                       self.down_button, self.remove_button, self.editor, self.run_button,
                       self.grid_button):
            widget.setEnabled(not running)
        self.stop_button.setEnabled(running)


def _rest_text(value: Any) -> str:
    """A rest as the editor shows it: as written, or s of a file read back."""
    if value is None:
        return ""
    return f"{value:g} s" if isinstance(value, (int, float)) else str(value)


def _describe(entry: Mapping[str, Any]) -> str:
    """One line for an entry of the list: ``p1 (rate=1e-3 /s) sample S`` or ``rest 1 h``."""
    if "rest" in entry:
        text = f"rest {_rest_text(entry['rest'])}"
    else:
        source = str(entry.get("protocol", "?"))
        name = Path(source).name if Path(source).suffix else source
        sets = ", ".join(f"{k}={v}" for k, v in entry.get("set", {}).items())
        text = name + (f" ({sets})" if sets else "")
        if entry.get("sample"):
            text += f" sample {entry['sample']}"
    return text + (f" — {entry['notes']}" if entry.get("notes") else "")
