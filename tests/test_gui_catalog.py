"""The GUI's run history searched through the run catalog (offscreen Qt): the search box
filters the listed runs to what the catalog finds, the summary of a selected run comes from
the index; checked against the synthetic tree's own values (benchmarks/bench_catalog)."""
from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"

import pytest  # noqa: E402

pytest.importorskip("PyQt6")
pytest.importorskip("pyqtgraph")
pytest.importorskip("pytestqt")

from PyQt6 import QtCore, QtTest  # noqa: E402

from app.gui.history_panel import HISTORY_COLUMNS  # noqa: E402
from app.gui.main_window import MainWindow  # noqa: E402
from app.services.catalog import CatalogError, parse_search  # noqa: E402
from benchmarks.bench_catalog import make_tree  # noqa: E402


def test_parse_search_reads_filters_and_words():
    q = parse_search("sample:HG-batch-7 status:completed bubble leak")
    assert (q.sample, q.status, q.text) == ("HG-batch-7", "completed", "bubble leak")
    with pytest.raises(CatalogError, match="colour: is not a filter"):
        parse_search("colour:red")


def test_history_search_box_filters_by_the_catalog(qtbot, tmp_path):
    runs = tmp_path / "runs"
    truth = make_tree(runs, 12)
    settings = QtCore.QSettings(str(tmp_path / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=runs, auto_connect=False, settings=settings)
    qtbot.addWidget(w)
    hp = w.history_panel
    try:
        qtbot.waitUntil(lambda: len(hp.folders()) == len(truth) - 3, timeout=20000)  # 3 foreign

        def shown():
            return sorted(os.path.basename(f) for f in hp.folders())

        hp.search.setText("sample:HG-batch-8 status:completed")
        expected = sorted(t["name"] for t in truth if t["kind"] == "run"
                          and t["sample"] == "HG-batch-8" and t["status"] == "completed")
        assert expected
        qtbot.waitUntil(lambda: shown() == expected, timeout=20000)
        item = next(hp.runs.topLevelItem(i) for i in range(hp.runs.topLevelItemCount())
                    if not hp.runs.topLevelItem(i).isHidden())
        hp.runs.setCurrentItem(item)
        assert "sample HG-batch-8" in hp.info.toPlainText()
        hp.search.setText("")
        qtbot.waitUntil(lambda: len(shown()) == len(truth) - 3, timeout=20000)
    finally:
        w.shutdown()


def _click_header(hp, key):
    """A left click on the header of history column ``key`` (as the user sorts)."""
    header = hp.runs.header()
    column = list(HISTORY_COLUMNS).index(key)
    x = header.sectionViewportPosition(column) + header.sectionSize(column) // 2
    QtTest.QTest.mouseClick(header.viewport(), QtCore.Qt.MouseButton.LeftButton,
                            pos=QtCore.QPoint(x, header.height() // 2))


def test_history_columns_sort_and_hide(qtbot, tmp_path):
    """A click on a header sorts the runs by that column (numbers as numbers; again: the
    other way), the header's menu hides a column, the window keeps the columns for the next
    start, and the selected run's summary is the catalog's — all against the synthetic
    tree's own values."""
    runs = tmp_path / "runs"
    truth = [t for t in make_tree(runs, 30) if t["kind"] == "run"]
    by_name = {t["name"]: t for t in truth}
    settings = QtCore.QSettings(str(tmp_path / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=runs, auto_connect=False, settings=settings)
    qtbot.addWidget(w)
    hp = w.history_panel
    keys = list(HISTORY_COLUMNS)
    w.show()
    w.docks["history"].raise_()
    try:
        qtbot.waitExposed(hp.runs)
        qtbot.waitUntil(lambda: len(hp.folders()) == len(truth), timeout=20000)

        def finished_names():       # a run cut off has no summary, hence no peak
            return [os.path.basename(f) for f in hp.folders()
                    if by_name[os.path.basename(f)]["status"] != "running"]

        by_peak = sorted((t for t in truth if t["status"] != "running"),
                         key=lambda t: t["peak"])
        _click_header(hp, "peak")
        assert finished_names() == [t["name"] for t in by_peak]
        _click_header(hp, "peak")
        assert finished_names() == [t["name"] for t in reversed(by_peak)]
        _click_header(hp, "sample")
        samples = [hp.runs.topLevelItem(i).text(keys.index("sample"))
                   for i in range(len(truth))]
        assert samples == sorted((t["sample"] for t in truth), key=str.lower)  # as read

        top = hp.runs.topLevelItem(0)           # the summary of a selected row, after sorting
        name = os.path.basename(top.data(0, QtCore.Qt.ItemDataRole.UserRole))
        hp.runs.setCurrentItem(top)
        assert f"sample {by_name[name]['sample']}" in hp.info.toPlainText()
        assert f"operator {by_name[name]['operator']}" in hp.info.toPlainText()

        header = hp.runs.header()
        header.customContextMenuRequested.emit(QtCore.QPoint(5, 5))
        menu = hp.column_menu
        assert menu is not None and not menu.isModal()
        action = next(a for a in menu.actions() if a.text() == HISTORY_COLUMNS["operator"])
        assert action.isChecked()
        action.trigger()
        assert header.isSectionHidden(keys.index("operator"))
        assert not header.isSectionHidden(keys.index("sample"))
        w.save_settings()
    finally:
        w.shutdown()
    again = MainWindow(rig="sim-3d", seed=1, runs_dir=runs, auto_connect=False,
                       settings=settings)
    qtbot.addWidget(again)
    try:
        assert not again.history_panel.column_visible("operator")
        assert again.history_panel.column_visible("sample")
    finally:
        again.shutdown()
