"""The ``softrig`` command line: scripted and simulated runs, reports, device tools.

Every sub-command imports what it needs when it runs, so ``softrig --help`` is instant and a
simulated run never imports a vendor library.
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

from app.errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, describe_error
from app.outputs import check_output_dir, check_output_file
from app.runs import unique_run_folder
from app.units import SCALE, fmt_value


def _fmt_si(value: float, unit: str, digits: int = 6) -> str:
    """``value`` (SI) in display ``unit``; NaN and ±inf printed as they are."""
    return fmt_value(value, unit, digits, missing=None)


# ------------------------------------------------------------------ model demo
def cmd_model_demo(args) -> int:
    import numpy as np

    import models
    from core.geometry import displacement_from_strain_3d

    params = models.preset(args.preset)
    height, rate, strain, hold = 0.08815, 3e-5, 0.03, 1000.0
    ramp = strain / rate
    t = np.linspace(0.0, 2 * ramp + hold, 30001)
    eps = np.interp(t, [0, ramp, ramp + hold, 2 * ramp + hold], [0, strain, strain, 0])
    force = models.sdves_force(t, displacement_from_strain_3d(eps, height), params,
                               u_before=0.0)
    print(f"SDVES on Protocol 1 (height 88.15 mm, 3e-5 /s to 3 %, hold 1000 s), "
          f"Table II set {args.preset}:")
    print(f"  peak force   {force.max():.6g} N at t = {t[np.argmax(force)]:.1f} s")
    print(f"  final force  {force[-1]:.6g} N")
    print(f"  min force    {force.min():.6g} N at t = {t[np.argmin(force)]:.1f} s"
          + ("  (tensile: the model itself predicts it)" if force.min() < 0 else ""))
    return 0


# ------------------------------------------------------------------ protocols
def cmd_protocols(args) -> int:
    import protocols

    if args.action == "show":
        proto = protocols.load_protocol(args.name)
        print(proto.describe())
        return 0
    for item in protocols.list_standard():
        print(f"{item['name']:4s} {item['title']}")
        params = ", ".join(f"{k}={v!r}" for k, v in item["params"].items())
        print(f"     {params}")
    return 0


# ------------------------------------------------------------------ run
def _parse_sets(pairs: list[str]) -> dict:
    from protocols.units import parse_override

    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = parse_override(key.strip(), value.strip())
    return out


def _parse_segments(text: str | None) -> tuple[int, ...]:
    """--full-rate-segments "0,2,5" → (0, 2, 5)."""
    if not text:
        return ()
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise SystemExit(f"--full-rate-segments expects step indices like 0,2,5, got "
                         f"{text!r}") from None


class _Progress:
    """One-line progress bar on stderr from runner events (throttled in wall time)."""

    def __init__(self, protocol, stream=None):
        self.protocol = protocol
        self.stream = sys.stderr if stream is None else stream   # the stderr of now, not of import
        self.segment = ""
        self._last = 0.0
        self._wall0 = time.monotonic()
        self.quantity = "F" if protocol.control == "strain" else "P"
        self.unit = "N" if protocol.control == "strain" else "kPa"

    def handle(self, event) -> None:
        if event.kind == "setup":
            self.stream.write(f"setup: {event.data['phase']}\n")
        elif event.kind == "segment":
            self.segment = event.data["name"]
        elif event.kind == "progress":
            now = time.monotonic()
            if now - self._last < 0.2:
                return
            self._last = now
            frac = event.data["fraction"]
            wall = now - self._wall0
            eta = wall * (1 - frac) / frac if frac > 0 else math.nan
            value = event.data["value"] * SCALE[self.unit]
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(f"\r[{bar}] {100 * frac:5.1f}%  t={event.data['elapsed']:8.0f} s  "
                              f"ETA {eta:6.1f} s  {self.quantity}={value:9.4g} {self.unit}  "
                              f"ε={100 * event.data['strain']:.3f}%  {self.segment[:28]:28s}")
            self.stream.flush()
        elif event.kind == "safe_state":
            self.stream.write("\nsafe state: stopping and retracting the stage, venting, "
                              "stopping the sensors\n")
        elif event.kind in ("limit", "error"):
            self.stream.write(f"\n{event.kind}: {event.data['message']}\n")
        elif event.kind == "finished":
            self.stream.write("\n")


def _acquire_override(proto, args) -> dict | None:
    """--acquire-rate as a rig override of the oversampled sensor's ``rate`` (the force in
    strain control, the pressure in stress control); None without the option."""
    from protocols.oversample import OVERSAMPLED

    if args.acquire_rate is None:
        return None
    return {OVERSAMPLED[proto.control][0]: {"rate": args.acquire_rate}}


def _default_out(protocol_name: str) -> Path:
    return unique_run_folder("runs", protocol_name)


def cmd_run(args) -> int:
    import protocols
    from drivers.clock import VirtualClock
    from protocols.runner import RunOptions, Runner
    from rigs import build_rig

    proto = protocols.load_protocol(args.protocol, **_parse_sets(args.set))
    every = None if args.live_fit is None else _live_fit_every(args.live_fit)  # before any I/O
    out = None
    if not args.dry_run:  # before anything connects: the folder must be writable
        out = check_output_dir(Path(args.out) if args.out else _default_out(proto.name),
                               "run folder")
    runs_dir = out.parent if out is not None else (Path(args.out).parent if args.out
                                                   else Path("runs"))
    rig = build_rig(args.rig, seed=args.seed, overrides=_acquire_override(proto, args))
    if args.realtime and isinstance(rig.clock, VirtualClock):
        rig.clock.speed = 1.0
    try:
        live = _live_model(args.model, rig, proto, runs_dir)
    except ValueError:
        rig.close()
        raise
    print(f"model: {live.choice.note}")
    options = RunOptions(find_contact=args.find_contact, seed=args.seed, live_model=live,
                         metadata={"protocol_source": proto.source()},
                         record_rate=args.record_rate,
                         full_rate_segments=_parse_segments(args.full_rate_segments))
    if args.dry_run and not rig.simulated:     # the twin only: the hardware is not touched
        return _dry_run(proto, rig, options)
    rig.connect()
    try:
        proto.validate(protocols.rig_limits(
            rig, proto, contact_position=rig.config.get("experiment", {}).get("contact_position")))
    except ValueError:
        rig.close()
        raise
    if args.dry_run:
        return _dry_run(proto, rig, options)
    options.out_dir = out
    options.progress_interval = max(proto.duration / 500.0, 0.1)
    fitter = None
    if every is not None and out is not None:     # out is None only for a dry run
        from app.live_fit import LiveFitter

        fitter = LiveFitter(out, proto, live.choice.params, every=every,
                            control=proto.control, height=proto.height, rig_config=rig.config)
    runner = Runner(rig, proto, options, block_sinks=[fitter.sink] if fitter else ())
    try:
        res, signal_code = _execute(runner, proto)
    finally:
        rig.close()
        if fitter is not None:
            n = fitter.close()
            print(f"live fit: {n} fit(s) recorded in {fitter.path}")
    code = _print_summary(proto, res, no_figure=args.no_figure)
    return signal_code if signal_code and res.status != "completed" else code


def _execute(runner, proto):
    """Run ``runner`` on an engine thread with the progress bar on stderr and the signals of
    :mod:`app.interrupts` routed to it. Returns (RunResult, exit code of the signal that ended
    the run or None); re-raises what ``run()`` raised before anything moved."""
    from app.interrupts import RunInterrupts

    progress = _Progress(proto)
    result = {}

    def engine():
        try:
            result["r"] = runner.run()
        except BaseException as exc:  # noqa: BLE001 - re-raised on the main thread below
            result["error"] = exc

    thread = threading.Thread(target=engine, daemon=True)
    with RunInterrupts(runner.abort, runner.stop_now) as interrupts:
        thread.start()
        while thread.is_alive() or len(runner.events):
            event = runner.events.get(timeout=0.1)
            if event is not None:
                progress.handle(event)
        thread.join()
    if "error" in result:
        raise result["error"]
    return result["r"], interrupts.exit_code


def _live_model(source, rig, proto, runs_dir):
    from app.live_model import SDVESLiveModel
    from app.model_source import resolve_model

    return SDVESLiveModel(resolve_model(source, rig.name, rig.config, proto, runs_dir))


def _live_fit_every(text: str) -> float:
    from core.units import parse_quantity

    every = parse_quantity(text if any(c.isalpha() for c in text) else f"{text} s", "time",
                           name="--live-fit")
    if not every > 0:
        raise ValueError(f"--live-fit must be a positive time (e.g. 30s, 2min), got {text!r}")
    return every


def _dry_run(proto, rig, options) -> int:
    """Predict ``proto`` on ``rig``'s simulated twin and print it; closes ``rig``."""
    from protocols.runner import dry_run
    from rigs import twin_factory

    try:
        pred = dry_run(proto, options, twin_factory=twin_factory(rig))
    finally:
        rig.close()
    key = "force" if proto.control == "strain" else "strain"
    unit = "N" if key == "force" else ""
    print(f"dry run of {proto.name} on the simulated twin of {rig.name}:")
    print(f"  predicted peak {key}  {_fmt_si(pred['peak_' + key], unit)}")
    print(f"  predicted min {key}   {_fmt_si(pred['min_' + key], unit)}")
    print(f"  duration             {pred['duration']:.1f} s")
    print(f"  limit trip           {'YES: ' + pred['reason'] if pred['limit_tripped'] else 'no'}")
    missing = [] if rig.simulated else rig.limits.missing(rig.devices)
    if missing:
        print(f"  note: the real rig needs [limits] {'; '.join(missing)} before a run")
    return EXIT_FAILURE if pred["limit_tripped"] else EXIT_OK


