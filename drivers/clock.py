"""Rig clocks: one per rig, shared by every device and the runner.

``MonotonicClock`` is wall time. ``VirtualClock`` is simulated time that only moves when
somebody waits on it (``sleep``/``sleep_until``): a simulated six-hour protocol then runs as
fast as the computer can produce its samples, and deterministically. A ``VirtualClock`` can be
throttled to a multiple of real time (``speed``) for rehearsals and the GUI.
All times are seconds (float).
"""
from __future__ import annotations

import math
import threading
import time


class Clock:
    """Time source of a rig (seconds)."""

    virtual: bool = False

    def now(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        """Wait ``dt`` seconds of rig time (``dt`` <= 0 returns at once)."""
        self.sleep_until(self.now() + dt)

    def sleep_until(self, t: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class MonotonicClock(Clock):
    """Wall time from ``time.monotonic`` relative to the clock's creation."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t: float) -> None:
        dt = t - self.now()
        if dt > 0:
            time.sleep(dt)


class VirtualClock(Clock):
    """Simulated time that jumps ahead when waited on.

    Args:
        start: initial time in s.
        speed: ``math.inf`` (default) jumps at once; a finite value > 0 paces the jumps so that
            simulated time runs ``speed`` times faster than wall time (1.0 = real time).
    Thread-safe: several threads may wait; time never goes backwards.
    """

    virtual = True

    def __init__(self, start: float = 0.0, speed: float = math.inf) -> None:
        self._t = float(start)
        self._lock = threading.Lock()
        self.speed = speed

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        if not (value > 0):
            raise ValueError(f"clock speed must be > 0, got {value!r}")
        self._speed = float(value)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if not math.isfinite(t):
            raise ValueError(f"cannot sleep until non-finite time {t!r}")
        with self._lock:
            dt = t - self._t
            if dt <= 0:
                return
            self._t = t
        if math.isfinite(self._speed):
            time.sleep(dt / self._speed)
