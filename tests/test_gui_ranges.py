"""The live plots' own view ranges (app/gui/ranges.py): the range rule on its own, then the
plots following a growing run (every view holds all the data drawn, the axes change only
when the data leave them), a zoom stopping that and the "A" button restarting it."""
from __future__ import annotations

import os

os.environ["QT_QPA_PLATFORM"] = "offscreen"

import math  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("PyQt6")
pytest.importorskip("pyqtgraph")
pytest.importorskip("pytestqt")

from app.gui import make_app  # noqa: E402
from app.gui.buffers import ColumnStore  # noqa: E402
from app.gui.ranges import data_bounds, hold_range, merge_bounds  # noqa: E402


@pytest.fixture(scope="session")
def qapp():
    """The QApplication with softrig's look (pytest-qt uses this fixture)."""
    return make_app([])


# ============================================================================ the rule
def test_data_bounds_skip_nan_and_inf_and_empty_arrays():
    assert data_bounds([np.array([np.nan, 2.0, -1.0, np.inf]), np.array([])]) == (-1.0, 2.0)
    assert data_bounds([np.array([3.0]), np.array([-np.inf, 7.5])]) == (3.0, 7.5)
    assert data_bounds([np.array([np.nan]), np.empty(0)]) is None
    assert merge_bounds(None, (0.0, 1.0), (-2.0, 0.5)) == (-2.0, 1.0)
    assert merge_bounds(None, None) is None


def test_a_range_holding_the_data_is_kept_as_it_is():
    current = (-1.0, 11.0)
    assert hold_range(current, (0.0, 10.0), (0.1, 0.1)) is current
    assert hold_range(current, (-1.0, 11.0), (0.1, 0.1)) is current   # edges included


def test_a_fresh_range_is_the_data_plus_headroom():
    assert hold_range(None, (0.0, 10.0), (0.02, 0.25)) == pytest.approx((-0.2, 12.5))
    # a single value: ±5 % of it; zero: ±1
    assert hold_range(None, (4.0, 4.0), (0.1, 0.1)) == pytest.approx((3.8, 4.2))
    assert hold_range(None, (0.0, 0.0), (0.1, 0.1)) == (-1.0, 1.0)


def test_data_past_an_edge_get_the_growth_headroom_on_that_side_only():
    new = hold_range((0.0, 10.0), (0.0, 10.5), (0.1, 0.1), grow=0.25)
    assert new == pytest.approx((-1.05, 10.5 + 0.25 * 10.5))
    new = hold_range((0.0, 10.0), (-2.0, 5.0), (0.1, 0.1), grow=0.25)
    assert new == pytest.approx((-2.0 - 0.25 * 7.0, 5.0 + 0.1 * 7.0))


def test_a_range_much_wider_than_the_data_need_shrinks():
    # fresh range for (0, 1) with 10 % headroom is 1.2 wide; 2.4 is still held, 2.5 not
    assert hold_range((-0.7, 1.7), (0.0, 1.0), (0.1, 0.1), loose=2.0) == (-0.7, 1.7)
    assert hold_range((-0.75, 1.75), (0.0, 1.0), (0.1, 0.1), loose=2.0) == \
        pytest.approx((-0.1, 1.1))


def test_a_growing_series_moves_the_range_now_and_then_and_it_always_holds_the_data():
    current, changes = None, 0
    for k in range(1, 1001):                    # a ramp growing 1000-fold
        new = hold_range(current, (0.0, float(k)), (0.02, 0.02), grow=0.25)
        assert new[0] <= 0.0 and new[1] >= k
        changes += new != current
        current = new
    # each change leaves room for 25 % more: about log(1000)/log(1.25) ≈ 31 changes
    assert changes <= math.ceil(math.log(1000) / math.log(1.25)) + 1


@pytest.mark.parametrize("bounds, headroom, loose, grow, match", [
    ((1.0, 0.0), (0.1, 0.1), 2.0, 0.25, "low <= high"),
    ((0.0, math.nan), (0.1, 0.1), 2.0, 0.25, "finite"),
    ((0.0, 1.0), (-0.1, 0.1), 2.0, 0.25, "headroom"),
    ((0.0, 1.0), (0.1, 0.1), 0.5, 0.25, "loose"),
    ((0.0, 1.0), (0.1, 0.1), 2.0, -1.0, "grow"),
])
def test_bad_arguments_are_refused_by_name(bounds, headroom, loose, grow, match):
    with pytest.raises(ValueError, match=match):
        hold_range(None, bounds, headroom, loose=loose, grow=grow)


