"""``softrig rig commission RIG``: first contact with a rig, step by step, with a report.

Steps, in order (each can be skipped with ``--skip NAME``; the first failure stops the walk,
says what to check, and every device is left in its safe state):

``identity``         connect every device; model, serial, firmware and what it reports
``stage-servo``      the servo state the stage reports (C-863: ``SVO?`` at connect)
``stage-reference``  reference the axis with the rig file's ``reference_method``
``stage-move``       a small move and back at low speed; the position error after each; on
                     a controller with a data recorder (C-863) the move is recorded at the
                     controller's own rate: the following error and the settling time
``stage-travel``     the travel window: the controller's soft limits and the rig's [limits]
``force-noise``      noise floor of the force sensor over ``--noise-time`` (unloaded)
``force-rate``       the sample rate measured on the rig clock against the requested one
``force-drift``      drift of the unloaded force over ``--drift-time``
``pressure-step``    a small pressure step and vent, with the response times

Steps of devices the rig does not have are not part of its walk. The report goes into
``--out`` (default ``commissioning/RIG-DATE``): ``commissioning.json`` (strict JSON) and
``commissioning.txt``. Exit code 0 when every step that ran passed, 1 otherwise.
"""
from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from core.units import fmt_value

from .progress import AcquisitionProgress

if TYPE_CHECKING:
    from drivers.rig import Rig


class StepFailed(Exception):
    """A commissioning step found a problem: ``args[0]`` what, ``check`` what to look at."""

    def __init__(self, message: str, check: str):
        super().__init__(message)
        self.check = check


@dataclass
class Settings:
    """Amounts of the walk (SI): noise_time, drift_time (s); move (m), move_velocity (m/s,
    None: 10 % of the stage's maximum), position_tolerance (m), settle_window (m: the band
    the settling time of a recorded move refers to); rate_tolerance (relative);
    pressure_step (Pa, None: 5 % of the limits' span), pressure_timeout (s), reference_timeout
    (s)."""

    noise_time: float = 2.0
    drift_time: float = 10.0
    move: float = 0.5e-3
    move_velocity: float | None = None
    position_tolerance: float = 20e-6
    settle_window: float = 1e-6
    rate_tolerance: float = 0.02
    pressure_step: float | None = None
    pressure_timeout: float = 5.0
    reference_timeout: float = 120.0


@dataclass
class Walk:
    """State shared by the steps of one walk."""

    rig: "Rig"
    settings: Settings
    infos: dict[str, Any] = field(default_factory=dict)
    #: where the steps say how far a long acquisition is
    say: Callable[[str], None] = print


# ------------------------------------------------------------------ the steps
def step_identity(w: Walk) -> dict[str, Any]:
    from drivers.errors import DeviceError
    from drivers.interfaces import device_report

    out: dict[str, Any] = {}
    for role, dev in w.rig.devices.items():
        try:
            info = dev.connect()
        except DeviceError as exc:
            raise StepFailed(f"{role}: {exc}", _CHECKS["identity"]) from exc
        w.infos[role] = info
        out[role] = {"model": info.model, "serial": info.serial, "firmware": info.firmware,
                     "extra": info.extra, "report": device_report(dev)}
    return out


def step_stage_servo(w: Walk) -> dict[str, Any]:
    info = w.infos["stage"]
    servo = getattr(w.rig.stage, "servo", info.extra.get("servo"))
    return {"servo_at_connect": servo,
            "note": "switched on by the reference move" if servo is False else
            ("not reported by this back-end" if servo is None else "on")}


def step_stage_reference(w: Walk) -> dict[str, Any]:
    stage, clock = w.rig.stage, w.rig.clock
    method = getattr(stage, "reference_method", "FRF")   # the C-863 driver's setting
    t0 = clock.now()
    stage.reference(timeout=w.settings.reference_timeout)
    if not stage.referenced:
        raise StepFailed(f"the reference move ({method}) ended but the axis is not referenced",
                         _CHECKS["stage-reference"])
    return {"reference_method": method, "duration_s": clock.now() - t0,
            "position_m": stage.position()}


