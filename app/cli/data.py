"""``softrig export``, ``fit``, ``analyze`` and ``report numerics``: what is done with
recorded runs."""
from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from app.cli.errors import EXIT_FAILURE
from app.cli.options import whole_number
from app.services.outputs import check_output_dir, check_output_file

if TYPE_CHECKING:
    from models.fit import FitResult, Trace


def cmd_export(args: argparse.Namespace) -> int:
    from rundata.export import default_output, export_run, fullrate_csv_path
    from rundata.runfile import FULLRATE, open_extra, open_run, print_warnings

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


def cmd_report(args: argparse.Namespace) -> int:
    from app.services.reports import MissingDependency

    try:
        from app.services.reports.numerics import write_numerics_report
    except MissingDependency as exc:
        print(f"softrig: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE    # a missing optional package: 1, as every command (README)
    if args.out is None:
        import time

        from app.services.data_folder import default_folder

        args.out = default_folder("reports") / f"numerics-{time.strftime('%Y%m%d-%H%M%S')}"
    path = write_numerics_report(check_output_dir(args.out, "report folder"))
    print(f"report written: {path}")
    return 0


# ------------------------------------------------------------------ fit / analyze
def _parse_assignments(pairs: Sequence[str] | None, what: str) -> dict[str, float]:
    """NAME=VALUE pairs of --fix (values with units, see models.fit.parse_param_value)."""
    from models.fit import FitError, parse_param_value

    out: dict[str, float] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise FitError(f"{what} expects NAME=VALUE (e.g. u_c=2.6mm), got {pair!r}")
        name, value = (s.strip() for s in pair.split("=", 1))
        out[name] = parse_param_value(name, value)
    return out


def _parse_bounds(pairs: Sequence[str] | None) -> dict[str, tuple[float, float]]:
    """NAME=LOW:HIGH pairs of --bound."""
    from models.fit import FitError, parse_param_value

    out: dict[str, tuple[float, float]] = {}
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


def _read_traces(dirs: Sequence[str], args: argparse.Namespace) -> list[Trace]:
    """The fit traces of the run folders ``dirs`` (as --target, --use-history and
    --max-samples ask), printing each run's warnings and notes."""
    from app.services.run_traces import reduction_note, trace_from_run
    from rundata.runfile import open_run, print_warnings

    traces: list[Trace] = []
    for path in dirs:
        run = open_run(path)
        tr = trace_from_run(run, target=args.target, use_history=args.use_history,
                            max_samples=args.max_samples)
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
        traces.append(tr)
    return traces


def cmd_fit(args: argparse.Namespace) -> int:
    from core.jsonio import write_json
    from models.fit import MODEL_PARAMS, FitError, comparison_table, fit_models
    from models.fitting.validation import validation_table

    names = list(MODEL_PARAMS) if args.model == "all" else [args.model]
    fixed = _parse_assignments(args.fix, "--fix")
    bounds = _parse_bounds(args.bound)
    for what, d in (("--fix", fixed), ("--bound", bounds)):
        unknown = [k for k in d if not any(k in MODEL_PARAMS[m] for m in names)]
        if unknown:
            raise FitError(f"{what}: {', '.join(unknown)} is not a parameter of "
                           f"{', '.join(names)}")
    from rundata.runfile import open_run

    _check_distinct(args.run_dirs, list(args.validate_on or []))
    for path in args.run_dirs + list(args.validate_on or []):
        open_run(path)   # every folder readable before any fit is computed
    out_folders = [Path(args.out)] if args.out else [Path(p) for p in args.run_dirs]
    for folder in out_folders:
        check_output_dir(folder, "fit output folder")  # before any fit is computed
    traces = _read_traces(args.run_dirs, args)
    validation = _read_traces(args.validate_on, args) if args.validate_on else []
    if args.joint:
        _check_joint(traces)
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
        extra: dict = {}
        if tag and len(group) >= 2:
            extra["joint"] = _joint_checks(results, group, kwargs)
        for name, res in results.items():
            if name != res.model:
                print(f"[{name}]")
            print(res.report())
            print()
        print(comparison_table(results))
        if validation:
            extra["validation"] = _validate_on(results, validation, validation_table)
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
                               "models": {n: r.as_dict() for n, r in results.items()},
                               **extra})
        print(f"parameters written: {json_path}")
        if not args.no_figure:
            from app.services.fit_figures import fit_figure

            png = fit_figure(group, results, out_dir / f"{stem}.png", title=label)
            print(f"figure written:     {png}")
        print()
    if len(traces) >= 2:
        _cross_validation(names, traces, dict(fixed=fixed, bounds=bounds,
                                              multistart=args.multistart, seed=args.seed,
                                              offsets=args.offset and all(
                                                  tr.target == "force" for tr in traces),
                                              **({"target": args.target} if args.target
                                                 else {})))
    return 0


