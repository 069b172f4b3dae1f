"""The GUI's model panel: sources (presets with provenance, recent fits of the rig, a file),
fits that say which run and data they belong to, parameter traces with error bars."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("PyQt6")

from app.gui import make_app  # noqa: E402
from app.gui.model_panel import ModelPanel  # noqa: E402
from models import preset  # noqa: E402


@pytest.fixture(scope="module")
def qapp():
    return make_app([])


def _run_with_fit(folder, rig, k):
    folder.mkdir(parents=True)
    (folder / "metadata.json").write_text(json.dumps({"rig": {"name": rig}}))
    fit = {"runs": [str(folder)], "models": {"sdves": {
        "params": {**preset("1a").as_dict(), "k": k}, "free": ["k"], "cov": [[1e10]]}}}
    (folder / "fit.json").write_text(json.dumps(fit))
    return folder / "fit.json"


def test_sources_offer_presets_recent_fits_and_a_file(qtbot, tmp_path):
    panel = ModelPanel()
    qtbot.addWidget(panel)
    box = panel.preset_box
    labels = [box.itemText(i) for i in range(box.count())]
    assert "Table II 3g ⚠ suspect" in labels and "Table II 3c" in labels
    panel.select_preset("3g")
    assert "SUSPECT" in panel.describe_choice() and "3g-likely" in panel.describe_choice()
    mine = _run_with_fit(tmp_path / "runs" / "a", "sim-3d", 1e9)
    _run_with_fit(tmp_path / "runs" / "b", "sim-2d", 2e9)
    panel.set_rig("sim-3d", tmp_path / "runs")
    fits = [box.itemData(i) for i in range(box.count()) if box.itemText(i).startswith("fit of")]
    assert fits == [str(mine)]
    assert panel.source == "3g"  # the choice survives the new list
    other = _run_with_fit(tmp_path / "elsewhere", "lab", 3e9)
    with qtbot.waitSignal(panel.presetChanged) as sig:
        panel.use_fit_file(other)
    assert sig.args == [str(other)] and panel.source == str(other)
    assert panel.describe_choice() == f"fit {other}"


def test_live_fits_become_parameter_traces_with_error_bars(qtbot, tmp_path):
    panel = ModelPanel()
    qtbot.addWidget(panel)
    run = tmp_path / "20261217-p1"
    run.mkdir()
    lines = [json.dumps({"index": i, "time": 100.0 * (i + 1), "run": str(run),
                         "params": {**preset("1a").as_dict(), "a": 4 + 0.1 / (i + 1)},
                         "stderr": {"a": 0.05 / (i + 1), "k": None}})
             for i in range(3)]
    (run / "live_fits.jsonl").write_text("\n".join(lines) + "\n{\"index\": 3, \"ti")  # cut
    assert panel.load_live_fits(run) == 3
    t, v, e = panel.trace_data("a")
    assert list(t) == [100.0, 200.0, 300.0]
    assert np.allclose(v, [4.1, 4.05, 4 + 0.1 / 3]) and np.allclose(e, [0.05, 0.025, 0.05 / 3])
    assert np.isnan(panel.trace_data("k")[2]).all()
    assert run.name in panel.trace_plot.getPlotItem().getAxis("left").labelText
    x, y = panel._trace_curve.getData()
    assert list(x) == [100.0, 200.0, 300.0]
    # the bars' path is built with the data, never lazily by a bounding-rect query that may
    # come while the scene is torn down (ModelPanel._set_trace_bars)
    assert panel._trace_bars.path is not None
    assert panel._trace_bars.path.boundingRect().width() == 200.0


def test_a_fit_says_which_run_and_which_data(qtbot):
    from types import SimpleNamespace

    panel = ModelPanel()
    qtbot.addWidget(panel)
    res = SimpleNamespace(traces=[{"target": "force"}], time=0.5, stderr={"a": 0.01},
                          rms=4e-4, n_evaluations=10, success=True, warnings=[], notes=[])
    fit = {"result": res, "params": preset("1a"), "samples": 5000, "stride": 2,
           "data_span": (6.0, 1006.0)}
    panel.show_fit(fit, run="/runs/20261217-080051-p1")
    text = panel.source_label.text()
    assert "run 20261217-080051-p1" in text and "5000 samples" in text and "6–1006 s" in text
    assert panel.fit_points[-1][0] == 1006.0


def test_gui_run_with_automatic_refit_fits_in_a_worker_process(qtbot, tmp_path):
    """'refit every' on during a run: the fits come from a LiveFitter process (a block sink
    of the run), land in the run's live_fits.jsonl and become the panel's traces."""
    from app.gui.main_window import MainWindow
    from app.services.live_fit import read_live_fits

    w = MainWindow(rig="sim-3d", seed=1, runs_dir=tmp_path / "runs")
    qtbot.addWidget(w)
    w.show()
    try:
        qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                    for row in w.rig_panel.rows.values()), timeout=60000)
        pp = w.protocol_panel
        pp.choose_standard("p1")
        pp.set_param("rate", "1e-3 /s")
        pp.set_param("hold", "50 s")
        w.model_panel.auto_interval.setValue(20)
        w.model_panel.auto_fit.setChecked(True)
        qtbot.waitUntil(lambda: w.run_panel.start_button.isEnabled(), timeout=20000)
        w.run_panel.start_button.click()
        assert w.live_fit_folder is not None and w.live_fit_folder == w.last_folder
        qtbot.waitUntil(lambda: w.controller is None, timeout=60000)
        folder = w.last_result.folder
        qtbot.waitUntil(lambda: "(worker process)" in w.model_panel.fit_status.text(),
                        timeout=60000)
        recs = read_live_fits(folder / "live_fits.jsonl")
        assert recs and recs[-1]["final"] and recs[-1]["run"] == str(folder)
        assert [p[0] for p in w.model_panel.fit_points] == [r["time"] for r in recs]
        assert folder.name in w.model_panel.trace_plot.getPlotItem().getAxis("left").labelText
    finally:
        if w.controller is not None:
            w.controller.abort("test teardown")
            w.controller.wait(30)
        w.shutdown()
