"""The limits of one run: the pre-flight on the connected rig, and the safety monitor that
holds the limits while the run (or a manual move) goes.

:func:`preflight` runs once the devices are connected and before anything moves. It refuses a
run whose limits are missing (real hardware), lie beyond what the hardware can do or measure
(a force trip above the load cell's measurable range can never fire), whose plan the rig
cannot follow (strain, rate, pressure range, travel) or whose data would not fit on the
disk. :func:`run_monitor` and :func:`manual_monitor` build the
:class:`~protocols.engine.safety.SafetyMonitor` with the checks the rig's devices need.
Only device interfaces are used; units SI.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

from drivers.interfaces import ForceSensor
from drivers.limits import SafetyLimits
from drivers.rig import Rig

from ..plan import Protocol, ProtocolError, rig_capabilities
from .recording import disk_problem
from .result import Trip
from .safety import (
    Check,
    FiniteReadings,
    FollowingError,
    LowerLimit,
    MeasurableRange,
    PredictedForce,
    Reading,
    SafetyMonitor,
    StageHealthy,
    TravelWindow,
    UpperLimit,
)

__all__ = ["PreflightError", "preflight", "preflight_devices", "plan_travel_problem",
           "run_monitor",
           "manual_monitor", "travel_window", "TRIP_CHUNK", "STAGE_POLL"]

TRIP_CHUNK = 0.1        # s: the force is read and checked in chunks this long (or longer
                        # while the monitor's quiet time allows, see StageWatch.read_chunk)
CLOSE_CHUNK = 0.02      # s: ... and in blocks this long (or one sample) once the force is
                        # close to its limit: the stop is predicted one block ahead
STAGE_POLL = 0.5        # s: the stage's position and the controller's status are read this often
#: how far the measured pressure may pass its limit before it trips: a share of the span
PRESSURE_TOLERANCE = 0.02


class PreflightError(ValueError):
    """The run cannot start: a limit is missing, beyond the hardware, or the plan leaves it.

    Attributes: problems: every problem found (the message lists them)."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = problems
        super().__init__(problems[0] if len(problems) == 1 else
                         f"{len(problems)} problems:\n  " + "\n  ".join(problems))


def _mm(x: float | None, default: str) -> str:
    return default if x is None else f"{x * 1e3:.4g} mm"


def travel_window(rig: Rig, limits: SafetyLimits) -> tuple[float, float]:
    """The positions (m) the plate of ``rig`` may take under ``limits``
    (:meth:`SafetyLimits.travel_window` of the stage's travel)."""
    return limits.travel_window(rig.stage.travel_limits)


def plan_travel_problem(limits: SafetyLimits, protocol: Protocol,
                        contact: float | None) -> str | None:
    """Why the strain plan on a packing touching at ``contact`` (m, stage coordinate) would
    leave the travel window of ``limits``, or None."""
    if protocol.control != "strain" or contact is None or not protocol.height:
        return None
    lo, hi = limits.travel_min, limits.travel_max
    for i, step in enumerate(protocol.steps):
        for position in (contact + step.high * protocol.height,
                         contact + step.low * protocol.height):
            if (lo is not None and position < lo) or (hi is not None and position > hi):
                return (f"step[{i}] '{step.name}' moves the plate to {_mm(position, '')}, "
                        f"outside the travel window [{_mm(lo, '-inf')}, {_mm(hi, 'inf')}] of "
                        f"[limits] (contact at {_mm(contact, '')})")
    return None


def _outside(limits: SafetyLimits, keys: tuple[str, ...], span: tuple[float, float],
             what: str, fmt: Callable[[float], str]) -> list[str]:
    """A problem for each of the ``[limits]`` ``keys`` that is set and lies outside
    ``span`` (low, high; SI): "… lies outside ``what``", the value written with ``fmt``."""
    low, high = span
    return [f"[limits] {key} = {fmt(value)} lies outside {what}"
            for key in keys if (value := getattr(limits, key)) is not None
            and not low <= value <= high]


