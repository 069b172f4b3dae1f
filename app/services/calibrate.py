"""``softrig calibrate force``: a guided multi-point calibration of a rig's load cell.

The procedure: measure the unloaded cell (zero), then each known load (a mass in g/kg, turned
into a force with the local gravity, or a force in N) the user places and enters one by one,
then the unloaded cell again (return to zero: the repeatability check). Each point waits
``settle`` s after the load is placed, then averages the raw signal (V) over ``average`` s.

A straight line V = V0 + F / S through the points (least squares, the known forces exact)
gives the sensitivity S in N/V and its standard uncertainty; the residuals, expressed in N,
give the non-linearity (largest |residual| in % of the largest load) and points repeated at
the same load give the repeatability (largest spread, % of the largest load). A calibration
beyond either tolerance is refused: nothing is written. Otherwise a calibration file (strict
JSON, :func:`drivers.load_cell.write_calibration`) records date, device, points and result;
the rig file refers to it with ``calibration_file``.

On a simulated rig, ``--simulate-masses`` places each load on the simulated cell itself
(``place_load``) so that the whole procedure runs without anybody; the simulated cell is then
given a true sensitivity ``--sim-true-error`` (default +2 %) away from its nominal one, so the
calibration has something to find. It is refused on a rig with real devices.
"""
from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from core.units import UnitError, parse_quantity

from .progress import AcquisitionProgress

if TYPE_CHECKING:                       # numpy and the drivers load when the command runs
    from drivers.interfaces import DeviceInfo, ForceSensor

#: Standard gravity, m/s² (CGPM 1901); use ``--gravity`` for the local value.
STANDARD_GRAVITY = 9.80665
#: the local gravity ``--gravity`` accepts, m/s² (the Earth's surface spans 9.76–9.84): a
#: value outside is a wrong unit or a typo, not a place
GRAVITY_RANGE = (9.7, 9.9)


@dataclass(frozen=True)
class Load:
    """A known load: force in N (compression positive), the mass in kg it came from (None
    when entered as a force), and the text the user gave."""

    force: float
    mass: float | None
    text: str


def parse_load(text: str, gravity: float = STANDARD_GRAVITY) -> Load:
    """A load from what the user typed: a mass (``"500 g"``, ``"1.2 kg"``) or a force
    (``"4.9 N"``); ``"0"`` is no load. ValueError (UnitError) when it is neither, or negative."""
    text = str(text).strip()
    if text in ("0", "0.0"):
        return Load(0.0, 0.0, text)
    mass: float | None
    try:
        mass = parse_quantity(text, "mass", name="load")
    except UnitError:
        try:
            force = parse_quantity(text, "force", name="load")
        except UnitError:
            raise UnitError("load", f"{text!r} is neither a mass (e.g. '500 g', '1 kg') nor a "
                                    f"force (e.g. '4.9 N')") from None
        mass = None
    else:
        force = mass * gravity
    if force < 0:
        raise UnitError("load", f"{text!r}: a load must not be negative")
    return Load(float(force), mass, text)


@dataclass(frozen=True)
class Point:
    """One measured calibration point: the load, the mean and standard deviation of the raw
    signal (V) over the averaging window, the number of samples, and the rig time (s) the
    window started."""

    load: Load
    mean: float
    std: float
    samples: int
    t: float


def measure(sensor: "ForceSensor", settle: float, average: float,
            say: Callable[[str], None] | None = None) -> tuple[float, float, int, float]:
    """Start ``sensor``, drop ``settle`` s of samples, average the raw signal (V) over the
    next ``average`` s, stop; with ``say``, how far it is every few seconds
    (:class:`~app.services.progress.AcquisitionProgress`). Returns (mean V, standard
    deviation V, samples, rig time of the first averaged sample)."""
    import numpy as np

    skip = int(round(settle * sensor.rate))
    need = max(2, int(round(average * sensor.rate)))
    progress = AcquisitionProgress("settling and averaging", skip + need, sensor.rate,
                                   say or (lambda _: None))
    kept: list[np.ndarray] = []
    t_first = math.nan
    got = 0
    sensor.start()
    try:
        while got < skip + need:
            block = sensor.read()
            progress.advance(len(block))
            lo = max(0, skip - got)
            hi = min(len(block), skip + need - got)
            if hi > lo:
                if not kept:
                    t_first = float(block.t[lo])
                kept.append(np.asarray(block.raw[lo:hi], dtype=float))
            got += len(block)
    finally:
        sensor.stop()
    v = np.concatenate(kept)
    return float(v.mean()), float(v.std(ddof=1)), int(v.size), t_first


