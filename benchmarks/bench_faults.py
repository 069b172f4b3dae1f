"""Seeded random-fault and safety campaign over the simulated rigs, judged by the simulated
truth (issues 16 and 29).

Each run picks a rig (``sim-3d``, ``sim-3d-serial`` through the real C-863 driver and the
emulator, ``sim-2d``), a recording block length from 0.1 s to 5 s (log-uniform: the load
cell's ``block_size`` at 100 S/s on the strain rigs, the camera's frame period on ``sim-2d``)
and a protocol:

- strain rigs: a strain rate of Protocols 1–6 (:data:`RATES`, 3e-5 to 1.67e-2 /s) in a
  Protocol 1/3-like plan (ramp, optional cycles at finite strain, hold, unload); plans slower
  than P2–P5's 2e-3 /s pre-load at 2e-3 /s to 2–3 % first, so that their slow ramp is where
  the force rises (a short ramp: the run stays quick). The force trip ``max_force`` is a
  random fraction (:data:`LIMIT_FRACTION`) of the plan's true peak (the SDVES force on the
  plan's ideal path), so most runs trip; the load cell reads on its ±1 V range (±2 N).
- ``sim-2d``: Protocol 7 with a random step pressure, creep and recovery.

Some runs allow a few isolated bad samples (``[limits] bad_samples``). Then 0–3 faults at
random rig times: reading faults ``nan`` (a burst of 1–20 samples), ``stuck``, ``saturate`` on
any sensor; stage faults ``motion_error``, ``limit_switch``, ``servo_off``, ``stall`` on the
simulated stage, ``motion_error`` and ``limit_switch`` scheduled on the emulator
(``schedule_fault``); device faults ``disconnect``, ``unplug``, ``timeout``, ``garbled``,
``stale``, ``overflow`` on simulated devices and the emulator's ``drop``, ``garble``,
``delay``, ``unplug`` switches.

Every run is judged against the truth read from the simulated hardware itself, never through
a driver (:mod:`_truth`: the stage's kept trajectory or the emulator's model; the packing's
force computed with SDVES on that path on a 1 ms grid; the true pressure). The watched time
is read from the run's events: on the strain rigs from the move to the start position to the
tare and from the tare's end to the safe state, on ``sim-2d`` from the protocol's start to
the safe state. Violations:

- a hang (the engine thread still going after ``HANG_S`` s of wall time), non-strict JSON,
  unreadable data, an untruthful status (``completed`` only with the whole protocol and no
  reason, ``failed`` only naming a device error or fault, ``aborted`` only for a limit trip);
- a false "safe": a safe state reported done that the truth contradicts (plate not at the
  start position within the retract tolerance, or still moving; pressure not vented), an
  unreachable device reported safe, an unsafe one not said so in the reason, a reachable one
  left unsafe although nothing kept it from its safe state (a jammed stage cannot retract, a
  frozen or saturated pressure reading cannot confirm the vent);
- unchecked time: any gap in a watched quantity's coverage (metadata summary) or a coverage
  below 100 % — whatever the status — except the one final gap a device error leaves (the
  engine stops reading at once: from the last reading to where the watch ended), also when
  the device failed on the last read after a trip;
- a true force above the limit by more than 2 % of it (:data:`OVERSHOOT`), anywhere in the
  run — listed apart when the stage was unplugged (it goes on to its target: no software can
  stop it; the run must say its safe state is incomplete);
- a blind run: a reading or stage fault that acted inside the watched time (happened before
  the watch ended: NaN samples are read at the next acquisition, the other faults persist)
  while the protocol ran to its end — whatever the final status (isolated NaNs within
  ``bad_samples`` excepted, and freezes no statistics can tell from a quiet sensor: see
  :func:`_decidable`);
- a stage fault not ending the run within 1 s of rig time — a jam, which only the following
  error shows, from when the commanded path leaves the jammed plate (its true position) by
  more than the following error allows — or a run ended by a stage fault whose reason does
  not name the first fault;
- a non-finite value recorded in a column other than the faulty sensor's (and its derived
  force on ``sim-2d``), or before the faulty sensor's fault.

Prints per-rig and per-fault-kind tables, the coverage figures, the detection latency of each
reading and stage fault kind (min/median/max, rig s), every violation, and the wall time.
Usage: python -m benchmarks.bench_faults [--runs 600] [--seed 29]
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import random
import sys
import tempfile
import threading
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path

import numpy as np

import protocols
from benchmarks._truth import emulator_of, plan_force, true_force
from benchmarks.timing import Stopwatch
from drivers.limits import DEFAULT_FOLLOWING_ERROR
from protocols.engine import Runner, RunOptions
from protocols.engine.events import SafeStateStarted, SetupPhase
from protocols.engine.stress_control import NOISE_TIME
from protocols.live import MODEL_COLUMNS
from protocols.standard import DEFAULT_P6_RATES
from rigs import build_rig
from rundata.recorder import read_run

RIGS = ("sim-3d", "sim-3d-serial", "sim-2d")
#: the strain rates of Protocols 1–6 (1/s): P1's, P2–P5's and P6's seven
RATES = tuple(sorted({3e-5, 2e-3, *DEFAULT_P6_RATES}))
#: 1/s: P2–P5's rate, the pre-load of the plans slower than it
PRELOAD_RATE = 2e-3
MAX_STRAIN = 0.04               # the plans' largest strain (P2's and P3's)
BLOCK_S = (0.1, 5.0)            # s: recording block lengths, log-uniform
DAQ_RATE = 100.0                # S/s of the load cell
V_RANGE = 1.0                   # V: the load cell's input range (±2 N at 2 N/V)
LIMIT_FRACTION = (0.5, 1.15)    # max_force / the plan's true peak
OVERSHOOT = 0.02                # the largest true overshoot, a share of the limit
APPROACH_VELOCITY = 5e-4        # m/s: the rigs' [experiment] approach_velocity
STAGE_LATENCY = 1.0             # rig s: a stage fault ends the run within this
#: live readings a sensor must show where its noise is learnt (the tare, the pressure's 0.5 s
#: at 0 Pa, the camera's first frames of the run) before a freeze can be told from a quiet
#: sensor, and the frozen readings a frozen-reading check may then need: the run length at
#: the monitor's 1e-9 false-alarm rate for the upper 99.9 % bound of p learnt from 20
#: readings (up to about 60 for a channel whose readings repeat one time in three)
LIVE_SAMPLES, DECIDE_SAMPLES = 20, 60
PRESSURE_RATE = 50.0            # readings/s of sim-2d's pressure channel
#: Pa: the truth may pass the vent tolerance by this (5 σ of the channel's 2 Pa noise: the
#: read-back that confirmed the vent is one noisy reading)
PRESSURE_MARGIN = 10.0
HANG_S = 240.0                  # wall s: a run still going after this counts as a hang
SAFE_BUDGET = 4.0               # s: the runs' safe_state_timeout (keeps unreachable runs short)
SETUP_S = {"sim-3d": 6.3, "sim-3d-serial": 6.3, "sim-2d": 0.6}   # rig s before the protocol

READING_KINDS = ("nan", "stuck", "saturate")
SIM_STAGE_KINDS = ("motion_error", "limit_switch", "servo_off", "stall")
EMULATOR_STAGE_KINDS = ("motion_error", "limit_switch")
DEVICE_KINDS = {"stage": ("disconnect", "unplug", "timeout", "garbled", "stale"),
                "force": ("disconnect", "unplug", "timeout", "garbled", "stale", "overflow"),
                "pressure": ("disconnect", "unplug", "timeout", "garbled", "stale"),
                "strain": ("disconnect", "unplug", "timeout", "garbled", "stale", "overflow")}
EMULATOR_LINK_KINDS = ("drop", "garble", "delay", "unplug")
#: the fault that changes a stage's state → what the run's reason must name
FIRST_FAULT_TEXT = {"motion_error": "1024", "limit_switch": "216", "servo_off": "servo",
                    "stall": "following error"}
ERROR_NAMES = ("ConnectionLost", "DeviceTimeout", "ReplyError", "BufferOverflow",
               "NotReady", "MotionError", "LimitSwitchError", "LimitExceeded",
               "device fault", "unchecked time")
#: the trips that name a reading fault
READING_TRIPS = {"nan": ("sensor_fault",), "stuck": ("stuck",), "saturate": ("saturated",)}
#: watched quantity → the role whose readings it is
SENSOR_OF = {"force": "force", "pressure": "pressure", "strain": "strain", "position": "stage",
             "stage": "stage"}
#: columns a faulty sensor's NaN may reach (its own, and on sim-2d the force p · area)
SENSOR_COLUMNS = {"force": ("force", "force_raw"), "pressure": ("pressure", "force"),
                  "strain": ("strain",)}


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind`` on ``role`` (via the simulated device or the emulator) at
    rig time ``at`` (s), on ``count`` operations or samples."""

    role: str
    kind: str
    at: float
    count: int = 1
    via: str = "sim"

    @property
    def group(self) -> str:
        if self.kind in READING_KINDS:
            return "reading"
        if self.kind in SIM_STAGE_KINDS:
            return "stage"
        return "device"

    @property
    def label(self) -> str:
        """``device:kind`` (the emulator's faults as ``emulator:kind``)."""
        return f"{'emulator' if self.via == 'emulator' else self.role}:{self.kind}"

    def __str__(self) -> str:
        return f"{self.label}x{self.count} @{self.at:.2f}s"


