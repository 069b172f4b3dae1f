"""``softrig run`` and ``softrig rerun``: a protocol on a rig, with the progress bar, the
signals of :mod:`app.cli.interrupts`, the summary and the run figure."""
from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TextIO, TypeVar, cast

from app.cli.errors import EXIT_FAILURE, EXIT_OK
from app.cli.options import build_rig_with, quantity, step_list, whole_number
from app.services.outputs import check_output_dir
from app.services.run_folders import unique_run_folder
from core.units import SCALE, fmt_duration

T = TypeVar("T")

if TYPE_CHECKING:   # the engine is imported when a run starts: --help stays instant
    from app.services.figure_worker import FigureWorker
    from app.services.live_model import FittedLiveModel
    from drivers.rig import Rig
    from protocols.engine import Runner, RunOptions, RunResult
    from protocols.engine.events import Event, EventQueue
    from protocols.live import LiveModel
    from protocols.plan import Protocol


def parse_sets(pairs: list[str] | None) -> dict[str, Any]:
    """``--set key=value`` options → {key: value} (:func:`protocols.quantities.parse_override`;
    ValueError for one without ``=``)."""
    from protocols.quantities import parse_override

    out: dict[str, Any] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        key, value = (s.strip() for s in pair.split("=", 1))
        out[key] = parse_override(f"--set {key}", value)
    return out


def _load_protocol(source: str, pairs: list[str] | None) -> Protocol:
    """The protocol ``source`` with the ``--set KEY=VALUE`` overrides ``pairs``; a refused
    value is named as the option's (``--set rate: …``). Raises ValueError/ProtocolError."""
    from protocols.files import load_protocol_with

    return load_protocol_with(source, parse_sets(pairs), option="--set")


def _check_segments(segments: tuple[int, ...], proto: Protocol) -> tuple[int, ...]:
    """--full-rate-segments against the protocol's steps (0 … steps − 1), before any rig is
    built. Raises ValueError naming the option, the indices and the protocol's step count."""
    beyond = [i for i in segments if i >= len(proto.steps)]
    if beyond:
        raise ValueError(f"--full-rate-segments: step {', '.join(map(str, beyond))} is not a "
                         f"step of {proto.name}, which has {len(proto.steps)} steps "
                         f"(0 … {len(proto.steps) - 1}; `softrig protocols show` lists them)")
    return segments


