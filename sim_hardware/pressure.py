"""Simulated Fluigent LineUP Flow EZ channel.

The setpoint takes effect at the next 20 ms update tick; the true pressure then follows a
first-order response (time constant ``response_tau``, default 150 ms) exactly; readings are
refreshed every 20 ms (``update_period``), quantised and noisy, and read ``rate`` times a
second by the run engine (default and at most once per refresh, as the real controller). The
true pressure at any past time is available to the simulated strain camera.
"""
from __future__ import annotations

import bisect
import math
from typing import Any

import numpy as np

from core import settings as kinds
from core.settings import Setting
from drivers.clock import Clock
from drivers.interfaces import DeviceInfo, PressureController, check_reading_rate
from drivers.rig import RigContext

from .device import ReadingFaults, SimDevice
from .faults import FAULT_PLAN, arm_plan
from .packing import shared_truth

#: s of setpoint history kept for :meth:`SimPressureController.true_pressures` (the strain
#: camera looks back one frame); older changes are forgotten in batches of as much again.
HISTORY = 60.0


class SimPressureController(SimDevice, PressureController):
    """Args (SI): max_pressure (Pa, range is [0, max]), limits (low, high) Pa,
    response_tau (s), update_period (s), resolution (Pa), noise (Pa rms), rate (readings/s
    the engine takes, default ``1 / update_period``; ValueError above it)."""

    def __init__(self, name: str, clock: Clock, *, seed: int = 0, max_pressure: float = 34.5e3,
                 limits: tuple[float, float] | None = None, response_tau: float = 0.15,
                 update_period: float = 0.02, resolution: float = 1.0, noise: float = 2.0,
                 rate: float | None = None):
        self._init_sim(name, clock)
        self._range = (0.0, float(max_pressure))
        self._limits = self._range
        if limits is not None:
            self.set_limits(*limits)
        self._tau = float(response_tau)
        self._period = float(update_period)
        self._rate = check_reading_rate(1.0 / self._period if rate is None else rate,
                                        self._period, name)
        self._resolution = float(resolution)
        self._noise = float(noise)
        self._rng = np.random.default_rng([seed, 3])
        self._reading_faults = ReadingFaults()
        # setpoint history: change times and (setpoint, pressure at change); the first
        # entry (time -inf: at rest at 0 Pa forever before) is never forgotten
        self._t = [-math.inf]
        self._sp = [0.0]
        self._p0 = [0.0]

    # -- truth
    def true_pressures(self, times: np.ndarray) -> np.ndarray:
        """True pressures (Pa) at ``times`` (s, any shape, within the last ``HISTORY`` s)."""
        times = np.asarray(times, dtype=float)
        first = self._entry_before(times)   # only the history from there on is looked at
        history_t = np.asarray(self._t[first:])
        idx = np.searchsorted(history_t, times, side="right") - 1
        t0 = history_t[idx]
        sp = np.asarray(self._sp[first:])[idx]
        p0 = np.asarray(self._p0[first:])[idx]
        dt = np.where(np.isfinite(t0), times - t0, np.inf)
        return sp + (p0 - sp) * np.exp(-dt / self._tau)

    def _entry_before(self, times: np.ndarray) -> int:
        """Index of the history entry in force at the earliest of ``times`` (s); 0 when
        ``times`` is empty or holds a NaN."""
        if times.size == 0:
            return 0
        earliest = float(times.min())
        return bisect.bisect_right(self._t, earliest) - 1 if earliest == earliest else 0

    def _true_at(self, t: float) -> float:
        i = bisect.bisect_right(self._t, t) - 1
        t0, sp, p0 = self._t[i], self._sp[i], self._p0[i]
        if not math.isfinite(t0):
            return sp
        return sp + (p0 - sp) * math.exp(-(t - t0) / self._tau)

    # -- Device
    def connect(self) -> DeviceInfo:
        return self._connect(DeviceInfo(name=self.name, model="simulated Fluigent LineUP Flow "
                                        "EZ 345 mbar", serial="SIM",
                                        extra={"range_Pa": self._range}))

    def close(self) -> None:
        self._connected = False

    @property
    def pressure_range(self) -> tuple[float, float]:
        return self._range

    @property
    def limits(self) -> tuple[float, float]:
        return self._limits

    def set_limits(self, low: float, high: float) -> None:
        self._limits = self.checked_limits(low, high)

    def set_pressure(self, p: float) -> None:
        self._require("set_pressure")
        self.check_value(p)
        self._send(float(p))

    def _send(self, p: float) -> None:
        tick = math.ceil(self.clock.now() / self._period - 1e-9) * self._period
        # a newer setpoint before the tick replaces the pending one
        while self._t[-1] >= tick and len(self._t) > 1:
            self._t.pop()
            self._sp.pop()
            self._p0.pop()
        p_now = self._true_at(tick)
        self._t.append(tick)
        self._sp.append(p)
        self._p0.append(p_now)
        if tick - self._t[1] > 2 * HISTORY:   # one list shift per HISTORY s, not per setpoint
            self._forget_before(tick - HISTORY)

    def _forget_before(self, t: float) -> None:
        i = bisect.bisect_left(self._t, t)
        if i > 1:
            del self._t[1:i], self._sp[1:i], self._p0[1:i]

    @property
    def setpoint(self) -> float:
        return self._sp[-1]

    @property
    def rate(self) -> float:
        return self._rate

    def pressure(self) -> tuple[float, float]:
        self._require("pressure")
        tick = math.floor(self.clock.now() / self._period + 1e-9) * self._period
        p = self._true_at(tick) + self._noise * self._rng.standard_normal()
        p = round(p / self._resolution) * self._resolution
        if self.faults.armed or self._reading_faults.active:
            p = float(self._reading_faults.apply(self.faults, np.array([tick]), np.array([p]),
                                                 self._range[1])[0])
        return tick, p

    def vent(self) -> None:
        """Setpoint 0 Pa, allowed whatever the software limits; faults apply as to any
        command (a disconnected channel cannot be vented until it is reconnected)."""
        self._require("vent")
        self._send(0.0)


#: rig-file settings of the ``sim`` pressure controller
SETTINGS: dict[str, Setting] = {
    "faults": FAULT_PLAN,
    "max_pressure": Setting(kinds.positive("pressure"), "channel range (0 to this), Pa"),
    "limits": Setting(kinds.window("pressure"), "software limits [low, high], Pa"),
    "response_tau": Setting(kinds.positive("time"), "pressure response time constant, s"),
    "update_period": Setting(kinds.positive("time"), "controller update period, s"),
    "resolution": Setting(kinds.positive("pressure"), "pressure resolution, Pa"),
    "noise": Setting(kinds.non_negative("pressure"), "pressure noise (σ), Pa"),
    "rate": Setting(kinds.positive("frequency"), "pressure readings per second, S/s (at most "
                                            "1 / update_period)"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> SimPressureController:
    settings = dict(settings)
    plan = settings.pop("faults", ())
    if "limits" in settings:
        settings["limits"] = tuple(settings["limits"])
    dev = SimPressureController(name, ctx.clock, seed=ctx.seed, **settings)
    arm_plan(dev.faults, plan)
    shared_truth(ctx).pressure = dev
    return dev
