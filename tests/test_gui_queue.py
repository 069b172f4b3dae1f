"""The GUI's queue panel (offscreen Qt): entries added from the protocol panel, reordered,
edited and removed, rests, a queue file saved and loaded back — checked against
``load_queue`` of the saved file, the protocols' own durations and the services' messages."""
from __future__ import annotations

import datetime as dt
import json
import math
import os
import signal
from pathlib import Path

os.environ["QT_QPA_PLATFORM"] = "offscreen"

import pytest  # noqa: E402

pytest.importorskip("PyQt6")
pytest.importorskip("pyqtgraph")
pytest.importorskip("pytestqt")

from PyQt6 import QtCore, QtGui, QtWidgets  # noqa: E402

import protocols  # noqa: E402
from app.cli import main  # noqa: E402
from app.gui.main_window import MainWindow  # noqa: E402
from app.gui.queue_panel import read_settings  # noqa: E402
from app.gui.widgets import ERROR_COLOUR  # noqa: E402
from app.services.queue import load_queue, state_path  # noqa: E402

#: the schedule's start in these tests (local time)
NOW = dt.datetime(2026, 12, 22, 1, 0).astimezone()


@pytest.fixture
def window(qtbot, tmp_path):
    settings = QtCore.QSettings(str(tmp_path / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=tmp_path / "runs", auto_connect=False,
                   settings=settings)
    qtbot.addWidget(w)
    w.queue_panel.now = lambda: NOW
    yield w
    w.shutdown()


def _hhmm(seconds: float) -> str:
    return (NOW + dt.timedelta(seconds=seconds)).strftime("%H:%M")


def test_queue_panel_builds_saves_and_loads_a_queue(window, tmp_path):
    w, qp, pp = window, window.queue_panel, window.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("rate", "2e-3 /s")
    pp.set_param("hold", "50 s")
    w.run_panel.sample.setText("HG-batch-7")
    w.run_panel.operator.setText("A. Lab")
    qp.add_button.click()
    qp.rest_edit.setText("30 min")
    qp.rest_button.click()
    pp.choose_standard("p3")
    w.run_panel.sample.setText("")
    qp.add_button.click()
    assert [e.get("protocol", "rest") for e in qp.entries] == ["p1", "rest", "p3"]
    assert qp.entries[0]["set"] == {"rate": "2e-3 /s", "hold": "50 s"}   # changed only
    assert "set" not in qp.entries[2] and qp.problems == ""

    qp.list.setCurrentRow(2)                     # p3 up, before the rest
    qp.up_button.click()
    assert [e.get("protocol", "rest") for e in qp.entries] == ["p1", "p3", "rest"]
    qp.settings_edit.setPlainText("cycles = 2\n")   # edit p3's settings and notes
    qp.fields["notes"].setText("second loading")
    qp.apply_button.click()
    assert qp.entries[1]["set"] == {"cycles": 2}
    assert qp.entries[1]["notes"] == "second loading"

    # each end as clock time, from the protocols' own durations and the rest
    d1 = protocols.load_protocol("p1", {"rate": "2e-3 /s", "hold": "50 s"}).duration
    d3 = protocols.load_protocol("p3", {"cycles": 2}).duration
    ends = [d1, d1 + d3, d1 + d3 + 1800]
    for i, end in enumerate(ends):
        assert qp.list.item(i).text().endswith(f"ends {_hhmm(end)}")
    assert f"the queue ends {_hhmm(ends[-1])}" in qp.schedule_label.text()

    path = tmp_path / "day.toml"
    assert qp.save(path)
    saved = load_queue(path)
    assert saved.items == qp.queue.items             # the file reads back identically
    first, second, rest = saved.items
    assert (first.protocol, first.settings) == ("p1", (("rate", "2e-3 /s"), ("hold", "50 s")))
    assert first.option("sample") == "HG-batch-7" and first.option("operator") == "A. Lab"
    assert (second.protocol, second.settings) == ("p3", (("cycles", 2),))
    assert second.option("notes") == "second loading" and second.option("sample") is None
    assert (rest.kind, rest.rest) == ("rest", 1800.0)

    qp.list.setCurrentRow(0)                     # remove: the others stay in order
    qp.remove_button.click()
    assert [e.get("protocol", "rest") for e in qp.entries] == ["p3", "rest"]
    assert not qp.saved
    assert qp.load(path)                          # loaded back: the saved three
    assert qp.saved and qp.queue.items == saved.items
    again = tmp_path / "again.toml"
    assert qp.save(again)
    assert [i.key for i in load_queue(again).items] == [i.key for i in saved.items]


def test_queue_panel_shows_the_services_errors(window, tmp_path):
    qp, pp = window.queue_panel, window.protocol_panel
    pp.choose_standard("p1")
    window.queue_panel.add_button.click()
    qp.add_entry({"protocol": "p1", "set": {"rate": "fast"}})
    assert "run[1].set: p1.rate: cannot read a number in 'fast'" in qp.problems
    assert qp.problems in qp.problems_view.toPlainText() and qp.problems_view.isVisibleTo(qp)
    assert qp.list.item(1).foreground().color() == QtGui.QColor(ERROR_COLOUR)
    assert qp.list.item(0).foreground().color() != QtGui.QColor(ERROR_COLOUR)
    assert qp.queue is None and "no schedule" in qp.schedule_label.text()
    bad = tmp_path / "bad.toml"
    assert not qp.save(bad) and not bad.exists()       # nothing written

    qp.list.setCurrentRow(1)                     # a settings line that is not key = value
    qp.settings_edit.setPlainText("rate 2e-3 /s")
    qp.apply_button.click()
    assert "settings line 1: expected key = value" in qp.problems_view.toPlainText()
    assert qp.entries[1]["set"] == {"rate": "fast"}     # unchanged
    qp.settings_edit.setPlainText("rate = 2e-3 /s")
    qp.apply_button.click()
    assert qp.problems == "" and qp.queue is not None

    broken = tmp_path / "broken.toml"
    broken.write_text('[[run]]\nprotocol = "p1"\nspeed = 3\n')
    assert not qp.load(broken)
    assert f"{broken}:3: run[0].speed: unknown key" in qp.problems_view.toPlainText()
    assert len(qp.entries) == 2                  # the panel's entries kept

    pp.set_external(protocols.load_protocol("p2", {}), "re-run: p2")   # no file behind it
    qp.add_button.click()
    assert "has no file" in qp.problems_view.toPlainText() and len(qp.entries) == 2


def test_read_settings_reads_values_as_set_does():
    assert read_settings("rate = 2e-3 /s\n\ncycles = 3\nfind = true") == {
        "rate": "2e-3 /s", "cycles": 3, "find": True}
    with pytest.raises(ValueError, match="settings line 2"):
        read_settings("rate = 1\nhold")


# ---------------------------------------------------------------------- running a queue
SHORT = 'protocol = "p1"\nset = { rate = "1e-3 /s", hold = "10 s" }\n'
TRIP = 'protocol = "p1"\nset = { rate = "1e-2 /s", strain = 0.2, hold = "5 s" }\n'
LONG = 'protocol = "p1"\nset = { hold = 100000 }\n'     # outlasts any test in wall time


def _queue_file(tmp_path, *entries):
    path = tmp_path / "day.toml"
    path.write_text('[defaults]\nsample = "HG-batch-7"\n\n'
                    + "\n".join(f"[[run]]\n{e}" for e in entries))
    return path


def _state(path):
    return json.loads(state_path(path).read_text())


def _meta(folder):
    return json.loads((Path(folder) / "metadata.json").read_text())


@pytest.fixture
def rig_window(qtbot, tmp_path):
    """A shown window on sim-3d with its devices connected, at full simulation speed."""
    settings = QtCore.QSettings(str(tmp_path / "gui.ini"), QtCore.QSettings.Format.IniFormat)
    w = MainWindow(rig="sim-3d", seed=1, runs_dir=tmp_path / "runs", settings=settings)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitUntil(lambda: all(row.state.text().startswith("connected")
                                for row in w.rig_panel.rows.values()), timeout=60000)
    w.set_speed(math.inf)
    yield w
    if w.queue_run is not None:
        w.stop_queue("test teardown")
        qtbot.waitUntil(lambda: w.queue_run is None, timeout=60000)
    w.shutdown()


def _run_queue_in(qtbot, w, path, timeout=120000):
    assert w.queue_panel.load(path)
    w.queue_panel.run_button.click()
    assert w.queue_run is not None
    qtbot.waitUntil(lambda: w.queue_run is None, timeout=timeout)


def test_gui_queue_runs_its_entries_and_the_cli_resumes_its_state(qtbot, rig_window,
                                                                  tmp_path):
    w = rig_window
    path = _queue_file(tmp_path, SHORT + 'notes = "one"\n', 'rest = "10 min"\n',
                       SHORT.replace("1e-3", "2e-3"))
    _run_queue_in(qtbot, w, path)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed"] * 3, state
    assert state["stopped"] == "" and state["rig"] == "sim-3d"
    first, second = state["items"][0]["folder"], state["items"][2]["folder"]
    assert state["items"][1]["folder"] is None                # a rest records nothing
    for folder, rate, entry in ((first, 1e-3, 0), (second, 2e-3, 2)):
        meta = _meta(folder)
        assert meta["status"] == "completed" and meta["sample"] == "HG-batch-7"
        assert meta["protocol"]["params"]["rate"] == pytest.approx(rate)
        assert meta["queue"]["entry"] == entry and meta["queue"]["file"] == str(path)
    assert _meta(first)["notes"] == "one"
    # the rest ran in rig time between the runs: 70 s of p1 (and its safe state), 600 s rest
    assert _meta(second)["protocol_start"] - _meta(first)["protocol_start"] > 670.0
    runs = sorted(p.name for p in (tmp_path / "runs").iterdir() if p.is_dir())
    assert runs == sorted([Path(first).name, Path(second).name])
    assert "queue completed: 3 entries" in w.queue_panel.status.toPlainText()
    # the CLI continues the GUI's state: nothing left, nothing repeated
    assert main(["queue", str(path), "--resume", "--runs", str(tmp_path / "runs"),
                 "--no-figure"]) == 0
    assert _state(path)["items"][0]["folder"] == first
    assert sorted(p.name for p in (tmp_path / "runs").iterdir() if p.is_dir()) == runs


def test_gui_queue_stops_at_a_trip(qtbot, rig_window, tmp_path):
    w = rig_window
    path = _queue_file(tmp_path, TRIP, SHORT)
    _run_queue_in(qtbot, w, path)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["aborted", "pending"], state
    assert "limit tripped" in state["items"][0]["reason"]
    assert state["stopped"].startswith("run[0]") and state["items"][1]["folder"] is None
    assert [p for p in (tmp_path / "runs").iterdir() if p.is_dir()] == [
        Path(state["items"][0]["folder"])]                   # the second never started
    assert "queue stopped: run[0]" in w.queue_panel.status.toPlainText()


def test_gui_continues_a_queue_the_cli_stopped(qtbot, rig_window, tmp_path):
    """``softrig queue`` stops at a trip; the GUI continues that state (the tripping entry
    edited): the completed run is not repeated."""
    path = _queue_file(tmp_path, SHORT, TRIP, SHORT)
    assert main(["queue", str(path), "--rig", "sim-3d", "--runs", str(tmp_path / "runs"),
                 "--no-figure"]) == 1
    before = _state(path)
    assert [r["status"] for r in before["items"]] == ["completed", "aborted", "pending"]
    path.write_text(path.read_text().replace("strain = 0.2", "strain = 0.02"))
    _run_queue_in(qtbot, rig_window, path)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed"] * 3
    assert state["items"][0]["folder"] == before["items"][0]["folder"]
    assert len([p for p in (tmp_path / "runs").iterdir() if p.is_dir()]) == 4


def test_emergency_stop_stops_the_queue_and_the_cli_resumes_it(qtbot, rig_window, tmp_path):
    """EMERGENCY STOP during the queue's second run: that run aborts to the safe state, the
    third never starts; ``softrig queue --resume`` (with the stopped entry edited) runs only
    the entries not completed."""
    w = rig_window
    path = _queue_file(tmp_path, SHORT, LONG, SHORT)
    assert w.queue_panel.load(path)
    w.queue_panel.run_button.click()
    qtbot.waitUntil(lambda: w.queue_run is not None and w.queue_run.current is not None
                    and w.queue_run.current.index == 1 and w.controller is not None
                    and w.run_state.name == "running", timeout=60000)
    w.stop_button.click()
    qtbot.waitUntil(lambda: w.queue_run is None, timeout=60000)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed", "aborted", "pending"]
    assert "EMERGENCY STOP" in state["items"][1]["reason"]
    first = state["items"][0]["folder"]
    assert _meta(state["items"][1]["folder"])["status"] == "aborted"
    path.write_text(path.read_text().replace("hold = 100000", 'hold = "5 s"'))
    assert main(["queue", str(path), "--resume", "--runs", str(tmp_path / "runs"),
                 "--no-figure"]) == 0
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed"] * 3
    assert state["items"][0]["folder"] == first               # never repeated
    assert len([p for p in (tmp_path / "runs").iterdir() if p.is_dir()]) == 4


def test_emergency_stop_ends_a_rest_and_the_queue(qtbot, rig_window, tmp_path):
    """A rest (on the rig clock, here at real-time speed) ends on EMERGENCY STOP, with what
    was left of it; the run after it never starts."""
    w = rig_window
    w.set_speed(1.0)
    path = _queue_file(tmp_path, 'rest = "1 h"\n', SHORT)
    assert w.queue_panel.load(path)
    w.queue_panel.run_button.click()
    qtbot.waitUntil(lambda: "[1/2] rest" in w.queue_panel.status.toPlainText(), timeout=30000)
    w.stop_button.click()
    qtbot.waitUntil(lambda: w.queue_run is None, timeout=60000)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["aborted", "pending"], state
    assert state["items"][0]["reason"].startswith("rest interrupted with")
    assert not (tmp_path / "runs").exists() or not any(
        p.is_dir() for p in (tmp_path / "runs").iterdir())


# ---------------------------------------------------------------------- the grid
def test_grid_of_settings_is_the_queue_softrig_queue_build_writes(window, tmp_path):
    """"Add grid" appends the protocol shown over a grid of settings: the saved file holds
    the entries `softrig queue build` writes for the same grid (the panel's other changed
    setting fixed, the varied one's field not), in the same order."""
    w, qp, pp = window, window.queue_panel, window.protocol_panel
    pp.choose_standard("p1")
    pp.set_param("hold", "20 s")
    pp.set_param("rate", "3e-3 /s")             # varied below: the field does not count
    w.run_panel.sample.setText("S")
    qp.grid_edit.setPlainText("rate=1e-3,2e-3\nstrain=0.02,0.03\n")
    qp.grid_rest.setText("5 min")
    qp.grid_button.click()
    assert qp.problems == "" and len(qp.entries) == 7
    gui = tmp_path / "gui.toml"
    assert qp.save(gui)
    cli = tmp_path / "cli.toml"
    assert main(["queue", "build", "p1", "--vary", "rate=1e-3,2e-3", "--vary",
                 "strain=0.02,0.03", "--set", "hold=20 s", "--rest", "5 min", "--sample", "S",
                 "-o", str(cli)]) == 0
    assert [i.key for i in load_queue(gui).items] == [i.key for i in load_queue(cli).items]
    runs = [i for i in load_queue(gui).items if i.kind == "run"]
    assert [(i.option("sample"), dict(i.settings)["rate"], dict(i.settings)["strain"])
            for i in runs] == [("S", "1e-3", "0.02"), ("S", "1e-3", "0.03"),
                               ("S", "2e-3", "0.02"), ("S", "2e-3", "0.03")]

    qp.grid_edit.setPlainText("rate")            # not key=values: the services' message
    qp.grid_button.click()
    assert "grid 'rate': expected KEY=VALUE" in qp.problems_view.toPlainText()
    qp.grid_edit.setPlainText("rate=1e-3,fast")
    qp.grid_button.click()
    assert "p1.rate: cannot read a number in 'fast'" in qp.problems_view.toPlainText()
    assert len(qp.entries) == 7                  # nothing added


def test_closing_the_window_during_a_queue_aborts_its_run_and_stops_it(qtbot, rig_window,
                                                                        tmp_path):
    w = rig_window
    path = _queue_file(tmp_path, LONG, SHORT)
    assert w.queue_panel.load(path)
    w.queue_panel.run_button.click()
    qtbot.waitUntil(lambda: w.controller is not None and w.run_state.name == "running",
                    timeout=60000)
    w.close()                                   # the non-modal question; "Yes" aborts
    w.close_question.button(QtWidgets.QMessageBox.StandardButton.Yes).click()
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=60000)
    qtbot.waitUntil(lambda: _state(path)["stopped"] != "", timeout=30000)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["aborted", "pending"], state
    assert "window closed" in state["items"][0]["reason"]


