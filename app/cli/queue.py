"""``softrig queue``: a queue of runs on one rig, unattended, and ``softrig queue build``: a
protocol over a grid of settings written as a queue file (the file format, the state file
and the rules are in :mod:`app.services.queue`).

Each run goes through the one path of ``softrig run`` (:func:`app.cli.run.run_on_rig`): its
own pre-flight, live model, live fit and signals. The rig is built and connected once for the
whole queue (a sample is taken through the runs in a row; a simulated packing keeps its
history, rests included).
"""
from __future__ import annotations

import argparse
import datetime as dt
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from app.cli.errors import EXIT_FAILURE, EXIT_OK, describe_error
from app.cli.options import whole_number
from app.services.data_folder import runs_folder

if TYPE_CHECKING:
    from app.services.queue import ItemOutcome, Queue, QueueItem, QueueState
    from drivers.clock import Clock
    from drivers.rig import Rig

USAGE = ("softrig queue QUEUE.toml [--rig RIG] [--resume | --restart] [--keep-going] "
         "[--runs DIR] [--check]\n       softrig queue build PROTOCOL --vary KEY=V1,V2,… "
         "[--vary …] -o QUEUE.toml")


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``queue`` (and its ``queue build`` form) to the CLI's sub-commands."""
    q = add(sub, "queue", usage=USAGE,
            help="run a queue file of runs and rests unattended; `queue build` makes one",
            description="Run the entries of QUEUE.toml in order on one rig (each run with "
                        "its own pre-flight); a run that fails or trips stops the queue. "
                        "The state is saved after every entry to QUEUE.state.json beside "
                        "the queue file: --resume continues at the first entry not "
                        "completed. `softrig queue build PROTOCOL --vary …` writes a queue "
                        "of PROTOCOL over a grid of settings.")
    q.add_argument("queue", metavar="QUEUE.toml|build",
                   help="the queue file, or `build` to write one")
    q.add_argument("protocol", nargs="?", metavar="PROTOCOL",
                   help="queue build: p1..p8, a protocol .toml or .py")
    run = q.add_argument_group("running a queue")
    run.add_argument("--rig", help="sim-3d, sim-2d, … or a rig .toml (default sim-3d; with "
                                   "--resume: the rig the queue started on)")
    run.add_argument("--resume", action="store_true",
                     help="continue a stopped or crashed queue at its first entry not "
                          "completed (never repeating a completed one)")
    run.add_argument("--restart", action="store_true",
                     help="start afresh although a saved state exists (its run folders stay)")
    run.add_argument("--keep-going", action="store_true",
                     help="simulated rigs only: after a run that fails or trips, go on with "
                          "the next (refused on a real rig; an interrupt still stops)")
    run.add_argument("--runs", default=None, metavar="DIR",
                     help="where the run folders go (default: the data folder's runs)")
    run.add_argument("--seed", type=whole_number(), default=0,
                     help="seed of the simulated rig")
    run.add_argument("--check", action="store_true",
                     help="read and check the queue, print its schedule, run nothing")
    run.add_argument("--no-figure", action="store_true")
    build = q.add_argument_group("queue build")
    build.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,…",
                       help="protocol parameter values, as for sweep (repeatable: the grid "
                            "is their Cartesian product, in the order given)")
    build.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="a parameter every run shares, as for run --set")
    build.add_argument("--rest", metavar="TIME", help="a rest at zero strain between runs, "
                                                      "e.g. '30 min'")
    build.add_argument("--sample")
    build.add_argument("--operator")
    build.add_argument("--notes")
    build.add_argument("--model", metavar="SOURCE", help="as for run --model")
    build.add_argument("-o", "--out", metavar="QUEUE.toml", help="the queue file to write")
    build.add_argument("--force", action="store_true", help="overwrite --out")
    q.set_defaults(func=cmd_queue)