def _joint_checks(results: dict, group: list, kwargs: dict) -> dict:
    """Leave-one-run-out / leave-one-protocol-out discrepancy of each joint SDVES and PLM fit
    (stored in its ``discrepancy``) and the "one set for all protocols?" criterion."""
    from app.services.fit_validation import joint_calibration, model_kwargs

    out = {}
    for name, res in results.items():
        if res.model not in ("sdves", "plm") or name != res.model:
            continue
        cal = joint_calibration(res, group, res.model, model_kwargs(res.model, kwargs))
        res.discrepancy = cal["discrepancy"]
        crit = cal["criterion"]
        out[name] = crit
        if crit is None:
            continue
        print(f"does one {name.upper()} parameter set serve these protocols? "
              f"{'YES' if crit['serves'] else 'NO'} ({crit['criterion']})")
        print(f"  {'protocol':8s} {'noise σ':>10s} {'RMS own':>10s} {'RMS joint':>10s} "
              f"{'RMS cv':>10s} {'excess joint':>12s} {'excess cv':>10s}")
        for r in crit["per_protocol"]:
            print(f"  {r['protocol']:8s} {r['noise']:10.3g} {r['rms_own']:10.4g} "
                  f"{r['rms_joint']:10.4g} {r['rms_cv']:10.4g} "
                  f"{r['excess_joint_sigma']:10.3g} σ {r['excess_cv_sigma']:8.3g} σ")
        print(f"  (RMS in {crit['per_protocol'][0]['unit']}; excess = √(RMS² − RMS²_own) in "
              "noise σ: what sharing one set costs, in the joint fit and predicting a "
              "protocol from the others)")
    return out


def _validate_on(results: Mapping[str, FitResult], validation: list[Trace],
                 table: Callable[[list[dict], str], str]) -> dict[str, dict]:
    """The predictive table of every fit on the --validate-on runs."""
    from app.services.fit_validation import validation_rows

    out = {}
    for name, res in results.items():
        try:
            rows = validation_rows(res, validation)
        except ValueError as exc:
            print(f"validation of {name}: not possible ({exc})")
            continue
        out[name] = rows
        print(table(rows["runs"] + rows["per_protocol"],
                    f"prediction of the --validate-on runs by the {name} fit:"))
    return out


def _cross_validation(names: list, traces: list, kwargs: dict) -> None:
    """Leave-one-run-out prediction errors of every model over the runs given."""
    from app.services.fit_validation import model_cross_validation

    cv = model_cross_validation(names, traces, kwargs)
    print(f"cross-validated prediction error (each of the {len(traces)} runs predicted by the "
          "fit of the others):")
    print(f"  {'model':8s} {'CV RMS':>12s} {'CV RMS z':>9s}")
    for m, r in sorted(cv.items(), key=lambda kv: (math.isnan(kv[1]['rms']), kv[1]['rms'])):
        if "error" in r:
            print(f"  {m:8s} not possible: {r['error']}")
            continue
        print(f"  {m:8s} {r['rms']:12.4g} {r['rms_z']:9.3g}")
    print("  lower is better; RMS in the runs' units (N, or strain), RMS z against each "
          "fit's total band (1: the band is right)")


def _check_distinct(fitted: list[str], validation: list[str]) -> None:
    """Each run once: a run fitted twice counts its samples twice (a joint fit's standard
    errors shrink by √2; cross-validation predicts it from itself), and a fitted run among
    the --validate-on runs is no validation. Raises FitError naming both places."""
    from models.fit import FitError

    seen: dict[Path, str] = {}
    for where, paths in (("RUN_DIR", fitted), ("--validate-on", validation)):
        for text in paths:
            key = Path(text).resolve()
            if key in seen:
                raise FitError(f"{text} ({where}) is the run {seen[key]} given again: each "
                               f"run may be given once (a run counted twice shrinks the "
                               f"standard errors by √2, and validating on a fitted run is "
                               f"no validation)")
            seen[key] = f"{text} ({where})"


def _check_joint(traces: Sequence[Trace]) -> None:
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
    from models.fit import MODEL_PARAMS, FitError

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