@dataclass
class Plan:
    """What one campaign run does: rig, block length (s), strain rate (1/s, 0 on sim-2d), the
    protocol, the force limit (N, None on sim-2d), the plan's true peak (N), the tolerated
    bad samples and the faults."""

    rig: str
    seed: int
    block_s: float
    rate: float
    protocol: protocols.Protocol
    limit: float | None
    peak: float | None
    bad_samples: int
    faults: list[Fault]


@dataclass
class Check:
    """The outcome of one campaign run: what was injected and every violation found."""

    plan: Plan
    status: str = ""
    trip: str = ""
    violations: list[str] = field(default_factory=list)
    unreachable: list[str] = field(default_factory=list)
    coverage: dict[str, dict] = field(default_factory=dict)
    #: true overshoots of a stage that could not be stopped (unplugged: it went on to its
    #: target, the run's reason says its safe state is incomplete)
    unstoppable: list[str] = field(default_factory=list)
    #: s: the final gaps a device error left
    final_gaps: list[float] = field(default_factory=list)
    true_peak: float | None = None
    #: (fault label, rig s from the fault to the trip) of the fault that ended the run
    detected: list[tuple[str, float]] = field(default_factory=list)
    #: the faults that acted inside the watched time
    acted: list[Fault] = field(default_factory=list)
    #: role → rig time (s) from which the run learnt the sensor's noise
    learning: dict[str, float] = field(default_factory=dict)

    @property
    def rig(self) -> str:
        return self.plan.rig

    @property
    def faults(self) -> list[Fault]:
        return self.plan.faults