def cmd_queue(args: argparse.Namespace) -> int:
    """``softrig queue``: run a queue file, or (``queue build``) write one."""
    building = args.queue == "build" and not Path(args.queue).is_file()
    build_only = [f"--{name.replace('_', '-')}" for name in
                  ("vary", "set", "rest", "sample", "operator", "notes", "model", "out",
                   "force") if getattr(args, name) not in (None, [], False)]
    run_only = [f"--{name.replace('_', '-')}" for name in
                ("rig", "resume", "restart", "keep_going", "check")
                if getattr(args, name) not in (None, False)]
    if building:
        if run_only:
            raise ValueError(f"queue build: {', '.join(run_only)} belong(s) to running a "
                             "queue")
        return cmd_build(args)
    if args.protocol is not None or build_only:
        what = [args.protocol] if args.protocol is not None else []
        raise ValueError(f"queue {args.queue}: {', '.join(what + build_only)} belong(s) to "
                         f"`softrig queue build`")
    return cmd_run_queue(args)


# ---------------------------------------------------------------------- queue build
def cmd_build(args: argparse.Namespace) -> int:
    """``softrig queue build``: one run per grid point of ``--vary`` (sweep's grid)."""
    from app.cli.run import parse_sets
    from app.services.queue import grid_runs, load_queue, queue_text
    from app.services.sweep import parse_axis
    from core.units import parse_quantity

    if args.protocol is None:
        raise ValueError("queue build: give the protocol (p1..p8 or a file), e.g. "
                         "softrig queue build p1 --vary rate=1e-3,2e-3 -o day.toml")
    if not args.out:
        raise ValueError("queue build: give the queue file to write with -o QUEUE.toml")
    if not args.vary:
        raise ValueError("queue build: give at least one --vary KEY=V1,V2,…")
    out = Path(args.out)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists: choose another -o or pass --force")
    axes = [parse_axis(v, "--vary") for v in args.vary]
    rest = parse_quantity(args.rest, "time", name="--rest") if args.rest else None
    if rest is not None and not rest > 0:
        raise ValueError(f"--rest must be a positive time, got {args.rest!r}")
    source = args.protocol if Path(args.protocol).suffix == "" else \
        str(Path(args.protocol).absolute())
    runs = grid_runs(source, axes, parse_sets(args.set), args.rest, option="--vary",
                     fixed_option="--set")
    defaults = {k: getattr(args, k) for k in ("sample", "operator", "notes", "model")
                if getattr(args, k)}
    grid = " × ".join(f"{k} ({len(v)})" for k, v in axes)
    header = (f"softrig queue build {args.protocol} " + " ".join(f"--vary {v}" for v in
                                                                  args.vary)
              + f"\n{len(runs) - (len(runs) // 2 if rest else 0)} runs over {grid}")
    out.write_text(queue_text(runs, header=header, defaults=defaults), encoding="utf-8")
    queue = load_queue(out)          # what was written reads back
    print(f"queue of {sum(i.kind == 'run' for i in queue.items)} runs of {args.protocol} "
          f"over {grid} → {out}")
    _print_plan(queue, queue.items, clock=None)
    print(f"run it with: softrig queue {out} --rig RIG")
    return EXIT_OK


# ---------------------------------------------------------------------- running a queue
def cmd_run_queue(args: argparse.Namespace) -> int:
    """``softrig queue QUEUE.toml``: the pending entries in order, the state saved after
    each; exit 0 when every entry completed, 1 when a run stopped the queue (or failed with
    --keep-going), 128 + N when signal N stopped it."""
    from app.services.queue import (
        QueueError,
        QueueState,
        load_queue,
        pending,
        queue_lock,
        state_path,
    )
    from rigs import build_rig, describe_rig

    if args.resume and args.restart:
        raise ValueError("--resume and --restart exclude each other")
    queue = load_queue(args.queue)
    spath = state_path(queue.path)
    given = _rig_spec(args.rig) if args.rig is not None else None
    if args.resume:
        saved = QueueState.load(spath)
        if given is not None and given != saved.rig:
            raise QueueError(f"{spath}: the queue was started on rig {saved.rig!r}, not "
                             f"{args.rig!r}; resume it on {saved.rig} (or start afresh with "
                             f"--restart)")
        rig_spec = saved.rig
        state = saved.merged(queue)
    else:
        rig_spec = given or "sim-3d"
        if spath.exists() and not args.restart and not args.check:
            saved = QueueState.load(spath)
            done = sum(r.status == "completed" for r in saved.items)
            raise QueueError(f"{spath}: this queue was started before ({done} of "
                             f"{len(saved.items)} entries completed): --resume to continue "
                             f"it, or --restart to start afresh")
        state = QueueState.new(queue, rig_spec)
    described = describe_rig(rig_spec)
    if args.keep_going and not described.simulated:
        raise ValueError(f"--keep-going is for simulated rigs only: on {described.name} a "
                         f"run that fails or trips stops the queue (its cause needs a look "
                         f"before the next run)")
    todo = pending(queue, state)
    done_before = len(queue.items) - len(todo)
    print(f"queue {queue.path}: {len(queue.items)} entries on {described.name}"
          + (f", {done_before} completed earlier (resuming)" if done_before else "")
          + f"; state in {spath}")
    _print_plan(queue, todo, clock=described.clock)
    if args.check:
        return EXIT_OK
    if not todo:
        print("nothing to do: every entry completed")
        return EXIT_OK
    runs_dir = runs_folder(args.runs)
    with queue_lock(spath):
        state.save()
        with build_rig(rig_spec, seed=args.seed) as rig:
            return _run_entries(queue, state, rig, args, runs_dir)


