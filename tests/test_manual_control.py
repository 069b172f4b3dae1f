"""Manual control outside runs goes through the run engine's safety monitor, judged by the
truth: the GUI's device jobs (:class:`app.gui.device_jobs.DeviceJobs`, the code the rig
process runs) move, jog, stop and tare the built-in ``sim-3d`` rig (travel window 5–45 mm,
force trip 15 N, packing touching at 20 mm). The stage's true path is kept whole and the
packing's true force on it computed with the SDVES model on a 1 ms grid.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

import models
from app.gui.device_jobs import DeviceJobs
from drivers.errors import LimitExceeded
from protocols.engine.manual import manual_move
from rigs import build_rig


def _jobs(**limits):
    rig = build_rig("sim-3d", seed=2, limits=limits or None)
    rig.stage.keep_history = True
    reports: list[tuple] = []
    jobs = DeviceJobs(rig, threading.Lock(), lambda *m: reports.append(m),
                      report_interval=0.0)
    jobs.run("connect")
    jobs.run("reference", "stage")
    return rig, jobs, reports


def _failures(reports, action="move"):
    return [m[3] for m in reports if m[0] == "failed" and m[2] == action]


def _true_force_peak(rig, t0: float) -> float:
    sim = rig.settings.sim
    t = np.arange(t0, rig.clock.now(), 1e-3)
    u = np.maximum(rig.stage.trajectory.positions(t) - sim.contact_position, 0.0)
    return float(models.sdves_force(t, u, models.preset(sim.params), u_before=0.0).max())


def test_a_move_beyond_the_travel_window_is_refused_before_anything_moves():
    """The rig file's window ends at 45 mm (the stage's own travel at 50 mm): 47 mm is
    refused with the window's numbers and the plate does not move."""
    rig, jobs, reports = _jobs()
    x0, _ = rig.stage.trajectory.state(rig.clock.now())
    jobs.queued("move")
    jobs.run("move", "stage", (0.047, 1e-3))
    why = _failures(reports)
    assert len(why) == 1 and "travel window 5 mm … 45 mm" in why[0], why
    assert rig.stage.trajectory.state(rig.clock.now())[0] == x0
    assert jobs.state["stage"]["limits"]["travel_window"] == (0.005, 0.045)
    rig.close()


@pytest.mark.parametrize("velocity", [2e-4, 1e-3, 5e-3])
def test_a_move_into_the_packing_stops_at_the_force_limit(velocity):
    """Down into the packing towards 45 mm with a 5 N trip: the monitor stops the plate
    and the packing's true force never passes the limit by more than 2 %."""
    rig, jobs, reports = _jobs(max_force=5.0)
    t0 = rig.clock.now()
    jobs.queued("move")
    jobs.run("move", "stage", (0.045, velocity))
    why = _failures(reports)
    assert len(why) == 1 and why[0].startswith("MoveStopped: move stopped at"), why
    assert "force" in why[0] and "5 N" in why[0]
    peak = _true_force_peak(rig, t0)
    assert 0.95 * 5.0 <= peak <= 1.02 * 5.0, peak
    x, v = rig.stage.trajectory.state(rig.clock.now())
    assert v == 0.0 and x < 0.045
    assert jobs.state["stage"]["reading"] == pytest.approx(x, abs=1e-6)
    rig.close()


def test_a_stop_queued_after_a_move_stops_it_at_once():
    """The stop button pressed while the move waits its turn (or goes on) ends it at the
    move's first reading: the plate goes nowhere near its target."""
    rig, jobs, reports = _jobs()
    x0, _ = rig.stage.trajectory.state(rig.clock.now())
    jobs.queued("move")
    jobs.queued("stop")
    jobs.run("move", "stage", (0.019, 1e-3))
    x, v = rig.stage.trajectory.state(rig.clock.now())
    assert v == 0.0 and abs(x - x0) < 2e-4, (x0, x)       # at most one check's travel
    assert not _failures(reports)
    jobs.queued("move")                                     # a new move is not stopped
    jobs.run("move", "stage", (0.019, 1e-3))
    assert rig.stage.trajectory.state(rig.clock.now())[0] == pytest.approx(0.019, abs=1e-6)
    rig.close()


def test_a_jog_is_a_move_and_is_reported_on_the_way():
    rig, jobs, reports = _jobs()
    jobs.queued("move")
    jobs.run("move", "stage", (0.0185, 1e-4))               # a 1 mm jog at 0.1 mm/s: 10 s
    on_the_way = [m[2] for m in reports if m[0] == "status" and m[1] == "stage"
                  and m[2].get("moving")]
    assert len(on_the_way) >= 5
    assert all(0.0175 - 1e-9 <= s["reading"] <= 0.0185 + 1e-9 for s in on_the_way)
    assert jobs.state["stage"]["reading"] == pytest.approx(0.0185, abs=1e-6)
    assert jobs.state["stage"]["moving"] is False
    rig.close()


def test_manual_move_watches_the_controller_health():
    """A motion error mid-move stops it with the fault named (the engine's own function)."""
    rig = build_rig("sim-3d", seed=3)
    for dev in rig.devices.values():
        dev.connect()
    rig.stage.reference()
    at = rig.clock.now() + 0.8                  # the 1.5 mm move takes 1.6 s
    rig.stage.faults.inject("motion_error", at=at)
    done = manual_move(rig, 0.019, 1e-3)
    assert done.trip is not None and done.trip.check == "stage_fault"
    assert "1024" in done.message and 0.0 <= done.trip.t - at <= 1.0
    rig.close()


def test_a_tare_refuses_a_loaded_or_saturated_cell():
    """A tare whose unloaded readings reach the input range's end (a 25 N load on a ±20 N
    input) is refused and the old offset kept; NaN readings too."""
    rig, jobs, reports = _jobs()
    offset = rig.force.offset
    rig.force.place_load(25.0)
    with pytest.raises(LimitExceeded, match="at the end of the ±10 V input range"):
        rig.force.tare()
    assert rig.force.offset == offset
    jobs.run("tare", "force")
    assert "LimitExceeded" in _failures(reports, "tare")[0]
    rig.force.place_load(0.0)
    jobs.run("tare", "force")
    assert len(_failures(reports, "tare")) == 1
    rig.close()


def test_a_rig_file_plans_simulated_faults_for_a_rehearsal():
    rig = build_rig("sim-2d", overrides={"pressure": {"faults": ["disconnect at 5 s"]}})
    reports: list[tuple] = []
    jobs = DeviceJobs(rig, threading.Lock(), lambda *m: reports.append(m))
    jobs.run("connect")
    jobs.run("poll", "pressure")
    assert jobs.state["pressure"]["error"] is None
    rig.clock.sleep(5.0)
    jobs.run("poll", "pressure")
    assert "ConnectionLost" in (jobs.state["pressure"]["error"] or "")
    rig.close()


def test_a_manual_command_the_device_does_not_take_is_refused_by_name():
    """"vent" on the stage and "stop" on the load cell are refused with a failure naming the
    problem, and the plate does not move."""
    rig, jobs, reports = _jobs()
    x0, _ = rig.stage.trajectory.state(rig.clock.now())
    jobs.run("vent", "stage")
    jobs.run("stop", "force")
    assert _failures(reports, "vent") == ["ValueError: stage is not a pressure controller"]
    assert _failures(reports, "stop") == ["ValueError: force is not a stage"]
    assert rig.stage.trajectory.state(rig.clock.now())[0] == x0
    rig.close()