def step_stage_move(w: Walk) -> dict[str, Any]:
    stage, clock, s = w.rig.stage, w.rig.clock, w.settings
    lo, hi = w.rig.limits.travel_window(w.rig.stage.travel_limits)
    if getattr(stage, "referenced", True) is False:
        raise StepFailed("the axis is not referenced, so its position means nothing: do not "
                         "skip stage-reference (or reference the stage first)",
                         _CHECKS["stage-reference"])
    p0 = stage.position()
    # move up (away from the packing) when there is room, else down
    target = p0 - s.move if p0 - s.move >= lo else p0 + s.move
    if not lo <= target <= hi:
        raise StepFailed(f"no room for a {s.move * 1e3:g} mm move inside the travel window "
                         f"[{lo * 1e3:g}, {hi * 1e3:g}] mm from {p0 * 1e3:g} mm",
                         _CHECKS["stage-travel"])
    from protocols.engine.manual import manual_move  # the engine (numpy) only when moving

    v = s.move_velocity if s.move_velocity is not None else 0.1 * stage.max_velocity
    recorder = bool(getattr(stage, "recorder_available", False))
    recording_stage: Any = stage      # a controller with a data recorder (the C-863 driver)
    legs = []
    for goal in (target, p0):
        t0 = clock.now()
        if recorder:   # the controller records the move at its own rate
            span = recording_stage.arm_recorder(s.move / v + RECORD_MARGIN) * 1024
        moved = manual_move(w.rig, goal, v)     # under the safety monitor, like any move
        if moved.trip is not None:
            raise StepFailed(moved.message, _CHECKS["stage-travel"])
        pos = stage.position()
        leg: dict[str, Any] = {"target_m": goal, "position_m": pos, "error_m": pos - goal,
                               "duration_s": clock.now() - t0}
        if recorder:
            clock.sleep(max(0.0, t0 + span - clock.now()))      # the recording's end
            leg.update(_recorded_response(recording_stage.read_recording(), s.settle_window))
        legs.append(leg)
    worst = max(abs(leg["error_m"]) for leg in legs)
    result: dict[str, Any] = {"velocity_m_per_s": v, "legs": legs, "max_error_m": worst,
                              "tolerance_m": s.position_tolerance,
                              "recorded": "by the controller's data recorder" if recorder
                              else "not available (no data recorder)"}
    if recorder:
        result["following_error_max_m"] = max(leg["following_error_max_m"] for leg in legs)
        settle = [leg["settling_time_s"] for leg in legs]
        result["settling_time_s"] = None if None in settle else max(settle)
        result["settle_window_m"] = s.settle_window
    if worst > s.position_tolerance:
        raise StepFailed(f"position error {worst * 1e6:.3g} µm > {s.position_tolerance * 1e6:g} "
                         f"µm after a {s.move * 1e3:g} mm move", _CHECKS["stage-move"])
    return result


#: s recorded beyond the move's duration at constant velocity: acceleration and settling
RECORD_MARGIN = 0.5


def _recorded_response(rec: Any, window: float) -> dict[str, Any]:
    """What a recorded leg shows: the largest following error, when the profile ended and
    how long the stage then took to stay within ``window`` of it."""
    from drivers.gcs_recording import move_response

    r = move_response(rec, window)
    return {"following_error_max_m": r.following_error_max, "profile_end_s": r.profile_end,
            "settling_time_s": r.settling_time, "recorded_points": rec.points,
            "sample_time_s": rec.sample_time}


def step_stage_travel(w: Walk) -> dict[str, Any]:
    dlo, dhi = w.rig.stage.travel_limits
    limits = w.rig.limits
    out = {"controller_limits_m": [dlo, dhi],
           "rig_window_m": [limits.travel_min, limits.travel_max],
           "window_used_m": list(w.rig.limits.travel_window(w.rig.stage.travel_limits))}
    for key, value in (("travel_min", limits.travel_min), ("travel_max", limits.travel_max)):
        if value is not None and not dlo <= value <= dhi:
            raise StepFailed(f"[limits] {key} = {value * 1e3:g} mm lies outside the "
                             f"controller's soft limits [{dlo * 1e3:g}, {dhi * 1e3:g}] mm",
                             _CHECKS["stage-travel"])
    return out


def _acquire(w: Walk, duration: float) -> tuple[Any, Any, float, int]:
    """Read the force sensor for ``duration`` s: (times, forces, rig seconds between the
    arrival of the first and the last block, samples in the blocks after the first)."""
    import numpy as np

    force, clock = w.rig.force, w.rig.clock
    need = max(2, int(math.ceil(duration * force.rate)))
    ts, fs = [], []
    force.start()
    try:
        first = force.read()
        t_first = clock.now()
        ts.append(first.t)
        fs.append(first.values)
        got, after_first = len(first), 0
        progress = AcquisitionProgress("reading the force", need + len(first), force.rate,
                                       w.say)
        progress.advance(got)
        while got < need + len(first):
            block = force.read()
            progress.advance(len(block))
            ts.append(block.t)
            fs.append(block.values)
            got += len(block)
            after_first += len(block)
        elapsed = clock.now() - t_first
    finally:
        force.stop()
    return np.concatenate(ts), np.concatenate(fs), elapsed, after_first