def _rig_spec(rig: str) -> str:
    """A rig as the state records it: a built-in name as it is, a rig file's absolute path
    (a resume from another folder finds it)."""
    from rigs import BUILTIN_RIGS

    return rig if rig in BUILTIN_RIGS else str(Path(rig).absolute())


def _run_entries(queue: Queue, state: QueueState, rig: Rig, args: argparse.Namespace,
                 runs_dir: Path) -> int:
    """Run the pending entries of ``queue`` on ``rig`` with the queue's own signal handling
    (between runs and in rests a signal stops the queue; in a run it aborts the run, whose
    safe state comes first, then the queue stops). Prints the outcome; returns the exit
    code."""
    from app.cli.interrupts import RunInterrupts
    from app.services.queue import pending, run_queue, schedule

    stop = threading.Event()
    reason: dict[str, str] = {}

    def request_stop(text: str = "interrupted") -> None:
        reason.setdefault("text", text)
        stop.set()

    timeline = _Timeline(rig.clock)

    def do(item: QueueItem) -> ItemOutcome:
        now = timeline.now()
        left = [i for i in pending(queue, state) if i.index >= item.index]
        end, last = schedule([item], now)[0], schedule(left, now)[-1]
        print(f"\n=== [{item.index + 1}/{len(queue.items)}] {item.describe()}"
              + (f" ({item.option('notes')})" if item.option("notes") else "")
              + f"; ends {_when(end, now, rig.clock)}; the queue ends "
              f"{_when(last, now, None)}", flush=True)
        if item.kind == "rest":
            return _rest(rig, item, stop)
        return _run_item(rig, item, queue, state, args, runs_dir, stop)

    with RunInterrupts(request_stop, lambda: request_stop()) as interrupts:
        done = run_queue(queue, state, do, keep_going=args.keep_going,
                         stop_requested=stop.is_set)
    signal_name = interrupts.first or next((o.signal for _, o in done if o.signal), "")
    print("\nqueue:")
    for record in state.items:
        where = f"  → {record.folder}" if record.folder else ""
        print(f"  [{record.index}] {record.describe:40s} {record.status}"
              + (f" ({record.reason})" if record.reason else "") + where)
    if state.stopped:
        print(f"queue stopped: {state.stopped}\n  resume with: softrig queue {queue.path} "
              f"--resume", file=sys.stderr)
    if signal_name:
        from app.cli.interrupts import EXIT_CODES

        return EXIT_CODES.get(signal_name, EXIT_FAILURE)
    if state.stopped or any(o.status != "completed" for _, o in done):
        return EXIT_FAILURE
    print(f"queue completed: {len(done)} entries")
    return EXIT_OK