def _print_summary(proto, res, no_figure=False) -> int:
    from protocols.runfile import open_run

    s = res.summary
    print(f"{proto.name}: {res.status}" + (f" ({res.reason})" if res.reason else ""))
    if not s["samples"]:
        print("  no samples recorded")
    elif proto.control == "strain":
        print(f"  peak force      {_fmt_si(s['peak_force'], 'N')}")
        print(f"  final force     {_fmt_si(s['final_force'], 'N')}")
        print(f"  min force       {_fmt_si(s['min_force'], 'N')}")
        print(f"  model RMS error {_fmt_si(s['model_rms_error'], 'N')}")
    else:
        print(f"  peak strain     {_fmt_si(s['peak_strain'], '%', 4)}")
        print(f"  final strain    {_fmt_si(s['final_strain'], '%', 4)}")
        print(f"  min strain      {_fmt_si(s['min_strain'], '%', 4)}")
        print(f"  model RMS error {_fmt_si(s['model_rms_error'], '%', 4)} strain")
    if s.get("model_band_samples"):    # no band line for a run without samples
        print(f"  outside ±2σ band {_fmt_si(s['band_outside_fraction'], '%', 3)} of "
              f"{s['model_band_samples']} samples (σ² = σ_model² + σ_noise², force); "
              f"largest |residual|/σ {s['max_standardised_residual']:.3g}")
    if s.get("model_strain_band_samples"):     # stress control: the inverse model's band
        print(f"  outside ±2σ band {_fmt_si(s['strain_band_outside_fraction'], '%', 3)} of "
              f"{s['model_strain_band_samples']} samples (σ² = σ_model² + σ_noise², strain); "
              f"largest |residual|/σ {s['strain_max_standardised_residual']:.3g}")
    print(f"  samples {s['samples']}, duration {s['duration']:.1f} s")
    if res.folder is not None:
        print(f"  run folder      {res.folder}")
        if not no_figure and s["samples"]:
            from app.figures import run_figure

            fig = run_figure(open_run(res.folder), Path(res.folder) / "run.png")
            print(f"  figure          {fig}")
    return EXIT_OK if res.status == "completed" else EXIT_FAILURE


