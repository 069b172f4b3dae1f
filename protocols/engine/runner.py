"""The run engine's entry point: one protocol on one rig, safe from its first to its last
instant.

:meth:`Runner.run` connects the rig's devices, runs the pre-flight (limits, ranges,
capabilities, travel, disk space: :func:`~protocols.engine.limits.preflight`), builds the
safety monitor, hands the protocol to the strain or stress controller, and whatever ends the
run — completion, a limit trip, an abort, a device error, a full disk, any exception — brings
every device to its safe state (stage stopped and returned to the start position, recovering
the controller after a fault; pressure vented; sensors stopped), each retried within
``safe_state_timeout`` s (rig file [experiment]) until a read-back confirms it. The run folder
then gets the final status, the reason, the trip, each watched quantity's coverage and the
safe state's outcome; a gap in the coverage fails a run that would otherwise have completed.

``pause``, ``resume``, ``abort`` and ``stop_now`` may be called from any thread; ``events``
is polled. Pause/resume take effect at step boundaries (data keep being acquired and checked
meanwhile), abort within one chunk; ``stop_now`` (a second Ctrl-C) makes the stop immediate:
the stage stops where it is, the pressure is vented without waiting.
"""
from __future__ import annotations

import math
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.errors import DeviceError
from drivers.interfaces import SafeOutcome, device_report
from drivers.limits import LIMIT_UNITS, SafetyLimits
from drivers.rig import Rig
from rundata.oversample import OVERSAMPLED, RecordingPlan, recording_plan

from ..live import LiveModel
from ..plan import Protocol, Step
from .events import (
    ContactFound,
    Event,
    EventQueue,
    Failure,
    Finished,
    LimitTrip,
    Notice,
    Paused,
    Progress,
    Resumed,
    SafeStateStarted,
    SegmentStarted,
    SetupPhase,
    Started,
)
from .limits import plan_travel_problem, preflight, preflight_devices, run_monitor, safety_notes
from .recording import BlockSink, DiskFull, RunRecording, columns_for
from .result import DryRunResult, RunResult, RunStatus, RunSummary, Trip
from .safe_state import incomplete_note, make_rig_safe, unconfirmed
from .safety import LimitTripped, SafetyMonitor
from .strain_control import StrainControl
from .stress_control import StressControl, prepare_strain_sensor

__all__ = ["Runner", "RunOptions", "RunAborted", "dry_run"]

#: trips that find a reading that stays wrong (frozen, saturated): a read-back of it
#: confirms nothing (a NaN burst passes; a lasting NaN fails the read-back by itself)
WRONG_READING = frozenset({"stuck", "saturated"})


class RunAborted(Exception):
    """The run was aborted by the user (or the GUI's emergency stop, or a signal)."""


@dataclass
class RunOptions:
    """How to run (SI units).

    Attributes:
        out_dir: the run folder (None: nothing is recorded; dry runs).
        find_contact: run the contact search even when the rig file knows the contact.
        live_model: fills the model columns (None: they are NaN).
        limits: limits that replace the rig file's (only those set; e.g. a lower force trip).
        seed: recorded with the run (the rig was built with it).
        progress_interval: s of rig time between progress events.
        metadata: extra metadata (protocol source, sample, operator, notes, ...).
        record_rate: S/s: record block means of the force (strain control) or pressure
            (stress control) acquired faster (:mod:`rundata.oversample`); None: the rig
            file's ``[experiment] record_rate``, else every sample.
        full_rate_segments: steps also kept at the full rate (``fullrate.bin``).
    """

    out_dir: Path | None = None
    find_contact: bool = False
    live_model: LiveModel | None = None
    limits: SafetyLimits | None = None
    seed: int = 0
    progress_interval: float = 10.0
    metadata: dict[str, Any] = field(default_factory=dict)
    record_rate: float | None = None
    full_rate_segments: tuple[int, ...] = ()


