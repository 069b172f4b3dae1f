"""The run engine end to end on simulated rigs: every protocol, safety, faults, recording."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import protocols
from app.services.modeling import live_model_for
from drivers.limits import SafetyLimits
from protocols.engine import Runner, RunOptions, contact_from_approach, dry_run
from rigs import build_rig, twin_factory
from rundata.recorder import HEADER_SIZE, read_run

REPO = Path(__file__).resolve().parents[1]
SLOW_RATE = {"force": {"rate": 5.0, "block_size": 10}}  # long protocols: fewer samples


def run(protocol, rig="sim-3d", tmp=None, overrides=None, sinks=(), **options):
    rig = build_rig(rig, seed=options.pop("seed", 0), overrides=overrides)
    out = None if tmp is None else Path(tmp) / "run"
    # the live overlay as `softrig run` builds it by default (the simulated packing's own)
    options.setdefault("live_model", live_model_for(rig, protocol, None))
    runner = Runner(rig, protocol, RunOptions(out_dir=out, **options), block_sinks=sinks)
    result = runner.run()
    return rig, runner, result, (read_run(out) if out else None)


def _segment_times(data, protocol):
    """(first time, last time) of each recorded segment index."""
    seg = data["segment"].astype(int)
    return {i: (data["time"][seg == i][0], data["time"][seg == i][-1])
            for i in range(len(protocol.steps)) if np.any(seg == i)}


def test_protocol_1_records_the_papers_numbers(tmp_path):
    proto = protocols.standard(1)
    rig, runner, res, data = run(proto, tmp=tmp_path)
    assert res.status == "completed", res.reason
    d = data.data
    contact = data.metadata["contact_position"]
    depth = d["setpoint_position"].max() - contact
    assert depth == pytest.approx(0.03 * 0.08815, abs=1e-9)          # 2.645 mm
    assert depth == pytest.approx(2.645e-3, abs=1e-6)
    times = _segment_times(d, proto)
    assert times[0][1] - times[0][0] == pytest.approx(1000.0, abs=0.2)   # ramp 1000 s
    assert times[1][1] - times[1][0] == pytest.approx(1000.0, abs=0.2)   # hold 1000 s
    assert d["setpoint_strain"][d["segment"] == 1] == pytest.approx(0.03)
    # measured strain follows the setpoint; the live model follows the measured force
    assert np.max(np.abs(d["strain"] - d["setpoint_strain"])) < 2e-4
    assert res.summary.model_rms_error < 0.01 * res.summary.peak
    assert res.summary.minimum < 0  # the noise floor and the model's tensile tail
    # safe state at the end: back at the start position
    assert rig.stage.position() == pytest.approx(rig.config["experiment"]["start_position"],
                                                 abs=1e-6)
    assert data.status == "completed"
    meta = data.metadata
    assert meta["protocol"]["params"]["strain"] == 0.03
    assert meta["model"]["params"]["a"] == 4.0 and meta["seed"] == 0
    assert meta["model"]["source"] == {"kind": "simulated packing"}
    assert meta["rig"]["name"] == "sim-3d" and "calibration" in meta["devices"]["force"]


SHORT_P2 = {"cycles": 2, "stages": 1, "hold": 300.0, "hold_low": 300.0}
#: Protocol 6 at its slowest and fastest rates only, with short waits (47 min of rig time
#: instead of the paper's 8.8 h; the whole protocol runs in tests/test_lab_rigs.py)
SHORT_P6 = {"rates": (3e-5, 2.03e-3, 1.67e-2), "hold": 100.0, "recovery": 300.0}


@pytest.mark.parametrize("n,strains,params", [
    (2, (0.035, 0.04), SHORT_P2), (3, (0.035, 0.04), {}), (4, (0.0, 0.055), {}),
    (5, (0.005, 0.055), {}), (6, (0.0, 0.03), SHORT_P6),
    # the paper's 15.6 h (its whole Protocol 6, 8.8 h, runs in tests/test_lab_rigs.py)
    pytest.param(2, (0.035, 0.04), {}, marks=pytest.mark.slow)])
def test_strain_protocols_end_to_end(tmp_path, n, strains, params):
    proto = protocols.standard(n, **params)
    rig, runner, res, data = run(proto, tmp=tmp_path, overrides=SLOW_RATE)
    assert res.status == "completed", res.reason
    d = data.data
    assert d["time"][-1] - d["time"][0] == pytest.approx(proto.duration, rel=2e-3, abs=2.0)
    sp = d["setpoint_strain"]
    lo, hi = strains
    assert sp.max() == pytest.approx(hi, abs=1e-9)
    if n in (2, 3):   # cycles between 3.5 % and 4 %
        assert np.isclose(sp, lo, atol=1e-9, rtol=0).sum() > 0
    if n == 2:        # waits (3000 s in the paper) at both ends of each cycle of each stage
        p = proto.params
        times = _segment_times(d, proto)
        holds = [times[i][1] - times[i][0] for i, s in enumerate(proto.steps)
                 if s.kind == "hold" and s.duration == p["hold"]]
        count = 2 * p["cycles"] * p["stages"]
        assert count == (16 if not params else 4)
        sample = 1.0 / SLOW_RATE["force"]["rate"]     # the holds are timed by the samples
        assert len(holds) == count and holds == pytest.approx([p["hold"]] * count,
                                                              abs=sample + 1e-6)
    if n == 5:       # amplitudes 1.0, 1.5 … 5.5 % above the 0.5 % baseline
        ramps_up = [s for s in proto.steps if s.kind == "ramp" and not s.history_only
                    and s.end > s.start and s.start >= 0.005 - 1e-12]
        peaks = sorted({round(s.end, 6) for s in ramps_up})
        assert peaks == pytest.approx([0.01 + 0.005 * k for k in range(10)])
        for s in ramps_up:   # and the recorded setpoint reaches each of them
            assert np.any(np.isclose(sp, s.end, atol=1e-9, rtol=0))
    if n == 6:       # slowest rate first
        rates = [s.rate for s in proto.steps if s.kind == "ramp"]
        assert rates[0] == pytest.approx(3e-5) and max(rates) == pytest.approx(1.67e-2)
        ramps = [s for s in proto.steps if s.kind == "ramp"]
        assert all(a.rate <= b.rate for a, b in zip(ramps[::2], ramps[2::2]))
        # each sample carries the setpoint of the step in force when it was taken, also in
        # a 1 s recording block that straddles the end of a 1.8 s ramp: no jump larger than
        # one sample's ramp increment, and the segment index never goes back
        dt = np.diff(d["time"])
        assert np.all(np.abs(np.diff(sp)) <= max(rates) * dt * (1 + 1e-6) + 1e-12)
        assert np.all(np.diff(d["segment"]) >= 0)
    assert np.max(np.abs(d["strain"] - sp)) < 2e-3


def test_protocol_7_step_stress(tmp_path):
    proto = protocols.standard(7)
    rig, runner, res, data = run(proto, rig="sim-2d", tmp=tmp_path)
    assert res.status == "completed", res.reason
    d = data.data
    assert np.allclose(np.diff(d["time"]), 0.1)                      # 10 Hz frames
    loaded = (d["time"] - data.metadata["protocol_start"]) < 180
    assert d["setpoint_pressure"][loaded][5:] == pytest.approx(10e3)
    assert d["setpoint_pressure"][~loaded][5:] == pytest.approx(0.0)
    assert d["pressure"][loaded][20:].mean() == pytest.approx(10e3, rel=0.01)
    strain = d["strain"]
    assert 0.01 < strain[loaded].max() < 0.1                         # a few percent
    assert strain[loaded][20] < strain[loaded][-1]                   # creep
    assert strain[-1] < 0.2 * strain[loaded].max()                   # recovery
    # the live inverse model predicts the measured strain (same packing parameters)
    assert np.max(np.abs(d["model_strain"] - strain)[loaded][30:]) < 2e-3
    assert rig.pressure.setpoint == 0.0                              # vented


def test_protocol_8_sine(tmp_path):
    proto = protocols.standard(8)
    rig, runner, res, data = run(proto, rig="sim-2d", tmp=tmp_path)
    assert res.status == "completed", res.reason
    d = data.data
    t = d["time"] - data.metadata["protocol_start"]
    assert np.allclose(np.diff(d["time"]), 5.0)                      # 120 frames per cycle
    expected = 10e3 - 10e3 * np.cos(2 * np.pi * t / 600.0)
    assert np.max(np.abs(d["setpoint_pressure"] - expected)) < 0.02 * 20e3
    assert proto.steps[0].history_only and not proto.steps[-1].history_only
    # a limit cycle: the last two cycles' strains agree
    c3 = d["strain"][(t >= 1800) & (t < 2400)]
    c4 = d["strain"][(t >= 2400) & (t < 3000)]
    n = min(len(c3), len(c4))
    assert np.max(np.abs(c3[:n] - c4[:n])) < 0.05 * c4.max()


def test_protocol_needs_its_devices():
    rig = build_rig("sim-3d")
    with pytest.raises(ValueError, match="pressure"):
        Runner(rig, protocols.standard(7), RunOptions()).run()


def _abort_at(runner_box, t_abort, seen=None):
    """A block sink that aborts the run once the recorded data pass rig time ``t_abort``
    (appending the newest recorded time then to ``seen``)."""
    def sink(cols, block):
        if block[-1, 0] > t_abort:
            if seen is not None and not seen:
                seen.append(float(block[-1, 0]))
            runner_box[0].abort("test abort")
    return sink


def test_abort_ends_in_safe_state_with_data(tmp_path):
    box, seen = [], []
    rig = build_rig("sim-3d")
    runner = Runner(rig, protocols.standard(1), RunOptions(out_dir=tmp_path / "run"),
                    block_sinks=[_abort_at(box, 500.0, seen)])
    box.append(runner)
    res = runner.run()
    assert res.status == "aborted" and "test abort" in res.reason
    data = read_run(tmp_path / "run")
    assert data.status == "aborted"
    # the abort came when the data reached seen[0]: the run stopped within one block
    assert 500.0 < seen[0] <= data["time"][-1] <= seen[0] + 0.5 + 1e-9
    assert rig.stage.position() == pytest.approx(rig.config["experiment"]["start_position"],
                                                 abs=1e-6)
    assert not rig.stage.is_moving()


def test_pause_and_resume_at_segment_boundaries(tmp_path):
    """Paused before the first segment, the runner keeps recording idle blocks until resumed
    (here by a block consumer, on the fifth block); then the protocol runs to its end."""
    rig = build_rig("sim-3d")
    box = []

    def resume_on_fifth_block(cols, block):
        box.append(block)
        if len(box) == 5:
            runner.resume()

    runner = Runner(rig, protocols.standard(1, hold=100.0), RunOptions(out_dir=tmp_path / "r"),
                    block_sinks=[resume_on_fifth_block])
    runner.pause()
    res = runner.run()
    assert res.status == "completed", res.reason
    events = runner.events.drain()
    kinds = [ev.kind for ev in events]
    paused, resumed = kinds.index("paused"), kinds.index("resumed")
    assert paused < resumed and "segment" not in kinds[paused:resumed]
    assert kinds[resumed + 1] == "segment"
    run_read = read_run(tmp_path / "r")
    # the pause is recorded in metadata.json at its events' rig times
    assert run_read.metadata["pauses"] == [[events[paused].t, events[resumed].t]]
    assert events[resumed].t - events[paused].t > 0
    d = run_read.data
    # the five blocks before the resume were recorded with the setpoint held at 0
    idle = np.concatenate([blk[:, 0] for blk in box[:5]])
    assert np.all(d["setpoint_strain"][np.isin(d["time"], idle)] == 0.0)
    assert d["time"][d["setpoint_strain"] > 0][0] > idle[-1]


def test_force_limit_trips_to_safe_state(tmp_path):
    rig, runner, res, data = run(protocols.standard(1), tmp=tmp_path,
                                 limits=SafetyLimits(max_force=0.05))
    assert res.status == "aborted" and "limit tripped" in res.reason and "force" in res.reason
    assert data.status == "aborted"
    assert 0.97 * 0.05 < data["force"].max() <= 1.02 * 0.05   # stopped at the crossing
    assert rig.stage.position() == pytest.approx(rig.config["experiment"]["start_position"],
                                                 abs=1e-6)


@pytest.mark.parametrize("role,kind,exc_name", [("force", "disconnect", "ConnectionLost"),
                                                ("force", "overflow", "BufferOverflow"),
                                                ("stage", "timeout", "DeviceTimeout"),
                                                ("stage", "garbled", "ReplyError")])
def test_injected_faults_end_in_safe_state(tmp_path, role, kind, exc_name):
    rig = build_rig("sim-3d")
    runner = Runner(rig, protocols.standard(1), RunOptions(out_dir=tmp_path / "run"))
    rig.devices[role].faults.inject(kind, at=800.0)
    res = runner.run()
    assert res.status == "failed" and exc_name in res.reason
    data = read_run(tmp_path / "run")
    assert data.status == "failed" and data.metadata["reason"] == res.reason
    assert len(data["time"]) > 500
    assert rig.stage.position() == pytest.approx(rig.config["experiment"]["start_position"],
                                                 abs=1e-6)


def test_pressure_fault_vents(tmp_path):
    rig = build_rig("sim-2d")
    runner = Runner(rig, protocols.standard(7), RunOptions(out_dir=tmp_path / "run"))
    rig.strain.faults.inject("garbled", at=60.0)
    res = runner.run()
    assert res.status == "failed" and "ReplyError" in res.reason
    assert rig.pressure.setpoint == 0.0
    rig.clock.sleep(2.0)
    assert abs(rig.pressure.pressure()[1]) < 50.0


def test_engine_crash_reaches_safe_state(tmp_path):
    def broken_sink(cols, block):
        if block[-1, 0] > 300:
            raise RuntimeError("consumer bug")
    rig, runner, res, data = run(protocols.standard(1), tmp=tmp_path, sinks=[broken_sink])
    assert res.status == "failed" and "consumer bug" in res.reason
    assert rig.stage.position() == pytest.approx(rig.config["experiment"]["start_position"],
                                                 abs=1e-6)


@pytest.mark.slow   # two twin runs of the paper's P1 (the default suite dry-runs P3: CLI, GUI)
def test_dry_run_predicts_and_flags_limits():
    twin = twin_factory(build_rig("sim-3d"))
    pred = dry_run(protocols.standard(1), twin_factory=twin)
    assert pred.status == "completed" and not pred.would_trip
    assert pred.summary.peak == pytest.approx(0.158, rel=0.02)
    assert pred.summary.duration == pytest.approx(3000, rel=0.01)
    pred = dry_run(protocols.standard(1), RunOptions(limits=SafetyLimits(max_force=0.05)),
                   twin_factory=twin)
    assert pred.would_trip and pred.trip.check in ("max_force", "predicted_force")


def test_a_closed_event_queue_hands_out_what_it_holds_then_never_waits():
    """The CLI's progress loop ends when the run's thread closes its queue: the events put
    before still come out in order, and then ``get`` returns None at once — with no
    timeout it would block for ever (the loop used to sit out its 0.1 s timeout after the
    last event of every run)."""
    from protocols.engine.events import EventQueue, SafeStateStarted

    q = EventQueue()
    first, second = SafeStateStarted(t=1.0), SafeStateStarted(t=2.0)
    q.put(first)
    q.put(second)
    assert not q.closed
    q.close()
    assert q.closed and q.get(timeout=None) is first and q.get(timeout=None) is second
    assert q.get(timeout=None) is None and len(q) == 0


def test_contact_search_finds_the_packing():
    rig = build_rig("sim-3d", overrides=SLOW_RATE)
    rig.config["experiment"].pop("contact_position")
    proto = protocols.standard(1, rate=3e-4, hold=100.0)   # the search is the point here
    runner = Runner(rig, proto, RunOptions(find_contact=True))
    res = runner.run()
    assert res.status == "completed", res.reason
    truth = rig.config["sim"]["contact_position"]
    # the power-law extrapolation lands within 0.3 mm of the true contact; a plain threshold
    # crossing at 0.05 N would lie about 2 mm late for this packing (F ∝ u^4 elastic)
    assert abs(runner.contact_position - truth) < 3e-4
    assert len(runner.contact_search["positions"]) == 3


def test_contact_from_approach_extrapolates_a_power_law():
    rng = np.random.default_rng(0)
    z = np.linspace(0.0, 3e-3, 3000)
    force = 2e4 * np.clip(z - 1e-3, 0, None) ** 2 + 1e-4 * rng.standard_normal(z.size)
    assert contact_from_approach(z, force, 0.05) == pytest.approx(1e-3, abs=2e-5)


def test_serial_rig_agrees_with_simulated_rig(tmp_path):
    for n, params in ((1, {"rate": 3e-4, "hold": 100.0}), (4, {"cycles": 2})):
        proto = protocols.standard(n, **params)
        _, _, ra, a = run(proto, rig="sim-3d", tmp=tmp_path / f"a{n}")
        _, _, rb, b = run(proto, rig="sim-3d-serial", tmp=tmp_path / f"b{n}")
        assert ra.status == rb.status == "completed", (ra.reason, rb.reason)
        m = min(len(a["time"]), len(b["time"]))
        assert abs(len(a["time"]) - len(b["time"])) <= 50
        resolution = 1e-7
        # the emulator's servo still settles from the approach (about 1 um) for the first
        # tens of ms: the protocol starts as soon as the stage reports the move done
        settled = a["time"][:m] >= a["time"][0] + 0.1
        assert np.max(np.abs(a["position"][:m] - b["position"][:m])[settled]) < 10 * resolution
        assert np.max(np.abs(a["position"][:m] - b["position"][:m])) < 2e-6
        lsb_force = 2 * 10.0 / 65536 * 2.0
        assert np.max(np.abs(a["force"][:m] - b["force"][:m])) < 2 * lsb_force + 1e-3


CRASH_SCRIPT = r"""
import sys
from rigs import build_rig
from drivers.clock import VirtualClock
import protocols
from protocols.engine import Runner, RunOptions
from app.services.modeling import live_model_for
rig = build_rig("sim-3d")
rig.clock.speed = 50.0
def sink(cols, block):
    print(repr(float(block[-1, 0])), flush=True)