def cmd_rerun(args) -> int:
    from protocols.runfile import open_run, print_warnings
    from protocols.runner import RunOptions, Runner
    from protocols.runs import protocol_of_run
    from rigs import build_rig

    run = open_run(args.run_dir)
    print_warnings(run)
    proto = protocol_of_run(run.metadata)
    rig_spec = args.rig or run.metadata["rig"]["config"]
    seed = run.metadata.get("seed", 0) if args.seed is None else args.seed
    out = check_output_dir(Path(args.out) if args.out else _default_out(proto.name),
                           "run folder")
    rig = build_rig(rig_spec, seed=seed,
                    source=f"{Path(run.folder) / 'metadata.json'} (the recorded rig)")
    try:
        live = _live_model(args.model, rig, proto, out.parent)
    except ValueError:
        rig.close()
        raise
    print(f"model: {live.choice.note}")
    options = RunOptions(out_dir=out, seed=seed, live_model=live,
                         metadata={"protocol_source": proto.source(),
                                   "rerun_of": str(run.folder)})
    try:
        res, signal_code = _execute(Runner(rig, proto, options), proto)
    finally:
        rig.close()
    code = _print_summary(proto, res, no_figure=args.no_figure)
    return signal_code if signal_code and res.status != "completed" else code


# ------------------------------------------------------------------ export / report
def cmd_export(args) -> int:
    from protocols.export import default_output, export_run, fullrate_csv_path
    from protocols.runfile import FULLRATE, open_extra, open_run, print_warnings

    fmt = "hdf5" if args.hdf5 else "csv"
    run = open_run(args.run_dir)
    target = Path(args.output) if args.output else default_output(run, fmt)
    check_output_file(target, force=args.force, what=f"{fmt.upper()} file")
    full = None if args.no_fullrate else open_extra(run, FULLRATE)
    if full is not None and fmt == "csv":
        check_output_file(fullrate_csv_path(run, target), force=args.force,
                          what="full-rate CSV file")
    paths = export_run(run, fmt, target, force=args.force,
                       include_fullrate=not args.no_fullrate)
    print_warnings(run)
    if full is not None:
        print_warnings(full)
    for path in paths:
        print(path)
    return 0


