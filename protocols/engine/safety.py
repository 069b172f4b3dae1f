"""The safety monitor: every limit of a run in one place, checked on every reading.

Everything the engine acquires while a run (or a manual move) can move or load the sample
passes :meth:`SafetyMonitor.observe` before the engine goes on. A check is a small object
with one job (:class:`Check`: a :class:`Reading` in, ``None`` or a :class:`Trip` out), in the
spirit of bluesky's suspenders: a new limit is one class. The monitor

- **fails closed**: a NaN, infinite or missing reading is a sensor fault
  (:class:`FiniteReadings`; ``[limits] bad_samples`` may allow a bounded number of isolated
  ones), and so are readings that stop changing where noise would make them change
  (:class:`StuckReadings`);
- **knows each sensor's measurable range**: a reading at its end is clipped — the value may
  be anything beyond — and trips as "sensor saturated" (:class:`MeasurableRange`);
- holds the **limits**: force (:class:`UpperLimit`, with :class:`PredictedForce` stopping the
  stage at the time a line through the recent force crosses the limit, never beyond the end
  of the commanded motion), strain, pressure (both ends), the travel window
  (:class:`TravelWindow`);
- watches the **stage controller's health** (:class:`StageHealthy`: the first motion error,
  limit switch or servo drop) and the **following error** (:class:`FollowingError`:
  measured position against the commanded path);
- **accounts for coverage**: for every watched quantity, which stretches of the watched
  time its samples covered (:class:`~protocols.engine.result.Coverage`); a gap is a failure.

:func:`preflight` is the part that runs before anything moves, on the connected devices:
missing limits, limits beyond what the hardware can do or measure, the plan against the
rig's capabilities and travel, the disk space for the data. Units SI throughout.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol as TypingProtocol

import numpy as np

from drivers.interfaces import StageHealth
from drivers.limits import SafetyLimits

from .result import Coverage, Trip

__all__ = ["Reading", "CommandedMotion", "Check", "LimitTripped", "FiniteReadings",
           "MeasurableRange", "UpperLimit", "LowerLimit", "StuckReadings", "PredictedForce",
           "TravelWindow", "StageHealthy", "FollowingError", "SafetyMonitor", "UNITS",
           "stuck_run_length", "frozen_reading_check"]

#: quantity → SI unit (messages)
UNITS = {"force": "N", "pressure": "Pa", "strain": "", "position": "m", "stage": ""}
#: the largest isolated bad samples a rig file may allow per quantity and run
MAX_BAD_SAMPLES = 100
#: probability of a false "stuck" alarm in a whole run
STUCK_FALSE_ALARM = 1e-9
#: the confidence of the bound on the chance of two equal consecutive readings (one-sided)
#: and its normal quantile
STUCK_CONFIDENCE, STUCK_Z = 0.999, 3.0902
#: bounds at or above this give no frozen-reading check (the run length would pass 200)
STUCK_MAX_P = 0.9


class LimitTripped(Exception):
    """The safety monitor stopped the run; ``trip`` says which check, value, limit and when."""

    def __init__(self, trip: Trip) -> None:
        self.trip = trip
        super().__init__(trip.message)


@dataclass
class Reading:
    """Readings of one quantity: ``values`` (SI) at increasing rig times ``t`` (s), both shape
    (n,); ``clipped`` marks samples the sensor itself saw clip (None: not known); ``health``
    the stage controller's status for ``quantity == "stage"``."""

    quantity: str
    t: np.ndarray
    values: np.ndarray
    clipped: np.ndarray | None = None
    health: StageHealth | None = None
    sensor: str = ""

    _extremes: tuple[float, float] | None = field(default=None, init=False, repr=False,
                                                  compare=False)

    @property
    def extremes(self) -> tuple[float, float]:
        """(smallest, largest) value — both NaN when a value is NaN, (inf, −inf) for no
        values — computed once for every check of the reading: a check whose limits hold
        for both goes on without looking at each value. (Cached by hand: Python 3.11's
        ``functools.cached_property`` takes a lock on every first access.)"""
        if self._extremes is None:
            v = self.values
            n = v.shape[0]
            if n == 0:
                self._extremes = math.inf, -math.inf
            elif n == 1:   # a stage poll: numpy's reductions cost more than the whole check
                x = float(v[0])
                self._extremes = x, x
            else:
                self._extremes = float(np.minimum.reduce(v)), float(np.maximum.reduce(v))
        return self._extremes


