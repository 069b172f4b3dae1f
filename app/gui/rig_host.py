"""The GUI side of the rig process (:mod:`app.gui.rig_process`): one :class:`RigHost` per
rig shown, one :class:`RigRun` per run, both seen by the window only through Qt signals.

The rig's devices live in a child process for the whole time the rig is shown: it builds the
rig, runs every device job (connect, poll, reference, tare, manual control, safe state) and
every run, so a fast virtual run, a slow serial port or building a rig never competes with
the GUI thread for the interpreter, and one process owns a hardware rig's ports. In the GUI
process a reader thread only unpickles messages and turns them into signals; recorded rows
go to the run's :class:`~app.gui.buffers.BlockInbox`, which the GUI thread drains once per
``dataReady``.

When the rig process dies (killed, crashed) or ends by itself (SIGTERM: it aborts a run to
its safe state and closes the devices first), ``died`` says so with what is known of the
safe state, and a run going on ends with a :class:`RigProcessDied` result — never a hang;
the window then starts a new rig process. A hang is seen by a watchdog: once the rig is
built the process sends a heartbeat every ``rig_process.HEARTBEAT_INTERVAL`` (0.25 s); a
silence of :data:`HEARTBEAT_TIMEOUT` (1.5 s) is reported (``unresponsive``) and one of
:data:`HANG_KILL_AFTER` (5 s) ends the process (SIGKILL: it cannot act on anything else), which
is then a death like any other.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from PyQt6 import QtCore

from drivers.rig import Rig
from protocols import Protocol
from rigs import RigDescription, describe_rig

from .buffers import BlockInbox
from .device_jobs import ACTIONS
from .processes import process_context
from .rig_process import RigBuildSpec, RunSpec, serve

__all__ = ["RigHost", "RigRun", "RigProcessDied", "RunSpec", "describe", "HEARTBEAT_TIMEOUT",
           "HANG_KILL_AFTER", "WATCH_INTERVAL_MS"]

#: s of silence (no heartbeat, no message) after which the rig process is reported as not
#: answering; with the watchdog's period the report comes within 1.75 s of the last word
HEARTBEAT_TIMEOUT = 1.5
#: s of silence after which a rig process that does not answer is killed and replaced
#: (its safety monitor no longer runs; a new process can bring the devices to the safe state)
HANG_KILL_AFTER = 5.0
#: ms between two looks of the watchdog
WATCH_INTERVAL_MS = 250


class RigProcessDied(RuntimeError):
    """The rig process ended without being asked to (killed or crashed)."""


def describe(spec: str | Path | Rig | RigDescription) -> tuple[RigDescription, RigBuildSpec]:
    """(what the rig is, what the rig process builds it from) for a built-in name, a rig file
    path or an already built rig (its configuration is built again in the rig process).
    Raises RigConfigError (a ValueError) or OSError for a rig that cannot be used."""
    if isinstance(spec, (Rig, RigDescription)):
        desc = describe_rig(spec.config, source=spec.source)
        return desc, (desc.config, desc.source)
    desc = describe_rig(spec)
    return desc, str(spec)


class RigRun(QtCore.QObject):
    """One protocol run in the rig process.

    Signals:
        runEvent(event): every runner event (a :mod:`protocols.engine.events` object:
            set-up, started, segment, progress, paused, resumed, limit, error, contact,
            safe state, finished), in order, on the GUI thread.
        dataReady(): rows are waiting in :attr:`inbox` (one signal per :meth:`take_blocks`).
        finished(result): the run ended; ``result`` is the RunResult, or the exception that
            kept it from starting or :class:`RigProcessDied`. Emitted after the last
            ``runEvent``.
    """

    runEvent = QtCore.pyqtSignal(object)
    dataReady = QtCore.pyqtSignal()
    finished = QtCore.pyqtSignal(object)

    def __init__(self, host: RigHost, protocol: Protocol,
                 parent: QtCore.QObject | None = None) -> None:
        # PyQt6's stub types QObject.__init__'s parent as Self (this class), not QObject
        super().__init__(parent)  # type: ignore[arg-type]
        self.host = host
        self.protocol = protocol
        self.inbox = BlockInbox()
        self.columns: list[str] | None = None
        self.result: Any = None
        self._done = threading.Event()

    @property
    def running(self) -> bool:
        """True until the run's result came back."""
        return not self._done.is_set()

    def pause(self) -> None:
        """Pause at the next segment boundary (the runner keeps recording meanwhile)."""
        self.host.send("pause")

    def resume(self) -> None:
        """Resume after a pause."""
        self.host.send("resume")

    def abort(self, reason: str = "aborted by user") -> None:
        """Abort: the engine reaches the safe state within one block; data are kept."""
        self.host.send("abort", reason)

    def take_blocks(self) -> list[np.ndarray]:
        """The recorded rows that arrived since the last call (GUI thread)."""
        return self.inbox.take()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the run's result (tests, shutdown); True if it came."""
        return self._done.wait(timeout)

    # reader thread
    def _end(self, result: Any) -> None:
        self.result = result
        self._done.set()
        _emit(self.finished, result)