def cmd_report(args) -> int:
    from app.reports import MissingDependency

    try:
        from app.reports.numerics import write_numerics_report
    except MissingDependency as exc:
        print(f"softrig report numerics: {exc}", file=sys.stderr)
        return 2
    path = write_numerics_report(check_output_dir(args.out, "report folder"))
    print(f"report written: {path}")
    return 0


# ------------------------------------------------------------------ fit / analyze
def _parse_assignments(pairs, what: str) -> dict:
    """NAME=VALUE pairs of --fix (values with units, see models.fit.parse_param_value)."""
    from models.fit import FitError, parse_param_value

    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise FitError(f"{what} expects NAME=VALUE (e.g. u_c=2.6mm), got {pair!r}")
        name, value = (s.strip() for s in pair.split("=", 1))
        out[name] = parse_param_value(name, value)
    return out


def _parse_bounds(pairs) -> dict:
    """NAME=LOW:HIGH pairs of --bound."""
    from models.fit import FitError, parse_param_value

    out = {}
    for pair in pairs or []:
        if "=" not in pair or ":" not in pair.split("=", 1)[1]:
            raise FitError(f"--bound expects NAME=LOW:HIGH (e.g. tau=10s:1e4s), got {pair!r}")
        name, value = (s.strip() for s in pair.split("=", 1))
        lo_text, hi_text = value.split(":", 1)
        lo, hi = parse_param_value(name, lo_text), parse_param_value(name, hi_text)
        if not lo < hi:
            raise FitError(f"--bound {name}: lower bound {_as_written(lo_text)} is not below "
                           f"upper bound {_as_written(hi_text)}")
        out[name] = (lo, hi)
    return out


