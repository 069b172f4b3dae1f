"""The GUI's child processes without a window: the rig process (devices and runs out of the
GUI process) reaches the safe state on its own when the GUI goes away, a rig is described
without building it, and a fit in a process of its own is cancelled at once.
"""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import time  # noqa: E402

import pytest  # noqa: E402

import protocols  # noqa: E402
from rigs import build_rig, describe_rig  # noqa: E402
from rundata.recorder import read_run  # noqa: E402

START_POSITION = 0.0175  # sim-3d: [experiment] start_position, the safe state's position


def next_message(conn, kind: str, what: str | None = None, timeout: float = 120.0):
    """The next message of ``kind`` (and, for events, of kind ``what``) from the rig
    process; fails when none comes (the process would hang the GUI)."""
    while True:
        assert conn.poll(timeout), f"no {kind} {what or ''} message from the rig process"
        msg = conn.recv()
        if msg[0] == kind and (what is None or getattr(msg[1], "kind", msg[1]) == what):
            return msg


def test_rig_process_runs_and_reaches_the_safe_state_when_the_gui_goes_away(tmp_path):
    """The GUI process dies mid-run (its end of the pipe closes): the rig process aborts the
    run, the engine brings the rig to its safe state, the devices are closed and the run
    folder says why."""
    from app.gui.processes import process_context
    from app.gui.rig_process import RunSpec, serve

    ctx = process_context()
    gui, child = ctx.Pipe()
    proc = ctx.Process(target=serve, args=(child, "sim-3d", 1, 100.0), daemon=True)
    proc.start()
    child.close()
    try:
        assert next_message(gui, "ready") == ("ready", ["stage", "force"])
        gui.send(("job", "poll", "stage", None))
        status = next_message(gui, "status")
        assert status[1] == "stage" and status[2]["connected"] is False
        folder = tmp_path / "run"
        gui.send(("run", RunSpec(protocol=protocols.standard("p1", rate=3e-4), out_dir=folder,
                                 seed=1, progress_interval=1.0)))
        assert next_message(gui, "columns")[1][0] == "time"
        next_message(gui, "event", "segment")          # the protocol itself goes
        assert next_message(gui, "blocks")[1].shape[0] > 0
        gui.close()                                    # the GUI process is gone
        proc.join(120)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
    run = read_run(folder)
    assert run.status == "aborted" and "the GUI process ended" in run.metadata["reason"]
    safe = {o["device"]: o for o in run.metadata["safe_state"]}
    assert safe["stage"]["completed"] and safe["force"]["completed"]
    assert abs(safe["stage"]["readback"]["position"] - START_POSITION) < 1e-5
    assert safe["stage"]["readback"]["moving"] is False


def test_rig_process_reports_a_rig_it_cannot_build():
    from app.gui.processes import process_context
    from app.gui.rig_process import serve

    ctx = process_context()
    gui, child = ctx.Pipe()
    bad = ({"name": "bad", "devices": {"stage": {"backend": "sim", "travel": "far"}}},
           "bad.toml")
    proc = ctx.Process(target=serve, args=(child, bad, 0, None), daemon=True)
    proc.start()
    child.close()
    kind, message = next_message(gui, "build_failed")
    proc.join(30)
    assert "bad.toml" in message and "RigConfigError" in message
    assert proc.exitcode == 0


@pytest.mark.parametrize("spec", ["sim-3d", "sim-2d", "sim-3d-serial",
                                  "drivers/rigs/lab-3d.toml", "drivers/rigs/lab-2d.toml"])
def test_a_rig_described_without_building_it_is_the_rig_built(spec):
    desc = describe_rig(spec)
    rig = build_rig(spec)
    try:
        assert (desc.name, desc.source, desc.config) == (rig.name, rig.source, rig.config)
        assert list(desc.devices) == list(rig.devices)
        assert desc.simulated == rig.simulated and desc.limits == rig.limits
        assert type(desc.clock) is type(rig.clock)
        assert getattr(desc.clock, "speed", None) == getattr(rig.clock, "speed", None)
    finally:
        rig.close()


def test_device_jobs_name_what_they_cannot_do():
    import threading

    from app.gui.device_jobs import DeviceJobs

    rig = build_rig("sim-2d", seed=0)
    reports = []
    jobs = DeviceJobs(rig, threading.Lock(), lambda *msg: reports.append(msg))
    jobs.run("tare", "pressure")
    jobs.run("reference", "stage")
    jobs.run("dance", None)
    failed = [m for m in reports if m[0] == "failed"]
    assert failed[0][1:3] == ("pressure", "tare") and "cannot be tared" in failed[0][3]
    assert failed[1][1] == "stage" and "has no stage device" in failed[1][3]
    assert "unknown device action 'dance'" in failed[2][3]
    jobs.run("connect", None)
    jobs.run("pressure", "pressure", 5000.0)
    status = [m for m in reports if m[0] == "status" and m[1] == "pressure"][-1][2]
    assert status["connected"] and status["setpoint"] == 5000.0 and status["error"] is None
    jobs.run("fault", "pressure", "disconnect")        # tests plan faults in the rig file
    assert "unknown device action 'fault'" in reports[-1][3]
    rig.close()