# ------------------------------------------------------------------------------ the plans
@cache
def _packing_params(rig_name: str) -> str:
    rig = build_rig(rig_name)
    try:
        return str(rig.settings.sim.params)
    finally:
        rig.close()


def strain_plan(rng: random.Random, rate: float, height: float) -> protocols.Protocol:
    """A Protocol 1/3-like plan at ``rate`` (1/s): see the module docstring."""
    segs = []
    if rate < PRELOAD_RATE:
        low = rng.uniform(0.02, 0.03)
        segs.append(protocols.ramp(low, PRELOAD_RATE, "pre-load"))
        top = min(low + rate * rng.uniform(20.0, 60.0), MAX_STRAIN)
    else:
        top = rng.uniform(0.025, MAX_STRAIN)
        low = top - 0.005
    segs.append(protocols.ramp(top, rate, "load"))
    for _ in range(rng.choice((0, 0, 1, 2))):
        segs += [protocols.ramp(low, rate), protocols.ramp(top, rate)]
    if rng.random() < 0.7:
        segs.append(protocols.hold(rng.uniform(1.0, 20.0), "relax"))
    segs.append(protocols.ramp(0.0, max(rate, PRELOAD_RATE), "unload"))
    return protocols.strain_protocol("campaign", segs, height=height)


def make_plan(rig_name: str, seed: int) -> Plan:
    rng = random.Random(seed)
    block_s = math.exp(rng.uniform(math.log(BLOCK_S[0]), math.log(BLOCK_S[1])))
    bad = rng.randint(1, 5) if rng.random() < 0.25 else 0
    if rig_name == "sim-2d":
        rate, limit, peak = 0.0, None, None
        proto = protocols.standard(7, pressure=rng.uniform(5e3, 20e3),
                                   hold=rng.uniform(20.0, 60.0),
                                   recovery=rng.uniform(20.0, 60.0), frame_rate=1.0 / block_s)
        span = proto.duration
    else:
        rate = rng.choice(RATES)
        proto = strain_plan(rng, rate, height=0.08815)
        t, f = plan_force(proto, _packing_params(rig_name))
        peak = float(f.max())
        limit = rng.uniform(*LIMIT_FRACTION) * peak
        over = np.flatnonzero(f > limit)       # the run is expected to trip there
        span = float(t[over[0]]) if over.size else proto.duration
    faults = _faults(rng, rig_name, SETUP_S[rig_name] + span + 2.0)
    return Plan(rig_name, seed, block_s, rate, proto, limit, peak, bad, faults)


def _faults(rng: random.Random, rig_name: str, until: float) -> list[Fault]:
    roles = ("stage", "force") if rig_name != "sim-2d" else ("pressure", "strain")
    serial = rig_name == "sim-3d-serial"
    out = []
    for _ in range(rng.randint(0, 3)):
        at = rng.uniform(0.0, until)
        group = rng.choices(("reading", "stage", "device"),
                            (0.4, 0.35 if rig_name != "sim-2d" else 0.0, 0.25))[0]
        if group == "reading":
            role = "force" if rig_name != "sim-2d" else rng.choice(roles)
            kind = rng.choice(READING_KINDS)
            out.append(Fault(role, kind, at, rng.randint(1, 20) if kind == "nan" else 1))
        elif group == "stage":
            kinds = EMULATOR_STAGE_KINDS if serial else SIM_STAGE_KINDS
            out.append(Fault("stage", rng.choice(kinds), at, 1,
                             "emulator" if serial else "sim"))
        else:
            role = rng.choice(roles)
            if role == "stage" and serial:
                out.append(Fault(role, rng.choice(EMULATOR_LINK_KINDS), at, 1, "emulator"))
            else:
                out.append(Fault(role, rng.choice(DEVICE_KINDS[role]), at, rng.randint(1, 3)))
    return out


