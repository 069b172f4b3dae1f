"""What every simulated device shares: its name and rig clock, connection state, and the
fault injector (see :mod:`sim_hardware.faults`)."""
from __future__ import annotations

import math

import numpy as np

from drivers.clock import Clock
from drivers.errors import NotReady
from drivers.interfaces import DeviceInfo

from .faults import READING_FAULTS, FaultInjector


class SimDevice:
    """Mixin for the simulated back-ends; put it before the interface in the bases."""

    def _init_sim(self, name: str, clock: Clock) -> None:
        self.name = name
        self.clock = clock
        self.faults = FaultInjector(name, clock)
        self._connected = False

    @property
    def connected(self) -> bool:
        """True between ``connect`` and ``close``; like a real back-end, a device whose link
        went down still says True until someone closes it (its calls raise ConnectionLost)."""
        return self._connected

    def _connect(self, info: DeviceInfo) -> DeviceInfo:
        """Connect (an injected fault may refuse it; a reconnect ends a disconnect) and
        return ``info``."""
        self.faults.check("connect")
        self._connected = True
        return info

    def _require(self, operation: str) -> None:
        """NotReady unless connected; then raise any injected fault due for ``operation``."""
        if not self._connected:
            raise NotReady(f"{operation}: not connected", device=self.name)
        self.faults.check(operation)


class SimSampler(SimDevice):
    """A simulated sensor sampled on the rig clock at ``self._rate`` Hz: sample k is at
    t0 + k/rate, with t0 one period after ``start`` (a first conversion takes a period)."""

    _running = False
    _rate: float            # samples per second, set by the sensor's configure()

    def close(self) -> None:
        self._running = False
        self._connected = False

    def start(self) -> None:
        self._require("start")
        self._t0 = self.clock.now() + 1.0 / self._rate
        self._k = 0
        self._running = True

    def stop(self) -> None:
        self._running = False

    def _require_running(self, operation: str) -> None:
        if not self._running:
            raise NotReady(f"{operation}: acquisition not started", device=self.name)


class ReadingFaults:
    """The reading faults of one simulated sensor (``nan``, ``stuck``, ``saturate``, see
    :mod:`sim_hardware.faults`) applied to what it reads, sample by sample at their times."""

    def __init__(self) -> None:
        self._nan: list[list[float]] = []       # [from time, samples left]
        self._stuck_from = math.inf
        self._stuck_value: float | None = None
        self._saturate_from = math.inf
        self._last = math.nan                   # the last reading handed out

    @property
    def active(self) -> bool:
        """True once a reading fault acts (or waits for its samples)."""
        return bool(self._nan) or math.isfinite(self._stuck_from) or \
            math.isfinite(self._saturate_from)

    def apply(self, faults: FaultInjector, t: np.ndarray, readings: np.ndarray,
              end: float) -> np.ndarray:
        """``readings`` (shape (n,), at increasing times ``t`` s) as the faulty sensor gives
        them; ``end`` is the value of a saturated input. Modifies and returns ``readings``."""
        if faults.armed and t.shape[0]:
            for kind, at, count in faults.take(READING_FAULTS, float(t[-1])):
                if kind == "nan":
                    self._nan.append([at, count])
                elif kind == "stuck":
                    self._stuck_from = min(self._stuck_from, at)
                else:
                    self._saturate_from = min(self._saturate_from, at)
        if t.shape[0] and t[-1] >= self._stuck_from:
            frozen = t >= self._stuck_from
            if self._stuck_value is None:
                before = readings[~frozen]
                self._stuck_value = float(before[-1]) if before.size else (
                    self._last if math.isfinite(self._last) else float(readings[0]))
            readings[frozen] = self._stuck_value
        if t.shape[0] and t[-1] >= self._saturate_from:
            readings[t >= self._saturate_from] = end
        for entry in list(self._nan):
            hit = np.flatnonzero(t >= entry[0])[:int(entry[1])]
            readings[hit] = math.nan
            entry[1] -= hit.size
            if entry[1] <= 0:
                self._nan.remove(entry)
        if readings.shape[0]:
            self._last = float(readings[-1])
        return readings
