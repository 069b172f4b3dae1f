"""Seeded random-fault campaign over every simulated rig (issue 16).

Each run: a short protocol on ``sim-3d`` (Protocol 1 at 1e-3 /s, 20 s hold), ``sim-3d-serial``
(the same through the real C-863 driver and the emulator) or ``sim-2d`` (Protocol 7), with 0–3
faults injected at random rig times: on simulated devices ``disconnect``, ``unplug``,
``timeout``, ``garbled``, ``stale``, ``overflow`` (sensors), ``motion_error`` (stage), each
with a count of 1–3; on the emulator its ``drop``, ``garble``, ``delay``, ``unplug`` and
``motion_error`` switches. Every run is checked for:

- no hang (the engine thread ends within ``HANG_S`` s of wall time);
- a truthful status: ``completed`` only with the whole protocol recorded and no reason,
  ``failed`` only with a device error named in the reason, ``aborted`` only for a limit trip;
- strict-JSON metadata (``json.loads(..., parse_constant=raise)``);
- readable data (rows as metadata records, every value finite);
- a verified safe state for every device the simulation can still reach — the safe-state
  outcome completed *and* the simulated truth agrees (plate at the start position and still,
  true pressure vented) — and, for an unreachable one, a reason that says the safe state is
  incomplete.

Prints one table row per rig and fault count and the total of violations (0 expected).
Usage: python benchmarks/bench_faults.py [--runs 210] [--seed 16]
"""
from __future__ import annotations

import argparse
import json
import logging
import random
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import protocols  # noqa: E402
from rigs import build_rig  # noqa: E402
from protocols.live import MODEL_COLUMNS  # noqa: E402
from rundata.recorder import read_run  # noqa: E402
from protocols.engine import RunOptions, Runner  # noqa: E402

RIGS = ("sim-3d", "sim-3d-serial", "sim-2d")
HANG_S = 240.0                 # wall s: a run still going after this counts as a hang
SAFE_BUDGET = 4.0              # s: the runs' safe_state_timeout (keeps unreachable runs short)
SIM_KINDS = {"stage": ("disconnect", "unplug", "timeout", "garbled", "stale", "motion_error"),
             "force": ("disconnect", "unplug", "timeout", "garbled", "stale", "overflow"),
             "pressure": ("disconnect", "unplug", "timeout", "garbled", "stale"),
             "strain": ("disconnect", "unplug", "timeout", "garbled", "stale", "overflow")}
EMULATOR_KINDS = ("drop", "garble", "delay", "unplug", "motion_error")
ERROR_NAMES = ("ConnectionLost", "DeviceTimeout", "ReplyError", "BufferOverflow",
               "NotReady", "MotionError", "LimitExceeded")


def _protocol(rig: str) -> protocols.Protocol:
    if rig == "sim-2d":
        return protocols.standard(7)
    return protocols.standard(1, rate=1e-3, hold=20.0)


@dataclass
class Check:
    """The outcome of one campaign run: what was injected and every violation found."""

    rig: str
    faults: list[str]
    status: str = ""
    violations: list[str] = field(default_factory=list)
    unreachable: list[str] = field(default_factory=list)


def _refuse(name: str) -> float:
    raise ValueError(f"non-strict JSON constant {name}")


def _arm(rig, name: str, rng: random.Random, duration: float, sinks: list) -> list[str]:
    """Arm 0–3 random faults on ``rig``; returns their descriptions."""
    roles = list(rig.devices)
    emulator = rig.context.shared.get("emulators", [None])[0]
    out = []
    for _ in range(rng.randint(0, 3)):
        role = rng.choice(roles)
        at = rng.uniform(0.0, duration + 40.0)       # set-up takes ~10 s; some fire late
        if role == "stage" and emulator is not None:
            kind = rng.choice(EMULATOR_KINDS)
            out.append(f"emulator {kind} @{at:.0f}s")
            sinks.append(_emulator_trigger(emulator, kind, at))
        else:
            kind = rng.choice(SIM_KINDS[role])
            count = rng.randint(1, 3)
            rig.devices[role].faults.inject(kind, at=at, count=count)
            out.append(f"{role} {kind}x{count} @{at:.0f}s")
    return out


def _emulator_trigger(emulator, kind: str, at: float):
    fired = []

    def sink(columns, block) -> None:
        if not fired and block[-1, 0] >= at:
            fired.append(True)
            if kind == "unplug":
                emulator.unplug()
            elif kind == "motion_error":
                emulator.motion_error()
            else:
                emulator.inject(kind, count=1, delay=3.0)
    return sink


def _reachable(rig, role: str) -> bool:
    emulator = rig.context.shared.get("emulators", [None])[0]
    if role == "stage" and emulator is not None:
        return emulator.pty_path is not None
    return not rig.devices[role].faults.unplugged