def step_force_noise(w: Walk) -> dict[str, Any]:
    import numpy as np

    t, f, _, _ = _acquire(w, w.settings.noise_time)
    resid = f - np.polyval(np.polyfit(t - t[0], f, 1), t - t[0])
    cap = getattr(w.rig.force, "capacity", None)
    sd = float(np.std(resid, ddof=1))
    return {"duration_s": float(t[-1] - t[0]), "samples": int(t.size),
            "mean_N": float(np.mean(f)), "noise_rms_N": sd,
            "noise_percent_of_capacity": None if not cap else 100.0 * sd / cap,
            "peak_to_peak_N": float(np.ptp(resid))}


def step_force_rate(w: Walk) -> dict[str, Any]:
    force = w.rig.force
    requested = float(getattr(force, "requested_rate", force.rate))
    _, _, elapsed, samples = _acquire(w, max(w.settings.noise_time, 20 * force.block_size
                                             / force.rate))
    measured = samples / elapsed if elapsed > 0 else math.nan
    rel = measured / requested - 1.0
    out = {"requested_rate_Sps": requested, "device_rate_Sps": float(force.rate),
           "measured_rate_Sps": measured, "relative_difference": rel,
           "tolerance": w.settings.rate_tolerance, "samples": samples, "elapsed_s": elapsed}
    if not abs(rel) <= w.settings.rate_tolerance:
        raise StepFailed(f"measured {measured:.6g} S/s against {requested:g} S/s requested "
                         f"({rel * 100:+.2g} %)", _CHECKS["force-rate"])
    return out


def step_force_drift(w: Walk) -> dict[str, Any]:
    import numpy as np

    t, f, _, _ = _acquire(w, w.settings.drift_time)
    slope, _ = np.polyfit(t - t[0], f, 1)
    span = float(t[-1] - t[0])
    return {"duration_s": span, "drift_N_per_s": float(slope),
            "drift_over_window_N": float(slope * span)}


def step_pressure_step(w: Walk) -> dict[str, Any]:
    ctl, clock, s = w.rig.pressure, w.rig.clock, w.settings
    lo, hi = ctl.limits
    if w.rig.limits.max_pressure is not None:
        hi = min(hi, w.rig.limits.max_pressure)
    step = s.pressure_step if s.pressure_step is not None else 0.05 * (hi - max(lo, 0.0))
    target = max(lo, 0.0) + step
    if not lo <= target <= hi:
        raise StepFailed(f"a {step:g} Pa step leaves the limits [{lo:g}, {hi:g}] Pa",
                         _CHECKS["pressure-step"])
    rise = _respond(ctl, clock, target, abs(step), s.pressure_timeout, "step")
    ctl.vent()
    fall = _respond(ctl, clock, 0.0, abs(step), s.pressure_timeout, "vent")
    return {"step_Pa": step, "target_Pa": target, "rise": rise, "vent": fall}


def _respond(ctl: Any, clock: Any, target: float, step: float, timeout: float,
             what: str) -> dict[str, Any]:
    """Set ``target`` (unless venting), then poll until within 10 % of ``step``: the 90 %
    response time on the rig clock."""
    t0 = clock.now()
    if what == "step":
        ctl.set_pressure(target)
    while True:
        t, p = ctl.pressure()
        if abs(p - target) <= 0.1 * step:
            return {"response_time_90_s": clock.now() - t0, "pressure_Pa": p}
        if clock.now() - t0 > timeout:
            raise StepFailed(f"pressure {p:g} Pa still {abs(p - target):g} Pa from {target:g} "
                             f"Pa {timeout:g} s after the {what}", _CHECKS["pressure-step"])
        clock.sleep(0.01)


#: step name → (roles it needs, function)
STEPS: dict[str, tuple[tuple[str, ...], Callable[[Walk], dict[str, Any]]]] = {
    "identity": ((), step_identity),
    "stage-servo": (("stage",), step_stage_servo),
    "stage-reference": (("stage",), step_stage_reference),
    "stage-move": (("stage",), step_stage_move),
    "stage-travel": (("stage",), step_stage_travel),
    "force-noise": (("force",), step_force_noise),
    "force-rate": (("force",), step_force_rate),
    "force-drift": (("force",), step_force_drift),
    "pressure-step": (("pressure",), step_pressure_step),
}

