"""The ``softrig sweep`` and ``softrig design`` commands (argument parsing and printing; the
work is in :mod:`app.services.sweep` and :mod:`app.services.design`)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

from app.cli.options import quantity, whole_number


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add the ``sweep`` and ``design`` sub-commands to the CLI's sub-parsers."""
    sweep = add(sub, "sweep", help="run a protocol over a grid of settings and/or "
                                         "packing truths on virtual rigs, optionally fitting")
    sweep.add_argument("protocol", help="p1..p8, a protocol .toml file or a .py")
    sweep.add_argument("--rig", default="sim-3d", help="a simulated rig (sim-3d, sim-3d-lab, "
                                                       "sim-2d, sim-2d-lab or a .toml)")
    sweep.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,…",
                       help="protocol parameter values, as for run --set (repeatable)")
    sweep.add_argument("--truth", action="append", default=[], metavar="KEY=V1,V2,…",
                       help="packing truth values: dotted keys into the rig's [sim] table, "
                            "e.g. params.G=100,300 or params=1a,2b (repeatable)")
    sweep.add_argument("--fit", choices=("sdves", "kv", "maxwell", "sls"),
                       help="fit this model to every run")
    sweep.add_argument("--jobs", type=whole_number(1), default=None,
                       help="local worker processes (default: the number of cores)")
    sweep.add_argument("--scheduler", help="dask.distributed scheduler address tcp://host:port "
                                           "(refused at once when nothing listens there, "
                                           "after 5 s when it does not answer)")
    sweep.add_argument("--out", help="sweep folder (default DATA/runs/<time>-sweep-<protocol>, "
                                     "DATA the data folder, README); "
                                     "an existing sweep folder resumes")
    sweep.add_argument("--seed", type=whole_number(), default=0,
                       help="base seed (point i: seed + i)")
    sweep.set_defaults(func=cmd_sweep)

    design = add(sub, "design", help="protocol settings that minimise the predicted "
                                           "standard errors of an SDVES fit")
    design.add_argument("--model", required=True,
                        help="preset name, fit.json or run folder with a fit")
    design.add_argument("--protocol", required=True, help="p1..p6 (strain-controlled)")
    design.add_argument("--vary", action="append", default=[],
                        help="parameters to vary: names (rate,strain,hold) or NAME=V1,V2")
    design.add_argument("--budget", type=quantity("time", above=0),
                        help="longest duration, e.g. 2h or '3000 s' (a bare number is in s)")
    design.add_argument("--rig", default="sim-3d", help="rig whose limits and force sensor "
                                                        "apply (default sim-3d)")
    design.add_argument("--sigma", type=quantity("force", above=0),
                        help="force noise, e.g. '0.5 mN' (a bare number is in N; default: the "
                             "simulated load cell's noise)")
    design.add_argument("--criterion", choices=("D", "A"), default="D")
    design.add_argument("--out", help="protocol file to write (default "
                                      "DATA/designs/<time>-<protocol>.toml, DATA the data "
                                      "folder, README)")
    design.add_argument("--force", action="store_true", help="overwrite --out")
    design.add_argument("--show", type=whole_number(1), default=15, help="candidates to list")
    design.set_defaults(func=cmd_design)


