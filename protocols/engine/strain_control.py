"""Strain control: the stage moves the plate, the load cell is read and checked as it comes.

Set-up: the stage is referenced if needed and brought to the start position (plate above the
packing) with the force watched, the force sensor is tared there, contact is found (the
paper's contact search) or taken from the rig file, and the plate goes to the contact point.
Then every ramp is "set velocity, absolute move" (the C-863 has no wave generator) and every
hold waits.

The force is acquired without a break from the tare to the end, in chunks of ``TRIP_CHUNK`` s
(longer while the monitor's quiet time allows: the plate still, moving away, or the force far below
its limit; one block of ``CLOSE_CHUNK`` s once the force is close to it), and every chunk passes the
safety monitor before the engine goes on; the stage's position and status are read every
``STAGE_POLL`` s and checked too. A step ends at its planned time whatever the chunk length (the
next command goes out on time); the samples of its tail come in the next chunk, which the monitor
checks like every other, and the run reads the last step's tail before it ends. Each force sample
gets the measured stage position interpolated between the polls around it; rows are assembled by
column name, handed to the live model and recorded in batches of at least the sensor's configured
block size and about ``FLUSH_WALL`` s of wall time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.geometry import displacement_from_strain_3d, strain_from_displacement_3d
from drivers.interfaces import SampleBlock

from ..live import no_model_block
from ..plan import Step
from .contact import find_contact
from .limits import STAGE_POLL
from .safety import frozen_reading_check, reads_in_run
from .stage_watch import StageWatch

if TYPE_CHECKING:
    from .runner import Runner

__all__ = ["StrainControl"]

#: s: while the stage still moves after a ramp's planned end (acceleration phases), the
#: engine looks again this often
SETTLE_POLL = 0.01
#: wall s of rows gathered before they are recorded, modelled and shown (at real time one
#: recording block is longer; a fast virtual clock gathers more rig time, at most FLUSH_MAX s)
FLUSH_WALL = 0.1
FLUSH_MAX = 10.0


@dataclass(frozen=True)
class _StepRecord:
    """A step as it ran: from rig time ``t0``, setpoints of ``step`` (or ``hold`` when
    paused) tagged with data ``segment``."""

    t0: float
    segment: int
    step: Step | None
    hold: float = 0.0

    def setpoint(self, t: np.ndarray) -> np.ndarray:
        step = self.step
        if step is None:
            return np.full_like(t, self.hold)
        if step.kind == "ramp":
            sign = math.copysign(1.0, step.end - step.start)
            lo, hi = sorted((step.start, step.end))
            return np.minimum(np.maximum(step.start + sign * step.rate * (t - self.t0), lo), hi)
        return np.full_like(t, step.end)


class StrainControl:
    """One strain-controlled run on ``engine``'s rig (see the module docstring)."""

    def __init__(self, engine: Runner) -> None:
        self.engine = engine
        self.stage = engine.rig.stage
        self.force = engine.rig.force
        self.clock = engine.rig.clock
        height = engine.protocol.height
        if height is None:
            raise ValueError(f"protocol {engine.protocol.name!r} has no packing height: a "
                             f"strain-controlled run needs it")
        self.height = float(height)
        self.contact: float | None = None
        self.start_position: float | None = None
        self.watch = StageWatch(engine.rig, engine.monitor, engine.limits,
                                check_abort=engine.check_abort, on_poll=self._assemble)
        self._steps: list[_StepRecord] = []
        self._batch: list[dict[str, np.ndarray]] = []
        self._batch_n = 0

    # the watched motion, for the contact search
    def read_chunk(self) -> SampleBlock:
        return self.watch.read_chunk()

    def command_move(self, target: float, velocity: float) -> None:
        self.watch.command_move(target, velocity)

    def move_and_wait(self, position: float, velocity: float) -> None:
        self.watch.move_and_wait(position, velocity)

    def acquire_until(self, t_end: float) -> None:
        self.watch.acquire_until(t_end)

    def stop_stage(self) -> None:
        self.watch.stop_stage()

    # ------------------------------------------------------------------ the run
    def run(self) -> None:
        e, watch = self.engine, self.watch
        if not self.stage.referenced:
            e.setup("referencing the stage")
            self.stage.reference()
        start = e.rig.experiment.start_position
        start = self.stage.position() if start is None else float(start)
        e.check_travel(start)        # before it becomes where the safe state retracts to
        self.start_position = e.start_position = start
        watch.start()
        e.setup("moving to the start position")
        watch.move_and_wait(start, self.stage.max_velocity * 0.5)
        watch.stop()
        e.setup("taring the force sensor")
        self.force.tare(duration=float(e.rig.experiment.tare_duration))
        samples = self.force.tare_samples
        frozen = None if samples is None else frozen_reading_check(
            "force", self.force.name, samples, self.clock.now(),
            reads_in_run(e.protocol.duration, self.force.rate))
        if frozen is not None:
            e.monitor.add(frozen)
        watch.start()
        known = e.rig.experiment.contact_position
        if e.options.find_contact or known is None:
            e.setup("contact search (approach, indent, relax)")
            self.contact, e.contact_search = find_contact(self, self.height)
        else:
            self.contact = float(known)
        e.contact_position = self.contact
        e.check_plan_travel(self.contact)
        e.setup("moving to the contact point")
        watch.move_and_wait(self.contact, float(e.rig.experiment.approach_velocity))
        watch.contact, watch.height = self.contact, self.height
        if e.live_model is not None:
            e.live_model.start("strain", {"height": self.height,
                                          "interpolation_span": STAGE_POLL})
        self._protocol()

    def _protocol(self) -> None:
        e, clock, watch = self.engine, self.clock, self.watch
        e.t_origin = clock.now()
        contact = self.contact
        assert contact is not None
        for index, step in enumerate(e.protocol.steps):
            self._boundary(index, step)
            t_start = clock.now()
            self._steps.append(_StepRecord(t_start, index, step))
            if step.kind == "ramp":
                watch.command_move(contact + step.end * self.height, step.rate * self.height)
                watch.acquire_until(t_start + step.duration)
                while self.stage.is_moving():   # the acceleration phases add a few ms
                    watch.acquire_until(clock.now() + SETTLE_POLL)
                watch.poll()                      # the corner: positions are interpolated
            else:
                watch.acquire_until(t_start + step.duration)
        watch.read_to(clock.now())        # the last step's tail: read and checked

    def _boundary(self, index: int, step: Step) -> None:
        """Pause here if asked (the force keeps being read and checked), then announce the
        step."""
        e = self.engine
        if e.pause_requested:
            e.emit_paused(step.name)
            hold = self._steps[-1].setpoint(np.array([self.clock.now()]))[0] \
                if self._steps else 0.0
            self._steps.append(_StepRecord(self.clock.now(), index, None, float(hold)))
            while e.pause_requested:
                e.check_abort()
                self.watch.read_chunk()
            e.emit_resumed(step.name)
        e.check_abort()
        e.emit_segment(index, step)

    def finish(self, drain: bool = True) -> None:
        """At the end, whatever ended the run: what was acquired is read (with ``drain``),
        checked and recorded. Never raises."""
        self.watch.finish(drain)
        try:
            self._flush_batch()
        except Exception:  # noqa: BLE001 - the rows that could be recorded are
            pass

    def restore_block_size(self) -> None:
        self.watch.restore_block_size()

    # ------------------------------------------------------------------ rows
    def _assemble(self, final: bool = False) -> None:
        """The pending chunks whose samples the polls cover, as protocol rows (set-up samples
        before the protocol start are checked, not recorded) — once they span a flush
        (:meth:`_flush_span`), or at once when ``final``."""
        watch = self.watch
        if not watch.pending or not watch.polls:
            return
        if not final and float(watch.pending[-1].t[-1]) - float(watch.pending[0].t[0]) < \
                self._flush_span():
            return
        t_poll = watch.polls[-1][0]
        take = [c for c in watch.pending if float(c.t[-1]) <= t_poll + 1e-12]
        if not take:
            return
        del watch.pending[:len(take)]
        t0 = self.engine.t_origin
        if t0 is None:
            del watch.polls[:-1]
            return
        t = np.concatenate([c.t for c in take]) if len(take) > 1 else take[0].t
        keep = t >= t0
        if not keep.any():
            del watch.polls[:-1]
            return
        values = np.concatenate([c.values for c in take]) if len(take) > 1 else take[0].values
        raw = np.concatenate([c.raw for c in take]) if len(take) > 1 else take[0].raw
        if not keep.all():
            t, values, raw = t[keep], values[keep], raw[keep]
        poll_t, poll_x = zip(*watch.polls)
        position = np.interp(t, poll_t, poll_x)
        del watch.polls[:-1]
        setpoint, segment = self._setpoints(t)
        self._batch.append({"time": t, "setpoint_strain": setpoint, "position": position,
                            "force": values, "force_raw": raw, "segment": segment})
        self._batch_n += t.shape[0]
        if self._batch_n >= self.watch.block_size:
            self._flush_batch()

    def _flush_span(self) -> float:
        """Rig s of rows gathered before they are recorded, modelled and shown: about
        :data:`FLUSH_WALL` of wall time (one recording block at real time; more when a
        virtual clock runs faster), at most :data:`FLUSH_MAX`."""
        return min(FLUSH_MAX, FLUSH_WALL * self.clock.speed)

    def _setpoints(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Setpoint strain and data segment of each sample: those of the step in force at
        the sample's time."""
        steps = self._steps
        if not steps:
            return np.zeros_like(t), np.zeros_like(t)
        starts = np.array([s.t0 for s in steps])
        which = np.maximum(np.searchsorted(starts, t, side="right") - 1, 0)
        first, last = int(which[0]), int(which[-1])
        if first == last:
            rec = steps[first]
            return rec.setpoint(t), np.full_like(t, float(rec.segment))
        sp = np.empty_like(t)
        seg = np.empty_like(t)
        for i in range(first, last + 1):
            mask = which == i
            if mask.any():
                sp[mask] = steps[i].setpoint(t[mask])
                seg[mask] = steps[i].segment
        return sp, seg

    def _flush_batch(self) -> None:
        if not self._batch:
            return
        parts, self._batch, self._batch_n = self._batch, [], 0
        cols = {k: np.concatenate([p[k] for p in parts]) if len(parts) > 1 else parts[0][k]
                for k in parts[0]}
        e = self.engine
        assert self.contact is not None, "rows are recorded only once the contact is known"
        t = cols["time"]
        u = cols["position"] - self.contact
        model = (no_model_block("strain", t.shape[0]) if e.live_model is None else
                 e.live_model.push(t, {"displacement": np.maximum(u, 0.0),
                                       "force": cols["force"]}))
        strain = strain_from_displacement_3d(u, self.height)
        setpoint = self.contact + displacement_from_strain_3d(cols["setpoint_strain"],
                                                              self.height)
        rows = e.recording.rows(t.shape[0], {
            **cols, "setpoint_position": setpoint, "strain": strain, **model})
        e.recording.record(rows)
        e.progress(int(cols["segment"][-1]), float(cols["force"][-1]), float(strain[-1]))