@dataclass(frozen=True)
class Fit:
    """The calibration result (SI units; percentages of the largest load ``full_scale``).

    sensitivity: N/V; uncertainty: its standard uncertainty (N/V); expanded: the half-width
    of its 95 % interval (Student t with ``dof`` degrees of freedom), N/V; zero: V at no load;
    residuals: measured − known force per point, N; nonlinearity: max |residual|, %;
    repeatability: largest spread of the measured force among points at the same load, N
    (and ``repeatability_pct``, %).
    """

    sensitivity: float
    uncertainty: float
    expanded: float
    zero: float
    dof: int
    residuals: list[float]
    rms_residual: float
    max_residual: float
    full_scale: float
    nonlinearity: float
    repeatability: float
    repeatability_pct: float


def fit_points(points: Sequence[Point]) -> Fit:
    """Least-squares line V = V0 + F/S through ``points`` (see the module docstring).
    ValueError with fewer than 3 points or fewer than 2 distinct loads, or a zero slope."""
    import numpy as np
    from scipy import stats

    if len(points) < 3:
        raise ValueError(f"a calibration needs at least 3 points (zero and two loads, or a "
                         f"load and zero twice); got {len(points)}")
    f = np.array([p.load.force for p in points])
    v = np.array([p.mean for p in points])
    if np.unique(f).size < 2:
        raise ValueError("a calibration needs at least two different loads")
    fm, vm = f.mean(), v.mean()
    sxx = float(np.sum((f - fm) ** 2))
    b = float(np.sum((f - fm) * (v - vm)) / sxx)          # V per N
    if b == 0 or not math.isfinite(b):
        raise ValueError("the signal does not change with the load: is the load cell wired?")
    a = vm - b * fm
    res_v = v - (a + b * f)
    dof = len(points) - 2
    s2 = float(np.sum(res_v ** 2)) / dof if dof > 0 else 0.0
    u_b = math.sqrt(s2 / sxx)
    sens = 1.0 / b
    u_s = u_b / b ** 2
    residuals = res_v * sens                               # measured − known force, N
    measured = (v - a) * sens
    full_scale = float(np.max(np.abs(f)))
    spread = 0.0
    for load in np.unique(f):
        same = measured[f == load]
        if same.size > 1:
            spread = max(spread, float(same.max() - same.min()))
    max_res = float(np.max(np.abs(residuals)))
    return Fit(sensitivity=sens, uncertainty=u_s,
               expanded=float(stats.t.ppf(0.975, dof)) * u_s if dof > 0 else math.inf,
               zero=float(a), dof=dof, residuals=[float(r) for r in residuals],
               rms_residual=float(np.sqrt(np.mean(residuals ** 2))), max_residual=max_res,
               full_scale=full_scale, nonlinearity=100.0 * max_res / full_scale,
               repeatability=spread, repeatability_pct=100.0 * spread / full_scale)


def problems(fit: Fit, max_nonlinearity: float, max_repeatability: float) -> list[str]:
    """Why ``fit`` is out of tolerance (percent of the largest load), with what to check."""
    out = []
    if fit.nonlinearity > max_nonlinearity:
        out.append(f"non-linearity {fit.nonlinearity:.3g} % of {fit.full_scale:.4g} N > "
                   f"{max_nonlinearity:g} % (largest residual {fit.max_residual:.3g} N): check "
                   f"the masses entered, that each load hangs freely and nothing touches the "
                   f"cell")
    if fit.repeatability_pct > max_repeatability:
        out.append(f"repeatability {fit.repeatability_pct:.3g} % of {fit.full_scale:.4g} N > "
                   f"{max_repeatability:g} % (spread {fit.repeatability:.3g} N at the same "
                   f"load): let the cell and amplifier warm up, check for drift or creep, "
                   f"average longer")
    return out


def loads_from_text(text: str, gravity: float) -> list[Load]:
    """Loads from ``--points``: comma-separated masses or forces, e.g. "100 g, 200 g, 0.5 kg"."""
    items = [t for t in (s.strip() for s in text.split(",")) if t]
    if not items:
        raise UnitError("--points", "give at least one load, e.g. '100 g, 200 g, 500 g'")
    return [parse_load(t, gravity) for t in items]


def load_limit(sensor: "ForceSensor") -> float:
    """The largest load in N the cell of ``sensor`` may carry in a calibration: its rated
    capacity, and no more than its input reads unclipped (from a zero offset)."""
    clip = sensor.clip_level() * abs(sensor.calibration)
    return min(clip, sensor.capacity) if sensor.capacity is not None else clip


def check_load(load: Load, limit: float, gravity: float = STANDARD_GRAVITY) -> Load:
    """``load`` if it is at most ``limit`` N (:func:`load_limit`); else UnitError naming
    both, in N and as a mass."""
    if load.force > limit:
        raise UnitError("load", f"{load.text!r} = {load.force:.5g} N is beyond what the cell "
                                f"may carry: {limit:.5g} N ({1e3 * limit / gravity:.5g} g; its "
                                f"rated capacity and input range); do not place it")
    return load