def cmd_sweep(args: argparse.Namespace) -> int:
    """``softrig sweep``. The first SIGINT/SIGTERM/SIGHUP cancels the queued points, stops
    the running ones and writes the table of those done (a re-run resumes), exit
    128 + signal; a second one ends the command at once."""
    import os
    import signal

    from app.services.data_folder import default_folder
    from app.services.outputs import check_output_dir
    from app.services.sweep import (
        SweepInterrupted,
        default_jobs,
        make_executor,
        plan_sweep,
        run_sweep,
    )

    out = check_output_dir(Path(args.out) if args.out else default_folder("runs") / (
        f"{time.strftime('%Y%m%d-%H%M%S')}-sweep-{Path(args.protocol).stem}"), "sweep folder")
    sweep = plan_sweep(args.protocol, args.rig, vary=args.vary, truth=args.truth,
                       seed=args.seed, out=out, fit=args.fit)
    jobs = default_jobs() if args.jobs is None else args.jobs
    t0 = time.perf_counter()
    where = args.scheduler or f"{jobs} local worker process{'es' if jobs > 1 else ''}"

    def progress(done: int, total: int, row: dict, skipped: bool) -> None:
        what = "done earlier" if skipped else f"{row['status']} in {row['wall_time']:.1f} s"
        if not skipped and "fit_wall_time" in row:
            what += (f" (run {row['run_wall_time']:.1f} s, fit {row['fit_wall_time']:.1f} s)")
        print(f"  [{done}/{total}] point {row['index']:04d} {what}", flush=True)

    def interrupted(signum: int, frame: Any) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):   # a second one: at once
            signal.signal(sig, lambda n, f: os._exit(128 + n))
        raise SweepInterrupted(signum, 0, len(sweep.points))

    previous: dict[signal.Signals, Any] = {}
    try:   # a signal between two of these installs is already the sweep's
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, interrupted)
        print(f"sweep of {args.protocol} on {args.rig}: {len(sweep.points)} points on "
              f"{where} → {out}", flush=True)
        executor = make_executor(jobs, args.scheduler)
        try:
            rows = run_sweep(sweep, executor, progress)
        finally:
            executor.shutdown(wait=False)   # queued points were cancelled on an interrupt
    except SweepInterrupted as exc:
        print(f"sweep {exc}; the table of the points done is in {out / 'sweep.csv'}; run the "
              f"same command again to resume", file=sys.stderr)
        return 128 + exc.signum
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    bad = [r for r in rows if r["status"] != "completed"]
    print(f"{len(rows)} points in {time.perf_counter() - t0:.1f} s; table in "
          f"{out / 'sweep.csv'} and {out / 'sweep.json'}")
    for r in bad:
        print(f"  point {r['index']:04d} {r['status']}: {r['reason']}", file=sys.stderr)
    return 1 if bad else 0


def cmd_design(args: argparse.Namespace) -> int:
    import protocols
    from app.services.data_folder import default_folder
    from app.services.design import FORCE_MARGIN, DesignError, design, design_table
    from app.services.model_source import resolve_model
    from app.services.outputs import check_output_file
    from app.services.run_folders import unique_run_folder
    from protocols.engine.limits import force_limit
    from protocols.files import save_toml
    from rigs import describe_rig, twin_factory

    out = check_output_file(Path(args.out) if args.out else unique_run_folder(
        default_folder("designs"), args.protocol, ".toml"), force=args.force,
        what="protocol file")
    vary: list[str] = []
    for entry in args.vary:
        vary += [entry] if "=" in entry else [v for v in entry.split(",") if v.strip()]
    budget = args.budget
    base = protocols.standard(args.protocol)
    described = describe_rig(args.rig)
    rig = twin_factory(described)(0)   # a design is a computation: no device is opened, the
    rig.connect()                      # rig file's settings and limits on its simulated twin
    try:
        choice = resolve_model(args.model, rig.name, rig.settings.sim, base)
        # a simulated load cell states its noise; a real one's is measured (--sigma)
        sigma = args.sigma if args.sigma is not None else (
            getattr(rig.force, "noise_sd", None) if described.simulated else None)
        if sigma is None:
            raise DesignError("give the force noise with --sigma (e.g. '0.5 mN'): the rig's "
                              "force sensor is not simulated")
        rate = rig.force.rate
        contact = rig.experiment.contact_position
        trip = force_limit(rig.force, rig.limits)
        reach = rig.force.input_range[1]
        ceiling = FORCE_MARGIN * (reach if trip is None else min(trip[1], reach))
        if choice.params is None:
            raise DesignError(f"--model {args.model}: a PLM fit; the design is of SDVES fits "
                              "(choose an SDVES source)")
        result = design(args.protocol, choice.params, vary=vary, sigma=sigma,
                        sample_rate=rate, budget=budget, criterion=args.criterion,
                        force_ceiling=ceiling,
                        limits=lambda p: protocols.rig_capabilities(rig, p,
                                                                    contact_position=contact))
    finally:
        rig.close()
    print(f"design of {args.protocol} for {choice.note or args.model}")
    print(f"  force noise σ = {sigma * 1e3:.3g} mN at {rate:g} samples/s; criterion "
          f"{args.criterion}; " + "; ".join(result.notes))
    print(design_table(result, args.show))
    best = result.best
    save_toml(best.protocol, out)
    settings = ", ".join(f"{k}={v:.4g}" for k, v in best.settings.items())
    print(f"chosen: {settings} ({best.duration:.0f} s, predicted peak {best.peak_force:.3g} N) "
          f"→ {out}  (softrig run {out} --rig {args.rig})"
          + (f"\n  NOTE: {best.extrapolation}" if best.extrapolation else ""))
    return 0