def cmd_analyze(args: argparse.Namespace) -> int:
    from app.services.run_traces import ANALYSIS_MAX_SAMPLES, reduction_note, trace_from_run
    from core.jsonio import write_json
    from models.analysis import analyze
    from rundata.runfile import open_run, print_warnings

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
                  mask=tr.mask, name=tr.name, u_before=tr.u_before, control=control,
                  tare_sd=tr.meta.get("tare_sd"))
    print(rep.report())
    out_dir = Path(args.out) if args.out else folder
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "analysis.json", {"model_source": source,
                                           "warnings": tr.meta["warnings"],
                                           "reduction": tr.meta["reduction"],
                                           **rep.as_dict()})
    print(f"analysis written: {out_dir / 'analysis.json'}")
    if not args.no_figure:
        from app.services.fit_figures import analysis_figure

        png = analysis_figure(rep, tr.t, tr.u, tr.F, out_dir / "analysis.png")
        print(f"figure written:   {png}")
    return 0


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``export``, ``fit``, ``analyze`` and ``report`` to the CLI's sub-commands."""
    report = add(sub, "report", help="reports")
    report_sub = report.add_subparsers(dest="report_command", required=True)
    numerics = add(report_sub, "numerics", help="error against run time, stiff cases")
    numerics.add_argument("--out", help="report folder (default DATA/reports/numerics-DATE, "
                                        "DATA the data folder, README)")
    numerics.set_defaults(func=cmd_report)

    export = add(sub, "export", help="export a run folder (CSV, or HDF5/NeXus)")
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

    fit = add(sub, "fit", help="fit SDVES and the classic models to run folders")
    fit.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    fit.add_argument("--model", default="all",
                     choices=["sdves", "plm", "kv", "maxwell", "sls", "all"],
                     help="sdves, plm (power-law memory, models.plm_spectrum), the classic kv, "
                          "maxwell, sls, or all (compared by AIC/BIC and, with several runs, "
                          "by cross-validated prediction error)")
    fit.add_argument("--fix", action="append", metavar="NAME=VALUE",
                     help="hold a parameter, e.g. u_c=2.6mm, tau=1500s, w=6, k=2.73G")
    fit.add_argument("--bound", action="append", metavar="NAME=LOW:HIGH",
                     help="bounds of a parameter, e.g. tau=10s:1e4s")
    fit.add_argument("--joint", action="store_true",
                     help="one parameter set for all runs (default: each run on its own); "
                          "with several protocols also answers whether one set serves them "
                          "(leave-one-protocol-out) and calibrates the model discrepancy out "
                          "of sample")
    fit.add_argument("--validate-on", nargs="+", metavar="RUN_DIR",
                     help="predict these runs with every fit: RMS, coverage of the ±2σ "
                          "bands, RMS of the standardised errors, per run and per protocol")
    fit.add_argument("--target", choices=["force", "strain"],
                     help="stress-controlled runs: fit the strain through the inverse model "
                          "(default: the camera's noise is on the output) or the force from "
                          "the measured strain (the paper's consistency check)")
    fit.add_argument("--offset", action=argparse.BooleanOptionalAction, default=True,
                     help="fit a constant offset of the measured force per run (the force "
                          "sensor's tare error and what the model's structure puts there; "
                          "carried into predictions made from the fit); --no-offset holds it "
                          "at the run's measured tare (0 after the tare, its σ in the band)")
    fit.add_argument("--multistart", type=whole_number(), default=0, help="extra starts (seeded)")
    fit.add_argument("--seed", type=whole_number(), default=0)
    fit.add_argument("--use-history", action="store_true",
                     help="also fit the samples of history-only steps")
    fit.add_argument("--max-samples", type=whole_number(), metavar="N",
                     help="longer runs are fitted on means of consecutive-sample blocks "
                          "(default 250000; 0: every sample, memory grows with the run)")
    fit.add_argument("--out", help="folder for fit.json / fit.png (default: the run folder)")
    fit.add_argument("--no-figure", action="store_true")
    fit.set_defaults(func=cmd_fit)

    analyze = add(sub, "analyze", help="dissipation, rate, relaxation, tensile force, "
                                             "elastic/viscous decomposition of a run")
    analyze.add_argument("run_dir", metavar="RUN_DIR")
    src_group = analyze.add_mutually_exclusive_group()
    src_group.add_argument("--params", help="fit.json of softrig fit, or a JSON of SDVES "
                                            "parameters (default RUN_DIR/fit.json, else the "
                                            "run's live model)")
    src_group.add_argument("--preset", help="Table II parameter set, e.g. 1a")
    analyze.add_argument("--use-history", action="store_true")
    analyze.add_argument("--max-samples", type=whole_number(), metavar="N",
                         help="longer runs are analysed as means of consecutive-sample "
                              "blocks (default 100000; 0: every sample)")
    analyze.add_argument("--out", help="folder for analysis.json / .png (default RUN_DIR)")
    analyze.add_argument("--no-figure", action="store_true")
    analyze.set_defaults(func=cmd_analyze)
