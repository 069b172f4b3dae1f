"""Sweeps: one protocol over a grid of parameter settings and/or packing truths on virtual
rigs, optionally fitting each run, collected into a table (``sweep.csv`` + ``sweep.json``).

A sweep is a list of points, each a protocol override set (``--vary rate=1e-3,2e-3``, values
as for ``--set``) combined with a packing-truth override set (``--truth params.G=100,300``:
dotted keys into the rig file's ``[sim]`` table; ``--truth params=1a,2b`` swaps presets). The
points are the Cartesian product of all values, in the order given. Each point runs on its own
freshly built rig with its own seed (``seed + index``), so a point's result does not depend on
which executor runs it, in which order, or alongside what.

Points run through the standard :class:`concurrent.futures.Executor` interface: a local
process pool (``jobs``) by default, or a ``dask.distributed`` cluster's executor for a
scheduler address (dask is the optional ``softrig[dask]`` extra; its workers need softrig
importable). Every finished point writes ``points/<id>/point.json`` atomically; a re-run of
the same sweep skips the points that hold one with the same specification (resumable after an
interruption) and re-runs the others from scratch.
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import csv
import hashlib
import itertools
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from core.jsonio import dumps, write_json


class SweepError(ValueError):
    """A sweep that cannot be set up: bad grid, non-virtual rig, unwritable output."""


@dataclass(frozen=True)
class PointSpec:
    """Everything one sweep point needs, picklable for any executor.

    Attributes:
        index: position in the sweep (its seed is ``seed + index``).
        protocol: protocol source (``p1``..``p8``, a TOML or Python file).
        rig: rig source (built-in name or TOML path), a simulated rig.
        settings: protocol overrides, key → text as for ``--set``.
        truth: ``[sim]`` overrides, dotted key → value.
        seed: base seed of the sweep.
        folder: the point's folder (``points/<id>``).
        fit: model to fit to the run ("sdves", "kv", "maxwell", "sls") or None.
    """

    index: int
    protocol: str
    rig: str
    settings: tuple[tuple[str, str], ...]
    truth: tuple[tuple[str, Any], ...]
    seed: int
    folder: str
    fit: str | None = None

    @property
    def key(self) -> str:
        """Stable hash of what determines the point's result (not where it is written)."""
        d = asdict(self)
        d.pop("folder")
        return hashlib.sha256(dumps(d).encode()).hexdigest()[:16]


@dataclass
class Sweep:
    """A planned sweep: its points and where it writes."""

    out: Path
    points: list[PointSpec] = field(default_factory=list)


def parse_axis(text: str, option: str) -> tuple[str, list[str]]:
    """``key=v1,v2,…`` → (key, [v1, v2, …]); SweepError naming the option otherwise."""
    key, sep, values = text.partition("=")
    key = key.strip()
    items = [v.strip() for v in values.split(",")] if sep else []
    if not key or not items or any(not v for v in items):
        raise SweepError(f"{option} {text!r}: expected KEY=VALUE[,VALUE…], e.g. "
                         f"{option} rate=1e-3,2e-3")
    return key, items


def _truth_value(text: str) -> Any:
    """A truth override value: a number where it reads as one, else the text (a preset)."""
    try:
        value = float(text)
    except ValueError:
        return text
    if not math.isfinite(value):
        raise SweepError(f"--truth value {text!r} is not a finite number")
    return value


def plan_sweep(protocol: str, rig: str, *, vary: Sequence[str] = (),
               truth: Sequence[str] = (), seed: int = 0, out: str | Path,
               fit: str | None = None) -> Sweep:
    """The points of a sweep (Cartesian product of ``vary`` and ``truth`` axes, in order).

    Checks before anything runs: every protocol setting is valid for the protocol, every
    truth key exists in the rig's ``[sim]`` table and builds a packing, the rig is virtual.
    Raises SweepError (or the protocol's/rig's own error) naming the option and value.
    """
    from protocols.files import load_protocol_with
    from rigs import describe_rig, load_rig_config

    axes = [("set", *parse_axis(v, "--vary")) for v in vary] + \
           [("truth", *parse_axis(v, "--truth")) for v in truth]
    config, source = load_rig_config(rig)     # the [sim] table is edited per point
    described = describe_rig(config, source=source)
    if described.settings.clock.kind != "virtual" or described.settings.sim is None:
        raise SweepError(f"{source}: sweeps run on simulated rigs with a virtual clock "
                         "(e.g. sim-3d, sim-3d-lab, sim-2d, sim-2d-lab)")
    for kind, key, _ in axes:
        if kind == "truth":
            _apply_truth(config, ((key, None),), check_only=True, source=source)
    names = [f"{kind}:{key}" for kind, key, _ in axes]
    if len(set(names)) != len(names):
        raise SweepError(f"an axis is given twice: {', '.join(names)}")
    out = Path(out).absolute()     # workers may run in another folder
    points = []
    for index, combo in enumerate(itertools.product(*[vals for _, _, vals in axes])):
        settings = tuple((key, value) for (kind, key, _), value in zip(axes, combo)
                         if kind == "set")
        truth_ = tuple((key, _truth_value(value)) for (kind, key, _), value in zip(axes, combo)
                       if kind == "truth")
        load_protocol_with(protocol, dict(settings), option="--vary")  # names the option
        points.append(PointSpec(index=index, protocol=protocol, rig=rig, settings=settings,
                                truth=truth_, seed=seed, folder=str(out / "points" /
                                                                     f"{index:04d}"), fit=fit))
    return Sweep(out=out, points=points)


