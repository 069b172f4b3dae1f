"""Simulated C-863 + M-451 stage: trapezoidal motion on the rig clock, travel and velocity
limits, referencing, position readback with resolution and noise, controller-like errors."""
from __future__ import annotations

import math

import numpy as np

from drivers.clock import Clock
from drivers.errors import LimitExceeded, NotReady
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
        if self._connected:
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

    def set_velocity(self, v: float) -> None:
        self._require("set_velocity")
        if not (math.isfinite(v) and 0 < v <= self._vmax):
            raise LimitExceeded(f"velocity {v!r} m/s outside (0, {self._vmax}]", device=self.name,
                                code=8, vendor_text="velocity out of limits")
        self._velocity = float(v)

    def move_to(self, position: float) -> None:
        self._require("move_to")
        if not self._referenced:
            raise NotReady("move on an unreferenced axis", device=self.name, code=5,
                           vendor_text="not referenced or servo off")
        lo, hi = self._limits
        if not (math.isfinite(position) and lo <= position <= hi):
            raise LimitExceeded(f"target {position!r} m outside travel [{lo}, {hi}]",
                                device=self.name, code=7, vendor_text="position out of limits")
        self.trajectory.move(self.clock.now(), float(position), self._velocity, self._acc)

    def position(self) -> float:
        self._require("position")
        x, _ = self.trajectory.state(self.clock.now())
        x += self._noise * self._rng.standard_normal()
        return round(x / self._resolution) * self._resolution

    def is_moving(self) -> bool:
        self._require("is_moving")
        return self.trajectory.moving(self.clock.now())

    def stop(self) -> None:
        if self._connected:
            self.trajectory.stop_now(self.clock.now())

    def halt(self) -> None:
        if self._connected:
            self.trajectory.halt(self.clock.now(), self._acc)


def build(name: str, settings: dict, ctx) -> SimStage:
    """Rig back-end ``sim`` for the stage role; registers itself as the truth of positions."""
    stage = SimStage(name, ctx.clock, seed=ctx.seed, **settings)
    shared_truth(ctx).stage = stage
    return stage
