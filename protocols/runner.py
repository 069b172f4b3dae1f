"""The run engine: executes a protocol on a rig, records every sample, keeps the hardware safe.

Strain control (stage + force sensor): the stage is referenced if needed and brought to the
start position (plate above the packing), the force sensor is tared there, contact is found if
asked (else taken from the rig file), then every ramp is "set velocity, absolute move" on the
stage (the C-863 has no wave generator) and every hold waits, while force blocks are read
continuously. Each force sample gets the measured stage position interpolated between the
position polls at block ends; strain for the live model comes from these measured positions.

Stress control (pressure controller + strain sensor): pressure steps are single setpoints,
sines and ramps are setpoint updates at 50 Hz; the pressure is read ``rate`` times a second
(the controller's ``rate``) and strain frames are read as they come. Rows are the camera's
frames (pressure interpolated between readings), or, when the pressure is recorded at a
``record_rate`` (:mod:`rundata.oversample`), the pressure readings themselves (strain
interpolated between the frames around them; readings before the first or after the last
frame of the run have no measured strain and are not recorded).

Safety: the force is checked in chunks of ``TRIP_CHUNK`` s as it arrives (not at the end of a
recording block): the stage is stopped at once when a sample is beyond ``max_force`` or when a
straight line through the last ``TRIP_WINDOW`` s of force predicts the crossing before the next
chunk arrives, so the overshoot does not depend on the recording block length. Travel, strain
and pressure limits are checked on every block. A limit trip, an abort, a device error or any
exception in the engine ends in the safe state: every device's ``make_safe`` (stage stopped and
returned to the start position, recovering the controller after a motion error; pressure
vented; sensors stopped), each retried within ``safe_state_timeout`` s (rig file
[experiment], default 20 s) until a read-back confirms it. What was done and read back is the
run metadata's ``safe_state``; the run folder's status says why the run ended.
``stop_now()`` (a second Ctrl-C) makes the stop immediate: the stage stops where it is, the
pressure is vented without waiting. Pause/resume take effect at segment (step) boundaries;
abort at any block.
"""
from __future__ import annotations

import bisect
import math
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.geometry import (displacement_from_log_strain, strain_from_displacement_3d)
from drivers.errors import DeviceError, DeviceTimeout
from drivers.interfaces import SafeOutcome, SampleBlock, device_report

from .events import Event, EventQueue
from .live import MODEL_COLUMNS, LiveModel, no_model_block
from rundata.oversample import OVERSAMPLED, RecordingPipeline, recording_plan
from .preflight import plan_travel_problem, preflight
from rundata.recorder import Recorder

STRAIN_COLUMNS = [("time", "s"), ("setpoint_strain", "1"), ("setpoint_position", "m"),
                  ("position", "m"), ("strain", "1"), ("force", "N"), ("force_raw", "V"),
                  *MODEL_COLUMNS["strain"], ("segment", "index")]
STRESS_COLUMNS = [("time", "s"), ("setpoint_pressure", "Pa"), ("pressure", "Pa"),
                  ("strain", "1"), ("force", "N"), *MODEL_COLUMNS["stress"],
                  ("segment", "index")]
SETPOINT_PERIOD = 0.02  # s: pressure setpoint updates at 50 Hz (LineUP refresh)
TRIP_CHUNK = 0.1        # s: the force limit is checked on chunks this long as they arrive
TRIP_WINDOW = 0.2       # s: force history the crossing prediction fits a line through
SAFE_RETRY_PAUSE = 0.5  # s (rig clock) between two safe-state attempts on one device


class LimitTripped(Exception):
    """A safety limit was exceeded (message names the limit and the value)."""


class RunAborted(Exception):
    """The run was aborted by the user (or the GUI's emergency stop)."""


@dataclass
class RunOptions:
    """How to run. Units SI. ``None`` limits come from the rig file's [limits] table."""

    out_dir: Path | None = None
    find_contact: bool = False
    live_model: LiveModel | None = None  # fills the model columns; None: they are NaN
    max_force: float | None = None
    max_strain: float | None = None
    max_pressure: float | None = None
    seed: int = 0
    progress_interval: float = 10.0
    metadata: dict = field(default_factory=dict)
    record_rate: float | None = None   # S/s: record force (strain control) or pressure
    #                                    (stress control) block means (rundata.oversample)
    full_rate_segments: tuple[int, ...] = ()  # steps also kept at full rate (fullrate.bin)


@dataclass
class RunResult:
    status: str
    reason: str
    folder: Path | None
    summary: dict


class _Stats:
    """Running summary of a run (no data kept in memory)."""

    def __init__(self) -> None:
        self.peak = -math.inf
        self.minimum = math.inf
        self.final = math.nan
        self.sq_err = 0.0
        self.n = 0

    def add(self, measured: np.ndarray, model: np.ndarray) -> None:
        self.peak = max(self.peak, float(measured.max()))
        self.minimum = min(self.minimum, float(measured.min()))
        self.final = float(measured[-1])
        self.sq_err += float(((measured - model) ** 2).sum())
        self.n += measured.shape[0]

    @property
    def rms(self) -> float:
        return math.sqrt(self.sq_err / self.n) if self.n else math.nan