def _range_problems(rig: Rig, protocol: Protocol, limits: SafetyLimits) -> list[str]:
    """Limits beyond what the connected devices can do or measure."""
    problems: list[str] = []
    stage = rig.stage if "stage" in rig.devices else None
    if stage is not None:
        smin, smax = stage.travel_limits
        problems += _outside(limits, ("travel_min", "travel_max"), (smin, smax),
                             f"the stage's travel [{_mm(smin, '')}, {_mm(smax, '')}]",
                             lambda x: _mm(x, ""))
    force = rig.force if "force" in rig.devices else None
    if force is not None and limits.max_force is not None:
        lo, hi = force.input_range
        if force.capacity is not None and limits.max_force > force.capacity:
            problems.append(f"[limits] max_force = {limits.max_force:.4g} N exceeds the load "
                            f"cell's rated capacity {force.capacity:.4g} N ([devices.force] "
                            f"capacity)")
        elif limits.max_force >= hi:
            problems.append(f"[limits] max_force = {limits.max_force:.4g} N is beyond what "
                            f"{force.name} can measure, {hi:.4g} N (input range ±"
                            f"{force.v_range:g} V × {force.calibration:.4g} N/V): a larger "
                            f"force reads clipped and the limit could never trip; lower "
                            f"max_force or widen the input range")
    pressure = rig.pressure if "pressure" in rig.devices else None
    if pressure is not None:
        plo, phi = pressure.pressure_range
        problems += _outside(limits, ("min_pressure", "max_pressure"), (plo, phi),
                             f"the pressure channel's range [{plo:g}, {phi:g}] Pa",
                             lambda x: f"{x:g} Pa")
    strain = rig.strain if "strain" in rig.devices else None
    if strain is not None and limits.max_strain is not None and protocol.control == "stress":
        _, shi = strain.measurable_range
        if limits.max_strain >= shi:
            problems.append(f"[limits] max_strain = {limits.max_strain:g} is beyond what "
                            f"{strain.name} can measure, {shi:g} (its measurable_range): the "
                            f"limit could never trip")
    return problems


def _plan_problems(rig: Rig, protocol: Protocol, limits: SafetyLimits) -> list[str]:
    """The plan against the rig's pressure window and travel window (no device asked)."""
    problems: list[str] = []
    if protocol.control == "stress":
        for i, step in enumerate(protocol.steps):
            if limits.max_pressure is not None and step.high > limits.max_pressure:
                problems.append(f"step[{i}] '{step.name}': pressure {step.high:g} Pa above "
                                f"[limits] max_pressure = {limits.max_pressure:g} Pa")
                break
            if limits.min_pressure is not None and step.low < limits.min_pressure:
                problems.append(f"step[{i}] '{step.name}': pressure {step.low:g} Pa below "
                                f"[limits] min_pressure = {limits.min_pressure:g} Pa")
                break
    start = rig.experiment.start_position
    if "stage" in rig.devices and start is not None:
        why = limits.travel_problem(start)
        if why:
            problems.append(f"start position: {why}")
    why = plan_travel_problem(limits, protocol, rig.experiment.contact_position)
    if why:
        problems.append(why)
    return problems


def preflight(rig: Rig, protocol: Protocol, limits: SafetyLimits, *,
              out_dir: Path | None = None, expected_bytes: float = 0.0) -> None:
    """What can be checked before any device is touched: the limits a rig with real
    hardware must set (and a real load cell's capacity), the plan against the pressure and
    travel windows, the disk space for the run's data. Then :func:`preflight_devices` checks
    what needs the connected devices.

    Raises: PreflightError listing every problem and what to add or change."""
    problems: list[str] = []
    if not rig.simulated:
        missing = limits.missing(rig.devices)
        if missing:
            problems.append(f"rig {rig.source} has real hardware but no explicit safety "
                            f"limit for it: add to its [limits] table: {'; '.join(missing)}")
        force = rig.force if "force" in rig.devices else None
        if force is not None and force.capacity is None:
            problems.append(f"{force.name}: a real load cell must state its rated capacity "
                            f"([devices.force] capacity, N)")
    problems += _plan_problems(rig, protocol, limits)
    if out_dir is not None:
        why = disk_problem(Path(out_dir), expected_bytes)
        if why:
            problems.append(why)
    if problems:
        raise PreflightError(problems)


def preflight_devices(rig: Rig, protocol: Protocol, limits: SafetyLimits) -> None:
    """With the devices connected: limits beyond what they can do or measure, and the plan
    against the rig's capabilities (strain and rate the stage allows, the pressure range).

    Raises: PreflightError listing every problem."""
    problems = [f"{rig.source}: {p}" for p in _range_problems(rig, protocol, limits)]
    try:
        protocol.validate(rig_capabilities(rig, protocol,
                                           contact_position=rig.experiment.contact_position))
    except ProtocolError as exc:
        problems.append(str(exc))
    if problems:
        raise PreflightError(problems)


#: S/s: below this force sample rate the force limit acts on samples so far apart that a
#: fast ramp can pass it between two of them by more than 2 % (see safety_notes)
MIN_FORCE_RATE = 20.0


def safety_notes(rig: Rig, protocol: Protocol, limits: SafetyLimits) -> list[str]:
    """What the run's limits can and cannot promise on this rig, in words, for the run's
    metadata and the user: a force limit on a force sampled below :data:`MIN_FORCE_RATE`
    holds only to within what the force does between two samples."""
    notes: list[str] = []
    if protocol.control == "strain" and force_limit(rig.force, limits) is not None and \
            rig.force.rate < MIN_FORCE_RATE:
        notes.append(f"the force is sampled at {rig.force.rate:g} S/s: the force limit is "
                     f"checked every {1.0 / rig.force.rate:.3g} s and a fast rise can pass it "
                     f"between two samples; at {MIN_FORCE_RATE:g} S/s or more it holds to "
                     f"within 2 % (acquire faster and record block means with --record-rate "
                     f"to keep the data small)")
    return notes


