"""How runs end on the simulated rigs (virtual clock): the force trip's overshoot, and the
safe state after injected faults — retried, read back, recorded in strict-JSON metadata."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import protocols
from protocols.engine import Runner, RunOptions
from rigs import build_rig
from rundata.recorder import read_run

QUIET_FORCE = {"noise": 0.0, "v_range": 0.2}  # noise-free, 12 µN quantisation


def _strict(text: str) -> dict:
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("block_size", [50, 500])
def test_force_trip_overshoot_within_2_percent_whatever_the_block(tmp_path, block_size):
    """Protocol 3 at the fastest protocol rate (2e-3 /s) against a 50 mN limit: the recorded
    force never exceeds the limit by more than 2 % (the issue measured 11 % with 0.5 s
    blocks checked at their end), with 0.5 s and 5 s recording blocks alike."""
    limit = 0.05
    rig = build_rig("sim-3d", overrides={"force": {**QUIET_FORCE, "block_size": block_size}},
                    limits={"max_force": limit})
    proto = protocols.standard(3, cycles=1)
    res = Runner(rig, proto, RunOptions(out_dir=tmp_path / "r")).run()
    data = read_run(tmp_path / "r")
    assert res.status == "aborted" and "limit tripped: force" in res.reason
    peak = float(data["force"].max())
    assert 0.97 * limit < peak <= 1.02 * limit
    assert rig.force.block_size == block_size          # the sensor's own setting is restored
    assert data.metadata["rows"] == len(data["time"])  # the partial block was recorded too


def _with_safe_state_budget(rig, seconds):
    """``rig`` with another ``[experiment] safe_state_timeout``."""
    rig.settings = replace(rig.settings, experiment=replace(rig.experiment,
                                                            safe_state_timeout=seconds))
    return rig


def _short_p1():
    return protocols.standard(1, rate=1e-3, hold=20.0)   # 30 s ramps, 80 s in all


def _true_stage(rig):
    x, v = rig.stage.trajectory.state(rig.clock.now())
    return x, v


@pytest.mark.parametrize("kind,count,action", [
    ("disconnect", 1, "reconnect"),     # a USB reset: reconnect, then retract
    ("motion_error", 1, "recover"),     # servo off: recover() before the retract
    ("timeout", 4, "stop"),             # the fault outlasts the first safe-state attempt
])
def test_stage_fault_still_retracts(tmp_path, kind, count, action):
    rig = build_rig("sim-3d")
    rig.stage.faults.inject(kind, at=30.0, count=count)
    res = Runner(rig, _short_p1(), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "failed" and "safe state incomplete" not in res.reason
    meta = _strict((tmp_path / "r" / "metadata.json").read_text())
    stage = next(o for o in meta["safe_state"] if o["device"] == "stage")
    assert stage["completed"] and action in " ".join(stage["actions"])
    assert stage["readback"]["moving"] is False and stage["readback"]["retracted"] is True
    if count > 1:
        assert stage["attempts"] >= 2
    start = rig.config["experiment"]["start_position"]
    x, v = _true_stage(rig)
    assert x == pytest.approx(start, abs=1e-6) and v == 0.0
    assert stage["readback"]["position"] == pytest.approx(start, abs=1e-6)


def test_unplugged_stage_is_reported_not_safe(tmp_path):
    """Nobody can reach an unplugged controller: the run says so, with what is unknown."""
    rig = _with_safe_state_budget(build_rig("sim-3d"), 2.0)
    rig.stage.faults.inject("unplug", at=30.0)
    res = Runner(rig, _short_p1(), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "failed" and "stage safe state incomplete" in res.reason
    assert "position unknown" in res.reason and "moving unknown" in res.reason
    meta = _strict((tmp_path / "r" / "metadata.json").read_text())
    stage = next(o for o in meta["safe_state"] if o["device"] == "stage")
    assert not stage["completed"] and "ConnectionLost" in stage["error"]
    assert stage["readback"] == {"position": None, "moving": None, "retracted": None}


@pytest.mark.parametrize("kind,count,completed", [
    ("timeout", 3, True), ("stale", 2, True), ("disconnect", 1, True), ("unplug", 1, False)])
def test_pressure_fault_vents_when_reachable(tmp_path, kind, count, completed):
    """Protocol 7 on sim-2d with a pressure fault at 10 s (setpoint 10 kPa by then): the
    channel is vented, retrying within the budget, unless it is unplugged."""
    rig = _with_safe_state_budget(build_rig("sim-2d"), 5.0)
    rig.pressure.faults.inject(kind, at=10.0, count=count)
    res = Runner(rig, protocols.standard(7), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "failed"
    meta = _strict((tmp_path / "r" / "metadata.json").read_text())
    pressure = next(o for o in meta["safe_state"] if o["device"] == "pressure")
    assert pressure["completed"] is completed
    if completed:
        assert "safe state incomplete" not in res.reason
        assert pressure["readback"]["setpoint"] == 0.0
        tol = 0.01 * rig.pressure.pressure_range[1]
        assert abs(pressure["readback"]["pressure"]) <= tol
        truth = rig.pressure.true_pressures(np.array([rig.clock.now()]))[0]
        assert abs(truth) <= tol
        assert pressure["attempts"] >= (2 if count > 1 else 1)
    else:
        assert "pressure safe state incomplete" in res.reason
        assert rig.pressure.true_pressures(np.array([rig.clock.now()]))[0] > 1000.0


def test_run_without_samples_has_strict_json_summary(tmp_path):
    """A run that fails before any sample (stage disconnected while referencing) writes null
    where a summary value does not exist, never NaN or ±Infinity, and names the phase."""
    rig = build_rig("sim-3d")
    rig.connect()
    rig.stage.faults.inject("disconnect", at=None)
    res = Runner(rig, _short_p1(), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "failed" and "during set-up (referencing the stage)" in res.reason
    meta = _strict((tmp_path / "r" / "metadata.json").read_text())
    assert meta["summary"]["samples"] == 0
    assert meta["summary"]["peak_force"] is None and meta["summary"]["model_rms_error"] is None


@pytest.mark.parametrize("rig_name,proto", [("sim-3d", _short_p1), ("sim-2d",
                                                                   lambda: protocols.standard(7))])
def test_runner_state_is_all_created_in_init(rig_name, proto):
    """Every attribute a run uses exists from construction on (none appears during run)."""
    runner = Runner(build_rig(rig_name), proto(), RunOptions())
    before = set(vars(runner))
    assert runner.run().status == "completed"
    assert set(vars(runner)) - before == set()
