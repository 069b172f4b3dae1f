"""Run history: the runs the run catalog lists for the runs folder (scanned at launch and
after each run), the runs of this session, any other run folder opened — in columns the user
sorts (a click on a header) and shows or hides (the header's context menu); the selected
run's summary from the catalog; the main window plots a run and can re-run its protocol."""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from PyQt6 import QtCore, QtGui, QtWidgets

from ..services.catalog import row_summary
from ..services.run_summary import recorded_summary_lines
from .dialogs import choose_path
from .display_units import DisplayUnits
from .formatting import fmt_duration, fmt_value
from .widgets import ERROR_COLOUR, OK_COLOUR, WARN_COLOUR

if TYPE_CHECKING:
    from rundata.recorder import RunData

__all__ = ["HistoryPanel", "describe_run", "HISTORY_COLUMNS"]

_STATUS_COLOUR = {"completed": OK_COLOUR, "aborted": WARN_COLOUR, "failed": ERROR_COLOUR,
                  "running": ERROR_COLOUR, "damaged": ERROR_COLOUR}

#: the history's columns: key → header; the keys are the run catalog's columns
#: (:data:`app.services.catalog.COLUMNS`) but ``run``, the run folder's name
HISTORY_COLUMNS: dict[str, str] = {
    "status": "status", "protocol": "protocol", "started_at": "started", "sample": "sample",
    "operator": "operator", "duration": "duration", "peak": "peak", "reason": "reason",
    "run": "run folder"}
_KEYS = list(HISTORY_COLUMNS)
#: the item data role holding a cell's sort key (a float or a lower-case text)
SORT_ROLE = QtCore.Qt.ItemDataRole.UserRole + 1
_FOLDER_ROLE = QtCore.Qt.ItemDataRole.UserRole
#: the item data role holding the row's values (catalog column → value)
_ROW_ROLE = QtCore.Qt.ItemDataRole.UserRole + 2


def _cells(folder: str, row: Mapping[str, Any], units: DisplayUnits
           ) -> list[tuple[str, str | float]]:
    """(text, sort key) of each column of :data:`HISTORY_COLUMNS` for a catalog row (keys
    it lacks are empty; a peak force in the unit chosen in ``units``). Without a start
    time a run not yet in the catalog (no ``kind``) sorts as the newest, a catalog row (a
    damaged folder) as the oldest."""
    unit = "%" if row.get("quantity") == "strain" else units.shown("N")
    peak, duration, started = row.get("peak"), row.get("duration"), row.get("started")
    texts = {"status": row.get("status") or "?", "protocol": row.get("protocol") or "?",
             "started_at": row.get("started_at") or "", "sample": row.get("sample") or "",
             "operator": row.get("operator") or "", "reason": row.get("reason") or (
                 "still running, or cut off (the program stopped during it)"
                 if row.get("status") == "running" else ""),
             "duration": fmt_duration(duration) if duration is not None else "",
             "peak": fmt_value(peak, unit, 4) if peak is not None else "",
             "run": Path(folder).name}
    keys: dict[str, str | float] = {
        "duration": -math.inf if duration is None else float(duration),
        "peak": -math.inf if peak is None else float(peak),
        "started_at": float(started) if started is not None
        else math.inf if row.get("kind") is None else -math.inf}
    return [(texts[k], keys.get(k, texts[k].lower())) for k in _KEYS]