@dataclass(frozen=True)
class CommandedMotion:
    """What the stage was told last: from rig time ``t0`` at ``x0`` (m) towards ``target``
    (m) at ``velocity`` (m/s, > 0); a hold is ``x0 == target``."""

    t0: float
    x0: float
    target: float
    velocity: float

    @property
    def end(self) -> float:
        """Rig time the motion reaches its target at the commanded velocity (s)."""
        return self.t0 + abs(self.target - self.x0) / self.velocity

    def position(self, t: np.ndarray) -> np.ndarray:
        """Where the plate should be at times ``t`` on a constant-velocity path (m)."""
        step = np.clip((t - self.t0) * self.velocity, 0.0, abs(self.target - self.x0))
        return self.x0 + math.copysign(1.0, self.target - self.x0) * step

    def position_at(self, t: float) -> float:
        """:meth:`position` at one time ``t`` (s), the same arithmetic on Python floats (m)."""
        step = min(max((t - self.t0) * self.velocity, 0.0), abs(self.target - self.x0))
        return self.x0 + math.copysign(1.0, self.target - self.x0) * step


class Check(TypingProtocol):
    """One safety check. ``quantity`` names the readings it looks at; ``check`` returns why
    they trip (a :class:`Trip`) or None. ``commanded`` hears about every new motion."""

    quantity: str

    def check(self, reading: Reading) -> Trip | None: ...

    def commanded(self, motion: CommandedMotion | None) -> None: ...


def _fmt(value: float, quantity: str) -> str:
    unit = UNITS.get(quantity, "")
    if quantity == "position":
        return f"{value * 1e3:.6g} mm"
    if quantity == "strain":
        return f"{value * 100:.4g} %"
    return f"{value:.4g} {unit}".rstrip()


class _Passive:
    """Checks that ignore commanded motions."""

    def commanded(self, motion: CommandedMotion | None) -> None:
        return None


# ------------------------------------------------------------------------------ sensor checks
class FiniteReadings(_Passive):
    """Fail closed: NaN and infinite readings are a sensor fault. Up to ``allowed`` isolated
    ones per run (each between two good readings) are tolerated and counted; two in a row,
    or one more than allowed, trip."""

    def __init__(self, quantity: str, sensor: str, allowed: int = 0) -> None:
        if not (isinstance(allowed, int) and 0 <= allowed <= MAX_BAD_SAMPLES):
            raise ValueError(f"bad_samples must be a whole number from 0 to "
                             f"{MAX_BAD_SAMPLES}, got {allowed!r}")
        self.quantity, self.sensor, self.allowed = quantity, sensor, allowed
        self.tolerated = 0
        self._last_bad = False

    def check(self, reading: Reading) -> Trip | None:
        low, high = reading.extremes
        bad = None if math.isfinite(low) and math.isfinite(high) \
            else ~np.isfinite(reading.values)        # None: every value finite
        if bad is None or not bad.any():
            self._last_bad = False
            return None
        run = bad[1:] & bad[:-1]
        first_bad = int(np.flatnonzero(bad)[0])
        if (self._last_bad and bad[0]) or run.any() or \
                self.tolerated + int(bad.sum()) > self.allowed:
            t = float(reading.t[first_bad])
            what = "NaN" if np.isnan(reading.values[first_bad]) else "infinite"
            return Trip("sensor_fault", self.quantity,
                        f"sensor fault: {self.sensor} read {int(bad.sum())} {what} "
                        f"{self.quantity} value(s) from t = {t:.6g} s "
                        f"({self.tolerated} isolated bad sample(s) tolerated before, "
                        f"[limits] bad_samples = {self.allowed})", t)
        self.tolerated += int(bad.sum())
        self._last_bad = bool(bad[-1])
        return None