proto = protocols.standard(1)
Runner(rig, proto, RunOptions(out_dir=sys.argv[1], live_model=live_model_for(rig, proto, None)),
       block_sinks=[sink]).run()
"""


def test_kill_9_leaves_a_readable_run_folder(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", CRASH_SCRIPT, str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    last = None
    deadline = time.monotonic() + 60
    lines = 0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        last = float(line)
        lines += 1
        if lines >= 40:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert last is not None
    # numpy, no repair step
    header = json.loads((out / "data.bin").read_bytes()[:HEADER_SIZE].decode().split("\n", 1)[1])
    cols = header["columns"]
    raw = np.fromfile(out / "data.bin", dtype="<f8", offset=HEADER_SIZE)
    assert raw.size % len(cols) == 0
    table = raw.reshape(-1, len(cols))
    # everything the engine had handed on before the kill is on disk
    assert table[:, cols.index("time")].max() >= last
    assert np.all(np.diff(table[:, cols.index("time")]) > 0) and np.isfinite(table).all()
    run_data = read_run(out)
    assert run_data.status == "running"
    assert len(run_data["time"]) == table.shape[0]


def _cli(capsys, *args):
    """``softrig ARGS`` in this process (the CLI's behaviour, not the process boundary, is what
    these tests check; ``test_cli_runs_as_a_program`` covers that)."""
    from app.cli import main

    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:      # argparse's own usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out, stderr=err)


def _read_csv(path):
    """(header names, float table) of a CSV written by ``softrig export`` (stdlib reader)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_cli_run_summary_figure_and_export(tmp_path, capsys):
    out = tmp_path / "p4"
    r = _cli(capsys, "run", "p4", "--rig", "sim-3d", "--out", out, "--set", "cycles=1")
    assert r.returncode == 0, r.stderr
    assert "peak force" in r.stdout and "model RMS error" in r.stdout
    assert (out / "run.png").stat().st_size > 10000
    r = _cli(capsys, "export", out, "--csv")
    assert r.returncode == 0, r.stderr
    names, table = _read_csv(out / "data.csv")
    recorded = read_run(out)
    assert "force [N]" in names and table.shape[0] == len(recorded["time"])
    assert np.allclose(table[:, names.index("force [N]")], recorded["force"], rtol=1e-9,
                       atol=1e-12)
    r = _cli(capsys, "rerun", out, "--out", tmp_path / "again", "--no-figure")
    assert r.returncode == 0, r.stderr
    again = read_run(tmp_path / "again")
    assert np.array_equal(again["setpoint_strain"], recorded["setpoint_strain"])


