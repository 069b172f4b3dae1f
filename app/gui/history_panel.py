"""Run history: the runs folder scanned at launch (each run with its status and reason),
the runs of this session, any other run folder opened; a run's metadata; the main window
plots it and can re-run its protocol."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from PyQt6 import QtCore, QtGui, QtWidgets

from .dialogs import choose_path
from .widgets import ERROR_COLOUR, OK_COLOUR, WARN_COLOUR

if TYPE_CHECKING:
    from rundata.recorder import RunData

__all__ = ["HistoryPanel", "describe_run", "RunEntry", "scan_runs"]

_STATUS_COLOUR = {"completed": OK_COLOUR, "aborted": WARN_COLOUR, "failed": ERROR_COLOUR,
                  "running": ERROR_COLOUR, "unreadable": ERROR_COLOUR}


@dataclass(frozen=True)
class RunEntry:
    """One run folder as the history lists it (from its metadata.json only)."""

    folder: str
    protocol: str
    status: str
    reason: str
    started: str


def scan_runs(folder: str | Path) -> list[RunEntry]:
    """The run folders directly inside ``folder`` (those with a metadata.json), newest
    first (a run folder's name begins with its start time). A run whose status is still
    "running" was cut off (the program stopped before the run ended; it keeps the recorded
    status "running"); a metadata.json that cannot be read is listed as "unreadable" with
    the reason. A missing ``folder`` gives an empty list."""
    root = Path(folder)
    if not root.is_dir():
        return []
    out = []
    for meta_path in root.glob("*/metadata.json"):
        try:
            meta = json.loads(meta_path.read_text())
            status, reason = str(meta.get("status", "?")), str(meta.get("reason") or "")
            if status == "running":
                reason = reason or "the run never finished (the program stopped during it)"
            out.append(RunEntry(str(meta_path.parent),
                                str(meta.get("protocol", {}).get("name", "?")), status, reason,
                                str(meta.get("started_at", ""))))
        except (OSError, ValueError, AttributeError) as exc:
            out.append(RunEntry(str(meta_path.parent), "?", "unreadable",
                                f"metadata.json: {exc}", ""))
    out.sort(key=lambda e: Path(e.folder).name, reverse=True)  # names begin with the time
    return out


def describe_run(run: RunData) -> str:
    """A few lines about a run folder read back (``rundata.recorder.RunData``)."""
    meta = run.metadata
    proto = meta.get("protocol", {})
    rig = meta.get("rig", {})
    rows = len(next(iter(run.data.values()))) if run.data else 0
    lines = [f"{proto.get('name', '?')} — {proto.get('title', '')}",
             f"status: {run.status}" + (f" ({meta.get('reason')})" if meta.get("reason") else ""),
             f"rig: {rig.get('name', '?')}   samples: {rows}",
             f"started {meta.get('started_at', '?')}   ended {meta.get('ended_at', '—')}",
             f"folder: {run.folder}"]
    lines += [f"warning: {w}" for w in getattr(run, "warnings", [])]
    return "\n".join(lines)


class HistoryPanel(QtWidgets.QGroupBox):
    """Signals: openRequested(folder) — show that run; rerunRequested(folder) — load its
    protocol into the protocol panel; overlayRequested([folder, ...]) — overlay the selected
    runs on the run shown (an empty list removes the overlays)."""

    openRequested = QtCore.pyqtSignal(str)
    rerunRequested = QtCore.pyqtSignal(str)
    overlayRequested = QtCore.pyqtSignal(list)
    #: the search box's text, when it changed (the main window asks the run catalog)
    searchRequested = QtCore.pyqtSignal(str)

    def __init__(self, parent=None):
        super().__init__("Run history", parent)
        layout = QtWidgets.QVBoxLayout(self)
        row = QtWidgets.QHBoxLayout()
        self.open_button = QtWidgets.QPushButton("Open run folder…")
        self.open_button.clicked.connect(self._browse)
        self.rerun_button = QtWidgets.QPushButton("Re-run its protocol")
        self.rerun_button.setToolTip("load the protocol this run recorded into the protocol "
                                     "panel (check the preview, then Start)")
        self.rerun_button.setEnabled(False)
        self.rerun_button.clicked.connect(self._rerun)
        row.addWidget(self.open_button)
        row.addWidget(self.rerun_button)
        row.addStretch(1)
        layout.addLayout(row)
        self.overlay_button = QtWidgets.QPushButton("Overlay selected")
        self.overlay_button.setToolTip("draw the selected runs (Ctrl/Shift-click to select "
                                       "several) over the run shown")
        self.overlay_button.clicked.connect(
            lambda: self.overlayRequested.emit(self.selected_folders()))
        self.clear_overlay_button = QtWidgets.QPushButton("Clear overlay")
        self.clear_overlay_button.clicked.connect(lambda: self.overlayRequested.emit([]))
        row2 = QtWidgets.QHBoxLayout()
        row2.addWidget(self.overlay_button)
        row2.addWidget(self.clear_overlay_button)
        row2.addStretch(1)
        layout.addLayout(row2)
        self.search = QtWidgets.QLineEdit()
        self.search.setPlaceholderText("search: words in notes, sample:…, status:…, "
                                       "protocol:…, rig:…, operator:…")
        self.search.setToolTip("searches the run catalog (RUNS/catalog.sqlite) of the runs "
                               "folder; empty: every run")
        self.search.setClearButtonEnabled(True)
        self._search_timer = QtCore.QTimer(self, singleShot=True, interval=300)
        self._search_timer.timeout.connect(
            lambda: self.searchRequested.emit(self.search.text().strip()))
        self.search.textChanged.connect(lambda _t: self._search_timer.start())
        layout.addWidget(self.search)
        self.runs = QtWidgets.QListWidget()
        self.runs.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.ExtendedSelection)
        self.runs.currentItemChanged.connect(self._show_summary)
        #: folder → the catalog's summary of it (from the last search)
        self.summaries: dict[str, str] = {}
        self.runs.itemActivated.connect(lambda item: self.openRequested.emit(item.data(
            QtCore.Qt.ItemDataRole.UserRole)))
        layout.addWidget(self.runs, 1)
        self.info = QtWidgets.QPlainTextEdit()
        self.info.setReadOnly(True)
        self.info.setMaximumHeight(110)
        layout.addWidget(self.info)
        self.shown: str | None = None
        #: where "Open run folder…" starts (the main window's runs folder)
        self.runs_dir = "runs"

    def list_runs(self, entries: list[RunEntry]) -> None:
        """Show the runs found in the runs folder (newest first, as :func:`scan_runs` gives
        them) below any already listed."""
        for entry in entries:
            self.add_run(entry.folder, entry.status, entry.protocol, entry.reason, newest=False)

    def add_run(self, folder: str, status: str, label: str, reason: str = "",
                newest: bool = True) -> QtWidgets.QListWidgetItem:
        """List a run (on top when ``newest``); an already listed folder is updated in
        place. The row shows the status and its reason (in full in the tooltip)."""
        folder = str(folder)
        row = 0
        for i in range(self.runs.count()):
            if self._folder_at(i) == folder:
                self.runs.takeItem(i)
                row = i
                break
        else:
            row = 0 if newest else self.runs.count()
        why = f" ({reason})" if reason else ""
        short = why if len(why) <= 60 else why[:57] + "…)"
        item = QtWidgets.QListWidgetItem(f"{status} {label}{short}  —  {Path(folder).name}")
        item.setToolTip(f"{folder}\n{status}{why}")
        item.setData(QtCore.Qt.ItemDataRole.UserRole, folder)
        item.setForeground(QtGui.QColor(_STATUS_COLOUR.get(status, "black")))
        self.runs.insertItem(row, item)
        return item

    def selected_folders(self) -> list[str]:
        """The folders of the selected rows, top to bottom."""
        rows = sorted(self.runs.row(item) for item in self.runs.selectedItems())
        return [folder for r in rows if (folder := self._folder_at(r)) is not None]

    def _folder_at(self, row: int) -> str | None:
        """The run folder listed on ``row`` (None: no such row)."""
        item = self.runs.item(row)
        return None if item is None else item.data(QtCore.Qt.ItemDataRole.UserRole)

    def set_running(self, running: bool) -> None:
        """During a run no folder is opened and no protocol re-loaded."""
        self.open_button.setEnabled(not running)
        self.rerun_button.setEnabled(not running and self.shown is not None)

    def show_run(self, run: RunData) -> None:
        """Show the metadata of the run the plots now display."""
        self.shown = str(run.folder)
        self.info.setPlainText(describe_run(run))
        self.rerun_button.setEnabled(True)
        item = self.add_run(str(run.folder), run.status,
                            run.metadata.get("protocol", {}).get("name", "?"),
                            str(run.metadata.get("reason") or ""))
        self.runs.setCurrentItem(item)      # the highlighted row is the run shown

    def filter_runs(self, found: list[tuple[str, str]] | None) -> None:
        """Show only the listed runs the search ``found`` ((folder, summary) pairs from
        :func:`app.services.catalog.search_runs`), all of them for None; the summaries are
        shown when a row is selected."""
        keep = None if found is None else {str(Path(f).resolve()) for f, _ in found}
        self.summaries = {str(Path(f).resolve()): text for f, text in found or []}
        for i in range(self.runs.count()):
            item = self.runs.item(i)
            if item is None:
                continue
            folder = str(Path(item.data(QtCore.Qt.ItemDataRole.UserRole)).resolve())
            item.setHidden(keep is not None and folder not in keep)

    def _show_summary(self, item: QtWidgets.QListWidgetItem | None,
                      _previous: QtWidgets.QListWidgetItem | None = None) -> None:
        if item is None:
            return
        text = self.summaries.get(str(Path(item.data(QtCore.Qt.ItemDataRole.UserRole))
                                      .resolve()))
        if text:
            self.info.setPlainText(text)

    def _browse(self) -> None:
        choose_path(self, "directory", "Open run folder", self.runs_dir,
                    self.openRequested.emit)

    def _rerun(self) -> None:
        if self.shown:
            self.rerunRequested.emit(self.shown)
