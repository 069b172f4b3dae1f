"""The simulated stage's motion with a history, so positions at past times can be evaluated.

A trajectory is a list of pieces of constant acceleration (t0, x0, v0, acc) planned by the
one trapezoid planner (:mod:`sim_hardware.trapezoid`); a new command replaces the pieces
after its time; :meth:`Trajectory.forget_before` drops what ended before a time (the stage
keeps a bounded history). Units: m, m/s, m/s², s.
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from .trapezoid import MovePlan, plan_brake, plan_move

#: Arrays up to this size find their extremes as Python floats (numpy's reductions cost
#: more than the whole evaluation of a short block).
_LIST_SPAN_MAX = 64


def _span(times: np.ndarray) -> tuple[float, float] | None:
    """(earliest, latest) of ``times`` (s); None when empty or when one of them is NaN."""
    if times.size == 0:
        return None
    if times.size <= _LIST_SPAN_MAX:
        values = times.ravel().tolist()
        if math.isnan(sum(values)):
            return None
        return min(values), max(values)
    first, last = float(times.min()), float(times.max())
    return (first, last) if first <= last else None


class Trajectory:
    """Piecewise-quadratic position x(t) of a stage axis, starting at rest at ``x0``."""

    def __init__(self, x0: float, t0: float = -math.inf):
        # columns: t_start, x_start, v_start, acceleration
        self._pieces: list[tuple[float, float, float, float]] = [(t0, x0, 0.0, 0.0)]
        self._array: np.ndarray | None = None  # cache of _pieces as an array
        self._starts: list[float] | None = None  # cache of the pieces' start times
        #: times before this were forgotten (:meth:`forget_before`): asking for them raises
        self.forgotten_before = -math.inf

    def state(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time t."""
        t0, x0, v0, a = self._piece_at(t)
        dt = t - t0 if math.isfinite(t0) else 0.0
        return x0 + v0 * dt + 0.5 * a * dt * dt, v0 + a * dt

    def _piece_at(self, t: float) -> tuple[float, float, float, float]:
        """The piece (t0 s, x0 m, v0 m/s, a m/s²) in force at time t (s)."""
        for piece in reversed(self._pieces):
            if piece[0] <= t:
                return piece
        return self._pieces[0]

    def positions(self, times: np.ndarray) -> np.ndarray:
        """Positions (m) at an array of times (s), any shape and order.

        Times that all lie in one piece (a sampler's block, nearly always) are evaluated with
        that piece's scalars; otherwise each time looks its piece up (vectorised). Both give
        the same numbers: the same formula on the same values."""
        times = np.asarray(times, dtype=float)
        span = _span(times)
        if span is not None and span[0] < self.forgotten_before:
            raise ValueError(f"positions before t = {self.forgotten_before:g} s were "
                             f"forgotten (keep the history to ask for them)")
        piece = None if span is None else self._common_piece(*span)
        if piece is not None:
            t0, x0, v0, acc = piece
            dt = times - t0 if math.isfinite(t0) else np.zeros_like(times)
        else:
            if self._array is None:
                self._array = np.array(self._pieces)
            pieces = self._array
            idx = np.maximum(pieces[:, 0].searchsorted(times, side="right") - 1, 0)
            t0, x0, v0, acc = pieces[idx].T
            dt = np.where(np.isfinite(t0), times - t0, 0.0)
        return x0 + v0 * dt + 0.5 * acc * dt * dt

    def _common_piece(self, first: float, last: float
                      ) -> tuple[float, float, float, float] | None:
        """The piece every time from ``first`` to ``last`` (s) lies in; None when they span
        several pieces."""
        if self._starts is None:
            self._starts = [piece[0] for piece in self._pieces]
        i = max(bisect.bisect_right(self._starts, first) - 1, 0)
        if i + 1 < len(self._starts) and last >= self._starts[i + 1]:
            return None
        return self._pieces[i]

    def end_time(self) -> float:
        """Time at which the last piece (motion) ends; the last piece is always at rest."""
        return self._pieces[-1][0]

    def target(self) -> float:
        return self._pieces[-1][1]

    def moving(self, t: float) -> bool:
        return t < self._pieces[-1][0]

    def forget_before(self, t: float) -> None:
        """Drop pieces that ended before t (keeps memory bounded on long runs); positions
        before t can no longer be asked for."""
        self._array = self._starts = None
        while len(self._pieces) > 1 and self._pieces[1][0] <= t:
            self._pieces.pop(0)
        self.forgotten_before = max(self.forgotten_before, t)

    def _truncate(self, t: float) -> tuple[float, float]:
        """Drop the plan after t (every command starts here); returns the state at t."""
        self._array = self._starts = None
        x, v = self.state(t)
        while len(self._pieces) > 1 and self._pieces[-1][0] > t:
            self._pieces.pop()
        if self._pieces[-1][0] > t:  # pragma: no cover - first piece is at -inf or past
            self._pieces[-1] = (t, x, v, 0.0)
        return x, v

    def stop_now(self, t: float) -> None:
        """Immediate stop at time t (no deceleration)."""
        x, _ = self._truncate(t)
        self._pieces.append((t, x, 0.0, 0.0))

    def halt(self, t: float, decel: float) -> None:
        """Decelerate to rest from time t (:func:`sim_hardware.trapezoid.plan_brake`)."""
        x, v = self._truncate(t)
        self._extend(plan_brake(t, x, v, decel))

    def move(self, t: float, target: float, vmax: float, acc: float,
             dec: float | None = None) -> None:
        """Re-plan from the state at time t to rest at ``target`` (m) at up to ``vmax`` (m/s)
        with ``acc`` and ``dec`` (m/s², dec = acc when not given), by the one planner
        (:func:`sim_hardware.trapezoid.plan_move`)."""
        x, v = self._truncate(t)
        self._extend(plan_move(t, x, v, target, vmax, acc, acc if dec is None else dec))

    def _extend(self, plan: MovePlan) -> None:
        """Append ``plan``'s pieces and its rest at the end."""
        self._pieces.extend((s.t0, s.x0, s.v0, s.a) for s in plan.segments)
        self._pieces.append((plan.t_end, plan.x_end, 0.0, 0.0))