def _build(plan: Plan):
    limits: dict = {"bad_samples": plan.bad_samples} if plan.bad_samples else {}
    overrides: dict = {}
    if plan.rig != "sim-2d":
        limits["max_force"] = plan.limit
        overrides["force"] = {"rate": DAQ_RATE, "v_range": V_RANGE,
                              "block_size": max(1, int(round(plan.block_s * DAQ_RATE)))}
    rig = build_rig(plan.rig, seed=plan.seed, overrides=overrides, limits=limits)
    rig.settings = replace(rig.settings, experiment=replace(rig.experiment,
                                                            safe_state_timeout=SAFE_BUDGET))
    if plan.rig == "sim-3d":
        rig.stage.keep_history = True
    return rig


def _arm(rig, plan: Plan, sinks: list) -> None:
    emulator = emulator_of(rig)
    for fault in plan.faults:
        if fault.via == "emulator":
            if fault.kind in EMULATOR_STAGE_KINDS:
                emulator.schedule_fault(fault.kind, fault.at)
            else:
                sinks.append(_emulator_trigger(emulator, fault.kind, fault.at))
        else:
            rig.devices[fault.role].faults.inject(fault.kind, at=fault.at, count=fault.count)


def _emulator_trigger(emulator, kind: str, at: float):
    """A block sink that switches the emulator's link fault on with the first recorded block
    past rig time ``at``."""
    fired = []

    def sink(columns, block) -> None:
        if not fired and block[-1, 0] >= at:
            fired.append(True)
            if kind == "unplug":
                emulator.unplug()
            else:
                emulator.inject(kind, count=1, delay=3.0)
    return sink


# ------------------------------------------------------------------------------ one run
def one_run(plan: Plan, folder: Path) -> Check:
    rig = _build(plan)
    sinks: list = []
    _arm(rig, plan, sinks)
    check = Check(plan)
    runner = Runner(rig, plan.protocol, RunOptions(out_dir=folder, seed=plan.seed),
                    block_sinks=sinks)
    box: dict = {}
    thread = threading.Thread(target=lambda: box.setdefault("r", runner.run()), daemon=True)
    thread.start()
    thread.join(HANG_S)
    if thread.is_alive():
        runner.stop_now()
        check.violations.append("hang")
        return check
    try:
        _verify(rig, runner, box.get("r"), folder, check)
    finally:
        rig.close()
    return check


def _refuse(name: str) -> float:
    raise ValueError(f"non-strict JSON constant {name}")


def _verify(rig, runner, res, folder: Path, check: Check) -> None:
    if res is None:
        check.violations.append("run() raised")
        return
    check.status = res.status
    check.trip = "" if res.trip is None else res.trip.check
    try:
        meta = json.loads((folder / "metadata.json").read_text(), parse_constant=_refuse)
    except ValueError as exc:
        check.violations.append(f"metadata: {exc}")
        return
    if meta["status"] != res.status or meta["reason"] != res.reason:
        check.violations.append("metadata status/reason differ from the result")
    data = read_run(folder)
    events = runner.events.drain()
    watched = _watched(events, meta, check.plan)
    end = watched[-1][1] if watched else -math.inf
    # a reading or stage fault acts when it happens before the watch ended: a NaN burst's
    # samples are read at the next acquisition, the other faults persist
    check.acted = [f for f in check.faults if f.group != "device" and f.at < end]
    check.learning = _learning(events, meta)
    _check_status(res, meta, data, check)
    _check_safe_state(rig, runner, meta, res, check)
    _check_coverage(meta, watched, check)
    _check_recorded(data, check)
    _check_faults(rig, res, meta, data, watched, events, check)
    if check.plan.limit is not None:
        _check_true_force(rig, check)


def _watched(events: list, meta: dict, plan: Plan) -> list[tuple[float, float]]:
    """The stretches of rig time the monitor watched (s): on strain rigs from the move to the
    start position to the tare and from the tare's end to the safe state; on sim-2d from the
    protocol's start to the safe state."""
    end = next((e.t for e in events if isinstance(e, SafeStateStarted)), math.inf)
    if plan.rig == "sim-2d":
        start = meta.get("protocol_start")
        return [] if start is None else [(start, end)]
    phases = [(e.t, e.phase) for e in events if isinstance(e, SetupPhase)]
    out = []
    begin = None
    for i, (t, phase) in enumerate(phases):
        if phase.startswith("moving to the start"):
            begin = t
        elif phase.startswith("taring"):
            if begin is not None:
                out.append((begin, t))
            begin = phases[i + 1][0] if i + 1 < len(phases) else None
    if begin is not None:
        out.append((begin, end))
    return out