def test_cli_dry_run_and_stress_run(tmp_path, capsys):
    r = _cli(capsys, "run", "p3", "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "predicted peak force" in r.stdout and "limit trip           no" in r.stdout
    # a long prediction is not silent: the twin's progress bar, its steps said as the twin's
    assert "setup (simulated twin): taring the force sensor" in r.stderr
    assert "%  t=" in r.stderr and "safe state (simulated twin)" in r.stderr
    r = _cli(capsys, "run", "p7", "--rig", "sim-2d", "--out", tmp_path / "p7", "--no-figure")
    assert r.returncode == 0, r.stderr
    assert "peak strain" in r.stdout


def test_cli_bad_protocol_file_and_options(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[protocol]\nname = "x"\ncontrol = "strain"\nheight = "88 mm"\n\n'
                   '[[segment]]\ntype = "ramp"\nto = "3 %"\nrate = "-2e-3 /s"\n')
    r = _cli(capsys, "run", bad)
    assert r.returncode == 2
    assert "bad.toml" in r.stderr and "rate" in r.stderr
    r = _cli(capsys, "run", "p1", "--set", "rate=-1")
    assert r.returncode == 2 and "rate" in r.stderr
    r = _cli(capsys, "run", "p1", "--set", "colour=blue")
    assert r.returncode == 2 and "colour" in r.stderr
    r = _cli(capsys, "run", "p1", "--rig", tmp_path / "nope.toml")
    assert r.returncode == 2 and "not found" in r.stderr
    r = _cli(capsys, "run", "p1", "--set", "strain=0.9")    # 79 mm: far beyond the travel
    assert r.returncode == 2 and "outside the travel window" in r.stderr


def test_cli_protocols_list_and_show(capsys):
    r = _cli(capsys, "protocols")
    assert r.returncode == 0 and "p8" in r.stdout
    r = _cli(capsys, "protocols", "show", "p5")
    assert r.returncode == 0
    assert "duration: 1380 s" in r.stdout and "peak: 5.5 %" in r.stdout


@pytest.mark.parametrize("fault,exc_name,retracts", [
    ("drop", "DeviceTimeout", True), ("garble", "ReplyError", True),
    ("unplug", "ConnectionLost", False),
    pytest.param("delay", "DeviceTimeout", True, marks=pytest.mark.slow),
    pytest.param("motion_error", "MotionError", True, marks=pytest.mark.slow)])
def test_emulator_fault_switches_end_in_safe_state(tmp_path, fault, exc_name, retracts):
    """Each fault switch of the C-863 emulator during a run on sim-3d-serial: the documented
    exception, the runner's safe state (retracted when the link still works) and an intact
    run folder."""
    rig = build_rig("sim-3d-serial")
    rig.settings = replace(rig.settings, experiment=replace(rig.experiment,
                                                            safe_state_timeout=8.0))
    emulator = rig.context.shared["emulators"][0]
    fired = []

    def sink(cols, block):
        if block[-1, 0] > 300.0 and not fired:
            fired.append(True)
            if fault == "unplug":
                emulator.unplug()
            elif fault == "motion_error":
                emulator.motion_error()
            else:
                emulator.inject(fault, count=1, delay=5.0)

    proto = protocols.standard(1)
    runner = Runner(rig, proto, RunOptions(out_dir=tmp_path / "run",
                                           live_model=live_model_for(rig, proto, None)),
                    block_sinks=[sink])
    try:
        res = runner.run()
    finally:
        rig.close()
    assert res.status == "failed" and exc_name in res.reason, res.reason
    data = read_run(tmp_path / "run")
    assert data.status == "failed" and len(data["time"]) > 1000
    assert np.isfinite(np.column_stack(list(data.data.values()))).all()
    start = rig.config["experiment"]["start_position"]
    if retracts:
        assert emulator.true_position() == pytest.approx(start, abs=1e-6)
    else:
        assert "safe state incomplete" in res.reason


def test_cli_refuses_a_folder_that_holds_a_run(tmp_path, capsys):
    out = tmp_path / "r"
    assert _cli(capsys, "run", "p3", "--out", out, "--no-figure").returncode == 0
    before = (out / "data.bin").read_bytes()
    r = _cli(capsys, "run", "p3", "--out", out, "--no-figure")
    assert r.returncode == 2 and "already holds a run" in r.stderr
    assert (out / "data.bin").read_bytes() == before
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["devices"]["force"]["offset"] != 0.0   # the tare's offset, recorded at the end


LAZY_SCRIPT = r"""
import sys
from app.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:           # --help
    code = exc.code
for name in ("numpy", "numba", "models"):
    print(name, "loaded" if name in sys.modules else "not loaded")
sys.exit(code)
"""


def test_cli_runs_as_a_program_and_loads_no_kernel_it_does_not_need():
    """``python -m app.cli`` as a process: exit codes and output; a command that needs no
    model (listing protocols) imports neither numba nor models, ``--help`` not even numpy."""
    r = subprocess.run([sys.executable, "-m", "app.cli", "protocols", "show", "p5"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "duration: 1380 s" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "app.cli", "run"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "usage" in r.stderr
    r = subprocess.run([sys.executable, "-c", LAZY_SCRIPT, "protocols"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "numba not loaded" in r.stdout and "models not loaded" in r.stdout
    r = subprocess.run([sys.executable, "-c", LAZY_SCRIPT, "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "usage" in r.stdout, r.stderr
    assert "numpy not loaded" in r.stdout                   # help text needs no numerics