def _check_truth(rig, role: str, outcome: dict, start: float | None, check: Check) -> None:
    """The simulated truth behind a completed outcome."""
    now = rig.clock.now()
    if role == "stage":
        emulator = rig.context.shared.get("emulators", [None])[0]
        if emulator is not None:
            x, x_later = emulator.true_position(now), emulator.true_position(now + 1.0)
            moving = x != x_later
        else:
            x, v = rig.stage.trajectory.state(now)
            moving = rig.stage.trajectory.moving(now)
        if moving:
            check.violations.append("stage reported safe but still moving")
        if start is not None and outcome["readback"].get("retracted") and abs(x - start) > 1e-6:
            check.violations.append(f"stage reported retracted but is at {x:.6f} m")
    elif role == "pressure":
        truth = float(rig.pressure.true_pressures(np.array([now]))[0])
        if abs(truth) > rig.pressure.vent_tolerance_pa():
            check.violations.append(f"pressure reported vented but is {truth:.0f} Pa")


def one_run(rig_name: str, seed: int, folder: Path) -> Check:
    rng = random.Random(seed)
    rig = build_rig(rig_name, seed=seed)
    rig.config.setdefault("experiment", {})["safe_state_timeout"] = SAFE_BUDGET
    proto = _protocol(rig_name)
    sinks: list = []
    check = Check(rig_name, _arm(rig, rig_name, rng, proto.duration, sinks))
    runner = Runner(rig, proto, RunOptions(out_dir=folder, seed=seed), block_sinks=sinks)
    box: dict = {}
    thread = threading.Thread(target=lambda: box.setdefault("r", runner.run()), daemon=True)
    thread.start()
    thread.join(HANG_S)
    if thread.is_alive():
        runner.stop_now()
        check.violations.append("hang")
        return check
    try:
        _verify(rig, runner, box.get("r"), proto, folder, check)
    finally:
        rig.close()
    return check


def _verify(rig, runner, res, proto, folder: Path, check: Check) -> None:
    if res is None:
        check.violations.append("run() raised")
        return
    check.status = res.status
    try:
        meta = json.loads((folder / "metadata.json").read_text(), parse_constant=_refuse)
    except ValueError as exc:
        check.violations.append(f"metadata: {exc}")
        return
    if meta["status"] != res.status or meta["reason"] != res.reason:
        check.violations.append("metadata status/reason differ from the result")
    data = read_run(folder)
    # the model columns are NaN by design here: the campaign's runs have no live model
    model = {name for cols in MODEL_COLUMNS.values() for name, _ in cols}
    measured = [v for k, v in data.data.items() if k not in model]
    table = np.column_stack(measured) if measured else np.empty((0, 0))
    if meta["rows"] != table.shape[0] or not np.isfinite(table).all():
        check.violations.append("data unreadable or non-finite")
    if res.status == "completed":
        end = meta.get("protocol_start", 0.0) + proto.duration
        if res.reason or table.shape[0] == 0 or data["time"][-1] < end - 1.0:
            check.violations.append("completed without the whole protocol")
    elif res.status == "failed":
        if not any(name in res.reason for name in ERROR_NAMES):
            check.violations.append(f"failed without a device error: {res.reason}")
    elif not res.reason.startswith("limit tripped"):
        check.violations.append(f"aborted without a limit trip: {res.reason}")
    for outcome in meta["safe_state"]:
        role = next(r for r, d in rig.devices.items() if d.name == outcome["device"])
        if _reachable(rig, role):
            if not outcome["completed"]:
                check.violations.append(f"{role} reachable but not safe: {outcome['error']}")
            else:
                _check_truth(rig, role, outcome, runner.start_position, check)
        else:
            check.unreachable.append(role)
            if outcome["completed"] and role in ("stage", "pressure"):
                check.violations.append(f"{role} unreachable but reported safe")
            elif not outcome["completed"] and f"{outcome['device']} safe state incomplete" \
                    not in res.reason:
                check.violations.append(f"{role} unsafe without saying so")


def campaign(runs: int, seed: int) -> list[Check]:
    checks = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(runs):
            rig = RIGS[i % len(RIGS)]
            checks.append(one_run(rig, seed * 100_000 + i, Path(tmp) / f"run{i}"))
    return checks


def table(checks: list[Check]) -> str:
    rows = defaultdict(Counter)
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
    total = sum(len(c.violations) for c in checks)
    lines.append(f"total: {len(checks)} runs, {total} violations")
    for c in checks:
        for v in c.violations:
            lines.append(f"  {c.rig} {c.faults}: {v}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=210)
    ap.add_argument("--seed", type=int, default=16)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)   # the drivers' resync warnings are expected here
    t0 = time.monotonic()
    checks = campaign(args.runs, args.seed)
    print(table(checks))
    print(f"wall time {time.monotonic() - t0:.0f} s")
    return 1 if any(c.violations for c in checks) else 0


if __name__ == "__main__":
    sys.exit(main())
