"""The rig process: where a GUI rig's devices live. It builds the rig, runs the device jobs
(:mod:`app.gui.device_jobs`) and the protocol runs, and streams what happens back to the GUI
process through one pipe, so neither the engine nor a device call ever competes with the
GUI thread for the interpreter. No Qt here; the GUI side is :class:`app.gui.rig_host.RigHost`.

Messages GUI → rig process (tuples): ``("job", action, role, value)``, ``("run", RunSpec)``,
``("pause",)``, ``("resume",)``, ``("abort", reason)``, ``("speed", s)``,
``("exit", close_devices)``.

Messages rig process → GUI, in the order things happened: ``("ready", roles)`` or
``("build_failed", message)``; ``("status", role, dict)``, ``("failed", role, action,
message)``, ``("done",)`` after every job, ``("idle",)`` when no job is left; for a run
``("columns", names)``, ``("blocks", rows)`` (recorded rows, consecutive blocks merged),
``("event", kind, t, data)`` and last ``("run_end", RunResult or exception)``, then
``("livefit", folder)`` once an automatic refit's last fit is written; ``("beat",)`` every
:data:`HEARTBEAT_INTERVAL` s once the rig is built (the GUI's watchdog: a silence of
``rig_host.HEARTBEAT_TIMEOUT`` is a hang); ``("ending", why)`` at once when the process is
asked to terminate (SIGTERM) without the GUI's "exit"; ``("bye",)``.

The process names itself ``softrig-rig`` (its ``multiprocessing`` name, written to
``/proc/self/comm`` on Linux: ``pgrep softrig-rig``, ``ps -C softrig-rig``, ``top`` show it; its
command line stays the fork server's, which needs native code to change).

Safety: a run owns the rig lock for its whole duration (a job waits, a poll skips); an abort
brings the rig to its safe state within one block. When the GUI process goes away (pipe
closed) or the process is asked to terminate (SIGTERM), a run is aborted — the engine
reaches its safe state — and the devices are closed before the process exits.
"""
from __future__ import annotations

import multiprocessing
import pickle
import queue
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.clock import VirtualClock

if TYPE_CHECKING:
    from drivers.rig import Rig
    from protocols import Protocol
    from protocols.engine import Runner

    from ..services.live_fit import LiveFitSettings

__all__ = ["RunSpec", "RigBuildSpec", "serve", "BATCH_SECONDS", "HEARTBEAT_INTERVAL",
           "name_process"]

#: What the rig process builds its rig from: a built-in rig name or a rig file path, or a
#: checked configuration with the source it came from (for messages)
RigBuildSpec = str | Path | tuple[dict[str, Any], str]

#: s: recorded blocks are gathered this long into one message (fewer, larger messages for
#: the GUI process to unpickle; well below a frame)
BATCH_SECONDS = 0.01
#: s between two heartbeats of the rig process (``("beat",)``)
HEARTBEAT_INTERVAL = 0.25


@dataclass
class RunSpec:
    """One run, as the GUI asks for it (picklable: sent to the rig process).

    Attributes:
        protocol: the checked protocol to run.
        out_dir: the (new) run folder (None: nothing is written; benchmarks).
        seed: seed of the run.
        progress_interval: s of rig time between progress events.
        metadata: extra metadata (protocol source, sample, operator, notes, model choice).
        model_source: the live overlay's model (a preset, fit.json, run folder; None = the
            rig's default), resolved in the rig process.
        runs_dir: where model sources naming earlier runs are looked up.
        live_fit: automatic refit ``{"every": s, "hold_tau_w": bool}``, or None.
        find_contact: run the contact search first (as ``softrig run --find-contact``).
        record_rate: S/s of the recorded block means (None: the rig file's).
    """

    protocol: Protocol
    out_dir: Path | None
    seed: int = 0
    progress_interval: float = 10.0
    metadata: dict[str, Any] | None = None
    model_source: str | None = None
    runs_dir: str = "runs"
    live_fit: LiveFitSettings | None = None
    find_contact: bool = False
    record_rate: float | None = None

    def __post_init__(self) -> None:
        if self.live_fit is not None and self.out_dir is None:
            raise ValueError("a live fit writes live_fits.jsonl into the run folder: a run "
                             "with live_fit needs an out_dir")