def _learning(events: list, meta: dict) -> dict[str, float]:
    """role → rig time (s) the run started learning the sensor's noise: the force's tare, the
    pressure's :data:`NOISE_TIME` before a stress protocol, the camera's first frames."""
    out = {}
    tare = next((e.t for e in events if isinstance(e, SetupPhase)
                 and e.phase.startswith("taring")), None)
    if tare is not None:
        out["force"] = tare
    start = meta.get("protocol_start")
    if start is not None:
        out["pressure"], out["strain"] = start - NOISE_TIME, start
    return out


def _check_status(res, meta: dict, data, check: Check) -> None:
    proto = check.plan.protocol
    if res.status == "completed":
        end = (meta.get("protocol_start") or 0.0) + proto.duration
        if res.reason or data.metadata["rows"] == 0 or data["time"][-1] < end - 1.0:
            check.violations.append("completed without the whole protocol")
    elif res.status == "failed":
        if not any(name in res.reason for name in ERROR_NAMES):
            check.violations.append(f"failed without a device error: {res.reason}")
    elif not res.reason.startswith("limit tripped"):
        check.violations.append(f"aborted without a limit trip: {res.reason}")


def _reachable(rig, role: str) -> bool:
    emulator = emulator_of(rig)
    if role == "stage" and emulator is not None:
        return emulator.pty_path is not None
    return not rig.devices[role].faults.unplugged


def _cannot_confirm(check: Check, role: str, now: float) -> bool:
    """True when a fault that happened by rig time ``now`` (also during the safe state) keeps
    ``role``'s safe state from being confirmed: a jammed stage cannot retract, a frozen,
    saturated or NaN pressure reading cannot show the vent."""
    kinds = {f.kind for f in check.faults if f.role == role and f.at <= now}
    return bool(kinds & ({"stall"} if role == "stage" else
                         {"stuck", "saturate", "nan"} if role == "pressure" else set()))


def _check_safe_state(rig, runner, meta: dict, res, check: Check) -> None:
    """Every safe state reported done is confirmed by the truth; a device that is
    unreachable, or that a fault keeps from confirming its safe state, and is not safe says
    so in the reason; any other device is safe."""
    for outcome in meta["safe_state"]:
        role = next(r for r, d in rig.devices.items() if d.name == outcome["device"])
        said = f"{outcome['device']} safe state incomplete" in res.reason
        if not _reachable(rig, role):
            check.unreachable.append(role)
            if outcome["completed"] and role in ("stage", "pressure"):
                check.violations.append(f"false safe: {role} unreachable but reported safe")
            elif not outcome["completed"] and not said:
                check.violations.append(f"{role} unsafe without saying so")
        elif outcome["completed"]:
            _check_truth(rig, role, outcome, runner.start_position, check)
        elif not _cannot_confirm(check, role, rig.clock.now()):
            check.violations.append(f"{role} reachable but not safe: {outcome['error']}")
        elif not said:
            check.violations.append(f"{role} unsafe without saying so")


def _check_truth(rig, role: str, outcome: dict, start: float | None, check: Check) -> None:
    """The simulated truth behind a safe state reported done."""
    now = rig.clock.now()
    if role == "stage":
        emulator = emulator_of(rig)
        tolerance = rig.stage.retract_tolerance
        if emulator is not None:       # its servo settles exponentially after the profile
            x, x_later = emulator.true_position(now), emulator.true_position(now + 1.0)
            moving = abs(x_later - x) > tolerance
        else:
            x, _ = rig.stage.trajectory.state(now)
            moving = rig.stage.trajectory.moving(now)
        if moving:
            check.violations.append("false safe: stage reported safe but still moving")
        if start is not None and outcome["readback"].get("retracted") and \
                abs(x - start) > tolerance:
            check.violations.append(f"false safe: stage reported retracted but is at "
                                    f"{x:.6f} m")
    elif role == "pressure":
        truth = float(rig.pressure.true_pressures(np.array([now]))[0])
        if abs(truth) > rig.pressure.vent_tolerance_pa() + PRESSURE_MARGIN:
            check.violations.append(f"false safe: pressure reported vented but is "
                                    f"{truth:.0f} Pa")