def test_a_fit_in_its_own_process_is_cancelled_at_once(qtbot):
    from app.gui.workers import BackgroundTasks, TaskCancelled

    tasks = BackgroundTasks()
    try:
        with qtbot.waitSignal(tasks.done, timeout=60000) as blocker:
            tasks.submit("fit", os.getpid, cancellable=True)
        kind, tag, result, error = blocker.args
        assert error is None and result != os.getpid()     # another process
        with qtbot.waitSignal(tasks.done, timeout=60000) as blocker:
            tag = tasks.submit("fit", time.sleep, 600, cancellable=True)
            qtbot.waitUntil(lambda: tasks.busy("fit"), timeout=30000)
            tasks.cancel("fit")
        kind, done_tag, result, error = blocker.args
        assert done_tag == tag and isinstance(error, TaskCancelled)
        assert not tasks.is_current("fit", tag)
        qtbot.waitUntil(lambda: not tasks.busy("fit"), timeout=10000)
    finally:
        tasks.shutdown(wait=True)


class _SlowStart:
    """A process context whose processes start only when ``go`` is set (a fork server
    busy for a while), recording whether they were terminated."""

    def __init__(self):
        import multiprocessing
        import threading

        self.go = threading.Event()
        self.started = threading.Event()
        self.terminated = False
        self._mp = multiprocessing.get_context("spawn")

    def Pipe(self, duplex=True):                # noqa: N802 - multiprocessing's name
        return self._mp.Pipe(duplex=duplex)

    def Process(self, target, args, daemon, name):  # noqa: N802
        ctx, (send, _fn, _args, _kwargs) = self, args

        class Proc:
            exitcode = -15

            def start(self):
                ctx.started.set()
                assert ctx.go.wait(60), "the test never let the process start"

            def terminate(self):
                ctx.terminated = True
                send.close()                    # the job's end: its pipe closes

            def join(self, timeout=None):
                pass

        return Proc()


def test_busy_and_cancel_do_not_wait_for_a_process_start(qtbot, monkeypatch):
    """While a cancellable job's process is starting, busy() and cancel() answer (they
    used to wait for the start: the GUI thread stalled tens of ms per fit); a cancel that
    came during the start still ends the process."""
    import app.gui.workers as workers

    slow = _SlowStart()
    monkeypatch.setattr(workers, "process_context", lambda: slow)
    tasks = workers.BackgroundTasks()
    try:
        with qtbot.waitSignal(tasks.done, timeout=60000) as blocker:
            tag = tasks.submit("fit", os.getpid, cancellable=True)
            assert slow.started.wait(60)
            assert tasks.busy("fit")            # answered while the start is under way
            assert tasks.cancel("fit")          # a job was starting: it is cancelled
            slow.go.set()
        kind, done_tag, result, error = blocker.args
        assert done_tag == tag and isinstance(error, workers.TaskCancelled)
        assert slow.terminated                  # ended by the job itself after its start
    finally:
        tasks.shutdown(wait=True)


def test_a_run_with_a_live_fit_needs_a_run_folder(tmp_path):
    """The live fit's only output is the run folder's live_fits.jsonl: a run that writes no
    folder cannot have one (the rig process used to fail deep in the run thread)."""
    from app.gui.rig_process import RunSpec

    proto = protocols.standard("p1", rate=3e-4)
    with pytest.raises(ValueError, match="live fit.*out_dir"):
        RunSpec(protocol=proto, out_dir=None, live_fit={"every": 10.0, "hold_tau_w": True})
    RunSpec(protocol=proto, out_dir=None)                   # no live fit: no folder needed
    RunSpec(protocol=proto, out_dir=tmp_path / "run", live_fit={"every": 10.0,
                                                                "hold_tau_w": True})


def test_a_speed_for_a_rig_on_the_wall_clock_is_ignored():
    """Only a virtual clock has a speed: asked to change it, the rig process of a rig on the
    wall clock goes on serving (it used to die of an AttributeError)."""
    from app.gui.processes import process_context
    from app.gui.rig_process import serve

    config = {"name": "wall", "clock": {"type": "monotonic"},
              "devices": {"stage": {"backend": "sim"}, "force": {"backend": "sim"}}}
    ctx = process_context()
    gui, child = ctx.Pipe()
    proc = ctx.Process(target=serve, args=(child, (config, "<test>"), 1, None), daemon=True)
    proc.start()
    child.close()
    try:
        assert next_message(gui, "ready") == ("ready", ["stage", "force"])
        gui.send(("speed", 10.0))
        gui.send(("job", "poll", "stage", None))
        assert next_message(gui, "status")[1] == "stage"
        gui.send(("exit", True))
        next_message(gui, "bye")
        proc.join(60)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
