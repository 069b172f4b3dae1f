"""The one trapezoidal motion planner of the simulations: a move with separate acceleration
and deceleration, in any length unit L (the C-863 emulator plans in mm, the simulated stage
in m) and s.

:func:`plan_move` re-plans from the current position and velocity to rest at a target (first
braking if the axis moves away from the target or cannot stop before it); :func:`plan_brake`
decelerates to rest. A :class:`MovePlan` evaluates (position, velocity) at any time; its
``segments`` are the pieces of constant acceleration (the simulated stage keeps them as its
history, :class:`sim_hardware.motion.Trajectory`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    """Constant acceleration ``a`` (L/s²) from time ``t0`` to ``t1`` (s), starting at ``x0``
    (L) with velocity ``v0`` (L/s)."""

    t0: float
    t1: float
    x0: float
    v0: float
    a: float


class MovePlan:
    """Piecewise constant-acceleration motion in L, s (clock time).

    ``state(t)`` gives (position L, velocity L/s); before ``t_start`` the start state,
    after ``t_end`` the end position at rest.
    """

    __slots__ = ("t_start", "x_start", "v_start", "segments", "t_end", "x_end")

    def __init__(self, t_start: float, x_start: float, v_start: float,
                 segments: list[Segment], x_end: float) -> None:
        self.t_start = t_start
        self.x_start = x_start
        self.v_start = v_start
        self.segments = segments
        self.t_end = segments[-1].t1 if segments else t_start
        self.x_end = x_end

    @classmethod
    def still(cls, t: float, x: float) -> "MovePlan":
        return cls(t, x, 0.0, [], x)

    def moving(self, t: float) -> bool:
        return bool(self.segments) and t < self.t_end

    def state(self, t: float) -> tuple[float, float]:
        if not self.segments or t >= self.t_end:
            return self.x_end, 0.0
        if t <= self.t_start:
            return self.x_start, self.v_start
        for s in self.segments:
            if t < s.t1:
                dt = t - s.t0
                return s.x0 + s.v0 * dt + 0.5 * s.a * dt * dt, s.v0 + s.a * dt
        return self.x_end, 0.0  # pragma: no cover - t < t_end guarantees a segment

    def acceleration(self, t: float) -> float:
        """The commanded acceleration at t (L/s²; 0 at rest and outside the motion)."""
        if not self.segments or t >= self.t_end or t < self.t_start:
            return 0.0
        for s in self.segments:
            if t < s.t1:
                return s.a
        return 0.0  # pragma: no cover - t < t_end guarantees a segment


def _add(segs: list[Segment], t: float, x: float, v: float, a: float,
         dt: float) -> tuple[float, float, float]:
    if t + dt > t:  # a duration too short to represent adds no segment (x still advances)
        segs.append(Segment(t, t + dt, x, v, a))
    return t + dt, x + v * dt + 0.5 * a * dt * dt, v + a * dt


def plan_move(t0: float, x0: float, v0: float, target: float, vmax: float, acc: float,
              dec: float) -> MovePlan:
    """Trapezoidal (or triangular) move from (x0 L, v0 L/s) at t0 to rest at ``target``.

    Cruise speed ``vmax`` > 0, acceleration ``acc`` > 0 and deceleration ``dec`` > 0 (L/s²).
    If the stage moves away from the target or cannot stop before it, it first brakes to rest
    (then returns). Ends exactly at ``target``. Raises ValueError for bad parameters.
    """
    if not (vmax > 0 and acc > 0 and dec > 0) or not all(
            math.isfinite(q) for q in (t0, x0, v0, target, vmax, acc, dec)):
        raise ValueError("plan_move needs finite values and vmax, acc, dec > 0")
    segs: list[Segment] = []
    t, x, v = t0, x0, v0
    d = target - x
    if v != 0.0:
        stop_dist = v * v / (2.0 * dec)
        if (v > 0 and (d < 0 or stop_dist > d)) or (v < 0 and (d > 0 or stop_dist > -d)):
            t, x, v = _add(segs, t, x, v, -math.copysign(dec, v), abs(v) / dec)
            v = 0.0
            d = target - x
    if d == 0.0 and v == 0.0:
        return MovePlan(t0, x0, v0, segs, target)
    s = 1.0 if (d > 0 or (d == 0 and v > 0)) else -1.0
    u0 = max(s * v, 0.0)
    dist = max(s * d, 0.0)
    if vmax >= u0:
        d1 = (vmax * vmax - u0 * u0) / (2.0 * acc)
    else:
        d1 = (u0 * u0 - vmax * vmax) / (2.0 * dec)
    d3 = vmax * vmax / (2.0 * dec)
    if d1 + d3 <= dist:
        vp, dc = vmax, dist - d1 - d3
    elif u0 >= vmax:  # only by rounding: stopping distance fits by construction
        vp, dc = vmax, 0.0
    else:
        vp = math.sqrt((dist + u0 * u0 / (2.0 * acc)) / (1.0 / (2.0 * acc) + 1.0 / (2.0 * dec)))
        vp, dc = max(vp, u0), 0.0
    a1 = acc if vp >= u0 else -dec
    t, x, v = _add(segs, t, x, s * u0, s * a1, abs(vp - u0) / abs(a1))
    t, x, v = _add(segs, t, x, s * vp, 0.0, dc / vp if vp > 0 else 0.0)
    _add(segs, t, x, s * vp, -s * dec, vp / dec)
    return MovePlan(t0, x0, v0, segs, target)


def plan_brake(t0: float, x0: float, v0: float, dec: float) -> MovePlan:
    """Decelerate from (x0 L, v0 L/s) to rest with ``dec`` L/s² (smooth halt)."""
    if v0 == 0.0:
        return MovePlan.still(t0, x0)
    segs: list[Segment] = []
    _, x, _ = _add(segs, t0, x0, v0, -math.copysign(dec, v0), abs(v0) / dec)
    return MovePlan(t0, x0, v0, segs, x)

