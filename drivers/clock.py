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
from typing import Callable


class Clock:
    """Time source of a rig (seconds)."""

    virtual: bool = False

    @property
    def speed(self) -> float:
        """Rig seconds per wall second (1 for real time; a virtual clock may run faster)."""
        return 1.0

    def now(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        """Wait ``dt`` seconds of rig time (``dt`` <= 0 returns at once)."""
        self.sleep_until(self.now() + dt)

    def sleep_until(self, t: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError


WallTime = Callable[[], float]
Wait = Callable[[float], None]


class MonotonicClock(Clock):
    """Wall time from ``time.monotonic`` relative to the clock's creation.

    Args:
        wall, wait: the wall time source (s) and the blocking wait (s); the defaults are
            ``time.monotonic`` and ``time.sleep`` (tests hand in a fake wall clock).
    """

    def __init__(self, wall: WallTime = time.monotonic, wait: Wait = time.sleep) -> None:
        self._wall, self._wait = wall, wait
        self._t0 = wall()

    def now(self) -> float:
        return self._wall() - self._t0

    def sleep_until(self, t: float) -> None:
        dt = t - self.now()
        if dt > 0:
            self._wait(dt)


class VirtualClock(Clock):
    """Simulated time that jumps ahead when waited on.

    Args:
        start: initial time in s.
        speed: ``math.inf`` (default) jumps at once; a finite value > 0 paces the jumps so that
            simulated time runs ``speed`` times faster than wall time (1.0 = real time),
            measured from when the speed was set. Work done between waits is absorbed, but
            a paced clock never builds up credit: when it finds itself more than
            ``max_credit`` wall s behind its schedule (the clock sat idle, or the simulation
            could not keep up), it restarts the schedule from now instead of racing to
            catch up, so the next stretch runs exactly at ``speed``.
        max_credit: the wall lag (s) a paced clock may still catch up (scheduler jitter).
        wall, wait: wall time source and blocking wait (s); ``time.monotonic`` and
            ``time.sleep`` by default (tests hand in a fake wall clock).
    Thread-safe: several threads may wait; time never goes backwards.
    """

    virtual = True

    def __init__(self, start: float = 0.0, speed: float = math.inf, max_credit: float = 0.05,
                 wall: WallTime = time.monotonic, wait: Wait = time.sleep) -> None:
        if not (max_credit >= 0):
            raise ValueError(f"max_credit must be >= 0 s, got {max_credit!r}")
        self._t = float(start)
        self._lock = threading.Lock()
        self._wall, self._wait = wall, wait
        self.max_credit = float(max_credit)
        self.speed = speed  # also sets the pacing origin

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        if not (value > 0):
            raise ValueError(f"clock speed must be > 0, got {value!r}")
        self._speed = float(value)
        # pace against wall time from here on: rig time t is due at wall0 + (t − t0)/speed
        self._pace_origin = (self._wall(), self._t)

    def lag(self) -> float:
        """How far (wall s) a paced clock is behind its schedule (0 when unpaced)."""
        if not math.isfinite(self._speed):
            return 0.0
        wall0, t0 = self._pace_origin
        return max(0.0, self._wall() - (wall0 + (self._t - t0) / self._speed))

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if not math.isfinite(t):
            raise ValueError(f"cannot sleep until non-finite time {t!r}")
        with self._lock:
            if t <= self._t:
                return
            self._t = t
            if not math.isfinite(self._speed):
                return
            wall0, t0 = self._pace_origin
            now = self._wall()
            delay = wall0 + (t - t0) / self._speed - now
            if delay < -self.max_credit:
                self._pace_origin = (now, t)  # behind: no catch-up burst, t is due now
                return
        if delay > 0:
            self._wait(delay)