class _Progress:
    """One-line progress bar on stderr from runner events (throttled in wall time); with the
    live model, its adequacy flag ("model inadequate since t = …, residuals N σ")."""

    #: no time estimate before this share of the protocol and this wall time (s) have passed
    #: since the first progress report: the rate is measured over the protocol itself, never
    #: over the set-up before it (a contact search, a move to the start), which misled
    ETA_AFTER, ETA_MIN_WALL = 0.01, 1.0

    def __init__(self, protocol: Protocol, stream: TextIO | None = None,
                 live: LiveModel | None = None, twin: bool = False) -> None:
        self.protocol = protocol
        self.live = live
        #: a dry run on the simulated twin: its set-up, trips and safe state are said as the
        #: twin's (nothing real moves)
        self.twin = twin
        self.stream = sys.stderr if stream is None else stream   # the stderr of now, not of import
        self.segment = ""
        self._last = 0.0
        self._first: tuple[float, float] | None = None   # (wall time, fraction) of the first
        self.quantity = "F" if protocol.control == "strain" else "P"
        self.unit = "N" if protocol.control == "strain" else "kPa"

    def _adequacy(self) -> str:
        """The live model's flag for the progress line ("" while adequate or without one)."""
        monitor = getattr(self.live, "adequacy", None)
        text = monitor.message() if monitor is not None else ""
        return f"  {text}" if text else ""

    def _eta(self, now: float, frac: float) -> str:
        """The time left, from the pace since the first progress report; "…" until that
        pace is measured over :data:`ETA_AFTER` of the protocol and :data:`ETA_MIN_WALL` s."""
        if self._first is None:
            self._first = (now, frac)
        wall0, frac0 = self._first
        done, spent = frac - frac0, now - wall0
        if done < self.ETA_AFTER or spent < self.ETA_MIN_WALL:
            return "   … s"
        return fmt_duration(spent * (1 - frac) / done).rjust(8)

    def handle(self, event: Event) -> None:
        from protocols.engine.events import (
            Failure,
            Finished,
            LimitTrip,
            Notice,
            Progress,
            SafeStateStarted,
            SegmentStarted,
            SetupPhase,
        )

        twin = " (simulated twin)" if self.twin else ""
        if isinstance(event, SetupPhase):
            self.stream.write(f"setup{twin}: {event.phase}\n")
        elif isinstance(event, Notice):
            self.stream.write(f"note: {event.message}\n")
        elif isinstance(event, SegmentStarted):
            self.segment = event.name
        elif isinstance(event, Progress):
            now = time.monotonic()
            if now - self._last < 0.2:
                return
            self._last = now
            frac = event.fraction
            eta = self._eta(now, frac)
            value = event.value * SCALE[self.unit]
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(f"\r[{bar}] {100 * frac:5.1f}%  t={event.elapsed:8.0f} s  "
                              f"ETA {eta}  {self.quantity}={value:9.4g} {self.unit}  "
                              f"ε={100 * event.strain:.3f}%  {self.segment[:28]:28s}"
                              + self._adequacy())
            self.stream.flush()
        elif isinstance(event, SafeStateStarted):
            self.stream.write(f"\nsafe state{twin}: stopping and retracting the stage, "
                              f"venting, stopping the sensors\n")
        elif isinstance(event, (LimitTrip, Failure)):
            self.stream.write(f"\n{event.kind}{twin}: {event.message}\n")
        elif isinstance(event, Finished):
            self.stream.write("\n")


def _acquire_override(proto: Protocol, args: argparse.Namespace) -> dict[str, Any] | None:
    """--acquire-rate as a rig override of the oversampled sensor's ``rate`` (the force in
    strain control, the pressure in stress control); None without the option."""
    from rundata.oversample import OVERSAMPLED

    if args.acquire_rate is None:
        return None
    return {OVERSAMPLED[proto.control][0]: {"rate": args.acquire_rate}}


def _default_out(protocol_name: str) -> Path:
    """A new run folder in the data folder's ``runs`` (:mod:`app.services.data_folder`)."""
    from app.services.data_folder import default_folder

    return unique_run_folder(default_folder("runs"), protocol_name)


def cmd_run(args: argparse.Namespace) -> int:
    """``softrig run``: a protocol on a rig (or, with --dry-run, on its simulated twin)."""
    from app.services.data_folder import data_folder
    from drivers.clock import VirtualClock

    proto = _load_protocol(args.protocol, args.set)
    segments = _check_segments(args.full_rate_segments or (), proto)   # before any I/O
    out = None
    if not args.dry_run:  # before anything connects: the folder must be writable
        out = check_output_dir(Path(args.out) if args.out else _default_out(proto.name),
                               "run folder")
    runs_dir = out.parent if out is not None else (Path(args.out).parent if args.out
                                                   else data_folder() / "runs")
    rig = build_rig_with(args.rig, _acquire_override(proto, args), seed=args.seed,
                         option=f"--acquire-rate {args.acquire_rate or 0:g} S/s")
    if args.realtime and isinstance(rig.clock, VirtualClock):
        rig.clock.speed = 1.0
    record = {k: v.strip() for k in ("sample", "operator", "notes")
              if (v := getattr(args, k)) and v.strip()}
    return _run_on(rig, proto, args, out=out, runs_dir=runs_dir, seed=args.seed,
                   metadata={"protocol_source": proto.source(), **record},
                   live_fit_every=args.live_fit,
                   find_contact=args.find_contact, record_rate=args.record_rate,
                   full_rate_segments=segments, dry_run=args.dry_run)