class RigHost(QtCore.QObject):
    """A rig in its own process, driven from the GUI thread without ever waiting for it.

    Device jobs: ``submit(action, role, value)`` (see :class:`app.gui.device_jobs.DeviceJobs`
    for the actions); runs: :meth:`start_run`.

    Signals:
        ready(): the rig is built and takes jobs.
        status(role, dict): after every job touching ``role`` (DeviceJobs' status, plus
            ``time``: the rig clock, s).
        failed(role, action, message): a job raised, or the rig could not be built
            (``action`` "build").
        idle(): no job is left.
        died(message): the rig process ended without being asked to (what is known of the
            safe state in ``message``).
        ending(message): the rig process was asked to terminate (SIGTERM) and is bringing
            the rig to its safe state before it exits (``died`` follows).
        unresponsive(seconds): no word from the rig process for :data:`HEARTBEAT_TIMEOUT`.
        responsive(seconds): it answers again after that silence.
        liveFit(folder): the last automatic refit of the run in ``folder`` is written.
        rested(left): a "rest" job ended; ``left`` s of it were not waited (0: in full).

    Args:
        spec: what :func:`describe` returned second (name, path or (config, source)).
        seed: seed of the simulated devices.
        speed: speed of a virtual clock to start with (None: the file's).
        after: a previous rig's host still closing its devices: this one's process starts
            after it has ended (the same serial port may be opened again), without the GUI
            thread waiting.
    """

    ready = QtCore.pyqtSignal()
    status = QtCore.pyqtSignal(str, object)
    failed = QtCore.pyqtSignal(str, str, str)
    idle = QtCore.pyqtSignal()
    died = QtCore.pyqtSignal(str)
    ending = QtCore.pyqtSignal(str)
    unresponsive = QtCore.pyqtSignal(float)
    responsive = QtCore.pyqtSignal(float)
    liveFit = QtCore.pyqtSignal(object)
    rested = QtCore.pyqtSignal(float)

    ACTIONS = ACTIONS

    def __init__(self, spec: RigBuildSpec, seed: int = 0, speed: float | None = None,
                 parent: QtCore.QObject | None = None, after: RigHost | None = None) -> None:
        # PyQt6's stub types QObject.__init__'s parent as Self (this class), not QObject
        super().__init__(parent)  # type: ignore[arg-type]
        ctx = process_context()
        self._conn, child = ctx.Pipe(duplex=True)
        self._process = ctx.Process(target=serve, args=(child, spec, int(seed), speed),
                                    name="softrig-rig", daemon=True)
        self._child_conn = child
        self._after = after
        self._lock = threading.Lock()
        self._submitted = 0
        self._done_jobs = 0
        self._state: dict[str, dict] = {}
        self._run: RigRun | None = None
        self._closing = False
        self._ended = threading.Event()
        self.is_ready = False
        self.exitcode: int | None = None
        #: monotonic s of the last message read from the rig process
        self.last_heard = time.monotonic()
        #: why the rig process said it ends by itself ("ending"), else ""
        self.ending_reason = ""
        #: seconds of silence after which the watchdog killed it (None: not killed)
        self.killed_after: float | None = None
        self._silent = False            # reported unresponsive, not answering since
        self._thread = threading.Thread(target=self._life, name="softrig-rig-reader",
                                        daemon=True)
        self._watchdog = QtCore.QTimer(self)
        self._watchdog.setInterval(WATCH_INTERVAL_MS)
        self._watchdog.timeout.connect(self.check_life)

    # ------------------------------------------------------------------ GUI thread
    def start(self) -> None:
        """Start the rig process (after the previous rig's, in the background)."""
        self._thread.start()
        self._watchdog.start()

    def silence(self) -> float:
        """Seconds since the rig process last said anything; 0 before the rig is built
        (building a rig is not watched) and once the process has ended."""
        if not self.is_ready or self._ended.is_set() or self._closing:
            return 0.0
        return time.monotonic() - self.last_heard

    @property
    def answering(self) -> bool:
        """False while the watchdog holds the rig process for hung."""
        return not self._silent

    def check_life(self) -> None:
        """The watchdog (GUI thread, every :data:`WATCH_INTERVAL_MS`): report a silence of
        :data:`HEARTBEAT_TIMEOUT`, the end of one, and kill after :data:`HANG_KILL_AFTER`."""
        if self._ended.is_set():
            self._watchdog.stop()
            return
        quiet = self.silence()
        if quiet >= HANG_KILL_AFTER:
            self.kill_hung(quiet)
        elif quiet >= HEARTBEAT_TIMEOUT and not self._silent:
            self._silent = True
            self.unresponsive.emit(quiet)
        elif quiet < HEARTBEAT_TIMEOUT and self._silent:
            self._silent = False
            self.responsive.emit(quiet)

    def kill_hung(self, quiet: float | None = None) -> None:
        """End a rig process that does not answer (SIGKILL); ``died`` follows, saying so."""
        if self._ended.is_set() or self._process.pid is None:
            return
        self.killed_after = self.silence() if quiet is None else quiet
        self._watchdog.stop()
        self._process.kill()

    @property
    def pid(self) -> int | None:
        """The rig process's id (None before it started)."""
        return self._process.pid

    def send(self, *msg: Any) -> bool:
        """Send a command to the rig process (queued in the pipe if it is still starting);
        False when the process is gone."""
        if self._ended.is_set():
            return False
        try:
            with self._lock:
                self._conn.send(msg)
            return True
        except (OSError, ValueError):
            return False

    def submit(self, action: str, role: str | None = None, value: Any = None) -> None:
        """Queue a device job; returns at once."""
        if action not in self.ACTIONS:
            raise ValueError(f"unknown device action {action!r}")
        with self._lock:
            self._submitted += 1
        if not self.send("job", action, role, value):
            with self._lock:
                self._submitted -= 1

    def pending(self) -> int:
        """Jobs sent whose ``done`` has not come back."""
        with self._lock:
            return self._submitted - self._done_jobs

    def snapshot(self, role: str) -> dict:
        """The last status reported for ``role`` (copy; empty before the first)."""
        with self._lock:
            return dict(self._state.get(role, {}))

    def set_speed(self, speed: float) -> None:
        """Speed of the rig's virtual clock (``math.inf``: as fast as possible)."""
        self.send("speed", float(speed))

    def start_run(self, spec: RunSpec, parent: QtCore.QObject | None = None) -> RigRun:
        """Start a run in the rig process; returns its handle (signals connected by the
        caller before the first event can arrive: they are queued to the GUI thread)."""
        run = RigRun(self, spec.protocol, parent=parent)
        with self._lock:
            if self._run is not None and self._run.running:
                raise RuntimeError("a run is already going on this rig")
            self._run = run
        if not self.send("run", spec):
            self._finish_run(RigProcessDied(self._death_text()))
        return run

    def shutdown(self, close_devices: bool = True, timeout: float = 5.0) -> bool:
        """Ask the rig process to end (a run is aborted to its safe state, the devices closed
        when ``close_devices``) and wait up to ``timeout`` s; a process still there then is
        terminated. True when it ended by itself."""
        self._closing = True
        self.send("exit", close_devices)
        if not self._thread.is_alive() and self._process.pid is None:
            return True                      # never started
        ok = self.join(timeout)
        if not ok and self._process.pid is not None and self._process.is_alive():
            self._process.terminate()       # SIGTERM: the process still aborts and closes
            self._process.join(timeout)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(1.0)
        return ok

    def retire(self) -> None:
        """Close every device and end the process, in the background (returns at once)."""
        self._closing = True
        self.send("exit", True)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the process to end (and its last messages to be read); True if it did."""
        if not self._thread.is_alive() and self._process.pid is None:
            return True
        return self._ended.wait(timeout)

    # ------------------------------------------------------------------ reader thread
    def _life(self) -> None:
        started = False
        try:
            if self._after is not None:
                self._after.join()
                self._after = None
            if self._closing:
                return                      # retired before it started
            self._process.start()
            started = True
            self._child_conn.close()
            self._read()
        finally:
            if started:
                self._process.join(5.0)
                self.exitcode = self._process.exitcode
            died = started and not self._closing
            self._ended.set()
            if died:
                message = self._death_text()
                self._finish_run(RigProcessDied(message))
                _emit(self.died, message)

    def _death_text(self) -> str:
        code = self._process.exitcode
        pid = self._process.pid
        if self.killed_after is not None:
            return (f"the rig process (pid {pid}) did not answer for "
                    f"{self.killed_after:.1f} s and was killed; its safety monitor had "
                    f"stopped, the devices' safe state is not confirmed — check the rig")
        if self.ending_reason:
            return (f"the rig process (pid {pid}) ended by itself, {self.ending_reason} "
                    f"(exit code {code}); see the run's safe-state record")
        how = (f"killed by signal {-code}" if code is not None and code < 0
               else f"exit code {code}" if code is not None else "no answer")
        return (f"the rig process (pid {pid}) ended unexpectedly ({how}); the devices' safe "
                f"state is not confirmed — check the rig")

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                return
            self.last_heard = time.monotonic()
            kind = msg[0]
            if kind == "bye":
                if not self.ending_reason:
                    self._closing = True     # the goodbye to the GUI's own "exit"
                return
            self._dispatch(kind, msg)

    def _dispatch(self, kind: str, msg: tuple) -> None:
        run = self._run
        if kind == "blocks":
            if run is not None and run.inbox.put(msg[1]):
                _emit(run.dataReady)
        elif kind == "event":
            if run is not None:
                _emit(run.runEvent, msg[1])
        elif kind == "columns":
            if run is not None:
                run.columns = list(msg[1])
        elif kind == "run_end":
            self._finish_run(msg[1])
        elif kind == "status":
            with self._lock:
                self._state[msg[1]] = dict(msg[2])
            _emit(self.status, msg[1], msg[2])
        elif kind == "failed":
            _emit(self.failed, msg[1], msg[2], msg[3])
        elif kind == "done":
            with self._lock:
                self._done_jobs += 1
        elif kind == "idle":
            _emit(self.idle)
        elif kind == "ready":
            self.is_ready = True
            _emit(self.ready)
        elif kind == "build_failed":
            self._closing = True        # not a death: the rig cannot be built
            _emit(self.failed, "rig", "build", msg[1])
        elif kind == "livefit":
            _emit(self.liveFit, Path(msg[1]))
        elif kind == "rested":
            _emit(self.rested, float(msg[1]))
        elif kind == "ending":
            if not self._closing:          # not the GUI's own exit: it ends by itself
                self.ending_reason = str(msg[1])
                _emit(self.ending, self.ending_reason)

    def _finish_run(self, result: Any) -> None:
        with self._lock:
            run, self._run = self._run, None
        if run is not None and run.running:
            run._end(result)


def _emit(signal: QtCore.pyqtBoundSignal, *args: Any) -> None:
    """Emit from the reader thread; the receiver may be gone (window closed)."""
    try:
        signal.emit(*args)
    except RuntimeError:
        pass