def _as_written(text: str) -> str:
    """A value as the user wrote it, number and unit spaced: ``"10s"`` → ``"10 s"``."""
    import re

    m = re.fullmatch(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*", text)
    return f"{m[1]} {m[2]}".strip() if m else text.strip()


def cmd_fit(args) -> int:
    from core.jsonio import write_json
    from models.fit import MODEL_PARAMS, FitError, comparison_table, fit_models
    from protocols.runfile import open_run, print_warnings
    from app.run_traces import reduction_note, trace_from_run

    names = list(MODEL_PARAMS) if args.model == "all" else [args.model]
    fixed = _parse_assignments(args.fix, "--fix")
    bounds = _parse_bounds(args.bound)
    for what, d in (("--fix", fixed), ("--bound", bounds)):
        unknown = [k for k in d if not any(k in MODEL_PARAMS[m] for m in names)]
        if unknown:
            raise FitError(f"{what}: {', '.join(unknown)} is not a parameter of "
                           f"{', '.join(names)}")
    runs = [open_run(p) for p in args.run_dirs]
    for folder in ([Path(args.out)] if args.out else [r.folder for r in runs]):
        check_output_dir(folder, "fit output folder")  # before any fit is computed
    traces = [trace_from_run(r, target=args.target, use_history=args.use_history,
                             max_samples=args.max_samples) for r in runs]
    if args.joint:
        _check_joint(traces)
    for run, tr in zip(runs, traces):
        print_warnings(run)
        if reduction_note(tr.meta):
            print(f"note: {tr.name}: {reduction_note(tr.meta)}")
        for key in ("history_note", "length_note"):
            if key in tr.meta and "history_samples" not in tr.meta:
                print(f"note: {tr.name}: {tr.meta[key]}")
        if tr.meta.get("dropped"):
            print(f"note: {tr.name}: {tr.meta['dropped']} sample(s) with non-finite values or "
                  "non-increasing time dropped")
        status = tr.meta.get("status")
        if status != "completed":
            print(f"WARNING: {tr.name}: the run's status is {status!r}, not 'completed': the "
                  "fit uses the data recorded until it stopped")
    groups = [(traces, "joint")] if args.joint else [([tr], None) for tr in traces]
    for group, tag in groups:
        label = " + ".join(tr.name for tr in group)
        print(f"=== fit of {label}" + (" (joint: one parameter set)" if tag else ""))
        force_only = all(tr.target == "force" for tr in group)
        kwargs = dict(fixed=fixed, bounds=bounds, multistart=args.multistart, seed=args.seed,
                      offsets=args.offset and force_only)
        if args.offset and not force_only:
            print("note: no offset fitted: the offset is fitted for force fits only")
        if args.target:
            kwargs["target"] = args.target
        results = fit_models(names, group, **kwargs)
        for name, res in results.items():
            if name != res.model:
                print(f"[{name}]")
            print(res.report())
            print()
        print(comparison_table(results))
        out_dir = Path(args.out) if args.out else Path(group[0].meta["folder"])
        out_dir.mkdir(parents=True, exist_ok=True)
        stem = "fit_joint" if tag else "fit"
        if args.out and not tag and len(groups) > 1:
            stem = f"fit_{group[0].name}"
        json_path = out_dir / f"{stem}.json"
        write_json(json_path, {"runs": [tr.meta.get("folder") for tr in group],
                               "traces": [tr.name for tr in group],
                               "warnings": {tr.name: tr.meta["warnings"] for tr in group},
                               "reduction": {tr.name: tr.meta["reduction"] for tr in group},
                                "models": {n: r.as_dict() for n, r in results.items()}})
        print(f"parameters written: {json_path}")
        if not args.no_figure:
            from app.fit_figures import fit_figure

            png = fit_figure(group, results, out_dir / f"{stem}.png", title=label)
            print(f"figure written:     {png}")
        print()
    return 0


def _check_joint(traces) -> None:
    """One parameter set for several runs needs runs of one kind (all 3D strain-controlled
    or all 2D stress-controlled)."""
    from models.fit import FitError

    kinds = {tr.name: tr.meta.get("control", "strain") for tr in traces}
    if len(set(kinds.values())) > 1:
        listed = ", ".join(f"{name} ({'3D strain' if c == 'strain' else '2D stress'} control)"
                           for name, c in kinds.items())
        raise FitError(f"--joint needs runs of one kind; got {listed}: fit them separately")


def _analysis_params(args, run):
    """(SDVES params dict, description) for softrig analyze."""
    import json

    import models
    from models.fit import FitError, MODEL_PARAMS

    def read(path: Path) -> dict:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FitError(f"{path}: not a readable JSON file ({exc}); give a fit.json of "
                           f"softrig fit or a JSON of SDVES parameters") from None
        if not isinstance(data, dict):
            raise FitError(f"{path}: expected a JSON object, got {type(data).__name__}")
        return data

    if args.params:
        path = Path(args.params)
        data = read(path)
        if "models" in data:
            if "sdves" not in data["models"]:
                raise FitError(f"{path} holds no SDVES fit")
            return data["models"]["sdves"]["params"], f"SDVES fit from {path}"
        if all(k in data for k in MODEL_PARAMS["sdves"]):
            return {k: float(data[k]) for k in MODEL_PARAMS["sdves"]}, f"parameters from {path}"
        raise FitError(f"{path}: neither a softrig fit file nor SDVES parameters")
    if args.preset:
        return models.preset(args.preset).as_dict(), f"Table II set {args.preset}"
    fit_file = Path(run.folder) / "fit.json"
    if fit_file.exists():
        data = read(fit_file)
        if "sdves" in data.get("models", {}):
            return data["models"]["sdves"]["params"], f"SDVES fit from {fit_file}"
    model = run.metadata.get("model")
    if isinstance(model, dict) and isinstance(model.get("params"), dict):
        model = model["params"]
    if isinstance(model, dict) and all(k in model for k in MODEL_PARAMS["sdves"]):
        return ({k: float(model[k]) for k in MODEL_PARAMS["sdves"]},
                "the run's live-model parameters (metadata; run `softrig fit` for fitted ones)")
    return None, "no model parameters"


def cmd_analyze(args) -> int:
    from core.jsonio import write_json
    from models.analysis import analyze
    from protocols.runfile import open_run, print_warnings
    from app.run_traces import ANALYSIS_MAX_SAMPLES, reduction_note, trace_from_run

    run = open_run(args.run_dir)
    folder = run.folder
    check_output_dir(Path(args.out) if args.out else folder, "analysis output folder")
    limit = ANALYSIS_MAX_SAMPLES if args.max_samples is None else args.max_samples
    tr = trace_from_run(run, use_history=args.use_history, max_samples=limit)
    print_warnings(run)
    if reduction_note(tr.meta):
        print(f"note: {reduction_note(tr.meta)}")
    params, source = _analysis_params(args, run)
    control = tr.meta.get("control", "strain")
    print(f"model: {source}")
    rep = analyze(tr.t, tr.u, tr.F, params=params, height=tr.meta.get("height"),
                  mask=tr.mask, name=tr.name, u_before=tr.u_before, control=control)
    print(rep.report())
    out_dir = Path(args.out) if args.out else folder
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "analysis.json", {"model_source": source,
                                           "warnings": tr.meta["warnings"],
                                           "reduction": tr.meta["reduction"],
                                           **rep.as_dict()})
    print(f"analysis written: {out_dir / 'analysis.json'}")
    if not args.no_figure:
        from app.fit_figures import analysis_figure

        png = analysis_figure(rep, tr.t, tr.u, tr.F, out_dir / "analysis.png")
        print(f"figure written:   {png}")
    return 0


