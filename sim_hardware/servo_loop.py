"""The following error of a position servo tracking a trapezoidal profile, in closed form
(mm, mm/s, mm/s², s of the emulated controller's clock), used by the C-863 emulator.

Model: the closed loop with velocity feed-forward is a critically damped second-order system
of natural frequency ω = 2π·bandwidth, so the error e = r − x between the profile r (the
commanded position) and the stage x obeys

    e'' + 2ω e' + ω² e = r''(t),

driven only by the profile's acceleration: zero error at constant velocity, a lag of about
r''/ω² while accelerating, and an exponential settling (time constant 1/ω) after the profile
ends. r'' is piecewise constant on a :class:`~sim_hardware.trapezoid.MovePlan`, so the
error is exact piecewise: with y = e − A/ω² for a constant acceleration A over τ,
y(τ) = (y₀ + (e'₀ + ω y₀) τ) e^{−ωτ}. ``bandwidth`` None is an ideal servo (e ≡ 0).

The bandwidth and the model are the emulator's choice (*unconfirmed*: MS249E gives no closed
loop response of the M-451); a real stage adds friction, backlash and noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .trapezoid import MovePlan


@dataclass(frozen=True)
class ErrorState:
    """Following error e (mm), its rate e' (mm/s) and acceleration e'' (mm/s²)."""

    e: float = 0.0
    de: float = 0.0
    dde: float = 0.0


def _propagate(e: float, de: float, accel: float, omega: float, tau: float) -> ErrorState:
    """The error state after ``tau`` s under a constant profile acceleration ``accel``."""
    y0 = e - accel / omega ** 2
    c2 = de + omega * y0
    decay = math.exp(-omega * tau)
    e1 = accel / omega ** 2 + (y0 + c2 * tau) * decay
    de1 = (de - omega * c2 * tau) * decay
    return ErrorState(e1, de1, accel - 2.0 * omega * de1 - omega ** 2 * e1)


class ServoSpan:
    """One trajectory of the profile generator with the servo's error along it.

    Args:
        traj: the commanded motion (starts at ``traj.t_start``).
        start: the error state at ``traj.t_start`` (see :func:`next_start`).
        bandwidth: closed-loop bandwidth in Hz (> 0), or None for an ideal servo.
    """

    __slots__ = ("traj", "start", "omega", "_knots")

    def __init__(self, traj: MovePlan, start: ErrorState, bandwidth: float | None) -> None:
        self.traj = traj
        self.omega = None if bandwidth is None else 2.0 * math.pi * float(bandwidth)
        self.start = start if self.omega is not None else ErrorState()
        # the error state at the start of each segment and at the end of the last
        self._knots: list[tuple[float, ErrorState]] = []
        if self.omega is not None:          # segments follow each other from traj.t_start
            state = self.start
            for seg in traj.segments:
                self._knots.append((seg.t0, state))
                state = _propagate(state.e, state.de, seg.a, self.omega, seg.t1 - seg.t0)
            self._knots.append((traj.t_end, state))

    def error(self, t: float) -> ErrorState:
        """The following error at clock time t (the start state before the span starts)."""
        if self.omega is None:
            return ErrorState()
        if t <= self.traj.t_start:
            return self.start
        for (t0, state), seg in zip(self._knots, self.traj.segments):
            if t < seg.t1:
                return _propagate(state.e, state.de, seg.a, self.omega, t - t0)
        t_end, state = self._knots[-1]
        return _propagate(state.e, state.de, 0.0, self.omega, t - t_end)

    def commanded(self, t: float) -> tuple[float, float, float]:
        """The profile at t: (position mm, velocity mm/s, acceleration mm/s²)."""
        x, v = self.traj.state(t)
        return x, v, self.traj.acceleration(t)

    def actual(self, t: float) -> tuple[float, float, float]:
        """Where the stage is at t: (position, velocity, acceleration) = profile − error."""
        x, v, a = self.commanded(t)
        err = self.error(t)
        return x - err.e, v - err.de, a - err.dde


def next_start(previous: ServoSpan | None, t: float, traj: MovePlan) -> ErrorState:
    """The error state at which a new trajectory ``traj`` starting at t takes over from
    ``previous``: the stage neither jumps nor changes speed, so a jump of the commanded
    position or velocity (an abrupt stop) jumps the error and its rate by the same amount."""
    if previous is None:
        return ErrorState()
    err = previous.error(t)
    x_old, v_old = previous.traj.state(t)
    return ErrorState(err.e + (traj.x_start - x_old), err.de + (traj.v_start - v_old),
                      err.dde)
