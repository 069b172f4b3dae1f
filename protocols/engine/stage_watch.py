"""Watching a stage while it moves: the force read in chunks and checked as it comes, the
controller's status and the position read every ``STAGE_POLL`` s and checked, every move
told to the monitor. Shared by strain-controlled runs (:mod:`.strain_control`) and manual
moves (:mod:`.manual`): one way to move the plate, under one safety monitor.

A trip stops the stage at once — or at the predicted crossing of the force limit — and
raises :class:`~protocols.engine.safety.LimitTripped`.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from core.geometry import strain_from_displacement_3d
from drivers.errors import DeviceError, DeviceTimeout
from drivers.interfaces import ForceSensor, SampleBlock, Stage
from drivers.limits import SafetyLimits
from drivers.rig import Rig

from .limits import STAGE_POLL, chunk_samples, travel_window
from .result import Trip
from .safety import CommandedMotion, LimitTripped, Reading, SafetyMonitor

__all__ = ["StageWatch", "MOVE_TIMEOUT"]

#: s: the longest a watched move may take before it counts as stuck
MOVE_TIMEOUT = 600.0


class StageWatch:
    """The stage of ``rig`` (and its force sensor, when it has one) under ``monitor``.

    Args:
        rig: the connected rig.
        monitor: the safety monitor that checks every reading.
        limits: the limits in force (the travel window of every move).
        check_abort: raises to end what is going on (the engine's abort); called between
            readings.
        on_poll: called after every stage poll with ``final=False``, and with ``final=True``
            when the watch stops (the strain controller turns the chunks read so far into
            rows there).
    """

    def __init__(self, rig: Rig, monitor: SafetyMonitor, limits: SafetyLimits, *,
                 check_abort: Callable[[], None] = lambda: None,
                 on_poll: Callable[[bool], None] = lambda final: None) -> None:
        self.stage: Stage = rig.stage
        self.force: ForceSensor | None = rig.force if "force" in rig.devices else None
        self.clock = rig.clock
        self.monitor = monitor
        self.window = travel_window(rig, limits)
        self._check_abort = check_abort
        self._on_poll = on_poll
        self.block_size = self.force.block_size if self.force is not None else 1
        self.chunk_size = 1 if self.force is None else chunk_samples(self.force)
        self._restore_size: int | None = None
        self.acquiring = False
        self.last_t = -math.inf              # the newest force sample read
        self.pending: list[SampleBlock] = []  # force chunks read, not yet made rows
        self.polls: list[tuple[float, float]] = []   # (rig time, measured position)
        self._next_poll = -math.inf
        self.target: float | None = None     # the last commanded position
        self.motion_end = -math.inf          # when the last commanded move should arrive
        self.contact: float | None = None    # with ``height``: strains are checked too
        self.height = 1.0

    # ------------------------------------------------------------------ motion
    def check_target(self, target: float) -> None:
        """LimitTripped when ``target`` (m) lies outside the travel window."""
        lo, hi = self.window
        if not (math.isfinite(target) and lo <= target <= hi):
            raise LimitTripped(Trip("travel", "position",
                                    f"target position {target * 1e3:.6g} mm outside the "
                                    f"travel window [{lo * 1e3:.6g}, {hi * 1e3:.6g}] mm",
                                    self.clock.now(), value=target))

    def command_move(self, target: float, velocity: float) -> None:
        """Send the stage to ``target`` (m) at ``velocity`` (m/s, capped at the maximum),
        after checking it against the travel window and the controller's health (a fault
        latched since the last poll is never hidden by the refusal of this move)."""
        self.check_target(target)
        self.poll()
        v = min(velocity, self.stage.max_velocity)
        x0 = self.polls[-1][1] if self.target is None else self.target
        self.stage.set_velocity(v)
        self.stage.move_to(target)
        self.target = target
        motion = CommandedMotion(self.clock.now(), x0, target, v)
        self.motion_end = motion.end
        self.monitor.commanded(motion)

    def move_and_wait(self, position: float, velocity: float,
                      timeout: float = MOVE_TIMEOUT) -> None:
        """A move with everything watched until the stage is still; DeviceTimeout after
        ``timeout`` s."""
        self.command_move(position, velocity)
        deadline = self.clock.now() + timeout
        while True:
            self._check_abort()
            # long chunks while it moves, one at a time once it should have arrived: the
            # end of the move is seen within a block of CLOSE_CHUNK s
            self.wait_a_little(until=self.motion_end)
            if not self.stage.is_moving():
                break
            if self.clock.now() > deadline:
                raise DeviceTimeout(f"move to {position:.6g} m did not finish within "
                                    f"{timeout} s", device=self.stage.name)
        self.poll()

    def wait_a_little(self, until: float = math.inf) -> None:
        """One chunk of force, not past ``until`` (rig time, s) by more than one block (or,
        without a force sensor, one stage poll period)."""
        if self.acquiring:
            self.read_chunk(until=until)
        else:
            self.clock.sleep(STAGE_POLL)
            self.poll()

    def stop_stage(self) -> None:
        """Stop the stage at once (a refused stop is left to the safe state's retries); the
        next move starts from where it stopped."""
        self.monitor.commanded(None)
        self.target = None
        try:
            self.stage.stop()
        except DeviceError:
            pass

    # ------------------------------------------------------------------ acquisition
    def start(self) -> None:
        """Start reading the force in chunks (when there is a force sensor) and watching."""
        force = self.force
        now = self.clock.now()
        quantities = ["position", "stage"]
        if force is not None:
            if self.chunk_size != force.block_size:
                if self._restore_size is None:
                    self._restore_size = force.block_size
                force.configure(rate=force.rate, block_size=self.chunk_size,
                                v_range=force.v_range, calibration=force.calibration,
                                offset=force.offset)
            force.start()
            self.acquiring = True
            quantities.append("force")
        self.last_t = now
        self.pending.clear()
        self.polls = []
        self._next_poll = -math.inf
        self.monitor.watch(quantities, now)
        self.poll()

    def stop(self) -> None:
        """Read what was acquired up to now, stop watching and stop the force acquisition."""
        self.read_to(self.clock.now())
        self._on_poll(True)
        self.monitor.unwatch(("force", "position", "stage"), self.clock.now())
        if self.force is not None and self.acquiring:
            self.force.stop()
        self.acquiring = False

    def restore_block_size(self) -> None:
        """Give the force sensor back its configured block size (the sensor stopped)."""
        size, self._restore_size = self._restore_size, None
        f = self.force
        if size is not None and f is not None:
            f.configure(rate=f.rate, block_size=size, v_range=f.v_range,
                        calibration=f.calibration, offset=f.offset)

    def read_chunk(self, until: float = math.inf) -> SampleBlock:
        """The next chunk of force: read, checked, kept in ``pending``; the stage polled
        when due. A chunk is as many blocks (of ``CLOSE_CHUNK`` s) as the monitor's quiet time
        allows — ``TRIP_CHUNK`` s as a rule, one block once the force is close to its limit —
        never past the next stage poll or ``until`` (rig time, s) by more than one block. A
        trip stops the stage (at the predicted crossing when it is one) and raises
        LimitTripped."""
        assert self.force is not None
        period = self.chunk_size / self.force.rate
        room = min(self.monitor.quiet_time(), self._next_poll - self.last_t,
                   until - self.last_t)
        blocks = max(1, int(room / period + 1e-9)) if room < math.inf else 1
        chunk = self.force.read(blocks=blocks)
        self.last_t = float(chunk.t[-1])
        trip = self.monitor.observe(Reading("force", chunk.t, chunk.values,
                                            clipped=self.force.clipped(chunk),
                                            sensor=self.force.name))
        self.pending.append(chunk)
        if self.clock.now() >= self._next_poll - 1e-9:
            self.poll()            # due before any wait: the stage is watched to the stop
        if trip is not None:
            if trip.at is not None and trip.at > self.clock.now():
                self.clock.sleep_until(trip.at)
            self.stop_stage()
            raise LimitTripped(trip)
        return chunk

    def poll(self) -> None:
        """The controller's status, then the position: checked (a fault first: it is the
        cause of what the position shows) and kept in ``polls``."""
        health = self.stage.health()
        t = self.clock.now()
        self._raise_on(self.monitor.observe(Reading("stage", np.array([t]), np.zeros(1),
                                                    health=health, sensor=self.stage.name)))
        x = self.stage.position()
        t = self.clock.now()
        self.polls.append((t, x))
        self._next_poll = t + STAGE_POLL
        self._raise_on(self.monitor.observe(Reading("position", np.array([t]), np.array([x]),
                                                    sensor=self.stage.name)))
        if self.contact is not None:
            self._raise_on(self.monitor.observe(Reading(
                "strain", np.array([t]),
                np.array([strain_from_displacement_3d(x - self.contact, self.height)]))))
        self._on_poll(False)

    def _raise_on(self, trip: Trip | None) -> None:
        if trip is not None:
            self.stop_stage()
            raise LimitTripped(trip)

    def acquire_until(self, t_end: float) -> None:
        """Read every chunk that completes by ``t_end`` (rig time, s), then wait until
        ``t_end`` exactly, so the next command goes out on time."""
        if self.force is None:
            while self.clock.now() + STAGE_POLL <= t_end:
                self._check_abort()
                self.clock.sleep(STAGE_POLL)
                self.poll()
        else:
            period = self.chunk_size / self.force.rate
            while self.last_t + period <= t_end + 1e-9:
                self._check_abort()
                self.read_chunk(until=t_end)
        self._check_abort()
        self.clock.sleep_until(t_end)

    def read_to(self, t: float) -> None:
        """Read chunks until every sample taken by rig time ``t`` has been read (and checked)."""
        if self.force is None:
            return
        period = 1.0 / self.force.rate
        while self.acquiring and self.last_t + period <= t + 1e-9:
            self.read_chunk(until=t)

    def finish(self, drain: bool = True) -> None:
        """Whatever ended the watch: with ``drain``, read what was acquired up to now
        (checked; a later trip is moot); make the last rows; stop watching. Never raises."""
        if not self.acquiring:
            return
        for step in (lambda: self.read_to(self.clock.now()), self.poll) if drain else ():
            try:
                step()
            except (LimitTripped, DeviceError, ValueError):
                pass      # a trip after the end is moot; what failed to read shows as a gap
        try:
            self._on_poll(True)
        except Exception:  # noqa: BLE001 - what could be recorded is; the status follows
            pass
        self.monitor.unwatch(("force", "position", "stage"), self.clock.now())
        self.acquiring = False