class _RunItem(QtWidgets.QTreeWidgetItem):
    """A history row sorted by its cells' sort keys (numbers as numbers)."""

    def __lt__(self, other: QtWidgets.QTreeWidgetItem) -> bool:
        tree = self.treeWidget()
        column = tree.sortColumn() if tree is not None else 0
        mine, theirs = self.data(column, SORT_ROLE), other.data(column, SORT_ROLE)
        if isinstance(mine, float) and isinstance(theirs, float):
            return mine < theirs
        return str(mine) < str(theirs)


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
    lines += recorded_summary_lines(meta)[1:]      # the figures, as softrig run printed them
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
        self.runs = QtWidgets.QTreeWidget()
        self.runs.setRootIsDecorated(False)
        self.runs.setUniformRowHeights(True)
        self.runs.setColumnCount(len(_KEYS))
        self.runs.setHeaderLabels(list(HISTORY_COLUMNS.values()))
        self.runs.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.ExtendedSelection)
        self.runs.setSortingEnabled(True)
        self.runs.sortByColumn(_KEYS.index("started_at"), QtCore.Qt.SortOrder.DescendingOrder)
        header = self.runs.header()
        assert header is not None                 # a tree widget always has one
        header.setSectionsMovable(True)
        header.setToolTip("click: sort by this column (again: the other way); right-click: "
                          "show or hide columns")
        header.setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        header.customContextMenuRequested.connect(self._column_menu)
        #: the header's show/hide menu while it is open (a popup: nothing waits on it)
        self.column_menu: QtWidgets.QMenu | None = None
        self.runs.currentItemChanged.connect(self._show_summary)
        #: folder → the catalog's summary of it (from the last scan or search)
        self.summaries: dict[str, str] = {}
        self._items: dict[str, QtWidgets.QTreeWidgetItem] = {}   # resolved folder → row
        self.runs.itemActivated.connect(
            lambda item, _column: self.openRequested.emit(item.data(0, _FOLDER_ROLE)))
        layout.addWidget(self.runs, 1)
        self.info = QtWidgets.QPlainTextEdit()
        self.info.setReadOnly(True)
        self.info.setMaximumHeight(110)
        layout.addWidget(self.info)
        self.shown: str | None = None
        #: the unit the peak force column is in (View ▸ Units)
        self.units = DisplayUnits()
        #: where "Open run folder…" starts (the main window's runs folder)
        self.runs_dir = "runs"

    # ------------------------------------------------------------------ columns
    def column_visible(self, key: str) -> bool:
        """True when column ``key`` (of :data:`HISTORY_COLUMNS`) is shown."""
        return not self.runs.isColumnHidden(_KEYS.index(key))

    def set_column_visible(self, key: str, visible: bool) -> None:
        """Show or hide column ``key``; the last column shown stays (KeyError: no such
        column)."""
        if key not in HISTORY_COLUMNS:
            raise KeyError(f"no history column {key!r}; columns: {', '.join(_KEYS)}")
        if not visible and [k for k in _KEYS if self.column_visible(k)] == [key]:
            return
        self.runs.setColumnHidden(_KEYS.index(key), not visible)

    def sort_by(self, key: str, descending: bool = False) -> None:
        """Sort the rows by column ``key`` (as a click on its header does)."""
        order = (QtCore.Qt.SortOrder.DescendingOrder if descending
                 else QtCore.Qt.SortOrder.AscendingOrder)
        self.runs.sortByColumn(_KEYS.index(key), order)

    def saved_columns(self) -> QtCore.QByteArray:
        """The columns' order, widths, shown/hidden and sort (for the window's settings)."""
        header = self.runs.header()
        return header.saveState() if header is not None else QtCore.QByteArray()

    def restore_columns(self, state: QtCore.QByteArray) -> None:
        """Columns as :meth:`saved_columns` gave them (a state that does not fit: ignored)."""
        header = self.runs.header()
        if header is not None:
            header.restoreState(state)

    def _column_menu(self, pos: QtCore.QPoint) -> None:
        """The header's context menu: one check box per column (a popup, not modal)."""
        menu = QtWidgets.QMenu(self)
        for key, title in HISTORY_COLUMNS.items():
            action = menu.addAction(title)
            assert action is not None            # addAction always makes one
            action.setCheckable(True)
            action.setChecked(self.column_visible(key))
            action.toggled.connect(lambda on, k=key: self.set_column_visible(k, on))
        self.column_menu = menu
        header = self.runs.header()
        menu.popup(header.mapToGlobal(pos) if header is not None else QtGui.QCursor.pos())

    # ------------------------------------------------------------------ rows
    def list_runs(self, rows: list[dict[str, Any]]) -> None:
        """Show the runs the catalog lists (:func:`app.services.catalog.list_runs`: rows
        with their ``folder``); a run already listed is updated in place."""
        self.runs.setSortingEnabled(False)       # sorted once, not after every row
        for row in rows:
            self._put(row["folder"], row)
            self.summaries[_key(row["folder"])] = row_summary(row, self.units.force)
        self.runs.setSortingEnabled(True)

    def add_run(self, folder: str, status: str, protocol: str, reason: str = ""
                ) -> QtWidgets.QTreeWidgetItem:
        """List a run of this session or a folder opened (its other columns as the catalog
        last listed them); an already listed folder is updated in place."""
        return self._put(str(folder), {"status": status, "protocol": protocol,
                                       "reason": reason}, keep=True)

    def _put(self, folder: str, row: Mapping[str, Any], keep: bool = False
             ) -> QtWidgets.QTreeWidgetItem:
        """The row of ``folder`` set from ``row`` (``keep``: cells ``row`` lacks keep their
        values), made when it is not listed yet."""
        item = self._item_of(folder)
        if item is None:
            item = _RunItem()
            item.setData(0, _FOLDER_ROLE, folder)
            self.runs.addTopLevelItem(item)
            self._items[_key(folder)] = item
        elif keep:
            old = item.data(0, _ROW_ROLE) or {}
            row = {**old, **{k: v for k, v in row.items() if v}}
        item.setData(0, _ROW_ROLE, dict(row))
        for column, (text, key) in enumerate(_cells(folder, row, self.units)):
            item.setText(column, text)
            item.setData(column, SORT_ROLE, key)
        status, reason = str(row.get("status") or "?"), str(row.get("reason") or "")
        item.setToolTip(0, f"{folder}\n{status}" + (f" ({reason})" if reason else ""))
        colour = QtGui.QColor(_STATUS_COLOUR.get(status, "black"))
        for column in range(len(_KEYS)):
            item.setForeground(column, colour)
        return item

    def _item_of(self, folder: str) -> QtWidgets.QTreeWidgetItem | None:
        """The row listing ``folder`` (None: not listed)."""
        return self._items.get(_key(folder))

    def folders(self, shown_only: bool = True) -> list[str]:
        """The folders listed, top to bottom (``shown_only``: those the search keeps)."""
        out = []
        for i in range(self.runs.topLevelItemCount()):
            item = self.runs.topLevelItem(i)
            if item is not None and not (shown_only and item.isHidden()):
                out.append(str(item.data(0, _FOLDER_ROLE)))
        return out

    def selected_folders(self) -> list[str]:
        """The folders of the selected rows, top to bottom."""
        items = sorted(self.runs.selectedItems(), key=self.runs.indexOfTopLevelItem)
        return [str(item.data(0, _FOLDER_ROLE)) for item in items]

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

    def set_units(self, units: DisplayUnits) -> None:
        """Show forces in ``units`` from now on (every row and summary rewritten)."""
        self.units = units
        for folder_key, item in self._items.items():
            row = item.data(0, _ROW_ROLE) or {}
            if "kind" in row:                    # a catalog row (not only this session's)
                self.summaries[folder_key] = row_summary(row, units.force)
            for column, (text, sort_key) in enumerate(_cells(item.data(0, _FOLDER_ROLE), row,
                                                             units)):
                item.setText(column, text)
                item.setData(column, SORT_ROLE, sort_key)

    def show_finished(self, folder: str, lines: list[str]) -> None:
        """The run that just ended in this window (its folder and summary lines): described
        in the info box and the one "Re-run" loads, as if opened from the list."""
        self.shown = str(folder)
        self.info.setPlainText("\n".join(lines))
        self.rerun_button.setEnabled(self.open_button.isEnabled())

    def filter_runs(self, found: list[tuple[str, str]] | None) -> None:
        """Show only the listed runs the search ``found`` ((folder, summary) pairs from
        :func:`app.services.catalog.search_runs`), all of them for None; the summaries are
        shown when a row is selected."""
        keep = None if found is None else {_key(f) for f, _ in found}
        # (a listed run keeps its summary in the units chosen; the search's is for others)
        self.summaries.update({_key(f): text for f, text in found or []
                               if _key(f) not in self.summaries})
        for i in range(self.runs.topLevelItemCount()):
            item = self.runs.topLevelItem(i)
            if item is not None:
                item.setHidden(keep is not None and _key(item.data(0, _FOLDER_ROLE))
                               not in keep)

    def _show_summary(self, item: QtWidgets.QTreeWidgetItem | None,
                      _previous: QtWidgets.QTreeWidgetItem | None = None) -> None:
        if item is None:
            return
        text = self.summaries.get(_key(item.data(0, _FOLDER_ROLE)))
        if text:
            self.info.setPlainText(text)

    def _browse(self) -> None:
        choose_path(self, "directory", "Open run folder", self.runs_dir,
                    self.openRequested.emit)

    def _rerun(self) -> None:
        if self.shown:
            self.rerunRequested.emit(self.shown)


def _key(folder: str | Path) -> str:
    """A run folder as the summaries are keyed (its resolved path)."""
    return str(Path(folder).resolve())