def _run_item(rig: Rig, item: QueueItem, queue: Queue, state: QueueState,
              args: argparse.Namespace, runs_dir: Path, stop: threading.Event
              ) -> ItemOutcome:
    """One run of the queue through :func:`app.cli.run.run_on_rig`."""
    import protocols
    from app.cli.run import run_on_rig
    from app.services.outputs import check_output_dir
    from app.services.queue import ItemOutcome, mark_folder
    from app.services.run_folders import unique_run_folder
    from drivers.errors import DeviceError

    assert item.protocol is not None            # a run entry (rests go to _rest)
    proto = protocols.load_protocol(item.protocol, dict(item.settings))
    out = check_output_dir(unique_run_folder(runs_dir, proto.name), "run folder").absolute()
    print(f"run folder {out}")
    mark_folder(state, item, str(out))
    metadata: dict[str, Any] = {"protocol_source": proto.source(),
                                "queue": {"file": str(queue.path.absolute()),
                                          "entry": item.index, "entries": len(queue.items)}}
    for key in ("sample", "operator", "notes"):
        if item.option(key):
            metadata[key] = item.option(key)
    options: dict[str, Any] = {"find_contact": bool(item.option("find_contact", False))}
    if item.option("record_rate") is not None:
        options["record_rate"] = item.option("record_rate")
    try:
        outcome = run_on_rig(rig, proto, out=out, runs_dir=runs_dir, seed=args.seed,
                             metadata=metadata, model=item.option("model"),
                             live_fit_every=item.option("live_fit"),
                             no_figure=args.no_figure, **options)
    except (ValueError, OSError, DeviceError) as exc:     # refused before anything moved
        _, message = describe_error(exc, rig=state.rig)
        print(f"softrig: run[{item.index}] refused: {message}", file=sys.stderr)
        return ItemOutcome("refused", message.splitlines()[0],
                           str(out) if (out / "metadata.json").exists() else None,
                           interrupted=stop.is_set())
    res = outcome.result
    return ItemOutcome(res.status.value, res.reason, str(out),
                       interrupted=bool(outcome.signal) or stop.is_set(),
                       signal=outcome.signal)


def _rest(rig: Rig, item: QueueItem, stop: threading.Event) -> ItemOutcome:
    """Wait ``item.rest`` s of rig time at zero strain: nothing moves (the stage stays where
    the last run's safe state retracted it, a pressure controller vented), nothing is
    recorded; a signal ends the rest and stops the queue."""
    from app.services.queue import ItemOutcome

    until = rig.clock.now() + item.rest
    while (left := until - rig.clock.now()) > 0:
        if stop.is_set():
            return ItemOutcome("aborted", f"rest interrupted with {left:.0f} s left",
                               interrupted=True)
        rig.clock.sleep(min(left, 1.0))
    return ItemOutcome("completed")


class _Timeline:
    """Clock times of a queue on ``clock``: the wall clock on a real rig; on a virtual one
    the queue's start plus the rig time since (so a schedule reads as on a real rig)."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.wall0 = dt.datetime.now().astimezone()
        self.rig0 = clock.now()

    def now(self) -> dt.datetime:
        """The queue's present as a clock time."""
        if not self.clock.virtual:
            return dt.datetime.now().astimezone()
        return self.wall0 + dt.timedelta(seconds=self.clock.now() - self.rig0)


def _when(end: dt.datetime, now: dt.datetime, clock: Clock | None) -> str:
    """The clock time of ``end`` ("03:15"); on a virtual clock said to be virtual (and,
    with a finite speed, the wall-clock time it will be)."""
    from app.services.queue import clock_time

    text = clock_time(end, now)
    if clock is None or not clock.virtual:
        return text
    speed = clock.speed
    if speed == float("inf"):
        return f"{text} in virtual time (this simulated rig runs as fast as it can)"
    wall = now + (end - now) / speed
    return f"{text} in virtual time (×{speed:g}: {clock_time(wall, now)} on the wall clock)"


def _print_plan(queue: Queue, items: Any, clock: Clock | None) -> None:
    """The schedule: each entry with its planned end, and the end of the queue."""
    from app.services.queue import schedule
    from core.units import fmt_duration

    now = dt.datetime.now().astimezone()
    ends = schedule(list(items), now)
    for item, end in zip(items, ends):
        print(f"  [{item.index}] {item.describe():44s} {fmt_duration(item.duration):>14s}  "
              f"ends {_when(end, now, None)}")
    if ends:
        total = sum(i.duration for i in items)
        print(f"  the queue: {fmt_duration(total)} of protocol time and rests, ends "
              f"{_when(ends[-1], now, clock)} (set-up, contact search and safe states add "
              f"a little to each run)")