def ask_loads(gravity: float, ask: Callable[[str], str] | None = None,
              say: Callable[[str], None] = print,
              max_force: float | None = None) -> Iterator[Load]:
    """Loads entered one by one (interactive, ``ask`` default ``input``); an empty answer
    (or closed input) ends the list. With ``max_force`` (N) the prompt says the largest
    load allowed and a larger one is refused."""
    ask = ask or input
    most = "" if max_force is None else (f" at most {max_force:.4g} N "
                                         f"({1e3 * max_force / gravity:.4g} g);")
    while True:
        try:
            answer = ask(f"place the next load and enter it (e.g. '500 g', '4.9 N');{most} "
                         "Enter alone when done: ").strip()
        except EOFError:
            return
        if not answer:
            return
        try:
            load = parse_load(answer, gravity)
            yield load if max_force is None else check_load(load, max_force, gravity)
        except UnitError as exc:
            say(f"  {exc}; try again")


def calibrate(sensor: "ForceSensor", loads: Iterable[Load], *, settle: float, average: float,
              place: Callable[[Load], None] | None = None,
              say: Callable[[str], None] = print,
              ask: Callable[[str], str] | None = None,
              placed_on_entry: bool = False) -> list[Point]:
    """Run the procedure on a connected, stopped ``sensor``: zero, every load of ``loads``
    (an iterable, so loads may be entered as the procedure goes), zero again. ``place(load)``
    puts a load on the cell (simulated masses); without it the user is asked (``ask``) to
    remove every load before a zero and — unless the loads are entered once placed
    (``placed_on_entry``, the interactive entry) — to place each load. Returns the points in
    the order measured."""
    def put(load: Load) -> None:
        if place is not None:
            place(load)
        elif ask is not None and load.force == 0.0:
            ask("remove every load from the cell, then press Enter: ")
        elif ask is not None and not placed_on_entry:
            ask(f"place {load.text} ({load.force:.5g} N) on the cell, then press Enter: ")

    points: list[Point] = []

    def take(load: Load) -> None:
        put(load)
        mean, std, n, t = measure(sensor, settle, average, say)
        points.append(Point(load, mean, std, n, t))
        say(f"  {load.text or '0':>10}  {load.force:10.5g} N  {mean:+.6f} V ± {std:.2g} V "
            f"({n} samples)")

    say(f"zero (no load), settle {settle:g} s, average {average:g} s")
    take(Load(0.0, 0.0, "0"))
    for load in loads:
        take(load)
    say("zero again (return to zero)")
    take(Load(0.0, 0.0, "0"))
    return points


def record(points: Sequence[Point], fit: Fit, *, rig: str, rig_source: str,
           info: "DeviceInfo", previous: float, settings: dict[str, Any],
           now: dt.datetime | None = None) -> dict[str, Any]:
    """The calibration file's content (see :mod:`drivers.load_cell`)."""
    from drivers.load_cell import CALIBRATION_FORMAT, CALIBRATION_VERSION

    now = now or dt.datetime.now(dt.timezone.utc)
    return {
        "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
        "date": now.isoformat(timespec="seconds"), "rig": rig, "rig_source": rig_source,
        "device": {"name": info.name, "model": info.model, "serial": info.serial,
                   "channel": str(info.extra.get("channel", ""))},
        "points": [{"load": p.load.text, "force_N": p.load.force, "mass_kg": p.load.mass,
                    "mean_V": p.mean, "std_V": p.std, "samples": p.samples, "t_s": p.t,
                    "residual_N": r} for p, r in zip(points, fit.residuals)],
        "result": {"sensitivity_N_per_V": fit.sensitivity,
                   "sensitivity_uncertainty_N_per_V": fit.uncertainty,
                   "sensitivity_expanded_uncertainty_95_N_per_V": fit.expanded,
                   "zero_V": fit.zero, "degrees_of_freedom": fit.dof,
                   "rms_residual_N": fit.rms_residual, "max_residual_N": fit.max_residual,
                   "full_scale_N": fit.full_scale, "nonlinearity_percent_FS": fit.nonlinearity,
                   "repeatability_N": fit.repeatability,
                   "repeatability_percent_FS": fit.repeatability_pct,
                   "previous_sensitivity_N_per_V": previous},
        "settings": settings,
    }


def default_path(rig: str, now: dt.datetime | None = None) -> Path:
    """``DATA/calibrations/RIG-force-DATE.json`` in the data folder
    (:mod:`app.services.data_folder`; the sub-folder created when missing)."""
    from .data_folder import default_folder
    from .run_folders import safe_name

    now = now or dt.datetime.now(dt.timezone.utc)
    name = f"{safe_name(rig)}-force-{now.strftime('%Y%m%d-%H%M%S')}.json"
    return default_folder("calibrations") / name


__all__ = ["Load", "Point", "Fit", "parse_load", "measure", "fit_points", "problems",
           "calibrate", "record", "loads_from_text", "ask_loads", "default_path",
           "STANDARD_GRAVITY", "GRAVITY_RANGE"]