# ------------------------------------------------------------------------------ monitors
def force_limit(force: ForceSensor, limits: SafetyLimits) -> tuple[str, float] | None:
    """(name, N) of the force trip: ``max_force``, or the load cell's ``capacity`` when the
    rig file sets no trip (never above the capacity); None when neither is known."""
    options = [(v, k) for k, v in (("max_force", limits.max_force),
                                   ("capacity", force.capacity)) if v is not None]
    if not options:
        return None
    value, name = min(options)
    return name, float(value)


def _force_checks(force: ForceSensor, limits: SafetyLimits, horizon: float) -> list[Check]:
    checks: list[Check] = [FiniteReadings("force", force.name, limits.tolerated_bad_samples),
                           _ForceRange(force)]
    trip = force_limit(force, limits)
    if trip is not None:
        name, value = trip
        checks += [UpperLimit(name, "force", value, magnitude=True),
                   PredictedForce(value, horizon, TRIP_CHUNK, name=name)]
    return checks


class _ForceRange(MeasurableRange):
    """The load cell's input range (where it clips) — it moves with the tare offset, so it is
    read again whenever the sensor's offset or calibration changed — with the samples the
    sensor itself reports clipped."""

    def __init__(self, force: ForceSensor) -> None:
        super().__init__("force", force.name, -math.inf, math.inf)
        self._force = force
        self._for: tuple[float, float] | None = None

    def check(self, reading: Reading) -> Trip | None:
        key = (self._force.offset, self._force.calibration)
        if key != self._for:
            self.low, self.high = self._force.input_range
            self._for = key
        return super().check(reading)


def _stage_checks(rig: Rig, limits: SafetyLimits) -> list[Check]:
    stage = rig.stage
    lo, hi = travel_window(rig, limits)
    return [StageHealthy(stage.name), TravelWindow(lo, hi),
            FollowingError(limits.following_error, stage.acceleration)]


def chunk_samples(force: ForceSensor) -> int:
    """Samples of one block of force as the engine reads it: ``CLOSE_CHUNK`` s worth, at
    least one, at most the sensor's configured block."""
    return max(1, min(force.block_size, int(round(force.rate * CLOSE_CHUNK))))


def run_monitor(rig: Rig, protocol: Protocol, limits: SafetyLimits) -> SafetyMonitor:
    """The safety monitor of a run of ``protocol`` on the connected ``rig``."""
    checks: list[Check] = []
    intervals: dict[str, float] = {}
    if protocol.control == "strain":
        force = rig.force
        chunk_period = chunk_samples(force) / force.rate
        checks += _force_checks(force, limits, horizon=chunk_period)
        checks += _stage_checks(rig, limits)
        if limits.max_strain is not None:
            checks.append(UpperLimit("max_strain", "strain", limits.max_strain))
        intervals["force"] = 1.5 / force.rate
        intervals["position"] = intervals["stage"] = STAGE_POLL + chunk_period + 1e-6
    else:
        pc, ss = rig.pressure, rig.strain
        plo, phi = pc.measurable_range
        span = phi - plo
        checks += [FiniteReadings("pressure", pc.name, limits.tolerated_bad_samples),
                   MeasurableRange("pressure", pc.name, plo - 0.05 * span, phi)]
        if limits.max_pressure is not None:
            checks.append(UpperLimit("max_pressure", "pressure", limits.max_pressure,
                                     tolerance=PRESSURE_TOLERANCE * span))
        if limits.min_pressure is not None:
            checks.append(LowerLimit("min_pressure", "pressure", limits.min_pressure,
                                     tolerance=PRESSURE_TOLERANCE * span))
        slo, shi = ss.measurable_range
        checks += [FiniteReadings("strain", ss.name, limits.tolerated_bad_samples),
                   MeasurableRange("strain", ss.name, slo, shi)]
        if limits.max_strain is not None:
            checks.append(UpperLimit("max_strain", "strain", limits.max_strain))
        intervals["pressure"] = 1.5 / pc.rate
        intervals["strain"] = 1.5 / ss.rate
    return SafetyMonitor(checks, intervals)


def manual_monitor(rig: Rig, limits: SafetyLimits) -> SafetyMonitor:
    """The safety monitor of a manual move of ``rig``'s stage: the travel window, the stage's
    health and following error, and the force limits when the rig has a force sensor."""
    checks = _stage_checks(rig, limits)
    chunk_period = (chunk_samples(rig.force) / rig.force.rate if "force" in rig.devices
                    else STAGE_POLL)
    intervals = {"position": STAGE_POLL + chunk_period + 1e-6}
    if "force" in rig.devices:
        checks += _force_checks(rig.force, limits, horizon=chunk_period)
        intervals["force"] = 1.5 / rig.force.rate
    return SafetyMonitor(checks, intervals)