_CHECKS = {
    "identity": "cables and power; the port/channel/serial in the rig file; `softrig rig check`",
    "stage-servo": "the controller's servo parameters and the stage cable",
    "stage-reference": "the reference switch or limit switches, the reference_method in the "
                       "rig file, and that nothing blocks the stage",
    "stage-move": "servo tuning, the load on the stage, the encoder cable; "
                  "--position-tolerance",
    "stage-travel": "the [limits] travel_min/travel_max against the controller's TMN?/TMX?",
    "force-noise": "amplifier grounding, shielding, terminal_config",
    "force-rate": "the USB connection and load on the computer; the requested rate",
    "force-drift": "warm-up time of amplifier and load cell, temperature",
    "pressure-step": "the pressure supply, tubing and outlet, the channel and limits",
}


def safe_state(rig: "Rig") -> list[str]:
    """Stop the stage, vent the pressure, stop acquisitions; returns what failed (text)."""
    failed = []
    for role, action in (("stage", "stop"), ("pressure", "vent"), ("force", "stop"),
                         ("strain", "stop")):
        dev = rig.devices.get(role)
        if dev is None or not dev.connected:
            continue
        try:
            getattr(dev, action)()
        except Exception as exc:  # noqa: BLE001 - every device gets its turn
            failed.append(f"{role}.{action}: {exc}")
    return failed


def commission(rig: "Rig", settings: Settings, skip: frozenset[str] | set[str] = frozenset(),
               say: Callable[[str], None] = print) -> dict[str, Any]:
    """Walk ``rig`` through the steps (see the module docstring); always ends in the safe
    state and closes the rig. Returns the report (plain data)."""
    from drivers.errors import DeviceError

    w = Walk(rig, settings, say=say)
    steps: list[dict[str, Any]] = []
    failed = False
    try:
        for name, (roles, fn) in STEPS.items():
            if not all(r in rig.devices for r in roles):
                continue
            entry: dict[str, Any] = {"step": name}
            steps.append(entry)
            if failed:
                entry["status"] = "not run"
                continue
            if name in skip:
                entry["status"] = "skipped"
                say(f"  {name}: skipped")
                continue
            try:
                if not w.infos:              # identity skipped: connect quietly
                    w.infos = {role: dev.connect() for role, dev in rig.devices.items()}
                entry["result"] = fn(w)
                entry["status"] = "passed"
                say(f"  {name}: passed")
            except (StepFailed, DeviceError) as exc:
                failed = True
                entry["status"] = "failed"
                entry["error"] = str(exc)
                entry["check"] = getattr(exc, "check", _CHECKS[name])
                say(f"  {name}: FAILED: {exc}\n      check: {entry['check']}")
    finally:
        problems = safe_state(rig)
        rig.close()
    return {"rig": rig.name, "source": rig.source, "simulated": rig.simulated,
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "settings": vars(settings), "steps": steps,
            "passed": not failed, "safe_state_problems": problems}


#: the display unit of what each role measures
MEASURED_UNITS = {"force": "N", "pressure": "kPa", "strain": "%", "stage": "mm"}


def report_text(report: dict[str, Any]) -> str:
    """The human-readable report."""
    lines = [f"Commissioning of rig {report['rig']} ({report['source']}), {report['date']}",
             f"result: {'PASSED' if report['passed'] else 'FAILED'}"]
    identity: dict[str, Any] = next(
        (e for e in report["steps"] if e["step"] == "identity"), {})
    for role, found in identity.get("result", {}).items():
        reach = (found.get("report") or {}).get("measurable_range") if isinstance(found, dict) \
            else None
        if reach is not None:
            lo, hi = reach
            lines.append(f"{role} measures {fmt_value(lo, MEASURED_UNITS[role])} … "
                         f"{fmt_value(hi, MEASURED_UNITS[role])}: a limit beyond it could "
                         f"never trip")
    lines.append("")
    for entry in report["steps"]:
        lines.append(f"[{entry['status']}] {entry['step']}")
        if "error" in entry:
            lines.append(f"    problem: {entry['error']}")
            lines.append(f"    check:   {entry['check']}")
        for key, value in _flatten(entry.get("result", {})):
            lines.append(f"    {key} = {value}")
    if report["safe_state_problems"]:
        lines.append("")
        lines.append("safe state problems: " + "; ".join(report["safe_state_problems"]))
    return "\n".join(lines) + "\n"


def _flatten(d: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted key, value) pairs of nested dicts and lists of dicts."""
    if isinstance(d, dict):
        return [item for k, v in d.items() for item in _flatten(v, f"{prefix}{k}.")]
    if isinstance(d, list) and d and all(isinstance(x, dict) for x in d):
        return [item for i, v in enumerate(d) for item in _flatten(v, f"{prefix}{i}.")]
    return [(prefix.rstrip("."), d)]
