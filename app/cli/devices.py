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
from app.cli.options import number, quantity, whole_number
from app.services.calibrate import (
    GRAVITY_RANGE,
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
from core.units import UnitError, fmt_value

#: the longest noise-floor and drift windows of ``rig commission`` (s): each is read without
#: a line of output; a longer drift is a measurement of its own, not a commissioning step
MAX_NOISE_TIME, MAX_DRIFT_TIME = 60.0, 600.0
#: the longest wait after placing a load and averaging time per point of ``calibrate force``
#: (s); zero, every load and zero again each take settle + average
MAX_SETTLE, MAX_AVERAGE = 600.0, 600.0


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
        print(f"softrig: error: {exc}", file=sys.stderr)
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
    from app.services.data_folder import default_folder
    from app.services.outputs import check_output_dir
    from app.services.run_folders import safe_name
    from core.jsonio import write_json
    from rigs import build_rig, describe_rig

    unknown = [s for s in args.skip if s not in STEPS]
    if unknown:
        print(f"softrig: error: unknown step(s) {', '.join(unknown)} for --skip; steps: "
              f"{', '.join(STEPS)}", file=sys.stderr)
        return EXIT_USAGE
    s = Settings(noise_time=args.noise_time, drift_time=args.drift_time, move=args.move,
                 position_tolerance=args.position_tolerance,
                 settle_window=args.settle_window, pressure_step=args.pressure_step)
    if args.pressure_step is not None and "pressure" not in describe_rig(args.rig).devices:
        print(f"softrig: error: --pressure-step: rig {args.rig} has no pressure controller "
              f"(the pressure step is the commissioning of one); leave the option out",
              file=sys.stderr)
        return EXIT_USAGE
    rig = build_rig(args.rig, seed=args.seed)
    now = dt.datetime.now(dt.timezone.utc)
    out = Path(args.out) if args.out else default_folder("commissioning") / (
        f"{safe_name(rig.name)}-{now.strftime('%Y%m%d-%H%M%S')}")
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
    p.add_argument("--out", help="report folder (default DATA/commissioning/RIG-DATE, DATA the "
                                 "data folder, README)")
    p.add_argument("--skip", nargs="+", default=[], metavar="STEP",
                   help=f"steps to skip: {', '.join(STEPS)}")
    p.add_argument("--noise-time", type=quantity("time", above=0, maximum=MAX_NOISE_TIME),
                   default=2.0, help=f"noise-floor window (default 2 s, at most "
                                     f"{MAX_NOISE_TIME:g} s; a bare number is in s)")
    p.add_argument("--drift-time", type=quantity("time", above=0, maximum=MAX_DRIFT_TIME),
                   default=10.0, help=f"drift window (default 10 s, at most "
                                      f"{MAX_DRIFT_TIME:g} s)")
    p.add_argument("--move", type=quantity("length", above=0), default=0.5e-3,
                   help="small test move (default 0.5 mm; a bare number is in m)")
    p.add_argument("--position-tolerance", type=quantity("length", above=0), default=20e-6,
                   help="largest position error accepted after the move (default 20 um)")
    p.add_argument("--settle-window", type=quantity("length", above=0), default=1e-6,
                   help="band the settling time of a recorded move refers to (default 1 um)")
    p.add_argument("--pressure-step", type=quantity("pressure", above=0),
                   help="pressure step (default 5 %% of the limits; a bare number is in Pa); "
                        "rigs with a pressure controller only")
    p.add_argument("--seed", type=whole_number(), default=0, help="seed of a simulated rig")
    p.set_defaults(func=cmd_rig_commission)


# ------------------------------------------------------------------ calibrate force
def _ask(prompt: str) -> str:
    """``input(prompt)``; closed standard input (EOF) is an error saying what was asked.
    Raises ValueError (exit 2)."""
    try:
        return input(prompt)
    except EOFError:
        print(file=sys.stdout)         # end the prompt's line
        raise ValueError(f"standard input is closed, so nobody can answer "
                         f"{prompt.strip().rstrip(':')!r}: the calibration stopped and "
                         f"nothing was written; run it at a terminal (or, on a simulated "
                         f"rig, with --simulate-masses)") from None


def cmd_calibrate_force(args: Any) -> int:
    """``softrig calibrate force``: see the module docstring. Exit 0 written, 1 refused or a
    device failure, 2 bad input."""
    from app.services.outputs import check_output_file
    from drivers.load_cell import write_calibration
    from rigs import RigConfigError, build_rig, describe_rig

    gravity, settle, average = args.gravity, args.settle, args.average
    try:
        listed = loads_from_text(args.points, gravity) if args.points else None
    except UnitError as exc:
        print(f"softrig: error: --points: {exc}", file=sys.stderr)
        return EXIT_USAGE
    overrides: dict[str, dict[str, Any]] = {}
    if args.simulate_masses:
        try:
            described = describe_rig(args.rig)
        except RigConfigError as exc:
            print(f"softrig: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        spec = described.settings.devices.get("force")
        if spec is None:
            print(f"softrig: error: rig {args.rig} has no force sensor to calibrate",
                  file=sys.stderr)
            return EXIT_USAGE
        if spec.backend != "sim":
            print(f"softrig: error: --simulate-masses places simulated masses and works on "
                  f"simulated rigs only; {args.rig} has a real force sensor "
                  f"({spec.backend!r}): place real masses and leave the option "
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
                           ask=None if args.simulate_masses else _ask,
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
    print(f"wrote {out}\n  use it: {_how_to_use(out, rig.source)}")
    return EXIT_OK


def _how_to_use(calibration: Path, rig_source: str) -> str:
    """How to make a rig use ``calibration``: a line in the rig's own file; a built-in rig's
    file lies inside the installed package, so it is copied first, never edited."""
    from rigs import BUILTIN_RIGS, builtin_rig_path

    line = f'calibration_file = "{calibration}" in [devices.force]'
    builtin = {builtin_rig_path(name).resolve() for name in BUILTIN_RIGS}
    if Path(rig_source).resolve() in builtin:
        return (f"{Path(rig_source).name} is a built-in rig (inside the installed package): "
                f"copy it to a file of your own (cp {rig_source} my-rig.toml), add {line} "
                f"there and pass --rig my-rig.toml")
    return f"{line} of {rig_source}"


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
    force.add_argument("--settle", type=quantity("time", minimum=0, maximum=MAX_SETTLE),
                       default=2.0, help=f"wait after placing a load (default 2 s, at most "
                                         f"{MAX_SETTLE:g} s; a bare number is in s)")
    force.add_argument("--average", type=quantity("time", above=0, maximum=MAX_AVERAGE),
                       default=5.0, help=f"averaging time per point (default 5 s, at most "
                                         f"{MAX_AVERAGE:g} s)")
    force.add_argument("--gravity", type=quantity("acceleration", minimum=GRAVITY_RANGE[0],
                                                  maximum=GRAVITY_RANGE[1]),
                       default=STANDARD_GRAVITY,
                       help=f"local gravity for masses, m/s^2 (default standard 9.80665; "
                            f"{GRAVITY_RANGE[0]:g} to {GRAVITY_RANGE[1]:g}: on the Earth)")
    force.add_argument("--max-nonlinearity", type=number(above=0, maximum=100), default=0.5,
                       help="refuse above this largest residual, %% of the largest load "
                            "(default 0.5; > 0, at most 100)")
    force.add_argument("--max-repeatability", type=number(above=0, maximum=100), default=0.5,
                       help="refuse above this spread at a repeated load, %% of the largest "
                            "load (default 0.5; > 0, at most 100)")
    force.add_argument("--out", help="calibration file to write (default "
                                     "DATA/calibrations/RIG-force-DATE.json, DATA the data "
                                     "folder, README)")
    force.add_argument("--force", action="store_true", help="overwrite --out")
    force.add_argument("--simulate-masses", action="store_true",
                       help="simulated rigs only: place each load on the simulated cell")
    force.add_argument("--sim-true-error", type=number(above=-1, below=1), default=0.02,
                       help="with --simulate-masses: the simulated cell's true sensitivity "
                            "relative to its nominal one, minus 1 (default 0.02; between -1 "
                            "and 1, exclusive)")
    force.add_argument("--seed", type=whole_number(), default=0, help="seed of a simulated rig")
    force.set_defaults(func=cmd_calibrate_force)
