"""Real signals to a real ``softrig run`` child process (sim-3d, sim-3d-serial): SIGINT once
and twice, SIGTERM, SIGHUP, kill -9. Afterwards the run folder's status, reason, safe state
and data are read back. The tests wait for the child's own output, never for wall time."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli.interrupts import EXIT_CODES
from rundata.recorder import read_run

REPO = Path(__file__).resolve().parents[1]
LONG = ["--set", "hold=100000"]  # the hold outlasts any test: the signal always lands mid-run


def _strict(path: Path) -> dict:
    def refuse(name):
        raise ValueError(f"{path}: not strict JSON ({name})")
    return json.loads(path.read_text(), parse_constant=refuse)


class Child:
    """``python -m app.cli run ...`` with its stderr read up to a marker."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "app.cli", "run", *args,
                                      "--no-figure"], cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE)
        self.err = b""

    def wait_for(self, marker: bytes) -> None:
        while marker not in self.err:
            chunk = self.proc.stderr.read1(4096)
            assert chunk, f"child ended before {marker!r}: {self.err.decode()}"
            self.err += chunk

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def finish(self) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=300)
        self.err += err
        return self.proc.returncode, out.decode(), self.err.decode()


@pytest.mark.parametrize("rig,sig", [("sim-3d", signal.SIGINT), ("sim-3d", signal.SIGTERM),
                                     ("sim-3d", signal.SIGHUP),
                                     ("sim-3d-serial", signal.SIGINT),
                                     ("sim-3d-serial", signal.SIGTERM)])
def test_one_signal_aborts_to_the_safe_state(tmp_path, rig, sig):
    out = tmp_path / "run"
    child = Child("p1", "--rig", rig, "--out", str(out), *LONG)
    child.wait_for(b"% ")                      # the progress bar: the protocol is running
    child.signal(sig)
    rc, stdout, stderr = child.finish()
    name = signal.Signals(sig).name
    assert rc == EXIT_CODES[name] == 128 + int(sig)
    assert "Traceback" not in stderr
    meta = _strict(out / "metadata.json")
    assert meta["status"] == "aborted" and f"interrupted ({name})" in meta["reason"]
    assert "safe state incomplete" not in meta["reason"]
    stage = next(o for o in meta["safe_state"] if o["device"] == "stage")
    assert stage["completed"] and stage["readback"]["retracted"] is True
    assert stage["readback"]["position"] == pytest.approx(0.0175, abs=1e-6)
    data = read_run(out)
    assert data.status == "aborted" and meta["rows"] == len(data["time"]) > 0
    assert f"p1: aborted (interrupted ({name})" in stdout


SLOW_STAGE_RIG = """
name = "slow-stage"
[clock]
type = "virtual"
[experiment]
start_position = 0.0175
contact_position = 0.020
approach_velocity = 2e-4
[limits]
max_force = 15.0
travel_min = 0.005
travel_max = 0.045
[sim]
kind = "3d"
params = "1a"
height = 0.08815
contact_position = 0.020
[devices.stage]
backend = "sim"
max_velocity = 4e-4       # m/s: the retract (at half of it) takes tens of seconds
start_position = 0.005    # m: powered up 12.5 mm above the start position (off the packing)
reference_position = 0.005
referenced = true
[devices.force]
backend = "sim"
capacity = 100.0
rate = 100.0
block_size = 50
"""


def test_second_sigint_during_the_safe_state_stops_at_once(tmp_path):
    """In real time, Ctrl-C while the stage moves to the start position (set-up), then Ctrl-C
    again once the safe state's retract is under way: the stage stops where it is, the status
    is still written, the set-up interruption is named and no ±inf/NaN is printed."""
    rig = tmp_path / "slow.toml"
    rig.write_text(SLOW_STAGE_RIG)
    out = tmp_path / "run"
    child = Child("p1", "--rig", str(rig), "--out", str(out), "--realtime")
    child.wait_for(b"setup: moving to the start position\n")
    child.signal(signal.SIGINT)
    child.wait_for(b"safe state: ")
    child.signal(signal.SIGINT)
    rc, stdout, stderr = child.finish()
    assert rc == 130 and "Traceback" not in stderr
    meta = _strict(out / "metadata.json")
    assert meta["status"] == "aborted"
    assert "interrupted (SIGINT) during set-up (moving to the start position)" in meta["reason"]
    stage = next(o for o in meta["safe_state"] if o["device"] == "stage")
    assert stage["completed"] and stage["readback"]["moving"] is False
    assert stage["readback"]["retracted"] is False       # stopped on the way, not retracted
    assert 0.005 < stage["readback"]["position"] < 0.0175
    # the retract was commanded, and the action list says it did not complete
    assert "retract to 0.0175 m" in stage["actions"]
    assert "retract to 0.0175 m" not in stage["confirmed"] and "stop" in stage["confirmed"]
    assert "during set-up (moving to the start position)" in stdout
    assert "no samples recorded" in stdout
    for bad in ("inf", "nan", "None"):
        assert bad not in stdout.lower().replace("info", "")


def test_kill_9_of_a_serial_run_leaves_readable_data(tmp_path):
    out = tmp_path / "run"
    child = Child("p1", "--rig", "sim-3d-serial", "--out", str(out), *LONG)
    child.wait_for(b"% ")
    child.signal(signal.SIGKILL)
    rc, _, _ = child.finish()
    assert rc == -signal.SIGKILL
    meta = _strict(out / "metadata.json")
    assert meta["status"] == "running"            # nobody could write the end
    data = read_run(out)
    assert data.status == "running" and len(data["time"]) > 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
@pytest.mark.parametrize("delay", [1.0, 2.0])
def test_a_signal_before_the_run_starts_ends_the_command_quietly(tmp_path, sig, delay):
    """The console command (app.entry, what ``softrig`` runs) answers signals from its first
    instant: while it still imports and builds the rig, a signal ends it with 128 + n and
    no traceback (the issue saw tracebacks and outright kills in the first 0.5-2.5 s). Protocol
    2 (a minute of simulation) is still running at the latest of them."""
    proc = subprocess.Popen([sys.executable, "-m", "app.entry", "run", "p2", "--out",
                             str(tmp_path / "run"), "--no-figure"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + int(sig), err.decode()
    assert b"Traceback" not in err