class MeasurableRange(_Passive):
    """A reading at or beyond the end of the sensor's measurable range ``[low, high]`` (or
    one the sensor marks as clipped) is saturated: the true value may be anything beyond."""

    def __init__(self, quantity: str, sensor: str, low: float, high: float) -> None:
        self.quantity, self.sensor, self.low, self.high = quantity, sensor, low, high

    def check(self, reading: Reading) -> Trip | None:
        low, high = reading.extremes
        if self.low < low and high < self.high and (reading.clipped is None
                                                    or not reading.clipped.any()):
            return None
        v = reading.values
        out = (v >= self.high) | (v <= self.low)
        if reading.clipped is not None:
            out = out | reading.clipped
        if not out.any():
            return None
        i = int(np.flatnonzero(out)[0])
        t, value = float(reading.t[i]), float(v[i])
        return Trip("saturated", self.quantity,
                    f"sensor saturated: {self.sensor} reads {_fmt(value, self.quantity)} at "
                    f"t = {t:.6g} s, at the end of its measurable range "
                    f"[{_fmt(self.low, self.quantity)}, {_fmt(self.high, self.quantity)}]: "
                    f"the true {self.quantity} may be anything beyond", t, value=value,
                    limit=self.high if value > 0 else self.low)


class UpperLimit(_Passive):
    """``values`` (their magnitude with ``magnitude``) above ``limit`` + ``tolerance`` trip as
    ``name`` (the ``[limits]`` key)."""

    def __init__(self, name: str, quantity: str, limit: float, *, magnitude: bool = False,
                 tolerance: float = 0.0) -> None:
        self.name, self.quantity, self.limit = name, quantity, limit
        self.magnitude, self.tolerance = magnitude, tolerance

    def check(self, reading: Reading) -> Trip | None:
        low, high = reading.extremes
        bound = self.limit + self.tolerance
        if (max(-low, high) if self.magnitude else high) <= bound:
            return None
        v = np.abs(reading.values) if self.magnitude else reading.values
        return _limit_trip(self, reading, v > bound, ">")


class LowerLimit(_Passive):
    """``values`` below ``limit`` − ``tolerance`` trip as ``name``."""

    def __init__(self, name: str, quantity: str, limit: float, *,
                 tolerance: float = 0.0) -> None:
        self.name, self.quantity, self.limit, self.tolerance = name, quantity, limit, tolerance

    def check(self, reading: Reading) -> Trip | None:
        if reading.extremes[0] >= self.limit - self.tolerance:
            return None
        return _limit_trip(self, reading, reading.values < self.limit - self.tolerance, "<")


def _limit_trip(check: UpperLimit | LowerLimit, reading: Reading, beyond: np.ndarray,
                relation: str) -> Trip | None:
    """The trip of ``check`` at the first reading where ``beyond`` (bool, the readings'
    shape) holds, its message "<value> <relation> limit …"; None where it holds nowhere."""
    if not beyond.any():
        return None
    i = int(np.flatnonzero(beyond)[0])
    t, value = float(reading.t[i]), float(reading.values[i])
    return Trip(check.name, check.quantity,
                f"{check.quantity} {_fmt(value, check.quantity)} {relation} limit "
                f"{_fmt(check.limit, check.quantity)} ([limits] {check.name}) at "
                f"t = {t:.6g} s", t, value=value, limit=check.limit)


def stuck_run_length(samples: np.ndarray, opportunities: float = 1.0,
                     minimum: int = 20) -> int | None:
    """How many equal readings in a row betray a frozen sensor, from ``samples`` of its noise
    at rest (raw, consecutive), for a run that will read about ``opportunities`` samples (each
    a chance of a false alarm): the run length L with opportunities · p^(L−1) <
    :data:`STUCK_FALSE_ALARM`, p the upper :data:`STUCK_CONFIDENCE` bound (Wilson) of the
    probability that two consecutive readings are equal — a point estimate from a few dozen
    readings may be far too low (0 equal pairs of 24 for a channel whose readings repeat one
    time in seven) and would make a healthy sensor trip. None when the readings barely move
    (the bound reaches :data:`STUCK_MAX_P`: a noise-free signal cannot show a freeze), or when
    fewer than ``minimum`` (at least 2) samples were given."""
    x = np.asarray(samples, dtype=float)
    x = x[np.isfinite(x)]
    if x.shape[0] < max(2, minimum):
        return None
    n = x.shape[0] - 1                                  # pairs of consecutive readings
    share = int(np.count_nonzero(x[1:] == x[:-1])) / n
    z2 = STUCK_Z * STUCK_Z
    p = (share + z2 / (2 * n) + STUCK_Z * math.sqrt(share * (1 - share) / n
                                                    + z2 / (4 * n * n))) / (1 + z2 / n)
    if p >= STUCK_MAX_P:
        return None
    budget = STUCK_FALSE_ALARM / max(float(opportunities), 1.0)
    return max(5, 1 + math.ceil(math.log(budget) / math.log(p)))