def cmd_rerun(args: argparse.Namespace) -> int:
    """``softrig rerun``: a recorded run's protocol again, on its recorded rig by default."""
    from protocols.runs import protocol_of_run
    from rigs import build_rig
    from rundata.runfile import open_run, print_warnings

    run = open_run(args.run_dir)
    print_warnings(run)
    proto = protocol_of_run(run.metadata)
    rig_spec = args.rig or run.metadata["rig"]["config"]
    seed = run.metadata.get("seed", 0) if args.seed is None else args.seed
    out = check_output_dir(Path(args.out) if args.out else _default_out(proto.name),
                           "run folder")
    rig = build_rig(rig_spec, seed=seed,
                    source=f"{Path(run.folder) / 'metadata.json'} (the recorded rig)")
    return _run_on(rig, proto, args, out=out, runs_dir=out.parent, seed=seed,
                   metadata={"protocol_source": proto.source(), "rerun_of": str(run.folder)})


def _run_on(rig: Rig, proto: Protocol, args: argparse.Namespace, *, out: Path | None,
            runs_dir: Path, seed: int, metadata: dict[str, Any],
            live_fit_every: float | None = None, dry_run: bool = False,
            **options: Any) -> int:
    """``run`` and ``rerun``: one run on ``rig`` (:func:`run_on_rig`, or the dry run);
    closes ``rig``."""
    with rig:
        if dry_run:
            live = _live_model(args.model, rig, proto, runs_dir)
            print(f"model: {live.choice.note}")
            return _dry_run(proto, rig, _run_options(proto, out, seed, live, metadata,
                                                     options))
        return run_on_rig(rig, proto, out=out, runs_dir=runs_dir, seed=seed,
                          metadata=metadata, model=args.model, live_fit_every=live_fit_every,
                          no_figure=args.no_figure, **options).code


@dataclass(frozen=True)
class RunOutcome:
    """How one run of :func:`run_on_rig` ended.

    Attributes:
        result: the engine's RunResult.
        code: the command's exit code for it (0 completed, 1 aborted/failed, 128 + N when
            signal N ended it).
        signal: name of the signal that ended the run ("SIGTERM"), "" when none did.
    """

    result: RunResult
    code: int
    signal: str


def _run_options(proto: Protocol, out: Path | None, seed: int, live: LiveModel | None,
                 metadata: dict[str, Any], options: dict[str, Any]) -> RunOptions:
    """The engine options of a CLI run (progress every 1/500 of the protocol, >= 0.1 s)."""
    from protocols.engine import RunOptions

    return RunOptions(out_dir=out, seed=seed, live_model=live, metadata=metadata,
                      progress_interval=max(proto.duration / 500.0, 0.1), **options)