class Runner:
    """Runs one protocol on one rig (see the module docstring). ``run()`` blocks (call it in
    a thread for the GUI).

    Args:
        rig: the built rig (devices connected or not).
        protocol: the checked plan.
        options: how to run.
        block_sinks: ``sink(column names, recorded rows)``, called on the engine thread with
            every recorded block (the GUI's buffers, the live fit); they must not block.
    """

    def __init__(self, rig: Rig, protocol: Protocol, options: RunOptions | None = None,
                 block_sinks: Sequence[BlockSink] = ()) -> None:
        self.rig = rig
        self.protocol = protocol
        self.options = options or RunOptions()
        self.events = EventQueue()
        self.block_sinks = list(block_sinks)
        self.live_model = self.options.live_model
        self.limits = rig.limits.merged(self.options.limits)
        self.status = RunStatus.RUNNING
        self.phase = ""                                 # the set-up phase under way, if any
        self.safety_notes: list[str] = []               # what the limits cannot promise
        self.t_origin: float | None = None              # rig time the protocol started
        self.start_position: float | None = None        # m: where the safe state returns
        self.contact_position: float | None = None      # m, stage coordinate
        self.contact_search: dict[str, object] | None = None
        self.pauses: list[list[float | None]] = []      # [rig time paused, resumed or None]
        self.safe_state: list[SafeOutcome] = []
        self._abort = threading.Event()
        self._abort_reason = ""
        self._resume = threading.Event()
        self._resume.set()
        self._immediate = threading.Event()
        self._next_progress = -math.inf
        #: the run's safety monitor (built by ``run`` once the devices are connected)
        self.monitor = SafetyMonitor([], {})
        self._recording: RunRecording | None = None

    # ------------------------------------------------------------------ other threads
    def pause(self) -> None:
        """Pause at the next step boundary (data keep being acquired and checked)."""
        self._resume.clear()

    def resume(self) -> None:
        self._resume.set()

    def abort(self, reason: str = "aborted by user") -> None:
        """Abort now: the engine goes to the safe state within one chunk. A second abort
        keeps the first reason."""
        if not self._abort.is_set():
            self._abort_reason = reason
        self._abort.set()
        self._resume.set()

    def stop_now(self) -> None:
        """Make the stop immediate (any thread; e.g. a second Ctrl-C): abort if not yet done,
        stop the stage where it is and vent without waiting, here and in the safe state. The
        engine still writes the final status. Never raises."""
        self.abort("stopped immediately")
        self._immediate.set()
        for role in ("stage", "pressure"):
            dev = self.rig.devices.get(role)
            if dev is None:
                continue
            try:
                if role == "stage":
                    self.rig.stage.stop()
                else:
                    self.rig.pressure.vent()
            except Exception:  # noqa: BLE001 - the engine's safe state retries and reports
                pass

    # ------------------------------------------------------------------ for the controllers
    @property
    def recording(self) -> RunRecording:
        """The run's recording (made by ``run`` after the pre-flight)."""
        if self._recording is None:
            raise RuntimeError("the run has not started: no recording yet")
        return self._recording

    @property
    def pause_requested(self) -> bool:
        return not self._resume.is_set()

    def check_abort(self) -> None:
        if self._abort.is_set():
            raise RunAborted(self._abort_reason or "aborted")

    def emit(self, event: Event) -> None:
        self.events.put(event)

    def setup(self, phase: str) -> None:
        """Announce a set-up phase (an interruption during set-up names it)."""
        self.phase = phase
        self.emit(SetupPhase(self.rig.clock.now(), phase=phase))

    def emit_segment(self, index: int, step: Step) -> None:
        self.emit(SegmentStarted(self.rig.clock.now(), index=index, name=step.name,
                                 step_kind=step.kind, history_only=step.history_only))

    def emit_paused(self, segment: str) -> None:
        now = self.rig.clock.now()
        self.pauses.append([now, None])
        self.emit(Paused(now, segment=segment))

    def emit_resumed(self, segment: str) -> None:
        now = self.rig.clock.now()
        if self.pauses and self.pauses[-1][1] is None:
            self.pauses[-1][1] = now
        self.emit(Resumed(now, segment=segment))

    def emit_contact(self, cycle: int, position: float) -> None:
        self.emit(ContactFound(self.rig.clock.now(), cycle=cycle, position=position))

    def progress(self, index: int, value: float, strain: float) -> None:
        """A progress event when ``progress_interval`` s of rig time have passed."""
        now = self.rig.clock.now()
        if now < self._next_progress or self.t_origin is None:
            return
        self._next_progress = now + self.options.progress_interval
        elapsed = now - self.t_origin
        step = self.protocol.steps[min(index, len(self.protocol.steps) - 1)]
        self.emit(Progress(now, index=index, segment=step.name, elapsed=elapsed,
                           fraction=min(1.0, elapsed / max(self.protocol.duration, 1e-9)),
                           value=value, strain=strain))

    def check_travel(self, position: float) -> None:
        """LimitTripped when a move to ``position`` (m) would leave the travel window."""
        problem = self.limits.travel_problem(position)
        if problem:
            raise LimitTripped(Trip("travel", "position", problem, self.rig.clock.now(),
                                    value=position))

    def check_plan_travel(self, contact: float) -> None:
        """LimitTripped when the plan on a packing touching at ``contact`` (m) would leave
        the travel window (re-checked once a contact search found the contact)."""
        self.check_travel(contact)
        problem = plan_travel_problem(self.limits, self.protocol, contact)
        if problem:
            raise LimitTripped(Trip("travel", "position", problem, self.rig.clock.now()))

    # ------------------------------------------------------------------ the run
    def run(self) -> RunResult:
        """Execute the protocol; returns how it ended and never raises for what happens once
        it started (device errors, limits, aborts, a full disk end it with status "failed"
        or "aborted" and the reason). Before anything moves it raises: ValueError for a rig
        without the devices the protocol needs or bad recording rates, DeviceError when a
        device cannot be connected, PreflightError (a ValueError) for limits, ranges, the
        plan or the disk, FileExistsError for a folder that holds a run already."""
        missing = [r for r in self.protocol.required_roles if r not in self.rig.devices]
        if missing:
            raise ValueError(f"protocol {self.protocol.name!r} needs {', '.join(missing)} but "
                             f"rig {self.rig.name!r} has only "
                             f"{', '.join(self.rig.devices) or 'none'}")
        plan = self._recording_plan()
        preflight(self.rig, self.protocol, self.limits, out_dir=self.options.out_dir,
                  expected_bytes=self._expected_bytes(plan))
        for dev in self.rig.devices.values():
            if not dev.connected:
                dev.connect()
        if self.protocol.control == "stress":
            prepare_strain_sensor(self.protocol, self.rig)
        preflight_devices(self.rig, self.protocol, self.limits)
        self.safety_notes = safety_notes(self.rig, self.protocol, self.limits)
        self.monitor = run_monitor(self.rig, self.protocol, self.limits)
        self._recording = RunRecording(self.protocol.control, plan, self.options.out_dir,
                                       self._metadata(), self.block_sinks)
        strain = self.protocol.control == "strain"
        controller: StrainControl | StressControl = (
            StrainControl(self) if strain else
            StressControl(self, pressure_clock=plan.record_rate is not None))
        status, reason, trip = RunStatus.COMPLETED, "", None
        self.emit(Started(self.rig.clock.now(), protocol=self.protocol.name,
                          duration=self.protocol.duration))
        for note in self.safety_notes:
            self.emit(Notice(self.rig.clock.now(), message=note))
        try:
            controller.run()
        except RunAborted as exc:
            status, reason = RunStatus.ABORTED, str(exc)
        except LimitTripped as exc:
            trip = exc.trip
            if trip.is_fault:
                status, reason = RunStatus.FAILED, f"device fault: {exc}"
                self.emit(Failure(self.rig.clock.now(), message=reason))
            else:
                status, reason = RunStatus.ABORTED, f"limit tripped: {exc}"
                self.emit(LimitTrip(self.rig.clock.now(), message=str(exc), trip=trip))
        except DiskFull as exc:
            status, reason = RunStatus.FAILED, str(exc)
            self.emit(Failure(self.rig.clock.now(), message=reason))
        except DeviceError as exc:
            status, reason = RunStatus.FAILED, f"device error: {type(exc).__name__}: {exc}"
            self.emit(Failure(self.rig.clock.now(), message=reason))
        except Exception as exc:  # noqa: BLE001 - any crash must still reach the safe state
            status, reason = RunStatus.FAILED, f"engine error: {type(exc).__name__}: {exc}"
            self.emit(Failure(self.rig.clock.now(), message=reason,
                              traceback=traceback.format_exc()))
        finally:
            # what was acquired up to now is read and checked — unless a device just failed
            controller.finish(drain=status is not RunStatus.FAILED or trip is not None)
            if status is not RunStatus.COMPLETED and self.t_origin is None and self.phase:
                reason = f"{reason} during set-up ({self.phase})"
            self.emit(SafeStateStarted(self.rig.clock.now()))
            self.safe_state = make_rig_safe(
                self.rig, immediate=self._immediate.is_set, retract_to=self.start_position,
                budget=float(self.rig.experiment.safe_state_timeout))
            if trip is not None and trip.check in WRONG_READING and trip.quantity == "pressure":
                # the vent's read-back is the pressure reading found faulty: not a confirmation
                self.safe_state = unconfirmed(
                    self.safe_state, self.rig.pressure.name,
                    f"the vent cannot be confirmed: the pressure reading is faulty "
                    f"({trip.check})")
            if isinstance(controller, StrainControl):
                _quietly(controller.restore_block_size)
        return self._finish(status, reason, trip)

    def _finish(self, status: RunStatus, reason: str, trip: Trip | None) -> RunResult:
        coverage = self.monitor.coverage()
        if status is RunStatus.COMPLETED:
            gap = self.monitor.unchecked(coverage)
            if gap is not None:
                status, reason, trip = RunStatus.FAILED, gap.message, gap
        unsafe = incomplete_note(self.safe_state)
        if unsafe:
            if status is RunStatus.COMPLETED:
                status, reason = RunStatus.FAILED, f"protocol completed, but {unsafe}"
            else:
                reason = f"{reason}; {unsafe}"
        self.recording.flush()
        model = dict(self.live_model.summary()) if self.live_model is not None else {}
        summary = self._summary(coverage, model)
        _quietly(lambda: self.recording.finish(
            status.value, reason, summary=summary.as_dict(), devices=self._device_info(),
            protocol_start=self.t_origin, contact_position=self.contact_position,
            contact_search=self.contact_search, pauses=self.pauses,
            trip=None if trip is None else trip.as_dict(),
            safe_state=[o.as_dict() for o in self.safe_state]))
        self.status = status
        self.emit(Finished(self.rig.clock.now(), status=status, reason=reason,
                           summary=summary))
        return RunResult(status, reason, self.options.out_dir, summary, trip,
                         tuple(self.safe_state))

    def _summary(self, coverage: dict[str, Any], model: dict[str, Any]) -> RunSummary:
        s = self.recording.stats
        return RunSummary(
            control=self.protocol.control, peak=_finite_or_none(s.peak),
            final=_finite_or_none(s.final), minimum=_finite_or_none(s.minimum),
            model_rms_error=_finite_or_none(s.rms), samples=self.recording.samples,
            duration=0.0 if self.t_origin is None else self.rig.clock.now() - self.t_origin,
            coverage=coverage, model=model)

    def _recording_plan(self) -> RecordingPlan:
        quantity, unit = OVERSAMPLED[self.protocol.control]
        sensor = self.rig.devices.get(quantity)
        exp = self.rig.experiment
        return recording_plan(
            [name for name, _ in columns_for(self.protocol.control)],
            getattr(sensor, "rate", None), self.options.record_rate or exp.record_rate,
            self.options.full_rate_segments or exp.full_rate_segments,
            quantity=quantity, unit=unit)

    def _expected_bytes(self, plan: RecordingPlan) -> float:
        """About what the run writes: duration × recorded rows/s × columns × 8 bytes, the
        full-rate steps included."""
        ncols = len(columns_for(self.protocol.control)) + len(plan.stat_columns)
        if self.protocol.control == "strain":
            full_rate = self.rig.force.rate
        else:
            full_rate = (self.rig.pressure.rate if plan.record_rate is not None
                         else self.rig.strain.rate)
        rows = self.protocol.duration * (plan.record_rate or full_rate)
        kept = sum(s.duration for i, s in enumerate(self.protocol.steps)
                   if i in plan.full_rate_segments)
        return 8.0 * (rows * ncols + kept * full_rate * len(columns_for(self.protocol.control)))

    def _device_info(self) -> dict[str, dict[str, Any]]:
        """Calibrations, ranges and limits each device reports now (role → dict)."""
        return {role: device_report(dev) for role, dev in self.rig.devices.items()}

    def _metadata(self) -> dict[str, Any]:
        p = self.protocol
        return {"protocol": {"name": p.name, "title": getattr(p, "title", ""),
                             "control": p.control, "height": p.height, "params": p.params,
                             "duration": p.duration,
                             "source": self.options.metadata.get("protocol_source")
                             or p.source()},
                "rig": {"name": self.rig.name, "source": self.rig.source,
                        "config": self.rig.config},
                "limits": self.limits.as_dict(), "limit_units": dict(LIMIT_UNITS),
                "safety_notes": list(self.safety_notes),
                "devices": self._device_info(),
                "model": None if self.live_model is None else self.live_model.metadata(),
                "seed": self.options.seed, **{k: v for k, v in self.options.metadata.items()
                                              if k != "protocol_source"}}


