"""Stress control: the pressure controller imposes the load, the strain sensor reads the packing.

Pressure steps are single setpoints, sines and ramps setpoint updates every
``SETPOINT_PERIOD`` s (the LineUP's 50 Hz refresh); the pressure is read ``rate`` times a
second (the controller's ``rate``) and strain frames as they come. Every reading passes the
safety monitor before the engine goes on. Before the protocol, the channel is read for
``NOISE_TIME`` s at 0 Pa: its noise tells a frozen reading from a live one; the strain
sensor's noise is taken from its first ``NOISE_FRAMES`` frames of the run.

Rows are the camera's frames (the pressure interpolated between its readings), or, when the
pressure is recorded at a ``record_rate`` (:mod:`rundata.oversample`), the pressure readings
themselves (the strain interpolated between the frames around them; readings before the
first or after the last frame of the run have no measured strain and are not recorded).
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from core.geometry import displacement_from_log_strain
from drivers.interfaces import SampleBlock

from ..live import no_model_block
from ..plan import Step
from .result import Trip
from .safety import LimitTripped, Reading, frozen_reading_check, reads_in_run

if TYPE_CHECKING:
    from drivers.rig import Rig

    from ..plan import Protocol
    from .runner import Runner

__all__ = ["StressControl", "SETPOINT_PERIOD", "prepare_strain_sensor"]

SETPOINT_PERIOD = 0.02  # s: pressure setpoint updates at 50 Hz (LineUP refresh)
NOISE_TIME = 0.5        # s of pressure readings at 0 Pa before the protocol (their noise)
NOISE_FRAMES = 20       # the run's first strain frames: their noise (frozen-reading check)

Program = Callable[[np.ndarray], np.ndarray]


def _constant(value: float) -> Program:
    """The setpoint program of a hold at ``value`` (Pa)."""
    return lambda t: np.full_like(t, value)


def prepare_strain_sensor(protocol: Protocol, rig: Rig) -> None:
    """Give the strain sensor the protocol's frame rate (when it has one and the camera is
    run by softrig), before the safety monitor learns the sensor's rate."""
    frame_rate = getattr(protocol, "frame_rate", None)
    if frame_rate:
        rig.strain.set_frame_rate(float(frame_rate))


