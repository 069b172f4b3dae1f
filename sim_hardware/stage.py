"""Simulated C-863 + M-451 stage: trapezoidal motion on the rig clock, travel and velocity
limits, referencing, position readback with resolution and noise, controller-like errors.

Faults (:mod:`sim_hardware.faults`) act like on the controller: a disconnect or unplug leaves
the motion in progress going on (nobody can stop it). A motion error, a limit switch or a servo
drop happens at its rig time whatever the host does: the axis stops there, and only the
controller's status says so (:meth:`SimStage.health`, the first fault kept until a move,
reference or recovery); after a fault or a servo drop moves are refused until
:meth:`SimStage.recover`. The true path keeps the last :data:`HISTORY` s (the truth the other
simulated devices and the tests read)."""
from __future__ import annotations

from typing import Any

import numpy as np

from core import settings as kinds
from core.settings import Setting
from drivers.clock import Clock
from drivers.errors import DeviceError, LimitSwitchError, MotionError, NotReady
from drivers.interfaces import DeviceInfo, Stage, StageHealth
from drivers.rig import RigContext

from .device import SimDevice
from .faults import FAULT_PLAN, STAGE_FAULTS, arm_plan
from .motion import Trajectory
from .packing import shared_truth

#: s of the true path kept behind the clock (longer histories are forgotten in steps)
HISTORY = 600.0


class SimStage(SimDevice, Stage):
    """A stage whose true motion is a trapezoidal profile in rig time.

    Args (all SI): name, clock, seed; min_position/max_position (soft travel limits, m),
    max_velocity (m/s), acceleration (m/s², also deceleration), resolution (m, readback
    quantisation), noise (m rms readback noise), start_position (true position at power-up),
    reference_position (where the reference switch is), reference_velocity (m/s),
    referenced (already referenced at power-up).
    """

    target_error = (7, "position out of limits")
    velocity_error = (8, "velocity out of limits")

    def __init__(self, name: str, clock: Clock, *, seed: int = 0, min_position: float = 0.0,
                 max_position: float = 0.05, max_velocity: float = 0.01,
                 acceleration: float = 0.05, resolution: float = 1e-7, noise: float = 2e-8,
                 start_position: float = 0.0175, reference_position: float = 0.0175,
                 reference_velocity: float = 0.002, referenced: bool = False):
        if not (min_position < max_position and max_velocity > 0 and acceleration > 0):
            raise ValueError(f"{name}: inconsistent stage limits")
        self._init_sim(name, clock)
        self._limits = (float(min_position), float(max_position))
        self._vmax = float(max_velocity)
        self._acc = float(acceleration)
        self._resolution = float(resolution)
        self._noise = float(noise)
        self._ref_pos = float(reference_position)
        self._ref_vel = float(reference_velocity)
        self._referenced = bool(referenced)
        self._velocity = min(self._vmax, 1e-3)
        self._rng = np.random.default_rng([seed, 1])
        self._servo = True
        self._jammed = False                # a mechanical jam: commanded moves do not happen
        self._fault: DeviceError | None = None
        self._forget_at = HISTORY
        self.trajectory = Trajectory(float(start_position))
        #: keep the whole true path (tests and benchmarks that judge a run by its truth)
        self.keep_history = False

    # -- truth for the other simulated devices
    def true_positions(self, times: np.ndarray) -> np.ndarray:
        """The plate's true positions (m) at rig times ``times`` (not later than now)."""
        if self.faults.armed:
            self._apply_state_faults(self.clock.now())
        return self.trajectory.positions(times)

    def _apply_state_faults(self, now: float) -> None:
        """Let the stage faults due by ``now`` happen at their own times (the axis stops
        there; the fault is latched for :meth:`health`)."""
        for kind, at, _ in self.faults.take(STAGE_FAULTS, now):
            self.trajectory.stop_now(at)
            if kind == "limit_switch":
                fault: DeviceError = LimitSwitchError(
                    "the stage drove into a limit switch and stopped (injected)",
                    device=self.name, code=216, vendor_text="stage on limit switch")
            elif kind == "stall":
                self._jammed = True
                continue
            elif kind == "motion_error":
                self._servo = False
                fault = MotionError("position error too large, servo switched off (injected)",
                                    device=self.name, code=1024,
                                    vendor_text="position error too large")
            else:
                self._servo = False
                continue
            if self._fault is None:
                self._fault = fault

    def _tick(self) -> float:
        """Rig time now, after the faults due by then happened and old history went."""
        now = self.clock.now()
        if self.faults.armed:
            self._apply_state_faults(now)
        if now > self._forget_at and not self.keep_history:
            self.trajectory.forget_before(now - HISTORY)
            self._forget_at = now + HISTORY
        return now

    # -- Device
    def connect(self) -> DeviceInfo:
        return self._connect(DeviceInfo(name=self.name, model="simulated C-863.11 + M-451",
                                        serial="SIM", firmware="sim",
                                        extra={"travel": self._limits,
                                               "max_velocity": self._vmax}))

    def close(self) -> None:
        if self._connected and not self.faults.link_down:  # an unreachable stage goes on
            now = self.clock.now()
            if self.trajectory.moving(now):
                self.trajectory.halt(now, self._acc)
        self._connected = False

    # -- Stage
    def reference(self, timeout: float = 60.0) -> None:
        self._require("reference")
        now = self._tick()
        if not self._servo:
            raise NotReady("reference move with the servo off", device=self.name, code=5,
                           vendor_text="servo off")
        x, _ = self.trajectory.state(now)
        duration = abs(x - self._ref_pos) / self._ref_vel
        if duration > timeout:
            from drivers.errors import DeviceTimeout

            raise DeviceTimeout(f"reference move needs {duration:.1f} s > timeout {timeout} s",
                                device=self.name)
        self.trajectory.move(now, self._ref_pos, self._ref_vel, self._acc)
        self.clock.sleep_until(self.trajectory.end_time())
        self._referenced = True
        self._fault = None

    @property
    def referenced(self) -> bool:
        return self._referenced

    @property
    def travel_limits(self) -> tuple[float, float]:
        return self._limits

    @property
    def max_velocity(self) -> float:
        return self._vmax

    def set_velocity(self, v: float) -> None:
        self._require("set_velocity")
        self._velocity = self.check_velocity(v)

    def move_to(self, position: float) -> None:
        """Start a move; NotReady (code 5) when unreferenced or the servo is off — raised as
        the first fault (e.g. the motion error that switched the servo off) when there is
        one, never masking it."""
        self._require("move_to")
        now = self._tick()
        if self._fault is not None:       # the controller refuses to move until recovered
            raise self._fault
        if not self._referenced or not self._servo:
            raise NotReady("move on an unreferenced axis or with the servo off",
                           device=self.name, code=5, vendor_text="not referenced or servo off")
        self.check_value(position)
        if not self._jammed:
            self.trajectory.move(now, float(position), self._velocity, self._acc)

    def recover(self) -> None:
        """Clear the fault and switch the servo on again (the position stays referenced)."""
        self._require("recover")
        self._tick()
        self._servo = True
        self._fault = None

    def health(self) -> StageHealth:
        self._require("health")
        x, _ = self.trajectory.state(self._tick())
        lo, hi = self._limits
        return StageHealth(servo_on=self._servo, fault=self._fault,
                           negative_limit=x <= lo, positive_limit=x >= hi)

    @property
    def acceleration(self) -> float:
        return self._acc

    def position(self) -> float:
        self._require("position")
        x, _ = self.trajectory.state(self._tick())
        x += self._noise * self._rng.standard_normal()
        return round(x / self._resolution) * self._resolution

    def is_moving(self) -> bool:
        self._require("is_moving")
        return self.trajectory.moving(self._tick())

    def stop(self) -> None:
        """Immediate stop; ConnectionLost while disconnected (the motion goes on)."""
        self._require("stop")
        self.trajectory.stop_now(self._tick())

    def halt(self) -> None:
        """Stop with the deceleration ramp; ConnectionLost while disconnected."""
        self._require("halt")
        self.trajectory.halt(self._tick(), self._acc)


