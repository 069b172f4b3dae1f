"""Simulated particle-tracking camera of the 2D rig: the packing's global strain under the true
imposed pressure, one value per frame (default 10 Hz), with tracking noise."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from core import settings as kinds
from core.settings import Setting
from drivers.clock import Clock
from drivers.errors import NotReady
from drivers.interfaces import DeviceInfo, SampleBlock, StrainSensor
from drivers.rig import RigContext

from .device import ReadingFaults, SimSampler
from .faults import FAULT_PLAN, arm_plan
from .packing import Truth, pressure_packing, shared_truth


class SimStrainSensor(SimSampler, StrainSensor):
    """Args: frame_rate (Hz), noise (strain rms per frame), measurable_range (the strains
    the camera's field can follow: a strain beyond them reads as the range's end), seed."""

    def __init__(self, name: str, clock: Clock, truth: Truth, *, seed: int = 0,
                 frame_rate: float = 10.0, noise: float = 2e-5,
                 measurable_range: tuple[float, float] = (-0.1, 0.5)):
        if not (math.isfinite(frame_rate) and frame_rate > 0):
            raise ValueError(f"{name}: frame_rate must be > 0, got {frame_rate!r}")
        lo, hi = (float(v) for v in measurable_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"{name}: measurable_range must be [low, high] with low < high, "
                             f"got {measurable_range!r}")
        self._init_sim(name, clock)
        self._field = (lo, hi)
        self._reading_faults = ReadingFaults()
        self.truth = truth
        self._packing = pressure_packing(truth.packing, name)   # refuses a 3-D packing
        self._rate = float(frame_rate)
        self._noise = float(noise)
        self._rng = np.random.default_rng([seed, 4])

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def measurable_range(self) -> tuple[float, float]:
        return self._field

    def set_frame_rate(self, rate: float) -> None:
        if self._running:
            raise NotReady("set_frame_rate while running", device=self.name)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"{self.name}: frame_rate must be > 0, got {rate!r}")
        self._rate = float(rate)

    def connect(self) -> DeviceInfo:
        return self._connect(DeviceInfo(name=self.name, model="simulated particle tracking",
                                        serial="SIM", extra={"frame_rate": self._rate}))

    def read(self, timeout: float = 10.0) -> SampleBlock:
        self._require_running("read")
        self.clock.sleep_until(self._t0 + self._k / self._rate)
        self.faults.check("read")
        last = int(math.floor((self.clock.now() - self._t0) * self._rate + 1e-9))
        k = np.arange(self._k, last + 1)
        self._k = last + 1
        t = self._t0 + k / self._rate
        p = self.truth.pressure.true_pressures(t) if self.truth.pressure is not None else 0 * t
        strain = self._packing.strain(t, p)
        strain = strain + self._noise * self._rng.standard_normal(strain.shape[0])
        strain = np.clip(strain, *self._field)   # beyond its field the tracking saturates
        strain = self._reading_faults.apply(self.faults, t, strain, self._field[1])
        return SampleBlock(t=t, values=strain, raw=strain)


#: rig-file settings of the ``sim`` strain camera
SETTINGS: dict[str, Setting] = {
    "faults": FAULT_PLAN,
    "frame_rate": Setting(kinds.positive("frequency"), "camera frame rate, Hz"),
    "noise": Setting(kinds.non_negative("strain"), "strain noise (σ)"),
    "measurable_range": Setting(kinds.window("strain"), "strains the tracking can follow "
                                                  "[low, high] (the camera's field)"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> SimStrainSensor:
    settings = dict(settings)
    plan = settings.pop("faults", ())
    camera = SimStrainSensor(name, ctx.clock, shared_truth(ctx), seed=ctx.seed, **settings)
    arm_plan(camera.faults, plan)
    return camera