class StressControl:
    """One stress-controlled run on ``engine``'s rig (see the module docstring)."""

    def __init__(self, engine: Runner, pressure_clock: bool) -> None:
        self.engine = engine
        self.pc = engine.rig.pressure
        self.ss = engine.rig.strain
        self.clock = engine.rig.clock
        self.monitor = engine.monitor
        self.limits = engine.limits
        self.area, self.length = engine.rig.settings.stress_geometry()
        self.max_pressure = (self.pc.limits[1] if self.limits.max_pressure is None
                             else float(self.limits.max_pressure))
        self.pressure_clock = pressure_clock
        self._polls_t: list[float] = []
        self._polls_p: list[float] = []
        self._poll_period = 1.0 / self.pc.rate
        self._next_poll = 0.0
        self._next_frame = 0.0
        self._next_setpoint = -math.inf
        self._pending: list[tuple[float, float, float, int]] = []  # (t, p, setpoint, step)
        self._last_frame: tuple[float, float] | None = None        # (t, strain)
        self._last_setpoint = 0.0
        self._watching = False
        #: the first strain frames of the run, until they arm the frozen-reading check
        self._strain_noise: list[np.ndarray] | None = []

    # ------------------------------------------------------------------ the run
    def run(self) -> None:
        e, pc, ss, clock = self.engine, self.pc, self.ss, self.clock
        if e.live_model is not None:
            e.live_model.start("stress", {"length": self.length,
                                          "interpolation_span": self._poll_period})
        pc.set_pressure(0.0)
        self._learn_noise()
        ss.start()
        e.t_origin = clock.now()
        self.monitor.watch(("pressure", "strain"), e.t_origin)
        self._watching = True
        self._polls_t, self._polls_p = [], []
        # the first frame is due one period on: a trip on the first reading must not make
        # the end of the run wait for a frame before it reads what is due and vents
        self._next_frame = clock.now() + 1.0 / ss.rate
        self._poll_pressure(0, _constant(0.0))
        self._next_poll = clock.now() + self._poll_period
        for index, step in enumerate(e.protocol.steps):
            self._boundary(index, step)
            t_start = clock.now()
            t_end = t_start + step.duration
            if step.kind == "step":
                self._set_pressure(step.end)
                continue
            if step.kind == "hold":
                self._set_pressure(step.end)
                program = _constant(step.end)
            else:
                program = self._pressure_program(step, t_start)
            self._next_setpoint = -math.inf
            while clock.now() < t_end - 1e-9:
                self._tick(index, program, t_end, update_setpoint=step.kind != "hold")
            self._last_setpoint = step.end
        self._last_frame_of_run(len(e.protocol.steps) - 1)

    def _last_frame_of_run(self, index: int) -> None:
        """Read the frame that covers the last step's tail (the next one due, at or after
        the protocol's end), the pressure read and checked while waiting for it as
        everywhere else (a bare wait would leave up to a frame period unchecked)."""
        due = self._next_frame
        while self.clock.now() < due - 1e-9:
            self._tick(index, self._hold_program(), due, update_setpoint=False)
        if self._next_frame <= due:           # the ticks did not read it already
            self._read_frames(index, self._hold_program())

    def _learn_noise(self) -> None:
        """Read the channel at 0 Pa for :data:`NOISE_TIME` s; a frozen-reading check follows
        from their noise (none for a channel whose readings do not move)."""
        readings = []
        end = self.clock.now() + NOISE_TIME
        while self.clock.now() < end:
            self.clock.sleep(self._poll_period)
            readings.append(self.pc.pressure()[1])
        frozen = frozen_reading_check("pressure", self.pc.name, np.array(readings),
                                      self.clock.now(),
                                      reads_in_run(self.engine.protocol.duration, self.pc.rate))
        if frozen is not None:
            self.monitor.add(frozen)

    def _boundary(self, index: int, step: Step) -> None:
        e = self.engine
        if e.pause_requested:
            e.emit_paused(step.name)
            while e.pause_requested:
                e.check_abort()
                self._tick(index, self._hold_program(), self.clock.now() + self._poll_period,
                           update_setpoint=False)
            e.emit_resumed(step.name)
        e.check_abort()
        e.emit_segment(index, step)

    def _hold_program(self) -> Program:
        return _constant(self._last_setpoint)

    def _tick(self, index: int, program: Program, t_end: float, *,
              update_setpoint: bool) -> None:
        """One wait of the stress loop: send the setpoint when ``SETPOINT_PERIOD`` has passed
        (if ``update_setpoint``), sleep until the next setpoint, reading or ``t_end`` (rig
        time, s), read the pressure when due (and at ``t_end``), read frames when due."""
        clock = self.clock
        self.engine.check_abort()
        if update_setpoint and clock.now() >= self._next_setpoint - 1e-9:
            self._set_pressure(float(program(np.array(clock.now()))))
            self._next_setpoint = clock.now() + SETPOINT_PERIOD
        wake = min(self._next_poll, t_end)
        clock.sleep_until(min(wake, self._next_setpoint) if update_setpoint else wake)
        now = clock.now()
        if now >= self._next_poll - 1e-9 or now >= t_end - 1e-9:
            self._poll_pressure(index, program)
            self._next_poll = now + self._poll_period
        if now >= self._next_frame:
            self._read_frames(index, program)

    def _pressure_program(self, step: Step, t_start: float) -> Program:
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
            raise LimitTripped(Trip("max_pressure", "pressure",
                                    f"pressure setpoint {p:.4g} Pa > limit "
                                    f"{self.max_pressure:.4g} Pa ([limits] max_pressure)",
                                    self.clock.now(), value=p, limit=self.max_pressure))
        self.pc.set_pressure(p)
        self._last_setpoint = p

    # ------------------------------------------------------------------ readings
    def _poll_pressure(self, index: int, program: Program) -> None:
        """One pressure reading: checked at once, kept for interpolation (and, on the
        pressure clock, as a full-rate row pending the next frame)."""
        t, p = self.pc.pressure()
        now = self.clock.now()
        trip = self.monitor.observe(Reading("pressure", np.array([now]), np.array([p]),
                                            sensor=self.pc.name))
        self._polls_t.append(now)
        self._polls_p.append(p)
        if len(self._polls_t) > 4096:
            del self._polls_t[:2048], self._polls_p[:2048]
        if self.pressure_clock:
            self._pending.append((t, p, float(program(np.array(t))), index))
        if trip is not None:
            raise LimitTripped(trip)

    def _read_frames(self, index: int, program: Program) -> None:
        block = self.ss.read()
        trip = self.monitor.observe(Reading("strain", block.t, block.values,
                                            sensor=self.ss.name))
        self._next_frame = float(block.t[-1]) + 1.0 / self.ss.rate
        if self.pressure_clock:
            p_last = self._pressure_rows(block)
        else:
            self._poll_pressure(index, program)
            p = self._interpolated_pressure(block.t)
            self._rows(block.t, program(block.t), p, block.values,
                       np.full(block.t.shape[0], float(index)))
            p_last = float(p[-1])
        if trip is not None:
            raise LimitTripped(trip)
        if self._strain_noise is not None:
            self._learn_strain_noise(block)
        self.engine.progress(index, p_last, float(block.values[-1]))

    def _learn_strain_noise(self, frames: SampleBlock) -> None:
        """Keep the run's first :data:`NOISE_FRAMES` finite frames (isolated bad ones may be
        tolerated); their noise arms the strain sensor's frozen-reading check (the camera
        runs only from the protocol's start)."""
        assert self._strain_noise is not None
        self._strain_noise.append(frames.values[np.isfinite(frames.values)])
        samples = np.concatenate(self._strain_noise)
        if samples.shape[0] < NOISE_FRAMES:
            return
        self._strain_noise = None
        frozen = frozen_reading_check("strain", self.ss.name, samples, float(frames.t[-1]),
                                      reads_in_run(self.engine.protocol.duration, self.ss.rate))
        if frozen is not None:
            self.monitor.add(frozen)

    def _interpolated_pressure(self, t: np.ndarray) -> np.ndarray:
        """The pressure readings (Pa) interpolated at increasing times ``t`` (s): only the
        readings from the last one at or before ``t[0]`` on are handed to np.interp."""
        first = max(bisect.bisect_right(self._polls_t, float(t[0])) - 1, 0)
        return np.interp(t, self._polls_t[first:], self._polls_p[first:])

    def _pressure_rows(self, frames: SampleBlock) -> float:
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
        strain = np.interp(take[:, 0], t_f, s_f)
        model = None
        if self.engine.live_model is not None:
            model = self._model_with_frames(take[:, 0], take[:, 1], strain, frames)
        if take.shape[0]:
            self._rows(take[:, 0], take[:, 2], take[:, 1], strain, take[:, 3], model)
        return float(pend[-1, 1])

    def _model_with_frames(self, t: np.ndarray, p: np.ndarray, strain: np.ndarray,
                           frames: SampleBlock) -> dict[str, np.ndarray]:
        """The live model on pressure-clock rows (times ``t`` s, pressures ``p`` Pa, the
        strain interpolated between frames) and on the camera's ``frames`` together, in time
        order: only the frames — the strain as measured — are scored against the band (an
        interpolated strain has no noise of its own to score it by); the rows are predicted.
        Returns the model columns of the rows, shape (len(t),) each."""
        n = t.shape[0]
        t_all, where = np.unique(np.r_[t, frames.t], return_inverse=True)
        p_all, s_all = np.empty(t_all.shape[0]), np.empty(t_all.shape[0])
        p_all[where[n:]] = self._interpolated_pressure(frames.t)
        p_all[where[:n]] = p                     # a reading at a frame's time is the reading
        s_all[where[:n]] = strain
        s_all[where[n:]] = frames.values
        measurement = np.zeros(t_all.shape[0], dtype=bool)
        measurement[where[n:]] = True
        model = self._model_block(t_all, p_all, s_all, measurement)
        return {name: values[where[:n]] for name, values in model.items()}

    def _model_block(self, t: np.ndarray, p: np.ndarray, strain: np.ndarray,
                     measurement: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The live model's columns for samples at times ``t`` (s) with pressure ``p`` (Pa)
        and ``strain``; ``measurement`` marks the samples whose strain was measured (None:
        all). NaN columns without a live model."""
        e = self.engine
        if e.live_model is None:
            return no_model_block("stress", t.shape[0])
        # a hydraulic pressure cannot pull: readings below 0 are noise around a vent
        measured = {"force": np.maximum(p * self.area, 0.0),
                    "displacement": displacement_from_log_strain(strain, self.length),
                    "strain": strain}
        if measurement is not None:
            measured["measurement"] = measurement
        return e.live_model.push(t, measured)

    def _rows(self, t: np.ndarray, setpoint: np.ndarray, p: np.ndarray, strain: np.ndarray,
              segment: np.ndarray, model: dict[str, np.ndarray] | None = None) -> None:
        """Record stress-control rows (arrays of one length; SI units) with the live model's
        columns ``model`` (None: the live model is asked for them)."""
        e = self.engine
        if model is None:
            model = self._model_block(t, p, strain)
        e.recording.record(e.recording.rows(t.shape[0], {
            "time": t, "setpoint_pressure": setpoint, "pressure": p, "strain": strain,
            "force": p * self.area, "segment": segment, **model}))

    def finish(self, drain: bool = True) -> None:
        """At the end, whatever ended it: with ``drain``, read the frames and the pressure up
        to now (checked; a later trip is moot); then stop watching. Never raises."""
        if not self._watching:
            return
        self._watching = False
        index = max(len(self.engine.protocol.steps) - 1, 0)
        if drain:
            try:
                if self.clock.now() >= self._next_frame:
                    self._read_frames(index, self._hold_program())
                self._poll_pressure(index, self._hold_program())
            except Exception:  # noqa: BLE001 - what could not be read shows as a gap
                pass
        self.monitor.unwatch(("pressure", "strain"), self.clock.now())