#: the simulated axis's geometry and motion (also the emulated controller's)
STAGE_GEOMETRY: dict[str, Setting] = {
    "min_position": Setting(kinds.quantity("length"), "lower end of travel, m"),
    "max_position": Setting(kinds.quantity("length"), "upper end of travel, m"),
    "max_velocity": Setting(kinds.positive("velocity"), "maximum velocity, m/s"),
    "acceleration": Setting(kinds.positive("acceleration"), "acceleration, m/s^2"),
    "start_position": Setting(kinds.quantity("length"), "position at power-on, m"),
    "reference_position": Setting(kinds.quantity("length"), "position of the reference switch, m"),
    "resolution": Setting(kinds.positive("length"), "position resolution, m"),
}


#: rig-file settings of the ``sim`` stage
SETTINGS: dict[str, Setting] = {
    "faults": FAULT_PLAN,
    **STAGE_GEOMETRY,
    "noise": Setting(kinds.non_negative("length"), "position noise (σ), m"),
    "reference_velocity": Setting(kinds.positive("velocity"), "referencing velocity, m/s"),
    "referenced": Setting(kinds.boolean, "start already referenced"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> SimStage:
    """Rig back-end ``sim`` for the stage role; registers itself as the truth of positions."""
    settings = dict(settings)
    plan = settings.pop("faults", ())
    stage = SimStage(name, ctx.clock, seed=ctx.seed, **settings)
    arm_plan(stage.faults, plan)
    shared_truth(ctx).stage = stage
    return stage