class _Server:
    """The rig process's state: the rig, its device-job thread, the run and the sender."""

    def __init__(self, conn: Connection, rig: Rig) -> None:
        from .device_jobs import DeviceJobs

        self.conn = conn
        self.rig = rig
        self.lock = threading.Lock()
        self.out: queue.Queue = queue.Queue()
        self.jobs: queue.Queue = queue.Queue()
        self.device_jobs = DeviceJobs(rig, self.lock, self._report)
        self.runner: Runner | None = None
        self.run_thread: threading.Thread | None = None
        self.sender = threading.Thread(target=self._send_loop, name="softrig-send", daemon=True)
        self.worker = threading.Thread(target=self._job_loop, name="softrig-devices",
                                       daemon=True)
        self._beating = threading.Event()
        self.heart = threading.Thread(target=self._beat, name="softrig-heartbeat", daemon=True)

    def _beat(self) -> None:
        """A heartbeat every :data:`HEARTBEAT_INTERVAL` s until the process says goodbye
        (through the sender, as every message: one writer on the pipe)."""
        while not self._beating.wait(HEARTBEAT_INTERVAL):
            self.send("beat")

    # ------------------------------------------------------------------ outgoing
    def send(self, *msg: Any) -> None:
        """Queue one message for the GUI (any thread; never blocks)."""
        self.out.put(msg)

    def _report(self, kind: str, *args: Any) -> None:
        """A device job's report (:class:`~app.gui.device_jobs.DeviceJobs`) to the GUI; a
        status gets the rig time (s) it was taken at."""
        if kind == "status":
            role, st = args
            self.send("status", role, {**st, "time": float(self.rig.clock.now())})
        else:
            self.send(kind, *args)

    def _send_loop(self) -> None:
        while True:
            first = self.out.get()
            if first is None:
                return
            if first[0] == "blocks":
                time.sleep(BATCH_SECONDS)
            batch = [first]
            while True:
                try:
                    batch.append(self.out.get_nowait())
                except queue.Empty:
                    break
            for msg in _merged(batch):
                if msg is None:
                    return
                try:
                    self.conn.send(msg)
                except (OSError, ValueError):
                    return  # the GUI is gone: the command loop aborts and closes
                except (pickle.PicklingError, TypeError, AttributeError) as exc:
                    self.conn.send(_picklable(msg, exc))

    # ------------------------------------------------------------------ device jobs
    def _job_loop(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            self.device_jobs.run(*job)
            self.send("done")
            if self.jobs.empty():
                self.send("idle")

    # ------------------------------------------------------------------ runs
    def start_run(self, spec: RunSpec) -> None:
        if self.run_thread is not None and self.run_thread.is_alive():
            self.send("run_end", RuntimeError("a run is already going on this rig"))
            return
        self.run_thread = threading.Thread(target=self._run, args=(spec,), name="softrig-run")
        self.run_thread.start()

    def _run(self, spec: RunSpec) -> None:
        from protocols.engine import Runner, RunOptions

        from ..services.modeling import live_model_for, start_live_fitter

        fitter = None
        done = threading.Event()
        pump = None
        result: Any = None
        try:
            proto = spec.protocol
            options = RunOptions(
                out_dir=spec.out_dir, seed=spec.seed,
                live_model=live_model_for(self.rig, proto, spec.model_source,
                                          spec.runs_dir),
                progress_interval=spec.progress_interval, metadata=dict(spec.metadata or {}),
                find_contact=spec.find_contact, record_rate=spec.record_rate)
            if spec.live_fit is not None:
                assert spec.out_dir is not None     # RunSpec refuses a live fit without one
                fitter = start_live_fitter(self.rig, proto, spec.out_dir, spec.model_source,
                                           **spec.live_fit)
            columns_sent: list[bool] = []

            def sink(columns: Sequence[str], block: np.ndarray) -> None:
                if not columns_sent:
                    columns_sent.append(True)
                    self.send("columns", list(columns))
                self.send("blocks", block)

            runner = Runner(self.rig, proto, options,
                            block_sinks=[sink] + ([fitter.sink] if fitter else []))
            self.runner = runner
            pump = threading.Thread(target=self._pump, args=(runner, done),
                                    name="softrig-events", daemon=True)
            pump.start()
            with self.lock:
                result = runner.run()
        except BaseException as exc:  # noqa: BLE001 - reported to the GUI, never lost
            result = exc
        finally:
            done.set()
            if pump is not None:
                pump.join()
            self.runner = None
            self.send("run_end", result)
        if fitter is not None:
            try:
                fitter.close()          # its last fit over all data
                self.send("livefit", str(spec.out_dir))
            except Exception as exc:  # noqa: BLE001 - the run is over; say why the fit is not
                self.send("failed", "model", "live fit", f"{type(exc).__name__}: {exc}")

    def _pump(self, runner: Runner, done: threading.Event) -> None:
        """Runner events → messages, in order, until the run ended and all are sent."""
        events = runner.events
        while True:
            ev = events.get(timeout=0.05)
            if ev is not None:
                self.send("event", ev)
            elif done.is_set():
                for ev in events.drain():
                    self.send("event", ev)
                return

    def abort(self, reason: str) -> None:
        runner = self.runner
        if runner is not None:
            runner.abort(reason)

    # ------------------------------------------------------------------ commands
    def serve(self) -> None:
        """The command loop (main thread) until "exit", a closed pipe or SIGTERM."""
        self.sender.start()
        self.worker.start()
        self.heart.start()
        self.send("ready", list(self.rig.devices))
        close_devices = True
        try:
            while True:
                try:
                    msg = self.conn.recv()
                except (EOFError, OSError):
                    self.abort("the GUI process ended")
                    break
                kind = msg[0]
                if kind == "job":
                    self.device_jobs.queued(msg[1])   # a stop acts on a move at once
                    self.jobs.put(tuple(msg[1:]))
                elif kind == "run":
                    self.start_run(msg[1])
                elif kind == "pause" and self.runner is not None:
                    self.runner.pause()
                elif kind == "resume" and self.runner is not None:
                    self.runner.resume()
                elif kind == "abort":
                    self.abort(str(msg[1]))
                elif kind == "speed" and isinstance(self.rig.clock, VirtualClock):
                    self.rig.clock.speed = float(msg[1])   # a wall clock keeps real time
                elif kind == "exit":
                    close_devices = bool(msg[1])
                    self.abort("the GUI closed the rig")
                    self.device_jobs.queued("stop")   # a manual move going on stops too
                    break
        except SystemExit as exc:
            # said at once: the GUI reports it before the safe state is reached
            self.send("ending", f"asked to terminate ({exc}): the run is aborted to its safe "
                      "state, a manual move stopped and the devices closed before it exits")
            self.abort("the rig process was asked to terminate")
            self.device_jobs.queued("stop")
        finally:
            self._finish(close_devices)

    def _finish(self, close_devices: bool) -> None:
        """Wait for a run to reach its safe state, close the devices, say goodbye."""
        if self.run_thread is not None:
            self.run_thread.join()
        self.jobs.put(None)
        self.worker.join()
        if close_devices:
            self.rig.close()
        self._beating.set()
        self.send("bye")
        self.out.put(None)
        self.sender.join(timeout=5.0)


def _merged(batch: list) -> list:
    """Consecutive ``blocks`` messages joined into one (same columns within a run)."""
    out: list = []
    for msg in batch:
        if (msg is not None and msg[0] == "blocks" and out and out[-1] is not None
                and out[-1][0] == "blocks"):
            out[-1] = ("blocks", np.concatenate([out[-1][1], msg[1]]))
        else:
            out.append(msg)
    return out


def _picklable(msg: tuple, exc: BaseException) -> tuple:
    """A message whose payload could not be pickled, with the payload as text."""
    return tuple(x if isinstance(x, (str, int, float)) else
                 RuntimeError(f"{type(x).__name__} (not picklable: {exc}): {x}")
                 for x in msg)


def _terminate(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(f"signal {signum}, {signal.Signals(signum).name}")


def name_process(name: str) -> bool:
    """Give this process ``name`` where process lists look for it: its ``multiprocessing``
    name and, on Linux, its command name (``/proc/self/comm``, at most 15 characters, what
    ``ps -o comm``, ``pgrep`` and ``top`` show). True when the system name was set."""
    multiprocessing.current_process().name = name
    try:
        with open("/proc/self/comm", "w") as fh:
            fh.write(name[:15])
        return True
    except OSError:
        return False             # not Linux (or no procfs): the multiprocessing name only


def serve(conn: Connection, spec: RigBuildSpec, seed: int, speed: float | None) -> None:
    """Entry point of the rig process: build the rig (``spec``: built-in name, TOML path, or
    ``(config dict, source)``), set the virtual clock's speed, then serve the GUI."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the GUI's to handle
    name_process("softrig-rig")
    # started as a daemon (the GUI's exit never waits for it: it gets SIGTERM, aborts and
    # closes), it still starts the live-fit worker of a run, which it ends itself
    multiprocessing.current_process().daemon = False
    from rigs import build_rig

    try:
        if isinstance(spec, tuple):
            config, source = spec
            rig = build_rig(config, seed=seed, source=source)
        else:
            rig = build_rig(spec, seed=seed)
        if isinstance(rig.clock, VirtualClock) and speed is not None:
            rig.clock.speed = float(speed)
    except Exception as exc:  # noqa: BLE001 - the GUI shows why the rig is not usable
        conn.send(("build_failed", f"{type(exc).__name__}: {exc}"))
        conn.close()
        sys.exit(0)
    _Server(conn, rig).serve()
    conn.close()
