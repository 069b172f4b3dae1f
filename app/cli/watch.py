"""``softrig watch [RUN_DIR]``: follow a run from its folder only (another terminal, another
computer on a shared disk): progress, latest readings, model error and adequacy, and how
it ended (:mod:`app.services.watch`)."""
from __future__ import annotations

import argparse
import math
import sys
from typing import Any, Callable

from app.cli.errors import EXIT_FAILURE, EXIT_OK
from app.cli.options import quantity
from app.services.data_folder import runs_folder


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``watch`` to the CLI's sub-commands."""
    w = add(sub, "watch", help="follow a running run from its folder (from anywhere)",
            description="Follow a run by reading its folder only (metadata.json and the "
                        "growing data.bin) until it ends; exit 0 when it completed, 1 "
                        "otherwise. Ctrl-C ends the watching, never the run.")
    w.add_argument("run_dir", nargs="?", metavar="RUN_DIR",
                   help="the run folder (default: the newest run in --runs)")
    w.add_argument("--runs", default=None, metavar="DIR",
                   help="where to look for the newest run (default: the data folder's runs)")
    w.add_argument("--interval", type=quantity("time", above=0.0), default=1.0, metavar="S",
                   help="s between looks at the folder (default 1)")
    w.add_argument("--stale", type=quantity("time", above=0.0), default=None, metavar="S",
                   help="give up (exit 1) when a running run's data have not grown for S s "
                        "(a run killed without a final status); default: warn after 60 s "
                        "and keep watching")
    w.set_defaults(func=cmd_watch)


#: s without new data after which a running run is said to look stopped
STALE_WARNING = 60.0


def _line(snap: Any) -> str:
    """One progress line of a snapshot (display units)."""
    from core.units import fmt_value

    if not snap.rows:
        return f"{snap.protocol}: {snap.status}, no data yet (setting up: moving, taring)"

    frac = snap.fraction if math.isfinite(snap.fraction) else 0.0
    bar = "#" * int(20 * frac) + "-" * (20 - int(20 * frac))
    step = (f"step {snap.step + 1}/{snap.steps} {snap.step_name[:20]!r}" if snap.steps
            and snap.step >= 0 else "")
    latest = snap.latest
    if snap.control == "strain":
        reading = (f"F={fmt_value(latest.get('force'), 'N', 4)}  "
                   f"ε={fmt_value(latest.get('strain'), '%', 4)}")
        error = fmt_value(snap.model_error, "mN", 3)
    else:
        reading = (f"P={fmt_value(latest.get('pressure'), 'kPa', 4)}  "
                   f"ε={fmt_value(latest.get('strain'), '%', 4)}")
        error = fmt_value(snap.model_error, "%", 3)
    if math.isfinite(snap.adequacy):
        model = (f"model err {error} (RMS, last rows), "
                 + (f"INADEQUATE ({snap.misfit_sigma:.3g} σ)" if snap.adequacy >= 1 else
                    f"adequate (test at {100 * snap.adequacy:.0f} % of its threshold)"))
    else:
        model = "no live model"
    return (f"[{bar}] {100 * frac:5.1f}%  t={snap.elapsed:8.0f} of {snap.duration:.0f} s  "
            f"{step}  {reading}  {model}  rows {snap.rows}")


def cmd_watch(args: argparse.Namespace) -> int:
    """``softrig watch``: print the run's state every --interval s until it ends."""
    from pathlib import Path

    from app.services.watch import follow, newest_run
    from core.units import fmt_duration

    folder = Path(args.run_dir) if args.run_dir else newest_run(runs_folder(args.runs))
    print(f"watching {folder} (reading the folder only; Ctrl-C stops the watching, not the "
          f"run)", flush=True)
    tty = sys.stdout.isatty()
    waiting = ""
    warned = False
    snap = None
    try:
        for item in follow(folder, interval=args.interval):
            if isinstance(item, str):
                if item != waiting:
                    print(f"waiting: {item}", flush=True)
                    waiting = item
                continue
            snap = item
            if snap.ended:
                break
            text = _line(snap)
            if snap.data_age > STALE_WARNING and not warned:
                print(f"\nno new data for {fmt_duration(snap.data_age)}: the run may have "
                      f"stopped without a final status (a crash, kill -9)", flush=True)
                warned = True
            if args.stale is not None and snap.data_age > args.stale:
                print(f"\ngiving up: no new data for {fmt_duration(snap.data_age)} "
                      f"(--stale {args.stale:g}); status still {snap.status}")
                return EXIT_FAILURE
            print(("\r" + text) if tty else text, end="" if tty else "\n", flush=True)
    except KeyboardInterrupt:
        print("\nstopped watching (the run goes on)")
        return EXIT_FAILURE
    assert snap is not None
    print(("\n" if tty else "") + _ending(snap), flush=True)
    return EXIT_OK if snap.status == "completed" else EXIT_FAILURE


def _ending(snap: Any) -> str:
    """How the run ended, with its main figures."""
    from core.units import fmt_value

    s = snap.summary
    q, unit = ("force", "N") if snap.control == "strain" else ("strain", "%")
    lines = [f"{snap.protocol} ended {snap.ended_at}: {snap.status}"
             + (f" ({snap.reason})" if snap.reason else "")]
    if s:
        lines.append(f"  peak {q} {fmt_value(s.get(f'peak_{q}'), unit, 5)}, final "
                     f"{fmt_value(s.get(f'final_{q}'), unit, 5)}, samples {s.get('samples')}, "
                     f"duration {s.get('duration', math.nan):.1f} s")
        if s.get("model_adequate") is False:
            lines.append(f"  MODEL INADEQUATE since t = {s.get('model_inadequate_since')} s")
        elif s.get("model_adequate") is True:
            lines.append("  the live model stayed adequate")
    lines.append(f"  rows {snap.rows}; folder {snap.folder}")
    lines += [f"  warning: {w}" for w in snap.warnings if "status" not in w]
    return "\n".join(lines)
