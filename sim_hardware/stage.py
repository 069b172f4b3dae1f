"""Simulated C-863 + M-451 stage: trapezoidal motion on the rig clock, travel and velocity
limits, referencing, position readback with resolution and noise, controller-like errors.

Faults (:mod:`sim_hardware.faults`) act like on the controller: a disconnect or unplug leaves
the motion in progress going on (nobody can stop it); a motion error stops the axis at once
and switches the servo off, so moves are refused (code 5) until :meth:`SimStage.recover`."""
from __future__ import annotations


import numpy as np

from drivers.clock import Clock
from drivers.errors import NotReady
from drivers.interfaces import DeviceInfo, Stage

from .device import SimDevice
from .motion import Trajectory
from .packing import shared_truth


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
        self.trajectory = Trajectory(float(start_position))

    # -- truth for the other simulated devices
    def true_positions(self, times: np.ndarray) -> np.ndarray:
        return self.trajectory.positions(times)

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
        now = self.clock.now()
        x, _ = self.trajectory.state(now)
        duration = abs(x - self._ref_pos) / self._ref_vel
        if duration > timeout:
            from drivers.errors import DeviceTimeout

            raise DeviceTimeout(f"reference move needs {duration:.1f} s > timeout {timeout} s",
                                device=self.name)
        self.trajectory.move(now, self._ref_pos, self._ref_vel, self._acc)
        self.clock.sleep_until(self.trajectory.end_time())
        self._referenced = True

    @property
    def referenced(self) -> bool:
        return self._referenced

    @property
    def travel_limits(self) -> tuple[float, float]:
        return self._limits

    @property
    def max_velocity(self) -> float:
        return self._vmax

    def _require(self, operation: str) -> None:
        """As for every simulated device; an injected motion error also stops the axis."""
        try:
            super()._require(operation)
        except NotReady:
            if self.faults.motion_error:
                self.trajectory.stop_now(self.clock.now())
            raise

    def set_velocity(self, v: float) -> None:
        self._require("set_velocity")
        self._velocity = self.check_velocity(v)

    def move_to(self, position: float) -> None:
        self._require("move_to")
        if not self._referenced or self.faults.motion_error:
            raise NotReady("move on an unreferenced axis or with the servo off",
                           device=self.name, code=5, vendor_text="not referenced or servo off")
        self.check_value(position)
        self.trajectory.move(self.clock.now(), float(position), self._velocity, self._acc)

    def recover(self) -> None:
        """Clear the error and switch the servo on again (the position stays referenced)."""
        self._require("recover")
        self.faults.motion_error = False

    def position(self) -> float:
        self._require("position")
        x, _ = self.trajectory.state(self.clock.now())
        x += self._noise * self._rng.standard_normal()
        return round(x / self._resolution) * self._resolution

    def is_moving(self) -> bool:
        self._require("is_moving")
        return self.trajectory.moving(self.clock.now())

    def stop(self) -> None:
        """Immediate stop; ConnectionLost while disconnected (the motion goes on)."""
        self._require("stop")
        self.trajectory.stop_now(self.clock.now())

    def halt(self) -> None:
        """Stop with the deceleration ramp; ConnectionLost while disconnected."""
        self._require("halt")
        self.trajectory.halt(self.clock.now(), self._acc)


def build(name: str, settings: dict, ctx) -> SimStage:
    """Rig back-end ``sim`` for the stage role; registers itself as the truth of positions."""
    stage = SimStage(name, ctx.clock, seed=ctx.seed, **settings)
    shared_truth(ctx).stage = stage
    return stage