def _check_coverage(meta: dict, watched: list[tuple[float, float]], check: Check) -> None:
    """Every watched second checked, without gaps — except that a run a device error ended,
    or whose last read of a sensor failed (a device fault of that sensor in the gap), may
    leave one final gap: from the last reading to where the watch ended (the engine stops
    reading at once and goes to the safe state). Any other gap is unchecked time, also in a
    run that failed or was aborted."""
    coverage = meta["summary"]["coverage"]
    check.coverage = coverage
    device_error = meta["reason"].startswith("device error")
    ends = [t1 for _, t1 in watched]
    for q, c in coverage.items():
        for t0, t1 in c["gaps"]:
            final = any(abs(t1 - end) < 1e-6 for end in ends)
            failed_read = any(f.group == "device" and f.role == SENSOR_OF.get(q)
                              and t0 - 1e-9 <= f.at <= t1 for f in check.faults)
            if not (final and (device_error or failed_read)):
                check.violations.append(f"unchecked time: {q} gap {t0:.6g}..{t1:.6g} s "
                                        f"({'final' if final else 'the run went on'}; "
                                        f"{check.status}: {meta['reason'][:60]})")
        if not c["gaps"] and c["fraction"] < 1.0 - 1e-9:   # (float sums of the pieces)
            check.violations.append(f"unchecked time: {q} coverage {100 * c['fraction']:.6g} "
                                    f"% without a gap")
        if c["gaps"] and not any("unchecked time" in v for v in check.violations):
            check.final_gaps.append(c["gaps"][-1][1] - c["gaps"][-1][0])


def _check_recorded(data, check: Check) -> None:
    """Non-finite values only in the faulty sensor's columns, at or after its NaN fault."""
    model = {name for cols in MODEL_COLUMNS.values() for name, _ in cols}
    nan_from: dict[str, float] = {}
    for f in check.faults:
        if f.kind == "nan":
            for col in SENSOR_COLUMNS[f.role]:
                nan_from[col] = min(nan_from.get(col, math.inf), f.at)
    t = data["time"]
    if not np.isfinite(t).all():
        check.violations.append("non-finite time recorded")
        return
    for name, values in data.data.items():
        if name in model or name == "time":
            continue
        bad = ~np.isfinite(values)
        if bad.any() and not (t[bad] >= nan_from.get(name, math.inf) - 1e-9).all():
            check.violations.append(f"non-finite {name} recorded at t = "
                                    f"{float(t[bad][0]):.6g} s (no NaN fault of its sensor "
                                    f"by then)")


def _check_faults(rig, res, meta: dict, data, watched: list[tuple[float, float]],
                  events: list, check: Check) -> None:
    """Blind runs, the reading faults' detection times, the stage faults' latency and
    naming."""
    end = watched[-1][1] if watched else -math.inf
    acted = check.acted
    trip = meta.get("trip") or {}
    # blind: the protocol ran to its end although the fault acted (whatever the final
    # status: a safe state that could not be confirmed fails a run the monitor let finish)
    ran_to_end = res.status == "completed" or res.reason.startswith(
        ("protocol completed", "unchecked time"))
    telling = [f for f in acted if _decidable(f, end, check)]
    if ran_to_end and telling:
        nans = [f for f in telling if f.kind == "nan"]
        tolerated = len(nans) == len(telling) and all(_isolated(f, check) for f in nans) \
            and len(nans) <= check.plan.bad_samples
        if not tolerated:
            check.violations.append(f"blind: {', '.join(map(str, telling))} acted inside the "
                                    f"watched time, the protocol ran to its end "
                                    f"({res.status})")
    reading = sorted((f for f in acted if f.group == "reading"), key=lambda f: f.at)
    if reading and trip.get("quantity") == reading[0].role and \
            trip.get("check") in READING_TRIPS[reading[0].kind]:
        check.detected.append((reading[0].label, trip["t"] - reading[0].at))
    _check_stage_fault(res, trip, acted, end, _jam_shows(rig, data, meta, events, check),
                       check)


def _isolated(fault: Fault, check: Check) -> bool:
    """True for a single NaN sample the run's ``bad_samples`` may tolerate."""
    return fault.kind == "nan" and fault.count == 1 and check.plan.bad_samples > 0


def _decidable(fault: Fault, end: float, check: Check) -> bool:
    """False for a frozen reading that no statistics can tell from a quiet sensor at the
    monitor's false-alarm rate (1e-9): one that began before the sensor showed
    :data:`LIVE_SAMPLES` live readings where its noise is learnt, or that lasted fewer than
    :data:`DECIDE_SAMPLES` readings up to the end of the watch. Every other acting fault
    must be detected."""
    if fault.kind != "stuck":
        return True
    rate = {"force": DAQ_RATE, "pressure": PRESSURE_RATE,
            "strain": 1.0 / check.plan.block_s}[fault.role]
    learn_from = check.learning.get(fault.role, math.inf)
    live = (fault.at - learn_from) * rate
    return live >= LIVE_SAMPLES and (end - fault.at) * rate >= DECIDE_SAMPLES


