"""The GUI's "Open rig file…" goes through the rig-file schema check (the same as `run`,
`rig check` and the dry run): a typo is shown with file, line and the closest key, and the
current rig stays."""
from __future__ import annotations

import pytest

pytest.importorskip("PyQt6")
pytest.importorskip("pyqtgraph")

from app.gui import make_app  # noqa: E402
from app.gui.main_window import MainWindow  # noqa: E402
from rigs import builtin_rig_path  # noqa: E402


@pytest.fixture(scope="module")
def qapp():
    return make_app([])


def test_open_rig_file_uses_the_schema_check(qtbot, tmp_path):
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=tmp_path / "runs")
    qtbot.addWidget(w)
    try:
        text = builtin_rig_path("sim-3d").read_text()
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace("max_force = 15.0", "max_froce = 15.0"))
        line = next(n for n, s in enumerate(bad.read_text().splitlines(), 1) if "max_froce" in s)
        w.rig_panel.rigRequested.emit(str(bad))
        message = w.run_panel.banner.text()
        assert f"{bad}:{line}: [limits] max_froce: unknown key; did you mean `max_force`?" \
            in message
        assert w.rig.name == "sim-3d"
    finally:
        w.shutdown()
