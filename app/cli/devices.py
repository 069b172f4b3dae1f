"""``softrig rig check``, ``rig commission``, ``calibrate force`` and ``emulate c863``: the
device tools (the procedures themselves are services: :mod:`app.services.commission`,
:mod:`app.services.calibrate`)."""
from __future__ import annotations

import argparse
import datetime as dt
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Callable

from app.cli.errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE
from app.services.calibrate import (
    STANDARD_GRAVITY,
    Load,
    ask_loads,
    calibrate,
    check_load,
    default_path,
    fit_points,
    load_limit,
    loads_from_text,
    problems,
    record,
)
from app.services.commission import MEASURED_UNITS, STEPS, Settings, commission, report_text
from core.units import UnitError, fmt_value, parse_quantity


def cmd_emulate(args: argparse.Namespace) -> int:
    from sim_hardware.c863_emulator import main as emulator_main

    return emulator_main(args.options)


def cmd_rig_check(args: argparse.Namespace) -> int:
    from drivers.errors import DeviceError
    from drivers.interfaces import device_report
    from rigs import RigConfigError, build_rig

    try:
        rig = build_rig(args.config)
    except RigConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"rig {rig.name} ({rig.source}): devices {', '.join(rig.devices)}")
    from drivers.limits import LIMIT_UNITS

    shown = {"N": "N", "m": "mm", "Pa": "kPa", "1": "%"}
    set_limits = {k: v for k, v in rig.limits.as_dict().items() if v is not None}
    print("  limits: " + (", ".join(f"{k} = {fmt_value(v, shown[LIMIT_UNITS[k]])}"
                                    for k, v in set_limits.items()) or "none"))
    missing = rig.limits.missing(rig.devices)
    if missing:
        print(f"  missing limits ({'needed before a run' if not rig.simulated else 'advised'}"
              f"): add to [limits]: {'; '.join(missing)}")
    failures = 0
    for role, dev in rig.devices.items():
        try:
            info = dev.connect()
            print(f"  {role}: {info.model} serial={info.serial} firmware={info.firmware}")
            report = device_report(dev)
            if "measurable_range" in report:
                lo, hi = report["measurable_range"]
                unit = MEASURED_UNITS[role]
                print(f"      measures {fmt_value(lo, unit)} … {fmt_value(hi, unit)} "
                      f"(a limit beyond it could never trip)")
            for key, value in {**report, **info.extra}.items():
                print(f"      {key} = {value}")
        except DeviceError as exc:
            failures += 1
            print(f"  {role}: NOT AVAILABLE: {exc}")
        finally:
            dev.close()
    return 1 if failures else 0


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``emulate``, ``rig check``, ``rig commission`` and ``calibrate force``."""
    emulate = add(sub, "emulate", help="device emulators")
    emulate.add_argument("device", choices=["c863"])
    emulate.add_argument("options", nargs=argparse.REMAINDER)
    emulate.set_defaults(func=cmd_emulate)
    rig = add(sub, "rig", help="rig configuration tools")
    rig_sub = rig.add_subparsers(dest="rig_command", required=True)
    check = add(rig_sub, "check", help="connect to each device, print identity, limits")
    check.add_argument("config")
    check.set_defaults(func=cmd_rig_check)
    register_commission(rig_sub, add)
    register_calibrate(sub, add)


# ------------------------------------------------------------------ rig commission
def cmd_rig_commission(args: Any) -> int:
    """``softrig rig commission``; exit 0 all passed, 1 a step failed, 2 bad input."""
    from app.services.outputs import check_output_dir
    from core.jsonio import write_json
    from rigs import build_rig

    unknown = [s for s in args.skip if s not in STEPS]
    if unknown:
        print(f"softrig: error: unknown step(s) {', '.join(unknown)} for --skip; steps: "
              f"{', '.join(STEPS)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        s = Settings(
            noise_time=parse_quantity(args.noise_time, "time", name="--noise-time",
                                      bare_si=True),
            drift_time=parse_quantity(args.drift_time, "time", name="--drift-time",
                                      bare_si=True),
            move=parse_quantity(args.move, "length", name="--move", bare_si=True),
            position_tolerance=parse_quantity(args.position_tolerance, "length",
                                              name="--position-tolerance", bare_si=True),
            settle_window=parse_quantity(args.settle_window, "length",
                                         name="--settle-window", bare_si=True),
            pressure_step=None if args.pressure_step is None else parse_quantity(
                args.pressure_step, "pressure", name="--pressure-step", bare_si=True))
        for what, v in (("--noise-time", s.noise_time), ("--drift-time", s.drift_time),
                        ("--move", s.move), ("--position-tolerance", s.position_tolerance),
                        ("--settle-window", s.settle_window)):
            if not v > 0:
                raise UnitError(what, f"must be > 0, got {v:g}")
    except UnitError as exc:
        print(f"softrig: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    rig = build_rig(args.rig, seed=args.seed)
    now = dt.datetime.now(dt.timezone.utc)
    out = Path(args.out) if args.out else Path("commissioning") / (
        f"{rig.name}-{now.strftime('%Y%m%d-%H%M%S')}")
    check_output_dir(out, "commissioning folder")
    print(f"commissioning rig {rig.name} ({rig.source}): devices {', '.join(rig.devices)}")
    report = commission(rig, s, set(args.skip))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "commissioning.json", report)
    (out / "commissioning.txt").write_text(report_text(report))
    print(f"report: {out / 'commissioning.txt'} and commissioning.json; "
          f"{'all steps passed' if report['passed'] else 'a step FAILED (see the report)'}")
    return EXIT_OK if report["passed"] else EXIT_FAILURE


def register_commission(rig_sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Register ``rig commission`` on the CLI's ``rig`` sub-command group."""
    p = add(rig_sub, "commission", help="first contact: identity, stage, force sensor, "
                                        "pressure controller; writes a report")
    p.add_argument("rig", help="rig file or built-in simulated rig")
    p.add_argument("--out", help="report folder (default commissioning/RIG-DATE)")
    p.add_argument("--skip", nargs="+", default=[], metavar="STEP",
                   help=f"steps to skip: {', '.join(STEPS)}")
    p.add_argument("--noise-time", default="2 s", help="noise-floor window (default 2 s)")
    p.add_argument("--drift-time", default="10 s", help="drift window (default 10 s)")
    p.add_argument("--move", default="0.5 mm", help="small test move (default 0.5 mm)")
    p.add_argument("--position-tolerance", default="20 um",
                   help="largest position error accepted after the move (default 20 um)")
    p.add_argument("--settle-window", default="1 um",
                   help="band the settling time of a recorded move refers to (default 1 um)")
    p.add_argument("--pressure-step", help="pressure step (default 5 %% of the limits)")
    p.add_argument("--seed", type=int, default=0, help="seed of a simulated rig")
    p.set_defaults(func=cmd_rig_commission)