# ============================================================================ the plots
COLUMNS = ["time", "setpoint_strain", "setpoint_position", "position", "strain", "force",
           "force_raw", "model_force", "model_force_sd", "segment"]


def _block(t: np.ndarray) -> np.ndarray:
    """Rows of a strain ramp with a growing force and a noise spike now and then."""
    strain = 1e-4 * t
    force = 0.2 * strain ** 2 + np.where(np.arange(t.size) % 397 == 0, 1e-3, 0.0)
    model = 0.2 * strain ** 2
    return np.column_stack([t, strain, strain, strain, strain, force, force, model,
                            np.full(t.size, 1e-5), np.zeros(t.size)])


def _assert_views_hold_curves(plots) -> None:
    """Every view under auto-range shows every sample of every curve it draws."""
    for key, plot in plots.plots.items():
        vb = plot.getViewBox()
        (x0, x1), (y0, y1) = vb.viewRange()
        auto_x, auto_y = vb.autoRangeEnabled()
        for tr, curve in plots.curves[key]:
            x, y = plots.curve_data(key, tr.label)
            ok = np.isfinite(y)
            if not ok.any():
                continue
            if auto_y:
                assert y0 <= y[ok].min() and y[ok].max() <= y1, (key, tr.label)
            if auto_x and (key == "loop" or vb is plots.time_view()):
                assert x0 <= x[ok].min() and x[ok].max() <= x1, (key, tr.label)


def shown_plots(qtbot):
    """(plots, store): the run plots shown at 1200×800 and an empty store of COLUMNS."""
    from app.gui.plots import LivePlots

    plots = LivePlots()
    qtbot.addWidget(plots)
    plots.resize(1200, 800)
    plots.show()
    return plots, ColumnStore(COLUMNS, differences={"residual": ("force", "model_force")})


def test_the_plots_follow_a_growing_run_and_change_their_ranges_only_when_needed(qtbot, qapp):
    plots, store = shown_plots(qtbot)
    rate, per_frame = 1000.0, 50
    store.append(_block(np.arange(per_frame) / rate))
    plots.attach(store, "strain")
    changes0 = {k: p.getViewBox().changes for k, p in plots.plots.items()}
    frames = 400
    for k in range(1, frames):
        store.append(_block((k * per_frame + np.arange(per_frame)) / rate))
        assert plots.refresh()
        _assert_views_hold_curves(plots)
    # the time axis, force, strain and loop all grow 400-fold: each range moved now and
    # then, far from every frame (pyqtgraph's auto-range moves every one of them each frame)
    for key, plot in plots.plots.items():
        moved = plot.getViewBox().changes - changes0[key]
        assert moved < frames / 8, (key, moved)
    # the newest samples are inside the time range shown
    (x0, x1), _ = plots.time_view().viewRange()
    assert x1 >= store.last("time") - store.column("time")[0]


def test_a_zoom_stops_following_and_the_a_button_brings_every_sample_back(qtbot, qapp):
    plots, store = shown_plots(qtbot)
    store.append(_block(np.arange(20_000) / 1000.0))
    plots.attach(store, "strain")
    vb = plots.time_view()
    vb.setXRange(5.0, 6.0, padding=0)          # as a mouse zoom does: auto-range off
    plots.refresh()
    store.append(_block(20.0 + np.arange(2000) / 1000.0))
    plots.refresh()
    assert vb.viewRange()[0] == pytest.approx([5.0, 6.0])   # not following any more
    # the force plot's y fits the samples in view (auto-range of y stays on)
    _, (y0, y1) = plots.plots["force"].getViewBox().viewRange()
    x, y = plots.curve_data("force", "measured")
    inside = (x >= 5.0) & (x <= 6.0)
    assert y0 <= y[inside].min() and y[inside].max() <= y1
    plots.plots["force"].autoBtnClicked()      # the "A" button
    plots.refresh()
    _assert_views_hold_curves(plots)
    (x0, x1), _ = vb.viewRange()
    assert x0 <= 0.0 and x1 >= 22.0 - 1e-3