def run_on_rig(rig: Rig, proto: Protocol, *, out: Path | None, runs_dir: Path, seed: int,
               metadata: dict[str, Any], model: str | None = None,
               live_fit_every: float | None = None, no_figure: bool = False,
               folder_hooks: Sequence[Callable[[Path], None]] | None = None,
               **options: Any) -> RunOutcome:
    """The one path of a run from the command line (``run``, ``rerun``, each run of
    ``queue``): the live model (``model``: a source as for ``--model``), the engine on a
    thread with the progress bar and the signals of :mod:`app.cli.interrupts`, the live fit
    (every ``live_fit_every`` s of run time), the summary and the figure. ``rig`` stays open
    (the caller closes it). ``folder_hooks`` are called with the run folder when the run
    starts (metadata written, status running) and when it ended; default: the update of
    the run catalog of ``runs_dir`` (:mod:`app.services.catalog`). ``options``: further
    RunOptions fields.
    Raises what ``Runner.run`` raises before anything moves (pre-flight, devices)."""
    from protocols.engine import Runner, RunStatus

    hooks = list(_catalog_hooks(runs_dir) if folder_hooks is None else folder_hooks)
    live = _live_model(model, rig, proto, runs_dir)
    print(f"model: {live.choice.note}")
    run_options = _run_options(proto, out, seed, live, metadata, options)
    fitter = None
    if live_fit_every is not None and out is not None:
        import models
        from app.services.live_fit import LiveFitter
        from app.services.model_source import default_preset

        # a PLM overlay has no SDVES parameters: the live fit starts from the preset
        start = live.choice.params or models.preset(default_preset(proto))
        fitter = LiveFitter(out, proto, start, every=live_fit_every,
                            control=proto.control, height=proto.height,
                            settings=rig.settings)
    runner = Runner(rig, proto, run_options, block_sinks=[fitter.sink] if fitter else ())
    started = (lambda: _call_hooks(hooks, out)) if out is not None else None
    worker = _figure_worker() if out is not None and not no_figure else None
    try:
        try:
            res, signal_code, signal_name = _execute(runner, proto, live, on_start=started)
        finally:
            if fitter is not None:
                n = fitter.close()
                print(f"live fit: {n} fit(s) recorded in {fitter.path}")
        if res.folder is not None:
            _call_hooks(hooks, Path(res.folder))
        code = _print_summary(proto, res, no_figure=no_figure, worker=worker)
    finally:
        if worker is not None:
            worker.close()
    if signal_code and res.status is not RunStatus.COMPLETED:
        code = signal_code
    return RunOutcome(res, code, signal_name)


def _catalog_hooks(runs_dir: Path) -> list[Callable[[Path], None]]:
    """The run catalog of ``runs_dir`` (the folder the run folder is in) as a folder hook."""
    from app.services.catalog import catalog_hook

    return [catalog_hook(runs_dir)]


def _call_hooks(hooks: Sequence[Callable[[Path], None]], folder: Path) -> None:
    """Call every hook with ``folder``; a failing hook is a note, never a failed run."""
    for hook in hooks:
        try:
            hook(folder)
        except Exception as exc:  # noqa: BLE001 - a hook never fails the run
            print(f"note: {getattr(hook, '__doc__', None) or 'a run hook'} failed "
                  f"({type(exc).__name__}: {exc}); the run folder is the record "
                  f"(`softrig runs reindex` rebuilds the catalog)", file=sys.stderr)


def _execute(runner: Runner, proto: Protocol, live: LiveModel | None = None,
             on_start: Callable[[], None] | None = None
             ) -> tuple[RunResult, int | None, str]:
    """Run ``runner`` on an engine thread with the progress bar on stderr (and the flag of
    the live model ``live``) and the signals of :mod:`app.cli.interrupts` routed to it;
    ``on_start()`` is called (main thread) when the engine reports the run started.
    Returns (RunResult, exit code of the signal that ended the run or None, its name or
    ""); re-raises what ``run()`` raised before anything moved."""
    from app.cli.interrupts import RunInterrupts

    with RunInterrupts(runner.abort, runner.stop_now) as interrupts:
        result = _with_progress(proto, runner.run, runner.events, live, on_start)
    return result, interrupts.exit_code, interrupts.first


def _with_progress(proto: Protocol, work: Callable[[], T], events: EventQueue,
                   live: LiveModel | None = None,
                   on_start: Callable[[], None] | None = None, twin: bool = False) -> T:
    """``work()`` on a worker thread while the ``events`` it puts draw the progress bar on
    stderr (with the flag of the live model ``live``; ``on_start()`` on the main thread when
    the run reports it started; ``twin``: the events are a dry run's); returns what ``work``
    returned, re-raises what it raised."""
    from protocols.engine.events import Started

    progress = _Progress(proto, live=live, twin=twin)
    result: dict[str, Any] = {}

    def worker() -> None:
        try:
            result["r"] = work()
        except BaseException as exc:  # noqa: BLE001 - re-raised on the main thread below
            result["error"] = exc
        finally:
            events.close()     # the loop below learns it at once, not at its next timeout

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    while not events.closed or len(events):
        event = events.get(timeout=0.1)
        if event is not None:
            progress.handle(event)
            if on_start is not None and isinstance(event, Started):
                on_start()
    thread.join()
    if "error" in result:
        raise result["error"]
    return cast(T, result["r"])