def reads_in_run(duration: float, rate: float) -> float:
    """About how many readings a sensor sampled at ``rate`` S/s gives in a run whose protocol
    lasts ``duration`` s, with 600 s for the set-up (contact search, approach): each is a chance
    of a false frozen-reading alarm (the ``opportunities`` of :func:`stuck_run_length`)."""
    return (duration + 600.0) * rate


def frozen_reading_check(quantity: str, sensor: str, samples: np.ndarray, t: float,
                         opportunities: float = 1.0) -> StuckReadings | None:
    """The frozen-reading check of ``sensor`` learnt from ``samples`` of it (consecutive raw
    readings, shape (n,), at least 20, the last taken at rig time ``t`` s): the tare's, or
    the first of a run, for a run that reads about ``opportunities`` samples. The run length
    follows (:func:`stuck_run_length`) from the readings
    up to their last change — however few: the smoothed estimate is then cautious — so that
    a freeze that began inside the samples does not pass for a quiet sensor; when their
    trailing run of equal readings is already that long, the sensor froze during the samples
    and LimitTripped ("stuck") is raised. None when the samples do not show the sensor's
    noise (a noise-free signal, or one frozen from its first sample: the two cannot be told
    apart), or when fewer than 20 were given. The check goes on from the samples' trailing
    run (when the readings it gets are in the samples' units)."""
    x = np.asarray(samples, dtype=float)
    x = x[np.isfinite(x)]
    changes = np.flatnonzero(x[1:] != x[:-1])
    if x.shape[0] < 20 or changes.shape[0] == 0:
        return None
    tail = x.shape[0] - 1 - int(changes[-1])          # equal readings after the last change
    run_length = stuck_run_length(x[:x.shape[0] - tail + 1], opportunities, minimum=2)
    if run_length is None:
        return None
    if tail >= run_length:
        raise LimitTripped(Trip(
            "stuck", quantity, f"sensor fault: {sensor}: its last {tail} {quantity} readings "
                               f"up to t = {t:.6g} s are the same, where its noise makes that "
                               f"improbable (< {STUCK_FALSE_ALARM:g}): the reading is frozen",
            t))
    return StuckReadings(quantity, sensor, run_length, last=float(x[-1]), run=tail)


class StuckReadings(_Passive):
    """``run_length`` equal readings in a row (see :func:`stuck_run_length`) trip as a frozen
    sensor: a frozen reading hides what the sample really does. ``last`` and ``run``: the
    reading before the first one checked and how many equal ones ended there (the run a
    freeze has already lasted)."""

    def __init__(self, quantity: str, sensor: str, run_length: int, *,
                 last: float = math.nan, run: int = 0) -> None:
        self.quantity, self.sensor, self.run_length = quantity, sensor, run_length
        self._run = run
        self._last = last

    def check(self, reading: Reading) -> Trip | None:
        v = reading.values
        if v.shape[0] == 0:
            return None
        n = v.shape[0]
        changes = np.nonzero(v[1:] != v[:-1])[0]   # reading i+1 differs from reading i
        if float(v[0]) != self._last:
            self._run = 0
        self._last = float(v[-1])
        if changes.shape[0] == 0:
            self._run += n
            longest = self._run
        else:
            longest = self._run + int(changes[0]) + 1     # the run the block continues
            if n > self.run_length and changes.shape[0] > 1:
                longest = max(longest, int((changes[1:] - changes[:-1]).max()))
            self._run = n - 1 - int(changes[-1])
        if longest < self.run_length:
            return None
        t = float(reading.t[-1])
        return Trip("stuck", self.quantity,
                    f"sensor fault: {self.sensor} read the same {self.quantity} "
                    f"({_fmt(float(v[-1]), self.quantity)}) {longest} times in a row up to "
                    f"t = {t:.6g} s, where its noise makes that improbable "
                    f"(< {STUCK_FALSE_ALARM:g}): the reading is frozen", t)