def _quietly(action: Callable[[], object]) -> None:
    try:
        action()
    except Exception:  # noqa: BLE001 - the end of a run must reach every step
        pass


def _finite_or_none(x: float) -> float | None:
    """``x``, or None when it is NaN/±inf (no samples yet): summaries are strict JSON."""
    return x if math.isfinite(x) else None


def dry_run(protocol: Protocol, options: RunOptions | None = None, *,
            twin_factory: Callable[[int], Rig],
            events: EventQueue | None = None) -> DryRunResult:
    """Run ``protocol`` on the rig's simulated twin (virtual time, nothing recorded) and
    return what it predicts: status, reason, the trip that would stop it, the summary.

    ``twin_factory(seed)`` builds the twin (the rig composition layer provides it:
    ``rigs.twin_factory(rig)``). With ``events``, the twin's run puts its events there
    (progress every ``options.progress_interval`` s of rig time), for a caller that shows a
    long prediction's progress from another thread; without, it runs silently."""
    options = options or RunOptions()
    interval = options.progress_interval if events is not None else math.inf
    twin_options = RunOptions(live_model=options.live_model, limits=options.limits,
                              seed=options.seed, progress_interval=interval)
    with twin_factory(options.seed) as twin:
        runner = Runner(twin, protocol, twin_options)
        if events is not None:
            runner.events = events
        result = runner.run()
    return DryRunResult(result.status, result.reason, result.summary, result.trip)