# ------------------------------------------------------------------ calibrate force
def cmd_calibrate_force(args: Any) -> int:
    """``softrig calibrate force``: see the module docstring. Exit 0 written, 1 refused or a
    device failure, 2 bad input."""
    from app.services.outputs import check_output_file
    from drivers.load_cell import write_calibration
    from rigs import RigConfigError, build_rig, describe_rig

    try:
        gravity = parse_quantity(args.gravity, "acceleration", name="--gravity", bare_si=True)
        settle = parse_quantity(args.settle, "time", name="--settle", bare_si=True)
        average = parse_quantity(args.average, "time", name="--average", bare_si=True)
        if not (gravity > 0 and settle >= 0 and average > 0):
            raise UnitError("", "--gravity and --average must be > 0, --settle >= 0")
        listed = loads_from_text(args.points, gravity) if args.points else None
    except UnitError as exc:
        print(f"softrig: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    overrides: dict[str, dict[str, Any]] = {}
    if args.simulate_masses:
        try:
            described = describe_rig(args.rig)
        except RigConfigError as exc:
            print(f"softrig: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        spec = described.settings.devices.get("force")
        if spec is None or spec.backend != "sim":
            backend = None if spec is None else spec.backend
            print(f"softrig: error: --simulate-masses places simulated masses and works on "
                  f"simulated rigs only; {args.rig} has a real force sensor "
                  f"({backend!r}): place real masses and leave the option "
                  f"out", file=sys.stderr)
            return EXIT_USAGE
        force_cfg = spec.settings
        if "true_sensitivity" not in force_cfg and "true_sensitivity_error" not in force_cfg:
            overrides["force"] = {"true_sensitivity_error": args.sim_true_error}
    rig = build_rig(args.rig, seed=args.seed, overrides=overrides)
    if "force" not in rig.devices:
        print(f"softrig: error: rig {rig.name} has no force sensor to calibrate",
              file=sys.stderr)
        return EXIT_USAGE
    sensor: Any = rig.force     # place_load: the simulated cell's (--simulate-masses)
    out = check_output_file(Path(args.out) if args.out else default_path(rig.name),
                            force=args.force, what="calibration file")
    limit = load_limit(sensor)
    try:     # every listed load is checked before anything is asked of the user
        loads: Iterable[Load] = ([check_load(x, limit, gravity) for x in listed]
                                 if listed is not None
                                 else ask_loads(gravity, max_force=limit))
    except UnitError as exc:
        rig.close()
        print(f"softrig: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        info = sensor.connect()
        previous = sensor.calibration
        print(f"calibrating {info.model} (serial {info.serial or '?'}) of rig {rig.name}; "
              f"sensitivity in use {previous:.6g} N/V")
        place = None
        if args.simulate_masses:
            place = lambda load: sensor.place_load(load.force)  # noqa: E731
        points = calibrate(sensor, loads, settle=settle, average=average, place=place,
                           ask=None if args.simulate_masses else input,
                           placed_on_entry=not args.points)
    finally:
        if args.simulate_masses:
            try:
                sensor.place_load(0.0)
            except Exception:  # noqa: BLE001 - the rig closes anyway
                pass
        rig.close()
    fit = fit_points(points)
    print(f"sensitivity {fit.sensitivity:.6g} N/V ± {fit.uncertainty:.2g} N/V (standard), "
          f"± {fit.expanded:.2g} N/V (95 %, {fit.dof} dof); zero {fit.zero:+.6f} V")
    print(f"residuals: rms {fit.rms_residual:.3g} N, largest {fit.max_residual:.3g} N "
          f"(non-linearity {fit.nonlinearity:.3g} % of {fit.full_scale:.4g} N); repeatability "
          f"{fit.repeatability:.3g} N ({fit.repeatability_pct:.3g} %)")
    issues = problems(fit, args.max_nonlinearity, args.max_repeatability)
    if issues:
        for issue in issues:
            print(f"refused: {issue}", file=sys.stderr)
        print("softrig: error: calibration refused, nothing written", file=sys.stderr)
        return EXIT_FAILURE
    settings = {"settle_s": settle, "average_s": average, "gravity_m_per_s2": gravity,
                "max_nonlinearity_percent": args.max_nonlinearity,
                "max_repeatability_percent": args.max_repeatability,
                "simulated_masses": bool(args.simulate_masses)}
    data = record(points, fit, rig=rig.name, rig_source=rig.source, info=info,
                  previous=previous, settings=settings)
    write_calibration(out, data)
    print(f"wrote {out}\n  use it: calibration_file = \"{out}\" in [devices.force] of "
          f"{rig.source}")
    return EXIT_OK


def register_calibrate(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Register ``calibrate force`` on the CLI's sub-command group ``sub`` (``add`` is the
    CLI's parser factory)."""
    cal = add(sub, "calibrate", help="calibrate a rig's sensors")
    cal_sub = cal.add_subparsers(dest="calibrate_command", required=True)
    force = add(cal_sub, "force", help="multi-point load-cell calibration: zero, known "
                                       "masses or forces, linear fit, calibration file")
    force.add_argument("--rig", required=True, help="rig file or built-in simulated rig")
    force.add_argument("--points", help="the loads, comma-separated, instead of asking one by "
                                        "one, e.g. '100 g, 200 g, 500 g, 1 kg' (zero is "
                                        "measured before and after)")
    force.add_argument("--settle", default="2 s", help="wait after placing a load (default 2 s)")
    force.add_argument("--average", default="5 s",
                       help="averaging time per point (default 5 s)")
    force.add_argument("--gravity", default=str(STANDARD_GRAVITY),
                       help="local gravity for masses, m/s^2 (default standard 9.80665)")
    force.add_argument("--max-nonlinearity", type=float, default=0.5,
                       help="refuse above this largest residual, %% of the largest load "
                            "(default 0.5)")
    force.add_argument("--max-repeatability", type=float, default=0.5,
                       help="refuse above this spread at a repeated load, %% of the largest "
                            "load (default 0.5)")
    force.add_argument("--out", help="calibration file to write (default "
                                     "~/softrig-data/calibrations/RIG-force-DATE.json)")
    force.add_argument("--force", action="store_true", help="overwrite --out")
    force.add_argument("--simulate-masses", action="store_true",
                       help="simulated rigs only: place each load on the simulated cell")
    force.add_argument("--sim-true-error", type=float, default=0.02,
                       help="with --simulate-masses: the simulated cell's true sensitivity "
                            "relative to its nominal one, minus 1 (default 0.02)")
    force.add_argument("--seed", type=int, default=0, help="seed of a simulated rig")
    force.set_defaults(func=cmd_calibrate_force)