# ------------------------------------------------------------------ devices
def cmd_emulate(args) -> int:
    from sim_hardware.c863_emulator import main as emulator_main

    return emulator_main(args.options)


def cmd_rig_check(args) -> int:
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
            for key, value in {**device_report(dev), **info.extra}.items():
                print(f"      {key} = {value}")
        except DeviceError as exc:
            failures += 1
            print(f"  {role}: NOT AVAILABLE: {exc}")
        finally:
            dev.close()
    return 1 if failures else 0


# ------------------------------------------------------------------ gui
def cmd_gui(args) -> int:
    """Open the experiment window (PyQt6 + pyqtgraph, imported only here)."""
    try:
        import pyqtgraph  # noqa: F401
        from PyQt6 import QtWidgets  # noqa: F401
    except ImportError as exc:
        print(f"softrig: error: the GUI needs PyQt6 and pyqtgraph (pip install "
              f"'softrig[gui]'): {exc}", file=sys.stderr)
        return 2
    from app.gui.qt_check import qt_start_problem

    problem = qt_start_problem()
    if problem:
        print(f"softrig: error: {problem}", file=sys.stderr)
        return 2
    from app.gui import run_app

    return run_app(args.rig, seed=args.seed, runs_dir=args.runs_dir)


# ------------------------------------------------------------------ parser
def _count(minimum: int = 0):
    """argparse type: a whole number >= ``minimum`` (``--multistart -5`` is refused)."""
    def parse(text: str) -> int:
        from core.validate import ValidationError, count

        try:
            return count(int(text), "", minimum)
        except ValueError as exc:
            reason = exc.reason if isinstance(exc, ValidationError) else \
                f"must be a whole number >= {minimum}, got {text!r}"
            raise argparse.ArgumentTypeError(reason) from None
    return parse


#: ``--debug`` after any sub-command (``softrig run p1 --debug``)
_DEBUG = argparse.ArgumentParser(add_help=False)
_DEBUG.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                    help="show the traceback of an error")