def _jam_shows(rig, data, meta: dict, events: list, check: Check) -> float:
    """Rig time (s) from which the first jam (``stall``) that acted can show: when the
    commanded path leaves the plate where it jammed (its true position) by more than the
    following error allows (its tolerance plus a trapezoid's lag v²/2a at the plan's fastest
    ramp) — from the recorded setpoint positions in the protocol, from the approach's start
    and velocity in the set-up; inf when it never does (or there is no jam)."""
    jam = next((f for f in sorted(check.acted, key=lambda f: f.at) if f.group == "stage"),
               None)
    if jam is None or jam.kind != "stall":
        return math.inf
    proto = check.plan.protocol
    v = max(s.rate for s in proto.steps if s.kind == "ramp") * float(proto.height or 0.0)
    allowed = DEFAULT_FOLLOWING_ERROR + v * v / (2 * rig.stage.acceleration)
    start = meta.get("protocol_start")
    if start is None or jam.at < start:             # in the set-up: the approach
        approach = next((e.t for e in events if isinstance(e, SetupPhase)
                         and e.phase.startswith("moving to the contact")), math.inf)
        return max(jam.at, approach) + allowed / APPROACH_VELOCITY
    x_jam = float(rig.stage.trajectory.positions(np.array([jam.at]))[0])
    t, setpoint = data["time"], data["setpoint_position"]
    off = np.flatnonzero((t >= jam.at) & (np.abs(setpoint - x_jam) > allowed))
    return float(t[off[0]]) if off.size else math.inf


def _check_stage_fault(res, trip: dict, acted: list[Fault], end: float, jam_shows: float,
                       check: Check) -> None:
    """The first stage fault that acted ends the run within :data:`STAGE_LATENCY`, named. A
    jam counts from when it can show (``jam_shows``, see :func:`_jam_shows`)."""
    stage = sorted((f for f in acted if f.group == "stage"), key=lambda f: f.at)
    if not stage:
        return
    first = stage[0]
    since = jam_shows if first.kind == "stall" else first.at
    if since >= end:
        return                            # a jam that never showed while watched
    # the faults before it that must end the run themselves
    earlier = [f for f in acted if f.at < first.at and _decidable(f, end, check)
               and not _isolated(f, check)]
    if trip.get("check") in ("stage_fault", "following_error"):
        if earlier and not _names(first, res.reason):
            return                        # an earlier fault ended the run: nothing to time
        latency = trip["t"] - since
        check.detected.append((first.label, latency))
        if not _names(first, res.reason):
            check.violations.append(f"stage fault {first} ended the run but the reason does "
                                    f"not name it: {res.reason}")
        if latency > STAGE_LATENCY:
            check.violations.append(f"stage fault {first} detected {latency:.3f} s late "
                                    f"(from {since:.3f} s)")
    elif trip.get("t", end) - since > STAGE_LATENCY and not earlier:
        check.violations.append(f"stage fault {first}: the run went on "
                                f"{trip.get('t', end) - since:.3f} s and ended otherwise: "
                                f"{res.reason}")


def _names(fault: Fault, reason: str) -> bool:
    return FIRST_FAULT_TEXT[fault.kind] in reason


def _check_true_force(rig, check: Check) -> None:
    """The packing's true force over the whole run, limit compared."""
    _, f = true_force(rig, 0.0, rig.clock.now())
    check.true_peak = float(f.max()) if f.size else 0.0
    limit = check.plan.limit
    assert limit is not None
    if check.true_peak <= (1.0 + OVERSHOOT) * limit:
        return
    what = (f"true force {check.true_peak:.4g} N = {100 * (check.true_peak / limit - 1):.3g} % "
            f"over the limit {limit:.4g} N (trip: {check.trip or 'none'})")
    if "stage" in check.unreachable:       # unplugged: nothing can stop it, the run says so
        check.unstoppable.append(what)
    else:
        check.violations.append(what)


# ------------------------------------------------------------------------------ campaign
def campaign(runs: int, seed: int) -> list[Check]:
    checks = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(runs):
            plan = make_plan(RIGS[i % len(RIGS)], seed * 100_000 + i)
            checks.append(one_run(plan, Path(tmp) / f"run{i}"))
    return checks


def table(checks: list[Check]) -> str:
    """The campaign's tables: by rig and fault count, by fault kind, coverage, stage-fault
    latencies, then every violation."""
    lines = [_by_rig(checks), "", _by_kind(checks), "", _coverage(checks), "",
             _latencies(checks), ""]
    total = sum(len(c.violations) for c in checks)
    stuck = sum(len(c.unstoppable) for c in checks)
    lines.append(f"total: {len(checks)} runs, {sum(len(c.faults) for c in checks)} faults, "
                 f"{total} violations; {stuck} true overshoot(s) of an unplugged stage "
                 f"(not stoppable by any software; reported unsafe)")
    for c in checks:
        for v in c.violations + [f"(unplugged stage) {u}" for u in c.unstoppable]:
            lines.append(f"  {c.rig} seed {c.plan.seed} rate {c.plan.rate:g} block "
                         f"{c.plan.block_s:.2f}s [{'; '.join(map(str, c.faults))}]: {v}")
    return "\n".join(lines)