def _apply_truth(config: dict, truth: Iterable[tuple[str, Any]], *, check_only: bool = False,
                 source: str = "rig") -> dict:
    """Config with the ``[sim]`` overrides applied (dotted keys); SweepError for a key the
    rig's ``[sim]`` table does not have (so a typo cannot sweep nothing)."""
    config = copy.deepcopy(config)
    for key, value in truth:
        node = config["sim"]
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise SweepError(f"--truth {key}: {source} [sim] has no table {part!r}")
            node = node[part]
        if parts[-1] not in node:
            raise SweepError(f"--truth {key}: {source} [sim] has no key {parts[-1]!r} "
                             f"(it has {', '.join(sorted(node))})")
        if not check_only:
            node[parts[-1]] = value
    return config


def run_point(spec: PointSpec) -> dict:
    """Run one point (in whatever process the executor chose) and return its result row.

    The row holds the point's index, settings, truth, status, reason, the run summary and,
    with ``fit``, the fitted parameters with standard errors and the fit's RMS; the wall times
    (s) of the run (``run_wall_time``), of the fit (``fit_wall_time``) and of the whole point
    (``wall_time``). Written to
    ``<folder>/point.json`` before returning.
    """
    import protocols
    from protocols.engine import Runner, RunOptions
    from rigs import build_rig, load_rig_config

    folder = Path(spec.folder)
    if folder.exists():
        shutil.rmtree(folder)  # an interrupted earlier attempt: start the point afresh
    folder.mkdir(parents=True)
    config, _ = load_rig_config(spec.rig)
    proto = protocols.load_protocol(spec.protocol, dict(spec.settings))
    t0 = time.perf_counter()
    with build_rig(_apply_truth(config, spec.truth), seed=spec.seed + spec.index) as rig:
        result = Runner(rig, proto, RunOptions(out_dir=folder / "run",
                                               seed=spec.seed + spec.index)).run()
    summary = result.summary.as_dict()
    summary.pop("coverage", None)      # a table of its own in the run's metadata
    row: dict[str, Any] = {"index": spec.index, "key": spec.key,
                           "settings": dict(spec.settings), "truth": dict(spec.truth),
                           "status": result.status.value, "reason": result.reason,
                           "run": str(folder / "run"), **summary,
                           "run_wall_time": time.perf_counter() - t0}
    if spec.fit and result.status == "completed":
        t_fit = time.perf_counter()
        row.update(_fit_row(spec.fit, folder / "run"))
        row["fit_wall_time"] = time.perf_counter() - t_fit
    row["wall_time"] = time.perf_counter() - t0     # the whole point: its run and its fit
    write_json(folder / "point.json", row)
    return row


def _fit_row(model: str, run: Path) -> dict:
    from app.services.run_traces import trace_from_run
    from models.fit import fit_model

    fit = fit_model(model, trace_from_run(run), offsets=model != "none")
    row = {f"fit_{k}": v for k, v in fit.params.items()}
    row.update({f"fit_{k}_se": v for k, v in fit.stderr.items()})
    row["fit_rms"] = fit.rms
    return row


def _done(spec: PointSpec) -> dict | None:
    """The recorded row of a finished point with the same specification, else None."""
    path = Path(spec.folder) / "point.json"
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and row.get("key") == spec.key else None


#: s to reach a dask scheduler, and for a first worker to join it
SCHEDULER_TIMEOUT = 5.0
WORKER_TIMEOUT = 30.0


class SweepInterrupted(Exception):
    """A signal stopped the sweep (``signum``): queued points were cancelled, running ones
    stopped; the points done are in the table and a re-run resumes from there."""

    def __init__(self, signum: int, done: int, total: int) -> None:
        self.signum, self.done, self.total = signum, done, total
        super().__init__(f"interrupted: {done} of {total} points done")