def _finite_or_none(x: float) -> float | None:
    """``x``, or None when it is NaN/±inf (no samples yet): summaries are strict JSON."""
    return x if math.isfinite(x) else None


class Runner:
    """Runs one protocol on one rig. ``run()`` blocks (call it in a thread for the GUI);
    ``pause``, ``resume`` and ``abort`` may be called from any thread; ``events`` is polled.

    ``block_sinks``: callables ``sink(columns: list[str], block: ndarray)`` called on the
    engine thread with every recorded block (the GUI's in-memory buffers); they must not block.
    """

    def __init__(self, rig, protocol, options: RunOptions | None = None, block_sinks=()):
        self.rig = rig
        self.protocol = protocol
        self.options = options or RunOptions()
        self.events = EventQueue()
        self.block_sinks = list(block_sinks)
        self._abort = threading.Event()
        self._abort_reason = ""
        self._resume = threading.Event()
        self._resume.set()
        self._immediate = threading.Event()
        self.experiment = dict(rig.config.get("experiment", {}))
        self.live_model = self.options.live_model
        self.recorder: Recorder | None = None
        self.status = "created"
        self.contact_position: float | None = None   # m, stage coordinate
        self.contact_search: dict | None = None        # the contact search's findings
        self.start_position: float | None = None       # m: where the safe state returns
        self._t_origin: float | None = None            # rig time the protocol started
        self._last_setpoint = 0.0  # strain or Pa: what a pause holds
        self._column_names: list[str] = []
        self.stats = _Stats()
        self.phase = ""                                 # the set-up phase under way, if any
        self.safe_state: list[SafeOutcome] = []         # the last safe state's outcome
        # strain control: force acquisition and the stage position polls
        self._block_period = 0.0                        # s per recording block
        self._record_size = 0                           # samples per recording block
        self._force_block_size: int | None = None       # the sensor's own block size
        self._trip_t: list[np.ndarray] = []             # recent force (times, values) for
        self._trip_f: list[np.ndarray] = []             # the crossing prediction
        self._last_block_end = 0.0
        self._polls: list[tuple[float, float]] = []
        #: (index, step, start time) of the step before the current one: the samples of a
        #: block read after a step boundary but taken before it belong to that step
        self._previous_step: tuple[int, Any, float] | None = None
        self._next_progress = 0.0
        # stress control
        self.area = 0.0
        self.length = 0.0
        self.max_pressure = math.inf
        self.max_strain = math.inf
        self._polls_t: list[float] = []
        self._polls_p: list[float] = []
        self._next_frame = 0.0
        self._poll_period = SETPOINT_PERIOD             # s between two pressure readings
        self._next_poll = 0.0
        self._next_setpoint = -math.inf
        self._pressure_clock = False                    # rows are the pressure readings
        self._pending: list[tuple[float, float, float, int]] = []  # (t, p, setpoint, step)
        self._last_frame: tuple[float, float] | None = None        # (t, strain)
        self._recording: RecordingPipeline | None = None

    # -- control from other threads
    def pause(self) -> None:
        """Pause at the next segment boundary (data keeps being recorded meanwhile)."""
        self._resume.clear()

    def resume(self) -> None:
        self._resume.set()

    def abort(self, reason: str = "aborted by user") -> None:
        """Abort now: the engine goes to the safe state within one chunk. A second abort keeps
        the first reason."""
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
                dev.stop() if role == "stage" else dev.vent()
            except Exception:  # noqa: BLE001 - the engine's safe state retries and reports
                pass

    # -- helpers
    def _emit(self, kind: str, **data) -> None:
        self.events.put(Event(kind, self.rig.clock.now(), data))

    def _setup(self, phase: str) -> None:
        """Announce a set-up phase (an interruption during set-up names it)."""
        self.phase = phase
        self._emit("setup", phase=phase)

    def _check_abort(self) -> None:
        if self._abort.is_set():
            raise RunAborted(self._abort_reason or "aborted")

    def _limit(self, name: str, default: float) -> float:
        value = getattr(self.options, name)
        if value is None:
            value = getattr(self.rig.limits, name)
        return float(default if value is None else value)

    def _check_travel(self, position: float) -> None:
        """Refuse a move whose target leaves the rig's travel window ([limits])."""
        problem = self.rig.limits.travel_problem(position)
        if problem:
            raise LimitTripped(problem)

    def _record(self, columns, block: np.ndarray) -> None:
        assert self._recording is not None, "recording starts before the first block"
        self._to_sinks(self._recording.push(block))  # full-rate rows in, recorded rows out

    def _to_sinks(self, rows: np.ndarray) -> None:
        if rows.shape[0]:
            for sink in self.block_sinks:
                sink(self._column_names, rows)

    # -- the run
    def run(self) -> RunResult:
        """Execute the protocol; never raises for device errors, limits or aborts (they end
        the run with status "failed" or "aborted" and the reason). Raises before anything
        moves for a missing device (ValueError) or a folder that holds a run already
        (FileExistsError)."""
        missing = [r for r in self.protocol.required_roles if r not in self.rig.devices]
        if missing:
            raise ValueError(f"protocol {self.protocol.name!r} needs {', '.join(missing)} but rig "
                             f"{self.rig.name!r} has only {', '.join(self.rig.devices) or 'none'}")
        preflight(self.rig, self.protocol, contact_position=self.experiment.get("contact_position"),
                  start_position=self.experiment.get("start_position"))
        strain = self.protocol.control == "strain"
        columns = STRAIN_COLUMNS if strain else STRESS_COLUMNS
        self.stats = _Stats()
        self.phase = ""
        status, reason = "completed", ""
        quantity, unit = OVERSAMPLED[self.protocol.control]
        sensor = self.rig.devices.get(quantity)
        plan = recording_plan(  # before any device moves: a bad rate or folder raises
            [name for name, _ in columns], getattr(sensor, "rate", None),
            self.options.record_rate or self.experiment.get("record_rate"),
            self.options.full_rate_segments or self.experiment.get("full_rate_segments", ()),
            quantity=quantity, unit=unit)
        self._pressure_clock = not strain and plan.record_rate is not None
        self._recording = RecordingPipeline(columns, plan, self.options.out_dir,
                                            self._metadata())
        self.recorder = self._recording.recorder
        self._column_names = self._recording.names
        try:
            for dev in self.rig.devices.values():
                if not dev.connected:
                    dev.connect()
            self.status = "running"
            self._emit("started", protocol=self.protocol.name, duration=self.protocol.duration)
            if strain:
                self._run_strain(columns)
            else:
                self._run_stress(columns)
        except RunAborted as exc:
            status, reason = "aborted", str(exc)
        except LimitTripped as exc:
            status, reason = "aborted", f"limit tripped: {exc}"
            self._emit("limit", message=str(exc))
        except DeviceError as exc:
            status, reason = "failed", f"device error: {type(exc).__name__}: {exc}"
            self._emit("error", message=reason)
        except Exception as exc:  # noqa: BLE001 - any crash must still reach the safe state
            status, reason = "failed", f"engine error: {type(exc).__name__}: {exc}"
            self._emit("error", message=reason, traceback=traceback.format_exc())
        finally:
            if status != "completed" and self._t_origin is None and self.phase:
                reason = f"{reason} during set-up ({self.phase})"
            self.safe_state = self._safe_state()
            safe_note = "; ".join(_safe_note(o) for o in self.safe_state if not o.completed)
            if safe_note:
                reason = f"{reason}; {safe_note}" if reason else safe_note
        summary = self.summary()
        self._to_sinks(self._recording.flush())
        if self.live_model is not None:
            summary.update(self.live_model.summary())
        if self.recorder is not None:
            self.recorder.finish(status, reason, summary=summary, devices=self._device_info(),
                                 protocol_start=self._t_origin,
                                 contact_position=self.contact_position,
                                 contact_search=self.contact_search,
                                 safe_state=[o.as_dict() for o in self.safe_state])
        self.status = status
        self._emit("finished", status=status, reason=reason, summary=summary)
        return RunResult(status, reason, self.options.out_dir, summary)

    def summary(self) -> dict:
        """Peak/final/min of the measured force (strain control) or strain (stress control),
        the model's RMS error, samples, duration (s). Values that do not exist yet (no
        samples) are None."""
        s = self.stats
        key = "force" if self.protocol.control == "strain" else "strain"
        return {f"peak_{key}": _finite_or_none(s.peak), f"final_{key}": _finite_or_none(s.final),
                f"min_{key}": _finite_or_none(s.minimum),
                "model_rms_error": _finite_or_none(s.rms), "samples": s.n,
                "duration": 0.0 if self._t_origin is None
                else self.rig.clock.now() - self._t_origin}

    def _device_info(self) -> dict:
        """Calibrations, ranges and limits each device reports now (role → dict)."""
        return {role: device_report(dev) for role, dev in self.rig.devices.items()}

    def _metadata(self) -> dict:
        p = self.protocol
        sensors = self._device_info()
        return {"protocol": {"name": p.name, "title": getattr(p, "title", ""),
                             "control": p.control, "height": p.height, "params": p.params,
                             "duration": p.duration,
                             "source": self.options.metadata.get("protocol_source")
                             or p.source()},
                "rig": {"name": self.rig.name, "source": self.rig.source,
                        "config": self.rig.config},
                "devices": sensors,
                "model": None if self.live_model is None else self.live_model.metadata(),
                "seed": self.options.seed, **{k: v for k, v in self.options.metadata.items()
                                              if k != "protocol_source"}}

    # ---------------------------------------------------------------- strain control
    def _run_strain(self, columns) -> None:
        rig, stage, force = self.rig, self.rig.stage, self.rig.force
        clock = rig.clock
        height = float(self.protocol.height)
        if not stage.referenced:
            self._setup("referencing the stage")
            stage.reference()
        start = float(self.experiment.get("start_position", stage.position()))
        self._check_travel(start)     # before it becomes where the safe state retracts to
        self.start_position = start
        self._setup("moving to the start position")
        self._move_and_wait(self.start_position, stage.max_velocity * 0.5)
        self._setup("taring the force sensor")
        force.tare(duration=float(self.experiment.get("tare_duration", 1.0)))
        if self.options.find_contact or "contact_position" not in self.experiment:
            self._setup("contact search (approach, indent, relax)")
            self.contact_position = self._find_contact(height)
        else:
            self.contact_position = float(self.experiment["contact_position"])
        contact = self.contact_position
        self._check_travel(contact)
        problem = plan_travel_problem(self.rig.limits, self.protocol, contact)
        if problem:
            raise LimitTripped(problem)
        lo, hi = stage.travel_limits
        # the force trip is never above the load cell's rated capacity (when it is known)
        max_force = min(self._limit("max_force", math.inf),
                        getattr(force, "capacity", None) or math.inf)
        max_strain = self._limit("max_strain", (hi - contact) / height)
        # the protocol starts with the plate at the contact point (strain 0)
        self._setup("moving to the contact point")
        self._move_and_wait(contact, float(self.experiment.get("approach_velocity", 5e-4)))
        if self.live_model is not None:
            self.live_model.start("strain", {"height": height})
        self._read_in_chunks(force)
        force.start()
        self._t_origin = clock.now()
        self._block_period = self._record_size / force.rate
        self._last_block_end = clock.now()
        self._polls = [(clock.now(), stage.position())]
        self._next_progress = clock.now()
        limits = (contact, height, max_force, max_strain)
        t_start = clock.now()
        for index, step in enumerate(self.protocol.steps):
            self._segment_boundary(index, step, columns)
            if index:
                self._previous_step = (index - 1, self.protocol.steps[index - 1], t_start)
            t_start = clock.now()
            if step.kind == "ramp":
                stage.set_velocity(step.rate * height)
                stage.move_to(contact + step.end * height)
                self._poll_stage()
                self._acquire_until(t_start + step.duration, columns, index, step, t_start,
                                    limits)
                while stage.is_moving():  # the acceleration phases add a few ms
                    self._acquire_until(clock.now() + 0.01, columns, index, step, t_start,
                                        limits)
                self._poll_stage()
            else:  # hold (and any other timed step)
                self._acquire_until(t_start + step.duration, columns, index, step, t_start,
                                    limits)

    def _poll_stage(self) -> None:
        self._polls.append((self.rig.clock.now(), self.rig.stage.position()))

    def _acquire_until(self, t_end, columns, index, step, t_start, limits) -> None:
        """Read every force block that completes before ``t_end``, then wait until ``t_end``
        exactly, so the next command goes out on time whatever the block length."""
        while self._last_block_end + self._block_period <= t_end:
            self._strain_block(columns, index, step, t_start, *limits)
        self._check_abort()
        self.rig.clock.sleep_until(t_end)

    def _segment_boundary(self, index, step, columns) -> None:
        if not self._resume.is_set():
            self._emit("paused", segment=step.name)
            while not self._resume.wait(0.0):
                self._check_abort()
                self._idle_block(columns, index)
            self._emit("resumed", segment=step.name)
        self._check_abort()
        self._emit("segment", index=index, name=step.name, step_kind=step.kind,
                   history_only=step.history_only)

    def _idle_block(self, columns, index) -> None:
        """Keep acquiring while paused (sensor buffers must not overflow)."""
        if self.protocol.control == "strain":
            step = self.protocol.steps[index - 1] if index else self.protocol.steps[0]
            self._strain_block(columns, index, step, -math.inf, self.contact_position,
                               float(self.protocol.height), self._limit("max_force", math.inf),
                               math.inf, hold_value=self._last_setpoint)
        else:
            hold = self._last_setpoint
            self._stress_tick(columns, index, lambda t: np.full_like(t, hold),
                              self.rig.clock.now() + self._poll_period, update_setpoint=False)

    def _strain_setpoint(self, step, t_start, t):
        if step.kind == "ramp":
            sign = math.copysign(1.0, step.end - step.start)
            sp = step.start + sign * step.rate * (t - t_start)
            lo, hi = sorted((step.start, step.end))
            return np.minimum(np.maximum(sp, lo), hi)   # np.clip, without its wrapper
        return np.full_like(t, step.end)

    def _read_in_chunks(self, force) -> None:
        """Read the force in chunks of ``TRIP_CHUNK`` s (at least one sample) while a recording
        block keeps the sensor's configured length; the block size is restored by the safe
        state. Only while the sensor is stopped."""
        self._record_size = force.block_size
        chunk = max(1, min(force.block_size, int(round(force.rate * TRIP_CHUNK))))
        self._trip_t, self._trip_f = [], []
        if chunk != force.block_size:
            self._force_block_size = force.block_size
            force.configure(rate=force.rate, block_size=chunk, v_range=force.v_range,
                            calibration=force.calibration, offset=force.offset)

    def _restore_block_size(self) -> None:
        size, self._force_block_size = self._force_block_size, None
        if size is not None:
            force = self.rig.force
            force.configure(rate=force.rate, block_size=size, v_range=force.v_range,
                            calibration=force.calibration, offset=force.offset)

    def _read_force(self, max_force: float) -> tuple[SampleBlock, str]:
        """One recording block of force, read chunk by chunk; each chunk is checked by
        :meth:`_force_trip` as it arrives. Returns the block (shorter when a trip or an abort
        ended it: what was read is kept for the recording) and the trip message ("" when
        none); on a trip the stage was told to stop at once (a refused stop is left to the
        safe state, which retries it)."""
        force = self.rig.force
        parts = []
        got = 0
        trip = ""
        while got < self._record_size:
            chunk = force.read()
            parts.append(chunk)
            got += len(chunk)
            trip = self._force_trip(chunk, max_force)
            if trip:
                try:
                    self.rig.stage.stop()
                except DeviceError:
                    pass
            if trip or self._abort.is_set():
                break
        if len(parts) == 1:
            return parts[0], trip
        return SampleBlock(t=np.concatenate([b.t for b in parts]),
                           values=np.concatenate([b.values for b in parts]),
                           raw=np.concatenate([b.raw for b in parts])), trip

    def _force_trip(self, chunk: SampleBlock, max_force: float) -> str:
        """Why the force limit trips on this chunk ("" if it does not): a sample beyond
        ``max_force`` (in magnitude), or a crossing that a least-squares line through the last
        ``TRIP_WINDOW`` s predicts before the next chunk is in (one chunk period ahead)."""
        if not math.isfinite(max_force):
            return ""
        peak = float(np.abs(chunk.values).max())
        if peak > max_force:
            return f"force {peak:.4g} N > limit {max_force:.4g} N"
        self._trip_t.append(chunk.t)
        self._trip_f.append(chunk.values)
        newest = float(chunk.t[-1])
        while len(self._trip_t) > 1 and newest - float(self._trip_t[1][0]) >= TRIP_WINDOW:
            del self._trip_t[0], self._trip_f[0]
        if peak < 0.5 * max_force:  # far from the limit: no prediction needed (cheap path)
            return ""
        n = sum(len(c) for c in self._trip_t)
        if n < 3:
            return ""
        stride = max(1, n // 512)   # a line needs few points: bounded cost at 250 kS/s
        t = np.concatenate([c[::stride] for c in self._trip_t])
        f = np.concatenate([c[::stride] for c in self._trip_f])
        x = t - newest
        dx = x - x.mean()
        slope = float(np.dot(dx, f - f.mean()) / np.dot(dx, dx))
        level = float(f.mean()) - slope * float(x.mean())   # the line at the last sample
        ahead = float(len(chunk)) / self.rig.force.rate
        predicted = level + slope * ahead
        if abs(predicted) > max_force:
            return (f"force {level:.4g} N predicted to cross the limit {max_force:.4g} N "
                    f"within {ahead:.3g} s")
        return ""

    def _strain_block(self, columns, index, step, t_start, contact, height, max_force,
                      max_strain, hold_value=None) -> None:
        self._check_abort()
        stage = self.rig.stage
        block, trip = self._read_force(max_force)
        self._last_block_end = float(block.t[-1])
        self._poll_stage()
        t_poll, p_poll = self._polls[-1]
        poll_t, poll_p = zip(*self._polls)
        pos = np.interp(block.t, poll_t, poll_p)
        del self._polls[:-1]
        u = pos - contact
        strain = strain_from_displacement_3d(u, height)
        # the model sees the packing's deformation max(u, 0)
        pred = self._predict(block.t, {"displacement": np.maximum(u, 0.0),
                                       "force": block.values})
        segment = np.full(block.t.shape[0], float(index))
        if hold_value is None:
            sp = self._strain_setpoint(step, t_start, block.t)
            # a block that straddles the step boundary (its first sample is older than the
            # step): its samples taken before this step started carry the previous step's
            # setpoint and index
            if block.t[0] < t_start and self._previous_step is not None:
                before = block.t < t_start
                p_index, p_step, p_start = self._previous_step
                sp[before] = self._strain_setpoint(p_step, p_start, block.t[before])
                segment[before] = p_index
        else:
            sp = np.full_like(block.t, hold_value)
        self._last_setpoint = float(sp[-1])
        rows = np.empty((block.t.shape[0], len(columns)))
        rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = block.t, sp, contact + sp * height, pos
        rows[:, 4], rows[:, 5], rows[:, 6] = strain, block.values, block.raw
        self._fill_model(rows, pred)
        rows[:, -1] = segment
        self._record(columns, rows)
        self.stats.add(block.values, pred["model_force"])
        if trip:
            raise LimitTripped(trip)
        self._check_abort()
        lo, hi = stage.travel_limits
        if not (lo <= p_poll <= hi):
            raise LimitTripped(f"position {p_poll:.6g} m outside travel [{lo}, {hi}]")
        if float(strain.max()) > max_strain:
            raise LimitTripped(f"strain {float(strain.max()):.4g} > limit {max_strain:.4g}")
        self._progress(index, step, block.values[-1], strain[-1])

    def _progress(self, index, step, value, strain) -> None:
        now = self.rig.clock.now()
        if now >= self._next_progress:
            self._next_progress = now + self.options.progress_interval
            elapsed = now - self._t_origin
            self._emit("progress", index=index, segment=step.name, elapsed=elapsed,
                       fraction=min(1.0, elapsed / max(self.protocol.duration, 1e-9)),
                       value=float(value), strain=float(strain))

    def _move_and_wait(self, position: float, velocity: float, timeout: float = 600.0) -> None:
        """Move the stage to ``position`` (m) at ``velocity`` (m/s, capped at the maximum) and
        wait until it is still, polling every 50 ms of rig time; an abort ends the wait (the
        safe state then stops the stage). DeviceTimeout after ``timeout`` s."""
        stage, clock = self.rig.stage, self.rig.clock
        self._check_travel(position)
        stage.set_velocity(min(velocity, stage.max_velocity))
        stage.move_to(position)
        deadline = clock.now() + timeout
        while stage.is_moving():
            self._check_abort()
            if clock.now() > deadline:
                raise DeviceTimeout(f"move to {position:.6g} m did not finish within "
                                    f"{timeout} s", device=stage.name)
            clock.sleep(0.05)

    def _find_contact(self, height: float) -> float:
        """The paper's initialisation (see protocols.plan.ContactSearch): approach at
        ``rate · height`` until the force exceeds the threshold, indent, dwell, return to the
        start; ``cycles`` times; then let the packing relax. Each approach's contact is the
        zero of a power law k (z − z_c)^a fitted to the approach force between the noise
        floor and the threshold (a threshold crossing alone lies late by the whole soft
        onset of a granular packing); the contact is the median over cycles."""
        from .plan import ContactSearch

        search = getattr(self.protocol, "contact", None) or ContactSearch()
        stage, clock = self.rig.stage, self.rig.clock
        start = self.start_position
        assert start is not None, "the contact search starts from the start position"
        found = []
        for cycle in range(search.cycles):
            z_c = self._approach(search.rate * height, search.threshold, search.max_travel)
            found.append(z_c)
            self._emit("contact", cycle=cycle, position=z_c)
            lo, hi = stage.travel_limits
            self._move_and_wait(min(hi, z_c + search.indent), search.rate * height)
            clock.sleep(search.dwell)
            self._move_and_wait(start, search.rate * height)
        clock.sleep(search.relax)
        self.contact_search = {"positions": found, "settings": search.__dict__}
        return float(np.median(found))

    def _approach(self, velocity: float, threshold: float, max_travel: float) -> float:
        stage, force = self.rig.stage, self.rig.force
        lo, hi = stage.travel_limits
        stage.set_velocity(min(velocity, stage.max_velocity))
        target = min(hi, stage.position() + max_travel)
        self._check_travel(target)
        stage.move_to(target)
        z_all, f_all = [], []
        force.start()
        last = (self.rig.clock.now(), stage.position())
        try:
            while True:
                self._check_abort()
                block = force.read()
                now, z = self.rig.clock.now(), stage.position()
                z_all.append(np.interp(block.t, [last[0], now], [last[1], z]))
                f_all.append(block.values)
                last = (now, z)
                if float(np.mean(block.values)) > threshold:
                    stage.stop()
                    break
                if not stage.is_moving():
                    raise LimitTripped(f"no contact within {max_travel * 1e3:.1f} mm of "
                                       f"approach (force never above {threshold} N)")
        finally:
            force.stop()
        return contact_from_approach(np.concatenate(z_all), np.concatenate(f_all), threshold)

    # ---------------------------------------------------------------- stress control
    def _run_stress(self, columns) -> None:
        rig, pc, ss = self.rig, self.rig.pressure, self.rig.strain
        clock = rig.clock
        self.area = float(self.experiment.get("effective_area",
                                              rig.config.get("sim", {}).get("effective_area", 4e-6)))
        self.length = float(self.experiment.get("length",
                                                rig.config.get("sim", {}).get("length", 8e-3)))
        self.max_pressure = self._limit("max_pressure", pc.limits[1])
        self.max_strain = self._limit("max_strain", math.inf)
        frame_rate = getattr(self.protocol, "frame_rate", None)
        if frame_rate and hasattr(ss, "set_frame_rate"):
            ss.set_frame_rate(frame_rate)
        if self.live_model is not None:
            self.live_model.start("stress", {"length": self.length})
        pc.set_pressure(0.0)
        ss.start()
        self._t_origin = clock.now()
        self._next_progress = clock.now()
        self._polls_t, self._polls_p = [clock.now()], [pc.pressure()[1]]
        self._poll_period = 1.0 / pc.rate
        self._next_poll = clock.now() + self._poll_period
        self._pending, self._last_frame = [], None
        self._next_frame = clock.now() + 1.0 / ss.rate
        for index, step in enumerate(self.protocol.steps):
            self._segment_boundary(index, step, columns)
            t_start = clock.now()
            t_end = t_start + step.duration
            if step.kind == "step":
                self._set_pressure(step.end)
                continue
            if step.kind == "hold":
                self._set_pressure(step.end)
                program = lambda t, v=step.end: np.full_like(t, v)  # noqa: E731
            else:
                program = self._pressure_program(step, t_start)
            self._next_setpoint = -math.inf
            while clock.now() < t_end - 1e-9:
                self._stress_tick(columns, index, program, t_end,
                                  update_setpoint=step.kind != "hold")
            self._last_setpoint = step.end

    def _stress_tick(self, columns, index, program, t_end, *, update_setpoint) -> None:
        """One wait of the stress loop: send the setpoint when ``SETPOINT_PERIOD`` has passed
        (if ``update_setpoint``), sleep until the next setpoint, reading or ``t_end``
        (rig time, s), read the pressure when due (and at ``t_end``), read frames when due."""
        clock = self.rig.clock
        self._check_abort()
        if update_setpoint and clock.now() >= self._next_setpoint - 1e-9:
            self._set_pressure(float(program(clock.now())))
            self._next_setpoint = clock.now() + SETPOINT_PERIOD
        wake = min(self._next_poll, t_end)
        clock.sleep_until(min(wake, self._next_setpoint) if update_setpoint else wake)
        now = clock.now()
        if now >= self._next_poll - 1e-9 or now >= t_end - 1e-9:
            self._poll_pressure(index, program)
            self._next_poll = now + self._poll_period
        if now >= self._next_frame:
            self._stress_frames(columns, index, program)

    def _pressure_program(self, step, t_start):
        """Setpoint (Pa) of a sine or ramp step as a function of rig time (scalar or array)."""
        if step.kind == "sine":
            return lambda t: step.start + step.amplitude * (
                1.0 - np.cos(2 * np.pi * step.frequency * (t - t_start)))
        sign = math.copysign(1.0, step.end - step.start)
        lo, hi = sorted((step.start, step.end))
        return lambda t: np.minimum(np.maximum(step.start + sign * step.rate * (t - t_start),
                                               lo), hi)

    def _set_pressure(self, p: float) -> None:
        if p > self.max_pressure:
            raise LimitTripped(f"pressure setpoint {p:.4g} Pa > limit {self.max_pressure:.4g} Pa")
        self.rig.pressure.set_pressure(p)
        self._last_setpoint = p

    def _poll_pressure(self, index: int, program) -> None:
        """One pressure reading: kept for interpolation (and, on the pressure clock, as a
        full-rate row pending the next frame), then checked against the limit at once."""
        t, p = self.rig.pressure.pressure()
        self._polls_t.append(self.rig.clock.now())
        self._polls_p.append(p)
        if len(self._polls_t) > 4096:
            del self._polls_t[:2048], self._polls_p[:2048]
        if self._pressure_clock:
            self._pending.append((t, p, float(program(t)), index))
        if p > self.max_pressure * 1.05 + 100.0:
            raise LimitTripped(f"pressure {p:.4g} Pa > limit {self.max_pressure:.4g} Pa")

    def _stress_frames(self, columns, index, program) -> None:
        self._check_abort()
        block = self.rig.strain.read()
        self._next_frame = float(block.t[-1]) + 1.0 / self.rig.strain.rate
        if self._pressure_clock:
            p_last = self._pressure_rows(columns, block)
        else:
            self._poll_pressure(index, program)
            p = self._interpolated_pressure(block.t)
            self._stress_rows(columns, block.t, program(block.t), p, block.values, index)
            p_last = p[-1]
        if float(block.values.max()) > self.max_strain:
            raise LimitTripped(f"strain {float(block.values.max()):.4g} > limit "
                               f"{self.max_strain:.4g}")
        self._progress(index, self.protocol.steps[index], p_last, block.values[-1])

    def _interpolated_pressure(self, t: np.ndarray) -> np.ndarray:
        """The pressure readings (Pa) interpolated at increasing times ``t`` (s): only the
        readings from the last one at or before ``t[0]`` on are handed to np.interp (the same
        numbers, without converting the whole list of recent readings on every frame)."""
        first = max(bisect.bisect_right(self._polls_t, float(t[0])) - 1, 0)
        return np.interp(t, self._polls_t[first:], self._polls_p[first:])

    def _pressure_rows(self, columns, frames: SampleBlock) -> float:
        """Record the pending pressure readings up to the last of ``frames``, each with the
        strain interpolated between the frames around it (readings before the run's first
        frame are dropped: no strain was measured yet). Returns the last pressure read (Pa)."""
        t_f, s_f = frames.t, frames.values
        if self._last_frame is not None:
            t_f, s_f = np.r_[self._last_frame[0], t_f], np.r_[self._last_frame[1], s_f]
        self._last_frame = (float(frames.t[-1]), float(frames.values[-1]))
        if not self._pending:
            return self._polls_p[-1]
        pend = np.array(self._pending)
        done = pend[:, 0] <= t_f[-1]
        self._pending = [r for r, d in zip(self._pending, done) if not d]
        take = pend[done & (pend[:, 0] >= t_f[0])]
        if take.shape[0]:
            self._stress_rows(columns, take[:, 0], take[:, 2], take[:, 1],
                              np.interp(take[:, 0], t_f, s_f), take[:, 3])
        return float(pend[-1, 1])

    def _stress_rows(self, columns, t, setpoint, p, strain, segment) -> None:
        """Build, model and record stress-control rows (arrays of one length; SI units)."""
        force = p * self.area
        # a hydraulic pressure cannot pull: readings below 0 are noise around a vented channel
        u = displacement_from_log_strain(strain, self.length)
        pred = self._predict(t, {"force": np.maximum(force, 0.0), "displacement": u,
                                 "strain": strain})
        rows = np.empty((t.shape[0], len(columns)))
        rows[:, 0], rows[:, 1], rows[:, 2] = t, setpoint, p
        rows[:, 3], rows[:, 4] = strain, force
        self._fill_model(rows, pred)
        rows[:, -1] = segment
        self._record(columns, rows)
        self.stats.add(strain, pred["model_strain"])

    # ---------------------------------------------------------------- live model
    def _predict(self, t: np.ndarray, measured: dict) -> dict:
        if self.live_model is None:
            return no_model_block(self.protocol.control, t.shape[0])
        return self.live_model.push(t, measured)

    def _fill_model(self, rows: np.ndarray, pred: dict) -> None:
        for name, _ in MODEL_COLUMNS[self.protocol.control]:
            rows[:, self._column_names.index(name)] = pred[name]

    # ---------------------------------------------------------------- safe state
    def _safe_state(self) -> list[SafeOutcome]:
        """Every device's ``make_safe`` (stage, pressure, then the sensors), each retried
        until a read-back confirms it or its budget is spent; then the force sensor's own block
        size is restored. Never raises."""
        self._emit("safe_state", phase="started")
        outcomes = []
        for role in ("stage", "pressure", "force", "strain"):
            if role in self.rig.devices:
                outcomes.append(self._make_safe(role))
        try:
            self._restore_block_size()
        except Exception:  # noqa: BLE001 - a sensor that cannot be configured stays as it is
            pass
        return outcomes

    def _make_safe(self, role: str) -> SafeOutcome:
        """``make_safe`` of one device, retried every ``SAFE_RETRY_PAUSE`` s of rig time for up
        to ``safe_state_timeout`` s (rig file [experiment], default 20 s) of both wall and rig
        time, whichever ends first; immediate once :meth:`stop_now` was called."""
        device = self.rig.devices[role]
        clock = self.rig.clock
        budget = float(self.experiment.get("safe_state_timeout", 20.0))
        wall_end, rig_end = time.monotonic() + budget, clock.now() + budget
        retract = self.start_position if role == "stage" else None
        outcome: SafeOutcome | None = None
        while True:
            attempt = device.make_safe(clock, immediate=self._immediate.is_set(),
                                       retract_to=retract)
            outcome = attempt if outcome is None else attempt.after(outcome)
            if outcome.completed or (time.monotonic() + SAFE_RETRY_PAUSE > wall_end
                                     or clock.now() + SAFE_RETRY_PAUSE > rig_end):
                return outcome
            clock.sleep(SAFE_RETRY_PAUSE)


def _safe_note(outcome: SafeOutcome) -> str:
    """One line for an incomplete safe state: device, the failure and what was read back."""
    rb = outcome.readback
    where = ", ".join(f"{k} {'unknown' if v is None else v}" for k, v in rb.items())
    return (f"{outcome.device} safe state incomplete after {outcome.attempts} attempt(s): "
            f"{outcome.error or 'read-back not safe'}" + (f" ({where})" if where else ""))


def contact_from_approach(z: np.ndarray, force: np.ndarray, threshold: float) -> float:
    """Contact position from an approach: fit F = k (z − z_c)^a to the samples between five
    noise σ (σ from the first quarter of the approach, before contact) and the threshold, and
    return z_c; falls back to the first threshold crossing when the fit fails."""
    from scipy.optimize import curve_fit

    crossing = float(z[np.argmax(force > threshold)]) if np.any(force > threshold) else float(z[-1])
    quarter = max(10, force.shape[0] // 4)
    sigma = float(np.std(force[:quarter])) or 1e-12
    floor = float(np.mean(force[:quarter]))
    sel = force > floor + 5 * sigma
    if sel.sum() < 10:
        return crossing
    zs, fs = z[sel], force[sel] - floor
    z_first = float(zs[0])
    span = max(crossing - z_first, 1e-6)

    def law(zz, logk, zc, a):
        return np.exp(logk) * np.clip(zz - zc, 0.0, None) ** a

    try:
        a0 = 2.0
        zc0 = z_first - span
        k0 = float(fs[-1]) / max(crossing - zc0, 1e-9) ** a0
        popt, _ = curve_fit(law, zs, fs, p0=[np.log(k0), zc0, a0],
                            bounds=([-np.inf, z_first - 20 * span, 0.5],
                                    [np.inf, z_first, 10.0]), maxfev=5000)
        return float(popt[1])
    except (RuntimeError, ValueError):
        return crossing


def run_protocol(rig, protocol, options: RunOptions | None = None) -> RunResult:
    """Convenience: ``Runner(rig, protocol, options).run()``."""
    return Runner(rig, protocol, options).run()


def dry_run(protocol, options: RunOptions | None = None, *, twin_factory) -> dict:
    """Run the protocol on the rig's simulated twin (virtual time, nothing recorded) and report
    predicted peak/min/final values, duration, and whether a limit would trip.

    ``twin_factory(seed)`` builds the twin (the rig composition layer provides it:
    ``rigs.twin_factory(rig)``)."""
    options = options or RunOptions()
    twin = twin_factory(options.seed)
    twin_options = RunOptions(out_dir=None, find_contact=False,
                              live_model=options.live_model, max_force=options.max_force,
                              max_strain=options.max_strain, max_pressure=options.max_pressure,
                              seed=options.seed, progress_interval=math.inf)
    result = Runner(twin, protocol, twin_options).run()
    twin.close()
    return {**result.summary, "status": result.status, "reason": result.reason,
            "limit_tripped": result.reason.startswith("limit tripped")}
