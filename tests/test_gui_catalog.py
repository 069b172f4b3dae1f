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

from PyQt6 import QtCore  # noqa: E402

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
        qtbot.waitUntil(lambda: hp.runs.count() == len(truth) - 3, timeout=20000)  # 3 foreign

        def shown():
            return sorted(os.path.basename(hp.runs.item(i).data(QtCore.Qt.ItemDataRole.UserRole))
                          for i in range(hp.runs.count()) if not hp.runs.item(i).isHidden())

        hp.search.setText("sample:HG-batch-8 status:completed")
        expected = sorted(t["name"] for t in truth if t["kind"] == "run"
                          and t["sample"] == "HG-batch-8" and t["status"] == "completed")
        assert expected
        qtbot.waitUntil(lambda: shown() == expected, timeout=20000)
        item = next(hp.runs.item(i) for i in range(hp.runs.count())
                    if not hp.runs.item(i).isHidden())
        hp.runs.setCurrentItem(item)
        assert "sample HG-batch-8" in hp.info.toPlainText()
        hp.search.setText("")
        qtbot.waitUntil(lambda: len(shown()) == len(truth) - 3, timeout=20000)
    finally:
        w.shutdown()