def _live_model(source: str | None, rig: Rig, proto: Protocol,
                runs_dir: Path) -> FittedLiveModel:
    from app.services.live_model import FittedLiveModel
    from app.services.model_source import resolve_model

    return FittedLiveModel(resolve_model(source, rig.name, rig.settings.sim, proto, runs_dir),
                           protocol=proto)


#: the most samples a dry run simulates: Protocol 2, the longest standard one, is 5.6·10⁶ on
#: sim-3d (Protocol 1's 3·10⁵ took 5 s on the 2-core development machine, so this bound is
#: some minutes); a longer protocol is refused with the figure, never simulated silently
MAX_DRY_RUN_SAMPLES = 2e7


def _dry_run(proto: Protocol, rig: Rig, options: RunOptions) -> int:
    """Predict ``proto`` on ``rig``'s simulated twin and print it. Raises ValueError (exit 2)
    when the twin would simulate more than :data:`MAX_DRY_RUN_SAMPLES` samples."""
    from protocols.engine import dry_run
    from rigs import twin_factory

    rate = max((float(getattr(d, "rate", 0.0) or 0.0) for d in rig.devices.values()),
               default=0.0)
    if proto.duration * rate > MAX_DRY_RUN_SAMPLES:
        raise ValueError(f"--dry-run: {proto.name} lasts {fmt_duration(proto.duration)}, "
                         f"{proto.duration * rate:.3g} samples at {rate:g} S/s on the "
                         f"simulated twin, more than the maximum {MAX_DRY_RUN_SAMPLES:g} (some "
                         f"minutes of simulation); shorten the protocol (--set) to predict it")

    from protocols.engine.events import EventQueue

    events = EventQueue()
    pred = _with_progress(proto, lambda: dry_run(proto, options, twin_factory=twin_factory(rig),
                                                 events=events), events, twin=True)
    from app.services.run_summary import figure_unit, fmt_figure

    key, unit, digits = figure_unit(proto.control)
    s = pred.summary
    print(f"dry run of {proto.name} on the simulated twin of {rig.name}:")
    print(f"  predicted peak {key}  {fmt_figure(s.peak, unit, digits)}")
    print(f"  predicted min {key}   {fmt_figure(s.minimum, unit, digits)}")
    print(f"  duration             {s.duration:.1f} s")
    print(f"  limit trip           {'YES: ' + pred.reason if pred.would_trip else 'no'}")
    missing = [] if rig.simulated else rig.limits.missing(rig.devices)
    if missing:
        print(f"  note: the real rig needs [limits] {'; '.join(missing)} before a run")
    return EXIT_FAILURE if pred.would_trip else EXIT_OK


def _figure_worker() -> FigureWorker | None:
    """The helper that gets matplotlib ready for the run's figure while the run runs
    (:mod:`app.services.figure_worker`); None when it cannot start (the CLI draws then)."""
    from app.services.figure_worker import FigureWorker

    try:
        return FigureWorker()
    except OSError:
        return None