def _ignore_interrupts() -> None:
    """A local worker leaves Ctrl-C to the sweep (which stops it), never a traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def default_jobs() -> int:
    """Local worker processes of a sweep when none are asked for: the cores this process may
    run on (its CPU affinity where the platform tells it, else the machine's core count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:   # no sched_getaffinity (macOS, Windows)
        return max(1, os.cpu_count() or 1)


def _check_listening(scheduler: str) -> None:
    """A ``tcp://host:port`` address must have something listening: a refused or unreachable
    address fails at once (dask itself retries until its timeout), one that does not answer
    within :data:`SCHEDULER_TIMEOUT` s fails then. Other address schemes are left to dask.
    Raises SweepError naming the address."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(scheduler)
    if parts.scheme != "tcp":
        return
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or port is None:
        raise SweepError(f"--scheduler {scheduler}: expected tcp://HOST:PORT")
    try:
        socket.create_connection((host, port), timeout=SCHEDULER_TIMEOUT).close()
    except OSError as exc:
        why = (f"no answer within {SCHEDULER_TIMEOUT:g} s" if isinstance(exc, TimeoutError)
               else (exc.strerror or str(exc)).lower())
        raise SweepError(f"--scheduler {scheduler}: no dask scheduler there ({why}); start "
                         f"one (dask scheduler) or leave --scheduler out") from None


def make_executor(jobs: int = 1, scheduler: str | None = None) -> cf.Executor:
    """A local process pool of ``jobs`` workers, or the executor of the dask.distributed
    scheduler at ``scheduler`` (``tcp://host:port``). SweepError when dask is missing, the
    scheduler does not answer within :data:`SCHEDULER_TIMEOUT` s or no worker joins it
    within :data:`WORKER_TIMEOUT` s."""
    if scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise SweepError("--scheduler needs dask.distributed: pip install "
                             "'softrig[dask]'") from None
        _check_listening(scheduler)
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--scheduler {scheduler}: no dask scheduler answered within "
                             f"{SCHEDULER_TIMEOUT:g} s ({type(exc).__name__}); start one "
                             f"(dask scheduler) or leave --scheduler out") from None
        try:
            client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
        except TimeoutError:
            client.close()
            raise SweepError(f"--scheduler {scheduler}: no worker joined within "
                             f"{WORKER_TIMEOUT:g} s; start workers (dask worker {scheduler}) "
                             f"or leave --scheduler out") from None
        return client.get_executor()
    if jobs < 1:
        raise SweepError(f"--jobs must be at least 1, got {jobs}")
    return cf.ProcessPoolExecutor(max_workers=jobs, initializer=_ignore_interrupts)


def run_sweep(sweep: Sweep, executor: cf.Executor,
              progress: Callable[[int, int, dict, bool], None] | None = None) -> list[dict]:
    """Run every point not yet done through ``executor``; returns the rows in point order
    and writes ``sweep.json`` and ``sweep.csv`` into ``sweep.out``. ``progress(done, total,
    row, skipped)`` is called as points finish."""
    sweep.out.mkdir(parents=True, exist_ok=True)
    rows: dict[int, dict] = {}
    todo = []
    for spec in sweep.points:
        row = _done(spec)
        if row is None:
            todo.append(spec)
        else:
            rows[spec.index] = row
            if progress:
                progress(len(rows), len(sweep.points), row, True)
    futures = {executor.submit(run_point, spec): spec for spec in todo}
    try:
        for future in cf.as_completed(futures):
            row = future.result()
            rows[row["index"]] = row
            if progress:
                progress(len(rows), len(sweep.points), row, False)
    except SweepInterrupted as exc:
        for future in futures:
            future.cancel()
        _stop_local_workers()
        write_table(sweep.out, [rows[i] for i in sorted(rows)])
        raise SweepInterrupted(exc.signum, len(rows), len(sweep.points)) from None
    ordered = [rows[i] for i in sorted(rows)]
    write_table(sweep.out, ordered)
    return ordered


def _stop_local_workers() -> None:
    """Stop the local worker processes now: killed, as sweeps run on virtual rigs only (no
    hardware waits for a safe state); their points are not done and a re-run does them."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.kill()


def write_table(out: Path, rows: list[dict]) -> None:
    """``sweep.json`` (strict JSON rows) and ``sweep.csv`` (settings and truth flattened as
    ``set.<key>`` and ``truth.<key>`` columns; missing values empty)."""
    write_json(out / "sweep.json", {"points": rows})
    flat = []
    for row in rows:
        r = {k: v for k, v in row.items() if k not in ("settings", "truth")}
        r.update({f"set.{k}": v for k, v in row.get("settings", {}).items()})
        r.update({f"truth.{k}": v for k, v in row.get("truth", {}).items()})
        flat.append(r)
    columns: list[str] = []
    for r in flat:
        columns += [k for k in r if k not in columns]
    tmp = out / "sweep.csv.tmp"
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for r in flat:
            writer.writerow({k: ("" if v is None or (isinstance(v, float) and not
                                                       math.isfinite(v)) else v)
                             for k, v in r.items()})
    tmp.replace(out / "sweep.csv")