def _add(group, *args, **kwargs) -> argparse.ArgumentParser:
    return group.add_parser(*args, parents=[_DEBUG], **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="softrig", description=__doc__.splitlines()[0],
                                epilog="exit codes: 0 success, 1 failure at run time (device, "
                                       "aborted or failed run, disk), 2 bad input or usage, "
                                       "128+N a run ended by signal N (130 SIGINT, 143 SIGTERM, "
                                       "129 SIGHUP)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)

    run = _add(sub, "run", help="run a protocol on a rig (simulated rigs in virtual time)")
    run.add_argument("protocol", help="p1..p8, a protocol .toml file or a .py with protocol()")
    run.add_argument("--rig", default="sim-3d", help="sim-3d, sim-2d, sim-3d-serial or a .toml")
    run.add_argument("--out", help="run folder (default runs/<time>-<protocol>)")
    run.add_argument("--realtime", action="store_true", help="simulated rigs: real-time pace")
    run.add_argument("--dry-run", action="store_true", help="predict on the simulated twin only")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="protocol parameter override, e.g. rate=2e-3 or 'hold=500 s'")
    run.add_argument("--seed", type=_count(), default=0)
    run.add_argument("--find-contact", action="store_true", help="find the contact first")
    run.add_argument("--acquire-rate", type=float, metavar="S/s",
                     help="acquire the force (strain control) or the pressure (stress "
                          "control) at this rate (default: the rig file's [devices.force] or "
                          "[devices.pressure] rate)")
    run.add_argument("--record-rate", type=float, metavar="S/s",
                     help="record the force (strain control) or the pressure (stress "
                          "control) at this rate, each row the mean (with std, min, max) of "
                          "the full-rate samples (default: the rig file's [experiment] "
                          "record_rate, else every sample)")
    run.add_argument("--full-rate-segments", metavar="I,J,…",
                     help="with --record-rate: also keep these protocol steps' full-rate "
                          "samples in fullrate.bin")
    run.add_argument("--no-figure", action="store_true")
    run.add_argument("--model", metavar="SOURCE",
                     help="parameters of the live overlay: a preset (e.g. 3c), a fit.json, a "
                          "run folder holding a fit, or 'packing' (simulated rigs; default: "
                          "the simulated packing, or on a real rig the latest fit of the rig, "
                          "else the protocol's literature preset)")
    run.add_argument("--live-fit", metavar="EVERY",
                     help="refit SDVES every EVERY of run time (e.g. 30s) in a worker process; "
                          "fits go to RUN/live_fits.jsonl")
    run.set_defaults(func=cmd_run)

    rerun = _add(sub, "rerun", help="run a recorded run's protocol again")
    rerun.add_argument("run_dir")
    rerun.add_argument("--rig", help="rig (default: the recorded rig configuration)")
    rerun.add_argument("--out")
    rerun.add_argument("--seed", type=_count())
    rerun.add_argument("--no-figure", action="store_true")
    rerun.add_argument("--model", metavar="SOURCE", help="as for run")
    rerun.set_defaults(func=cmd_rerun)

    prot = _add(sub, "protocols", help="list protocols, or show one")
    prot.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    prot.add_argument("name", nargs="?", default="p1")
    prot.set_defaults(func=cmd_protocols)

    model = _add(sub, "model", help="model tools")
    model_sub = model.add_subparsers(dest="model_command", required=True)
    demo = _add(model_sub, "demo", help="SDVES on Protocol 1 with a Table II set")
    demo.add_argument("--preset", default="1a")
    demo.set_defaults(func=cmd_model_demo)

    report = _add(sub, "report", help="reports")
    report_sub = report.add_subparsers(dest="report_command", required=True)
    numerics = _add(report_sub, "numerics", help="error against run time, stiff cases")
    numerics.add_argument("--out", default="reports/numerics")
    numerics.set_defaults(func=cmd_report)

    export = _add(sub, "export", help="export a run folder (CSV, or HDF5/NeXus)")
    export.add_argument("run_dir")
    fmt = export.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--csv", action="store_true", help="comma-separated text")
    fmt.add_argument("--hdf5", action="store_true",
                     help="HDF5 in the NeXus layout (needs h5py: softrig[hdf5])")
    export.add_argument("--output", help="file (default RUN_DIR/data.csv or data.h5)")
    export.add_argument("--force", action="store_true", help="overwrite an existing file")
    export.add_argument("--no-fullrate", action="store_true",
                        help="leave out the run's fullrate.bin (exported by default: HDF5 "
                             "/entry/fullrate, CSV a second file NAME.fullrate.csv)")
    export.set_defaults(func=cmd_export)

    fit = _add(sub, "fit", help="fit SDVES and the classic models to run folders")
    fit.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    fit.add_argument("--model", default="all", choices=["sdves", "kv", "maxwell", "sls", "all"])
    fit.add_argument("--fix", action="append", metavar="NAME=VALUE",
                     help="hold a parameter, e.g. u_c=2.6mm, tau=1500s, w=6, k=2.73G")
    fit.add_argument("--bound", action="append", metavar="NAME=LOW:HIGH",
                     help="bounds of a parameter, e.g. tau=10s:1e4s")
    fit.add_argument("--joint", action="store_true",
                     help="one parameter set for all runs (default: each run on its own)")
    fit.add_argument("--target", choices=["force", "strain"],
                     help="stress-controlled runs: fit the force from the measured strain "
                          "(default) or the strain through the inverse SDVES")
    fit.add_argument("--offset", action=argparse.BooleanOptionalAction, default=True,
                     help="fit a constant offset of the measured force per run (the force "
                          "sensor's tare error; default on for force fits, --no-offset to "
                          "turn it off)")
    fit.add_argument("--multistart", type=_count(), default=0, help="extra starts (seeded)")
    fit.add_argument("--seed", type=_count(), default=0)
    fit.add_argument("--use-history", action="store_true",
                     help="also fit the samples of history-only steps")
    fit.add_argument("--max-samples", type=_count(), metavar="N",
                     help="longer runs are fitted on means of consecutive-sample blocks "
                          "(default 250000; 0: every sample, memory grows with the run)")
    fit.add_argument("--out", help="folder for fit.json / fit.png (default: the run folder)")
    fit.add_argument("--no-figure", action="store_true")
    fit.set_defaults(func=cmd_fit)

    analyze = _add(sub, "analyze", help="dissipation, rate, relaxation, tensile force, "
                                             "elastic/viscous decomposition of a run")
    analyze.add_argument("run_dir", metavar="RUN_DIR")
    src_group = analyze.add_mutually_exclusive_group()
    src_group.add_argument("--params", help="fit.json of softrig fit, or a JSON of SDVES "
                                            "parameters (default RUN_DIR/fit.json, else the "
                                            "run's live model)")
    src_group.add_argument("--preset", help="Table II parameter set, e.g. 1a")
    analyze.add_argument("--use-history", action="store_true")
    analyze.add_argument("--max-samples", type=_count(), metavar="N",
                         help="longer runs are analysed as means of consecutive-sample "
                              "blocks (default 100000; 0: every sample)")
    analyze.add_argument("--out", help="folder for analysis.json / .png (default RUN_DIR)")
    analyze.add_argument("--no-figure", action="store_true")
    analyze.set_defaults(func=cmd_analyze)

    emulate = _add(sub, "emulate", help="device emulators")
    emulate.add_argument("device", choices=["c863"])
    emulate.add_argument("options", nargs=argparse.REMAINDER)
    emulate.set_defaults(func=cmd_emulate)

    gui = _add(sub, "gui", help="the experiment window: rig, protocol, live plots, fit")
    gui.add_argument("--rig", default=None, help="sim-3d, sim-2d, sim-3d-serial or a .toml "
                     "(default: the last session's rig, else sim-3d)")
    gui.add_argument("--seed", type=_count(), default=0, help="seed of simulated rigs")
    gui.add_argument("--runs-dir", default=None, help="where run folders are created "
                     "(default: the last session's, else runs)")
    gui.set_defaults(func=cmd_gui)

    rig = _add(sub, "rig", help="rig configuration tools")
    rig_sub = rig.add_subparsers(dest="rig_command", required=True)
    check = _add(rig_sub, "check", help="connect to each device, print identity, limits")
    check.add_argument("config")
    check.set_defaults(func=cmd_rig_check)
    from app import calibrate, commission      # light: their work imports lazily
    commission.add_parser(rig_sub, _add)
    calibrate.add_parser(sub, _add)
    from .lab_commands import register as register_lab_commands
    register_lab_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except Exception as exc:  # noqa: BLE001 - the user sees a message, not a traceback
        if args.debug:
            import traceback

            traceback.print_exc()
        code, message = describe_error(exc, rig=getattr(args, "rig", None)
                                       or getattr(args, "config", None))
        print(f"softrig: error: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
