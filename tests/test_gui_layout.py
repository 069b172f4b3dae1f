"""The default layout at 1366×768, the smallest screen a lab laptop has (issue 26): every
action of the window visible and whole without scrolling, no form that needs a scroll bar,
and manual control beside the live readings (not in a tab that hides them)."""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import pytest  # noqa: E402
from PyQt6 import QtCore, QtWidgets  # noqa: E402

from tests.gui_windows import connected_window  # noqa: E402

SCREEN = (1366, 768)


@pytest.fixture
def window(qtbot, tmp_path):
    w = connected_window(qtbot, tmp_path, size=SCREEN)
    qtbot.waitUntil(lambda: w.run_panel.start_button.isEnabled(), timeout=30000)
    yield w
    w.shutdown()


def whole(widget: QtWidgets.QWidget, window: QtWidgets.QWidget) -> bool:
    """True when ``widget`` is shown entirely: every pixel visible (nothing scrolled away
    or cut by its dock) and inside the window."""
    if not widget.isVisible():
        return False
    shown = widget.visibleRegion().boundingRect()
    top_left = widget.mapTo(window, QtCore.QPoint(0, 0))
    inside = (top_left.x() >= 0 and top_left.y() >= 0
              and top_left.x() + widget.width() <= window.width()
              and top_left.y() + widget.height() <= window.height())
    return inside and shown.size() == widget.size()


def unclipped(button: QtWidgets.QAbstractButton) -> bool:
    """True when the button is as wide as its text needs (no "Mov" for "Move")."""
    return button.width() >= button.sizeHint().width() - 1


def layout_problems(w) -> list[str]:
    """What is wrong with the window's default layout: an action not wholly visible or with
    clipped text, or a dock whose form scrolls."""
    rp, pp, mp = w.run_panel, w.protocol_panel, w.model_panel
    actions = {"EMERGENCY STOP": w.stop_button, "Start": rp.start_button,
               "Pause": rp.pause_button, "Abort": rp.abort_button,
               "Open protocol file": pp.open_button, "Dry run": pp.dry_button,
               "Fit now": mp.fit_button, "Fit file": mp.file_button,
               "Overlay": mp.overlay_button}
    for role, row in w.rig_panel.rows.items():
        for button in (row.connect_button, row.extra_button):
            if button is not None:
                actions[f"{role}: {button.text()}"] = button
    problems = [f"{name} ({button.text()!r}): "
                + ("not wholly visible" if not whole(button, w) else "clipped text")
                for name, button in actions.items()
                if not (whole(button, w) and unclipped(button))]
    for name, dock in w.docks.items():     # no form of the default layout scrolls
        area = dock.widget()
        if isinstance(area, QtWidgets.QScrollArea) and not dock.visibleRegion().isEmpty():
            bar = area.verticalScrollBar()
            if bar is not None and bar.maximum() != 0:
                problems.append(f"the {name} dock scrolls by {bar.maximum()} px")
    return problems


def test_every_action_is_visible_and_whole_at_1366x768(window, qtbot):
    """Once the docks have settled their sizes (they do so over a few event-loop turns after
    the window is shown, later on a loaded machine), every action is whole and visible and
    no dock scrolls; a layout that never gets there fails with what is wrong."""
    w = window
    assert (w.width(), w.height()) == SCREEN
    try:
        qtbot.waitUntil(lambda: not layout_problems(w), timeout=10_000)
    except qtbot.TimeoutError:
        pass
    assert not layout_problems(w), layout_problems(w)


def test_a_long_run_summary_and_banner_keep_the_window_on_the_screen(window, qtbot):
    w = window
    w.run_panel.show_summary([f"  line {i} of a long summary" for i in range(20)])
    w.run_panel.show_banner("LIMIT TRIPPED: " + "a long reason " * 40)
    qtbot.wait(300)
    assert w.minimumSizeHint().height() <= SCREEN[1] and w.height() == SCREEN[1]
    assert whole(w.run_panel.start_button, w) and whole(w.model_panel.fit_button, w)
    assert not w.run_panel.summary.visibleRegion().isEmpty()


def test_manual_control_is_beside_the_live_readings(window, qtbot):
    w = window
    manual, rig = w.docks["manual"], w.docks["rig"]
    assert manual not in w.tabifiedDockWidgets(rig)
    manual.raise_()
    qtbot.wait(200)
    assert whole(rig, w)                   # the position and force stay in view
    for row in w.rig_panel.rows.values():
        assert whole(row.reading, w) and whole(row.state, w)
    buttons = [b for b in w.manual_panel.findChildren(QtWidgets.QPushButton) if b.text()]
    assert buttons
    problems = [b.text() for b in buttons if not (whole(b, w) and unclipped(b))]
    assert not problems, problems