def test_a_rig_process_lost_in_a_rest_stops_the_queue(qtbot, rig_window, tmp_path):
    w = rig_window
    w.set_speed(1.0)
    path = _queue_file(tmp_path, 'rest = "1 h"\n', SHORT)
    assert w.queue_panel.load(path)
    w.queue_panel.run_button.click()
    qtbot.waitUntil(lambda: "[1/2] rest" in w.queue_panel.status.toPlainText(), timeout=30000)
    os.kill(w.devices.pid, signal.SIGKILL)
    qtbot.waitUntil(lambda: w.queue_run is None, timeout=60000)
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["failed", "pending"], state
    assert "ended unexpectedly" in state["items"][0]["reason"]


def test_queue_state_rig_record_and_entry_outcome(tmp_path):
    """The state the GUI continues is the CLI's: a built-in rig recorded by its name, a rig
    file by its path, a state of another rig refused; an exception before the run folder
    was written is a refused entry, after it a failed one."""
    from app.gui.queue_run import entry_outcome, queue_state, rig_record
    from app.gui.rig_host import RigProcessDied, describe
    from app.services.queue import QueueError, QueueState
    from rigs import builtin_rig_path

    sim3d = describe("sim-3d")[0]
    assert rig_record(sim3d) == "sim-3d"
    copy = tmp_path / "my-rig.toml"
    copy.write_text(builtin_rig_path("sim-3d").read_text())
    assert rig_record(describe(str(copy))[0]) == str(copy)
    path = _queue_file(tmp_path, SHORT, SHORT)
    queue = load_queue(path)
    assert queue_state(queue, sim3d).rig == "sim-3d"          # fresh: nothing saved yet
    QueueState.new(queue, "sim-2d").save()
    with pytest.raises(QueueError, match="started on rig 'sim-2d', not 'sim-3d'"):
        queue_state(queue, sim3d)

    folder = tmp_path / "run"
    refused = entry_outcome(ValueError("no contact"), str(folder), stopped=False)
    assert (refused.status, refused.folder) == ("refused", None)
    folder.mkdir()
    (folder / "metadata.json").write_text("{}")
    failed = entry_outcome(ValueError("late"), str(folder), stopped=True)
    assert (failed.status, failed.folder, failed.interrupted) == ("failed", str(folder), True)
    lost = entry_outcome(RigProcessDied("gone\nmore"), str(folder), stopped=False)
    assert (lost.status, lost.reason, lost.interrupted) == ("failed", "gone", True)