def _print_summary(proto: Protocol, res: RunResult, no_figure: bool = False,
                   worker: FigureWorker | None = None) -> int:
    """Print the run's summary (:func:`app.services.run_summary.summary_lines`), then draw
    run.png into its folder (by ``worker`` when there is one; here when it fails, so the
    error, if any, is the drawing's own); the exit code for how it ended."""
    from app.services.run_summary import summary_lines
    from protocols.engine import RunStatus
    from rundata.runfile import open_run

    print("\n".join(summary_lines(proto.name, res.status, res.reason, res.summary,
                                  res.folder)), flush=True)   # the summary before the figure
    if res.folder is not None and not no_figure and res.summary.samples:
        from app.services.figure_worker import FigureError

        try:
            fig = worker.draw(res.folder) if worker is not None else None
        except FigureError:
            fig = None
        if fig is None:
            from app.services.figures import run_figure

            fig = run_figure(open_run(res.folder), Path(res.folder) / "run.png")
        print(f"  figure          {fig}")
    return EXIT_OK if res.status is RunStatus.COMPLETED else EXIT_FAILURE


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``run`` and ``rerun`` to the CLI's sub-commands (``add`` is the parser factory with
    the common options)."""
    run = add(sub, "run", help="run a protocol on a rig (simulated rigs in virtual time)")
    run.add_argument("protocol", help="p1..p8, a protocol .toml file or a .py with protocol()")
    run.add_argument("--rig", default="sim-3d", help="sim-3d, sim-2d, sim-3d-serial or a .toml")
    run.add_argument("--out", help="run folder (default DATA/runs/<time>-<protocol>, DATA the "
                                   "data folder: $SOFTRIG_DATA, else the platform's user "
                                   "data folder, README)")
    run.add_argument("--realtime", action="store_true", help="simulated rigs: real-time pace")
    run.add_argument("--dry-run", action="store_true", help="predict on the simulated twin only")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="protocol parameter override, e.g. rate=2e-3 or 'hold=500 s'")
    run.add_argument("--seed", type=whole_number(), default=0)
    run.add_argument("--find-contact", action="store_true", help="find the contact first")
    run.add_argument("--acquire-rate", type=quantity("frequency", above=0), metavar="S/s",
                     help="acquire the force (strain control) or the pressure (stress "
                          "control) at this rate (default: the rig file's [devices.force] or "
                          "[devices.pressure] rate)")
    run.add_argument("--record-rate", type=quantity("frequency", above=0), metavar="S/s",
                     help="record the force (strain control) or the pressure (stress "
                          "control) at this rate, each row the mean (with std, min, max) of "
                          "the full-rate samples (default: the rig file's [experiment] "
                          "record_rate, else every sample)")
    run.add_argument("--full-rate-segments", type=step_list, metavar="I,J,…",
                     help="with --record-rate: also keep these protocol steps' full-rate "
                          "samples in fullrate.bin")
    run.add_argument("--no-figure", action="store_true")
    for key, what in (("sample", "the sample"), ("operator", "who runs it"),
                      ("notes", "notes on the run")):
        run.add_argument(f"--{key}", help=f"{what}: recorded in metadata.json, searched by "
                                          f"softrig runs")
    run.add_argument("--model", metavar="SOURCE",
                     help="the live overlay: a preset (e.g. 3c), a fit.json of softrig fit "
                          "(its SDVES fit, else its PLM fit; FIT.json#plm chooses), a run "
                          "folder holding a fit, or 'packing' (simulated rigs; default: the "
                          "simulated packing, or on a real rig the latest fit of the rig, "
                          "else the protocol's literature preset)")
    run.add_argument("--live-fit", metavar="EVERY", type=quantity("time", above=0),
                     help="refit SDVES every EVERY of run time (e.g. 30s; a bare number is in "
                          "s) in a worker process; "
                          "fits go to RUN/live_fits.jsonl")
    run.set_defaults(func=cmd_run)

    rerun = add(sub, "rerun", help="run a recorded run's protocol again")
    rerun.add_argument("run_dir")
    rerun.add_argument("--rig", help="rig (default: the recorded rig configuration)")
    rerun.add_argument("--out", help="run folder (default DATA/runs/<time>-<protocol>)")
    rerun.add_argument("--seed", type=whole_number())
    rerun.add_argument("--no-figure", action="store_true")
    rerun.add_argument("--model", metavar="SOURCE", help="as for run")
    rerun.set_defaults(func=cmd_rerun)