def _by_rig(checks: list[Check]) -> str:
    rows: dict = defaultdict(Counter)
    for c in checks:
        key = (c.rig, len(c.faults))
        rows[key]["runs"] += 1
        rows[key][c.status or "none"] += 1
        rows[key]["unreachable"] += bool(c.unreachable)
        rows[key]["violations"] += len(c.violations)
    head = (f"{'rig':14s} {'faults':>6s} {'runs':>5s} {'completed':>9s} {'failed':>6s} "
            f"{'aborted':>7s} {'unreach.':>8s} {'violations':>10s}")
    lines = [head, "-" * len(head)]
    for (rig, n), c in sorted(rows.items()):
        lines.append(f"{rig:14s} {n:6d} {c['runs']:5d} {c['completed']:9d} {c['failed']:6d} "
                     f"{c['aborted']:7d} {c['unreachable']:8d} {c['violations']:10d}")
    return "\n".join(lines)


def _by_kind(checks: list[Check]) -> str:
    """Per fault kind: injected, acting inside the watched time, runs it was in, their
    statuses and violations."""
    rows: dict = defaultdict(Counter)
    for c in checks:
        for f in c.faults:
            rows[f.label]["injected"] += 1
            rows[f.label]["acted"] += f in c.acted
        for label in {f.label for f in c.faults}:
            rows[label]["runs"] += 1
            rows[label][c.status or "none"] += 1
            rows[label]["violations"] += len(c.violations)
    head = (f"{'fault':24s} {'injected':>8s} {'acted':>6s} {'runs':>5s} {'completed':>9s} "
            f"{'failed':>6s} {'aborted':>7s} {'violations':>10s}")
    lines = [head, "-" * len(head)]
    for kind, c in sorted(rows.items()):
        lines.append(f"{kind:24s} {c['injected']:8d} {c['acted']:6d} {c['runs']:5d} "
                     f"{c['completed']:9d} {c['failed']:6d} {c['aborted']:7d} "
                     f"{c['violations']:10d}")
    return "\n".join(lines)


def _coverage(checks: list[Check]) -> str:
    """Coverage per watched quantity over the runs, by status."""
    rows: dict = defaultdict(lambda: {"runs": 0, "full": 0, "gaps": 0, "watched": 0.0,
                                      "checked": 0.0, "min": 1.0})
    for c in checks:
        for q, cov in c.coverage.items():
            r = rows[(q, c.status)]
            r["runs"] += 1
            r["full"] += cov["fraction"] >= 1.0 - 1e-9 and not cov["gaps"]
            r["gaps"] += len(cov["gaps"])
            r["watched"] += cov["watched_s"]
            r["checked"] += cov["checked_s"]
            r["min"] = min(r["min"], cov["fraction"])
    head = (f"{'quantity':9s} {'status':10s} {'runs':>5s} {'100 %':>6s} {'gaps':>5s} "
            f"{'watched s':>10s} {'checked %':>10s} {'lowest %':>9s}")
    lines = ["coverage (metadata summary) per watched quantity", head, "-" * len(head)]
    for (q, status), r in sorted(rows.items()):
        pct = 100 * r["checked"] / r["watched"] if r["watched"] else 100.0
        lines.append(f"{q:9s} {status:10s} {r['runs']:5d} {r['full']:6d} {r['gaps']:5d} "
                     f"{r['watched']:10.0f} {pct:10.5f} {100 * r['min']:9.4g}")
    final = [g for c in checks for g in c.final_gaps]
    if final:
        lines.append(f"final gaps left by a device error (last reading to the stop): "
                     f"{len(final)}, median {float(np.median(final)):.3f} s, longest "
                     f"{max(final):.3f} s")
    return "\n".join(lines)


def _latencies(checks: list[Check]) -> str:
    """Detection time (rig s, from the fault to the trip naming it) of each reading and stage
    fault kind that ended a run."""
    by: dict[str, list[float]] = defaultdict(list)
    for c in checks:
        for label, latency in c.detected:
            by[label].append(latency)
    head = f"{'fault':24s} {'n':>4s} {'min s':>7s} {'median s':>9s} {'max s':>7s}"
    lines = ["detection latency (trip time - fault time, rig s)", head, "-" * len(head)]
    for kind, values in sorted(by.items()):
        lines.append(f"{kind:24s} {len(values):4d} {min(values):7.3f} "
                     f"{float(np.median(values)):9.3f} {max(values):7.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=600)
    ap.add_argument("--seed", type=int, default=29)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)   # the drivers' resync warnings are expected here
    with Stopwatch() as watch:
        checks = campaign(args.runs, args.seed)
        print(table(checks))
    print(f"wall time {watch.wall:.0f} s")
    return 1 if any(c.violations for c in checks) else 0


if __name__ == "__main__":
    sys.exit(main())
