"""One unit per quantity across the window, chosen by the user (issue 26): View ▸ Units sets
the unit of forces, pressures and time axes for the rig panel's readings, the live plots,
the protocol preview and prediction and the run summary alike, and the choice is kept."""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import re  # noqa: E402

import pytest  # noqa: E402
from PyQt6 import QtCore  # noqa: E402

from app.gui.display_units import DisplayUnits  # noqa: E402
from tests.gui_windows import connected_window  # noqa: E402


def test_the_units_convert_format_and_refuse_what_is_not_offered():
    u = DisplayUnits()
    assert (u.force, u.pressure, u.time) == ("mN", "kPa", "auto")
    assert u.shown("N") == "mN" and u.factor("N") == 1e3 and u.format(0.0123, "N") == "12.3 mN"
    assert u.shown("Pa") == "kPa" and u.factor("Pa") == 1e-3 and u.shown("mm") == "mm"
    mbar = DisplayUnits(force="N", pressure="mbar", time="min")
    assert mbar.format(2500.0, "Pa") == "25 mbar" and mbar.format(0.5, "N") == "0.5 N"
    assert mbar.time_factor() == ("min", 60.0) and u.time_factor() is None
    with pytest.raises(ValueError, match="force unit must be one of mN, N, got 'kN'"):
        DisplayUnits(force="kN")


def test_settings_keep_the_units_and_an_edited_value_falls_back(tmp_path):
    settings = QtCore.QSettings(str(tmp_path / "g.ini"), QtCore.QSettings.Format.IniFormat)
    DisplayUnits(force="N", pressure="Pa", time="h").save(settings)
    assert DisplayUnits.load(settings) == DisplayUnits(force="N", pressure="Pa", time="h")
    settings.setValue("units/force", "lbf")
    assert DisplayUnits.load(settings).force == "mN"


@pytest.fixture
def window(qtbot, tmp_path):
    w = connected_window(qtbot, tmp_path)
    pp = w.protocol_panel                   # a short P1 run shown, so every plot is there
    pp.choose_standard("p1")
    pp.set_param("rate", "1e-3 /s")
    pp.set_param("hold", "10 s")
    qtbot.waitUntil(lambda: w.run_panel.start_button.isEnabled(), timeout=30000)
    w.run_panel.start_button.click()
    qtbot.waitUntil(lambda: w.controller is None and w.last_result is not None,
                    timeout=120000)
    qtbot.waitUntil(lambda: pp.prediction is not None, timeout=30000)
    yield w
    w.shutdown()


def _force_units_shown(w) -> set[str]:
    """The force units every part of the window shows now."""
    reading = w.rig_panel.rows["force"].reading.text()          # "force 12.3 mN"
    axis = w.plots.plots["force"].getAxis("left").labelText     # "force (mN)"
    preview = w.protocol_panel.preview.bottom.getAxis("left").labelText
    prediction = w.protocol_panel.prediction_label.text()       # "peak force 158 mN, …"
    summary = w.run_panel.summary.toPlainText()                 # "  peak force   158 mN"
    warning = w.protocol_panel.warnings_label.text()            # "tensile force (-5.03 mN)"
    return {reading.split()[-1], re.search(r"\((m?N)\)", axis).group(1),
            re.search(r"\((m?N)\)", preview).group(1),
            re.search(r"peak force \S+ (m?N)", prediction).group(1),
            re.search(r"peak force\s+\S+ (m?N)", summary).group(1),
            re.search(r"tensile force \(\S+ (m?N)\)", warning).group(1)}


def test_one_force_unit_across_the_window_chosen_in_the_view_menu(window, qtbot):
    w = window
    assert _force_units_shown(w) == {"mN"}
    peak = w.protocol_panel.prediction["peak"]                  # N, SI
    w.unit_actions[("force", "N")].trigger()
    assert _force_units_shown(w) == {"N"} and w.unit_actions[("force", "N")].isChecked()
    assert w.plots.plots["force"].getAxis("left").scale == 1.0
    shown = re.search(r"peak force (\S+) N", w.protocol_panel.prediction_label.text())
    assert float(shown.group(1)) == pytest.approx(peak, rel=1e-3)
    w.unit_actions[("force", "mN")].trigger()
    assert _force_units_shown(w) == {"mN"}
    assert w.plots.plots["force"].getAxis("left").scale == 1e3
    shown = re.search(r"peak force (\S+) mN", w.protocol_panel.prediction_label.text())
    assert float(shown.group(1)) == pytest.approx(1e3 * peak, rel=1e-3)
    assert DisplayUnits.load(w.settings).force == "mN"          # kept for the next start


def test_a_fixed_time_unit_labels_every_time_axis(window, qtbot):
    w = window
    w.unit_actions[("time", "min")].trigger()
    for panel in ("force", "residual", "strain"):
        axis = w.plots.plots[panel].getAxis("bottom")
        assert axis.scale == pytest.approx(1 / 60) and "(min)" in axis.labelText
    assert DisplayUnits.load(w.settings).time == "min"