def _quadratic(t: np.ndarray, f: np.ndarray) -> tuple[float, float, float]:
    """(value, slope, curvature/2) at t = 0 of the least-squares parabola through (t, f);
    the curvature is 0 for fewer than 5 points (then a line)."""
    if t.shape[0] < 5:
        slope, value = np.polyfit(t, f, 1)
        return float(value), float(slope), 0.0
    curve, slope, value = np.polyfit(t, f, 2)
    return float(value), float(slope), float(curve)


def _first_crossing(value: float, slope: float, curve: float, limit: float) -> float | None:
    """The first τ >= 0 at which value + slope·τ + curve·τ² reaches ``limit`` — the earlier
    of the parabola's crossing and its tangent line's (a conservative guess where the force
    is bending down) — or None when neither rises to it. The roots are taken in the form
    2q / (slope ± √(slope² + 4·curve·q)), q = limit − value, exact also for a tiny curvature."""
    q = limit - value
    if q <= 0:
        return 0.0
    found = [q / slope] if slope > 0 else []
    disc = slope * slope + 4.0 * curve * q
    if disc >= 0:
        root = math.sqrt(disc)
        for denom in (slope + root, slope - root):
            if denom > 0:
                found.append(2.0 * q / denom)
    return min(found) if found else None


class PredictedForce:
    """Stop the stage when the force will cross ``limit`` before the next check can act.

    A least-squares parabola through the last ``window`` s of force (a line for fewer than 5
    samples) predicts when it crosses the limit (in magnitude); the earlier of the parabola's
    crossing and its tangent's is taken. When that is within ``horizon`` s of the newest
    sample (the next reading's time) and before the commanded motion ends (after it the
    plate stands still and the force only relaxes), the trip is scheduled at the predicted
    crossing (``at``): the engine stops the stage then, so the trip's margin does not grow
    with the rate, and the curvature of a packing's rising force does not make it late."""

    quantity = "force"
    #: the stop aims at this share below the limit: the readings lag the true force (the
    #: sensor's filter) and a parabola underestimates a stiffening packing's rise
    AIM_BELOW = 0.01

    #: the force is watched closely (one chunk at a time, the crossing predicted) from this
    #: share of the limit on; below it :meth:`quiet_time` may let the engine read longer
    CLOSE = 0.5
    #: :meth:`quiet_time` is the doubling-time bound divided by this
    QUIET_SAFETY = 4.0
    #: the fit keeps at least this many samples, however long ago (a slowly sampled force)
    FIT_POINTS = 6

    def __init__(self, limit: float, horizon: float, usual_read: float, window: float = 0.3,
                 name: str = "max_force") -> None:
        """``limit`` N (in magnitude); ``horizon`` s: how long after a reading the next one
        comes while the force is close to the limit (one block); ``usual_read`` s: how long
        the engine reads at a time otherwise; ``window`` s of force are fitted; ``name``:
        the limit's name in the rig file."""
        self.limit, self.horizon, self.window, self.name = limit, horizon, window, name
        self.usual_read = usual_read
        self._t: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._held = 0              # samples in _t
        self._motion_end = -math.inf
        self._since = -math.inf
        self._pressing = False
        self._newest = -math.inf
        self._level = math.inf
        # (end time, smallest |force|) of the chunks since the motion started, both
        # increasing: a chunk is dropped once a later one reads as low (see quiet_time)
        self._low_t: list[float] = []
        self._low_f: list[float] = []
        self._base = math.inf       # the smallest |force| since the motion started

    def commanded(self, motion: CommandedMotion | None) -> None:
        self._motion_end = -math.inf if motion is None else motion.end
        # the force before a new motion started says nothing of its rise
        self._since = math.inf if motion is None else motion.t0
        self._pressing = motion is not None and motion.target > motion.x0
        self._t, self._f = [], []
        self._held = 0
        self._low_t, self._low_f = [], []
        self._level, self._base = math.inf, math.inf

    def quiet_time(self) -> float:
        """How long (s) after the newest reading the force cannot reach :data:`CLOSE` × the
        limit — how long the engine may wait for its next reading. Infinite while the plate
        stands still or moves away from the packing (the force only relaxes then); 0 once
        the force is close to the limit (the engine then reads one block at a time, and the
        crossing is predicted ``horizon`` s, one block, ahead); ``usual_read`` s at least.

        The bound: a rise that grew from an unknown moment t_c as c·(t − t_c)^a, for any
        a > 0, needs at least τ₂·log₂(L/E) to grow from E to L, where τ₂ is the time it took
        to double to E (τ₂·(x^(1/a) − 1)/(1 − 2^(−1/a)) is smallest as a → ∞). The rise is
        the force above the smallest reading since the motion started (the load the packing
        already carried); its doubling time is read conservatively (from the end of the
        last chunk that read at most half the rise), and the bound is divided by
        :data:`QUIET_SAFETY` for rises that are sums of such terms."""
        if not self._pressing or self._newest >= self._motion_end:
            return math.inf
        level, close, base = self._level, self.CLOSE * self.limit, self._base
        if not level < close:
            return 0.0
        if not base < level:
            return self.usual_read
        # the end of the latest chunk that read at most half the rise (the values increase)
        i = bisect.bisect_right(self._low_f, 0.5 * (level + base)) - 1
        if i < 0:
            return self.usual_read
        doubling = self._newest - self._low_t[i]
        return max(self.usual_read,
                   doubling * math.log2((close - base) / (level - base)) / self.QUIET_SAFETY)

    def _remember(self, t: np.ndarray, f: np.ndarray,
                  extremes: tuple[float, float] | None = None) -> None:
        """Keep the newest chunk's end and smallest |force| (for :meth:`quiet_time`);
        ``extremes``: the (smallest, largest) of ``f`` when known."""
        if extremes is not None and (extremes[0] >= 0.0 or extremes[1] <= 0.0):
            low, high = sorted((abs(extremes[0]), abs(extremes[1])))   # one sign: |f| too
        else:
            magnitude = np.abs(f)
            low, high = float(magnitude.min()), float(magnitude.max())
        while self._low_f and self._low_f[-1] >= low:
            del self._low_t[-1], self._low_f[-1]
        self._low_t.append(float(t[-1]))
        self._low_f.append(low)
        self._base = min(self._base, low)
        self._newest = float(t[-1])
        self._level = high

    def check(self, reading: Reading) -> Trip | None:
        low, high = reading.extremes
        known: tuple[float, float] | None = None
        if math.isfinite(low) and math.isfinite(high) and float(reading.t[0]) >= self._since:
            t, f, known = reading.t, reading.values, (low, high)   # all finite, this motion's
        else:
            good = np.isfinite(reading.values) & (reading.t >= self._since)
            t, f = reading.t[good], reading.values[good]
        if t.shape[0] == 0:
            return None
        self._remember(t, f, known)
        self._t.append(t)
        self._f.append(f)
        self._held += t.shape[0]
        newest = float(t[-1])
        # the last ``window`` s, and at least FIT_POINTS samples (a slowly sampled force)
        while len(self._t) > 1 and newest - float(self._t[1][0]) >= self.window and \
                self._held - self._t[0].shape[0] >= self.FIT_POINTS:
            self._held -= self._t[0].shape[0]
            del self._t[0], self._f[0]
        if self._level < self.CLOSE * self.limit:   # far from the limit: nothing to fit
            return None
        n = self._held
        if n < 4:
            return None
        stride = max(1, n // 512)      # a curve needs few points: bounded cost at 250 kS/s
        tt = np.concatenate([c[::stride] for c in self._t]) - newest
        ff = np.concatenate([c[::stride] for c in self._f])
        level, slope, curve = _quadratic(tt, ff)      # the force near the newest sample
        sign = math.copysign(1.0, level)
        ahead = _first_crossing(sign * level, sign * slope, sign * curve,
                                (1.0 - self.AIM_BELOW) * self.limit)
        if ahead is None:
            return None
        crossing = newest + ahead
        if crossing > min(newest + self.horizon, self._motion_end):
            return None
        at = max(crossing, newest)
        return Trip("predicted_force", "force",
                    f"force {level:.4g} N rising at {slope:.4g} N/s crosses the limit "
                    f"{self.limit:.4g} N ([limits] {self.name}) at t = {crossing:.6g} s: "
                    f"stage stopped then", newest, at=at, value=level, limit=self.limit)


# ------------------------------------------------------------------------------ stage checks
class TravelWindow(_Passive):
    """Measured positions outside ``[low, high]`` (m, stage coordinate) trip as ``travel``."""

    quantity = "position"

    def __init__(self, low: float, high: float) -> None:
        self.low, self.high = low, high

    def check(self, reading: Reading) -> Trip | None:
        low, high = reading.extremes
        if self.low <= low and high <= self.high:
            return None
        v = reading.values
        out = (v < self.low) | (v > self.high)
        if not out.any():
            return None
        i = int(np.flatnonzero(out)[0])
        t, value = float(reading.t[i]), float(v[i])
        return Trip("travel", "position",
                    f"position {value * 1e3:.6g} mm outside the travel window "
                    f"[{self.low * 1e3:.6g}, {self.high * 1e3:.6g}] mm at t = {t:.6g} s",
                    t, value=value, limit=self.high if value > self.high else self.low)


class StageHealthy(_Passive):
    """The stage controller's first fault (motion error, limit switch) or a servo drop."""

    quantity = "stage"

    def __init__(self, stage: str) -> None:
        self.stage = stage

    def check(self, reading: Reading) -> Trip | None:
        health = reading.health
        problem = None if health is None else health.problem()
        if problem is None:
            return None
        t = float(reading.t[-1])
        return Trip("stage_fault", "stage", f"stage fault: {self.stage}: {problem} "
                                            f"(seen at t = {t:.6g} s)", t)


class FollowingError:
    """The measured position against the commanded path: more than ``tolerance`` m off
    (plus the lag a trapezoid with ``acceleration`` m/s² shows against a constant-velocity
    path, v²/2a) trips as ``following_error``."""

    quantity = "position"

    def __init__(self, tolerance: float, acceleration: float | None = None) -> None:
        self.tolerance, self.acceleration = tolerance, acceleration
        self._motion: CommandedMotion | None = None
        self._allowance = tolerance

    def commanded(self, motion: CommandedMotion | None) -> None:
        self._motion = motion
        lag = 0.0
        if motion is not None and self.acceleration:
            lag = motion.velocity ** 2 / (2 * self.acceleration)
        self._allowance = self.tolerance + lag

    def check(self, reading: Reading) -> Trip | None:
        motion = self._motion
        if motion is None:
            return None
        if reading.values.shape[0] == 1 and abs(float(reading.values[0]) - motion.position_at(
                float(reading.t[0]))) <= self._allowance:
            return None      # a stage poll on its path (a NaN goes on below, as ever)
        err = np.abs(reading.values - motion.position(reading.t))
        off = err > self._allowance
        if not off.any():
            return None
        i = int(np.flatnonzero(off)[0])
        t = float(reading.t[i])
        return Trip("following_error", "position",
                    f"following error {err[i] * 1e3:.4g} mm > {self._allowance * 1e3:.4g} mm "
                    f"([limits] max_following_error {self.tolerance * 1e3:.4g} mm) at "
                    f"t = {t:.6g} s: the stage at {reading.values[i] * 1e3:.6g} mm, the "
                    f"commanded path at {float(motion.position(reading.t[i:i + 1])[0]) * 1e3:.6g}"
                    f" mm", t, value=float(err[i]), limit=self._allowance)


# ------------------------------------------------------------------------------ coverage
class _Track:
    """Coverage of one quantity: readings count as covering the time since the previous
    one when they come at most ``max_interval`` s apart."""

    def __init__(self, quantity: str, max_interval: float) -> None:
        self.quantity, self.max_interval = quantity, max_interval
        self.watched = self.checked = 0.0
        self.samples = 0
        self.gaps: list[tuple[float, float]] = []
        self._since: float | None = None
        self._last: float | None = None

    def watch(self, t: float) -> None:
        if self._since is None:
            self._since = self._last = t

    def add(self, times: np.ndarray) -> None:
        self.samples += int(times.shape[0])
        if self._last is None or times.shape[0] == 0:
            return
        first, newest = float(times[0]), float(times[-1])
        if newest <= self._last:
            return
        gap = first - self._last
        if gap > self.max_interval:
            self.gaps.append((self._last, first))
            self.checked += newest - first
        else:
            self.checked += newest - self._last
        self._last = newest

    def unwatch(self, t: float) -> None:
        if self._since is None or self._last is None:
            return
        tail = t - self._last
        if tail > self.max_interval:
            self.gaps.append((self._last, t))
        elif tail > 0:
            self.checked += tail
        self.watched += max(t - self._since, 0.0)
        self._since = self._last = None

    def report(self, bad: int) -> Coverage:
        return Coverage(self.quantity, self.watched, min(self.checked, self.watched),
                        self.samples, bad, tuple(self.gaps))


# ------------------------------------------------------------------------------ the monitor
class SafetyMonitor:
    """The checks of one run (or manual move) and the coverage of what they watched.

    Args:
        checks: the checks (:class:`Check`), in the order they run on each reading.
        intervals: watched quantity → the largest spacing (s) of its readings that still
            counts as covered (about 1.5 sample periods for a sampled sensor).
    """

    def __init__(self, checks: Iterable[Check], intervals: Mapping[str, float]) -> None:
        self.checks = list(checks)
        self._by_quantity: dict[str, list[Check]] = {}
        for check in self.checks:
            self._by_quantity.setdefault(check.quantity, []).append(check)
        self._tracks = {q: _Track(q, dt) for q, dt in intervals.items()}
        self._quiet = [c.quiet_time for c in self.checks if hasattr(c, "quiet_time")]

    def add(self, check: Check) -> None:
        """One more check from now on (e.g. a frozen-reading check once a tare has measured
        the sensor's noise)."""
        self.checks.append(check)
        self._by_quantity.setdefault(check.quantity, []).append(check)
        if hasattr(check, "quiet_time"):
            self._quiet.append(check.quiet_time)

    def observe(self, reading: Reading) -> Trip | None:
        """Run the checks of ``reading.quantity`` on it (every one, in order) and count it as
        checked; returns the first trip (None: go on). A trip with ``at`` in the future is a
        scheduled stop (a predicted crossing)."""
        first: Trip | None = None
        for check in self._by_quantity.get(reading.quantity, ()):
            trip = check.check(reading)
            if trip is not None and (first is None or (first.at is not None
                                                       and trip.at is None)):
                first = trip
        track = self._tracks.get(reading.quantity)
        if track is not None:
            track.add(reading.t)
        return first

    def commanded(self, motion: CommandedMotion | None) -> None:
        """Tell every check about the stage's new motion (None: stopped, nothing commanded)."""
        for check in self.checks:
            check.commanded(motion)

    def quiet_time(self) -> float:
        """How long (s) after the newest readings every check can wait for the next ones
        (the smallest of the checks' ``quiet_time``; a check without one never needs to
        be read sooner than the engine reads anyway)."""
        return min((q() for q in self._quiet), default=math.inf)

    def watch(self, quantities: Sequence[str], t: float) -> None:
        """From rig time ``t`` on, ``quantities`` must be read without gaps."""
        for q in quantities:
            if q in self._tracks:
                self._tracks[q].watch(t)

    def unwatch(self, quantities: Sequence[str], t: float) -> None:
        """``quantities`` are no longer watched after ``t`` (the data up to ``t`` must have
        been read: what was not is a gap)."""
        for q in quantities:
            if q in self._tracks:
                self._tracks[q].unwatch(t)

    def coverage(self) -> dict[str, Coverage]:
        """Every watched quantity's coverage so far (unwatch first to close a stretch)."""
        bad: dict[str, int] = {}
        for check in self.checks:
            if isinstance(check, FiniteReadings):
                bad[check.quantity] = bad.get(check.quantity, 0) + check.tolerated
        return {q: track.report(bad.get(q, 0)) for q, track in self._tracks.items()}

    @staticmethod
    def unchecked(coverage: Mapping[str, Coverage]) -> Trip | None:
        """The first gap of ``coverage`` as a failure (None when every watched second was
        checked)."""
        for c in coverage.values():
            if c.gaps:
                t0, t1 = c.gaps[0]
                return Trip("unchecked", c.quantity,
                            f"unchecked time: no {c.quantity} reading passed the safety "
                            f"monitor from t = {t0:.6g} s to {t1:.6g} s "
                            f"({len(c.gaps)} gap(s), {100 * c.fraction:.4g} % of "
                            f"{c.watched:.6g} s checked)", t0)
        return None


def limit_or_none(limits: SafetyLimits, name: str) -> float | None:
    """``limits.<name>`` (None when not set)."""
    value = getattr(limits, name)
    return None if value is None else float(value)
