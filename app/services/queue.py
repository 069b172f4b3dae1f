"""A queue of runs: the queue file, its saved state, its schedule and the order it runs in.

A queue file (TOML) lists what a rig does unattended, in order: ``[[run]]`` tables, each
either a run (``protocol``) or a wait at zero strain (``rest``); an optional ``[defaults]``
table gives keys every run shares (a run's own key wins)::

    [defaults]
    sample = "HG-batch-7"
    operator = "A. Lab"

    [[run]]
    protocol = "p1"                           # p1 … p8, or a protocol file (.toml, .py)
    set = { rate = "1e-3 /s", hold = "50 s" }  # as `softrig run --set`
    notes = "first loading"

    [[run]]
    rest = "1 h"                              # nothing moves, nothing is recorded

    [[run]]
    protocol = "protocols/two_step.toml"      # relative to the queue file's folder
    model = "3c"                              # as `softrig run --model`
    live_fit = "2 min"                        # as `softrig run --live-fit`

Keys of a run (:data:`RUN_KEYS`): ``protocol``, ``set``, ``model``, ``live_fit``, ``sample``,
``operator``, ``notes``, ``find_contact``, ``record_rate``; of a rest: ``rest`` (and
``notes``). Every bad key or value is reported with the file, the line and the key
(``overnight.toml:12: run[2].set.rate: …``), all at once, before anything runs: the
protocols are built with their settings when the file is read.

The state of a queue (:class:`QueueState`) is saved atomically beside the queue file
(:func:`state_path`: ``overnight.toml`` → ``overnight.state.json``) before and after every
entry, so a queue stopped by a trip, a signal or a crash (``kill -9``) resumes at the first
entry not completed and never repeats a completed one (:func:`pending`). Running the queue —
the rig, the runs and the waits — is the front end's (``softrig queue``, the GUI), through
:func:`run_queue`.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from core import settings as kinds
from core.jsonio import dumps, write_json
from core.settings import Setting
from core.tomllines import TomlFileError, key_lines, line_for, read_toml_file
from core.validate import ValidationError, closest

__all__ = ["QueueError", "QueueItem", "Queue", "QueueState", "ItemRecord", "RUN_KEYS",
           "ItemOutcome", "load_queue", "parse_queue", "queue_text", "state_path", "pending",
           "run_queue", "mark_folder", "grid_runs", "schedule", "clock_time", "queue_lock"]

#: the state file's format (key ``version``)
STATE_VERSION = 1


class QueueError(ValueError):
    """A queue file or state that cannot be used; the message names the file, line and key
    of every problem (one per line)."""


def _live_fit(value: Any) -> float:
    """``live_fit``: a positive time ("30 s", "2 min"; a bare number is seconds)."""
    return kinds.positive("time")(f"{value} s" if isinstance(value, (int, float))
                                  and not isinstance(value, bool) else value)


def _settings(value: Any) -> dict[str, Any]:
    """``set``: a table of protocol parameter → value (an SI number, true/false, or a
    string with its unit, as for ``--set``); checked by the protocol itself."""
    if not isinstance(value, dict):
        raise ValidationError("", f"must be a table of parameter = value, e.g. "
                                  f"{{ rate = \"1e-3 /s\" }}, got {value!r}")
    for key, v in value.items():
        if isinstance(v, (dict, list)):
            raise ValidationError("", f"{key}: must be a number, true/false or a string "
                                      f"with its unit, got {v!r}")
    return dict(value)


#: the keys of a run entry (and of ``[defaults]``, but ``protocol``)
RUN_KEYS: dict[str, Setting] = {
    "protocol": Setting(kinds.text, "p1 … p8, or a protocol file (.toml or .py; relative to "
                                    "the queue file's folder)"),
    "set": Setting(_settings, "protocol parameter overrides, as for `softrig run --set`"),
    "model": Setting(kinds.text, "the live overlay's source, as for `softrig run --model`"),
    "live_fit": Setting(_live_fit, "refit SDVES every this much run time, e.g. \"2 min\""),
    "sample": Setting(kinds.text, "the sample (recorded in metadata.json)"),
    "operator": Setting(kinds.text, "who runs it (recorded in metadata.json)"),
    "notes": Setting(kinds.text, "notes (recorded in metadata.json)"),
    "find_contact": Setting(kinds.boolean, "run the contact search first (true/false)"),
    "record_rate": Setting(kinds.positive("frequency"), "record block means at this rate, "
                                                        "e.g. \"2 Hz\" (S/s)"),
}
#: the keys of a rest entry
REST_KEYS: dict[str, Setting] = {
    "rest": Setting(kinds.positive("time"), "a wait at zero strain, e.g. \"1 h\" (s)"),
    "notes": Setting(kinds.text, "why the rest (shown when it starts)"),
}
_TOP = ("defaults", "run")


@dataclass(frozen=True)
class QueueItem:
    """One entry of a queue.

    Attributes:
        index: 0-based position in the queue; ``line``: its line in the queue file.
        kind: "run" or "rest".
        protocol: the protocol's source (p1 … p8 or a file path, resolved) for a run.
        settings: protocol parameter → value (as written) for a run.
        rest: s of rest for a rest entry (0 for a run).
        duration: s the entry is planned to take (the protocol's duration, or the rest).
        name: the protocol's name ("p1"), "rest" for a rest.
        options: the other keys (model, live_fit [s], sample, operator, notes,
            find_contact, record_rate [S/s]) as read.
    """

    index: int
    line: int | None
    kind: str
    protocol: str | None
    settings: tuple[tuple[str, Any], ...]
    rest: float
    duration: float
    name: str
    options: tuple[tuple[str, Any], ...] = ()

    def option(self, key: str, default: Any = None) -> Any:
        """The value of ``key`` (a :data:`RUN_KEYS` key) for this entry, else ``default``."""
        return dict(self.options).get(key, default)

    @property
    def key(self) -> str:
        """A stable hash of what the entry does (not where it is in the file)."""
        d = asdict(self)
        for k in ("index", "line", "duration"):
            d.pop(k)
        return hashlib.sha256(dumps(d).encode()).hexdigest()[:16]

    def describe(self) -> str:
        """One line: ``p1 (rate=1e-3 /s, hold=50 s)`` or ``rest 1 h 00 min``."""
        from core.units import fmt_duration

        if self.kind == "rest":
            return f"rest {fmt_duration(self.rest)} at zero strain"
        sets = ", ".join(f"{k}={v}" for k, v in self.settings)
        return f"{self.name}" + (f" ({sets})" if sets else "")

    def table(self) -> dict[str, Any]:
        """This entry as a ``[[run]]`` table for :func:`queue_text`, which
        :func:`load_queue` reads back to the same entry (its options as read: ``live_fit``
        and ``rest`` in s, ``record_rate`` in S/s; ``[defaults]`` already applied)."""
        if self.kind == "rest":
            return {"rest": self.rest, **dict(self.options)}
        out: dict[str, Any] = {"protocol": self.protocol}
        if self.settings:
            out["set"] = dict(self.settings)
        return {**out, **dict(self.options)}


@dataclass(frozen=True)
class Queue:
    """A checked queue file: ``items`` in order; ``path`` the file."""

    path: Path
    items: tuple[QueueItem, ...]

    @property
    def duration(self) -> float:
        """s of protocol time and rests of the whole queue (set-up not included)."""
        return sum(i.duration for i in self.items)


class _Problems:
    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = key_lines(text)
        self.items: list[str] = []

    def add(self, key: str, reason: str) -> None:
        line = line_for(self.lines, key)
        where = f"{self.path}:{line}" if line else str(self.path)
        self.items.append(f"{where}: {key}: {reason}")

    def raise_if_any(self) -> None:
        if self.items:
            raise QueueError("\n".join(self.items))


def _read_table(problems: _Problems, where: str, table: Any,
                schema: Mapping[str, Setting]) -> dict[str, Any]:
    if not isinstance(table, dict):
        problems.add(where, f"must be a table, got {table!r}")
        return {}
    out = {}
    for key, value in table.items():
        setting = schema.get(key)
        if setting is None:
            hint = closest(key, schema)
            problems.add(f"{where}.{key}", "unknown key" + (
                f"; did you mean `{hint}`?" if hint else
                f"; valid: {', '.join(schema)}" + ("; protocol parameters go in "
                                                   "`set = { … }`" if "set" in schema else "")))
            continue
        try:
            out[key] = setting.read(value)
        except ValidationError as err:
            problems.add(f"{where}.{key}", f"{err.reason} ({setting.doc})")
    return out


def _protocol_source(text: str, folder: Path) -> str:
    """A built-in name as it is, a file path resolved against the queue file's folder."""
    import re

    if re.fullmatch(r"[pP]?[1-8]", text.strip()):
        return text.strip()
    path = Path(text)
    return str(path if path.is_absolute() else (folder / path))


def load_queue(path: str | Path) -> Queue:
    """Read and check a queue file: every key and value, and every run's protocol built with
    its ``set`` values (so a typo fails now, not at 3 a.m.).

    Raises QueueError listing every problem as ``FILE:LINE: KEY: REASON``."""
    path = Path(path)
    try:
        raw, text = read_toml_file(path, "queue .toml file")
    except TomlFileError as exc:
        raise QueueError(f"queue file {path} not found" if exc.missing else str(exc)) from None
    return _checked(path, raw, text)


def parse_queue(text: str, path: str | Path) -> Queue:
    """Check the text of a queue file as :func:`load_queue` checks the file, as if it were
    saved as ``path`` (messages name it; protocol files are relative to its folder) — a
    queue being edited before it is saved.

    Raises QueueError listing every problem as ``PATH:LINE: KEY: REASON``."""
    import tomllib

    from core.tomllines import syntax_error

    path = Path(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        line, reason = syntax_error(exc, text)
        raise QueueError(f"{path}:{line}: {reason}" if line else f"{path}: {reason}") from None
    return _checked(path, raw, text)


def _checked(path: Path, raw: dict[str, Any], text: str) -> Queue:
    """The queue of the parsed tables ``raw`` of ``text`` (the file ``path``), every key,
    value and protocol checked; QueueError listing every problem."""
    import protocols

    problems = _Problems(path, text)
    for key in raw:
        if key not in _TOP:
            hint = closest(key, _TOP)
            problems.add(key, "unknown top-level key" + (f"; did you mean `{hint}`?" if hint
                                                         else "; valid: [defaults], [[run]]"))
    defaults_schema = {k: s for k, s in RUN_KEYS.items() if k != "protocol"}
    defaults = _read_table(problems, "defaults", raw.get("defaults", {}), defaults_schema)
    entries = raw.get("run", [])
    if not isinstance(entries, list) or not entries:
        problems.add("run", "no [[run]] tables: list at least one run")
        problems.raise_if_any()
    items = []
    for i, entry in enumerate(entries):
        where = f"run[{i}]"
        line = line_for(problems.lines, where)
        if isinstance(entry, dict) and "rest" in entry:
            if "protocol" in entry:
                problems.add(f"{where}.rest", "an entry is a run (protocol) or a rest, not "
                                              "both: put the rest in a [[run]] of its own")
                continue
            got = _read_table(problems, where, entry, REST_KEYS)
            if "rest" in got:
                items.append(QueueItem(i, line, "rest", None, (), got["rest"], got["rest"],
                                       "rest", (("notes", got["notes"]),)
                                       if "notes" in got else ()))
            continue
        got = {**defaults, **_read_table(problems, where, entry, RUN_KEYS)}
        if isinstance(entry, dict) and "protocol" not in entry:
            problems.add(where, "missing `protocol` (p1 … p8 or a protocol file) or `rest`")
            continue
        if "protocol" not in got:
            continue      # reported above
        source = _protocol_source(got.pop("protocol"), path.parent)
        settings = got.pop("set", {})
        try:
            proto = protocols.load_protocol(source, dict(settings))
        except ValueError as exc:
            problems.add(f"{where}.set" if settings else f"{where}.protocol", str(exc))
            continue
        items.append(QueueItem(i, line, "run", source, tuple(settings.items()), 0.0,
                               float(proto.duration), proto.name, tuple(sorted(got.items()))))
    problems.raise_if_any()
    return Queue(path=path, items=tuple(items))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(str(value), ensure_ascii=False)   # a TOML basic string


def queue_text(runs: Sequence[Mapping[str, Any]], *, header: str = "",
               defaults: Mapping[str, Any] | None = None) -> str:
    """The text of a queue file: ``defaults`` (a :data:`RUN_KEYS` table) and one ``[[run]]``
    table per mapping of ``runs`` (its ``set`` a table of parameter → value). ``header``:
    comment lines put first. :func:`load_queue` reads it back to the same entries."""
    out = [f"# {line}" for line in header.splitlines()]
    if defaults:
        out += ["", "[defaults]", *(f"{k} = {_toml_value(v)}" for k, v in defaults.items())]
    for run in runs:
        out += ["", "[[run]]"]
        for key, value in run.items():
            if key == "set":
                inner = ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items())
                out.append(f"set = {{ {inner} }}")
            else:
                out.append(f"{key} = {_toml_value(value)}")
    return "\n".join(out).lstrip("\n") + "\n"


def grid_runs(source: str, axes: Sequence[tuple[str, Sequence[str]]],
              fixed: Mapping[str, Any] | None = None, rest: Any = None, *,
              option: str = "vary", fixed_option: str = "set") -> list[dict[str, Any]]:
    """The ``[[run]]`` tables (for :func:`queue_text`) of the protocol ``source`` over the
    grid of ``axes`` ((parameter, values) pairs, as :func:`app.services.sweep.parse_axis`
    reads them): one run per point of their Cartesian product, in the order given, each with
    the ``fixed`` settings too, and a rest table of ``rest`` (e.g. "30 min"; checked when
    the queue is read) between runs when given. Every run's protocol is built with its
    settings. ValueError (``option``/``fixed_option`` name the inputs in messages) for a
    parameter varied twice or both varied and fixed; ProtocolError naming a bad key or
    value."""
    import itertools

    import protocols

    keys = [k for k, _ in axes]
    if len(set(keys)) != len(keys):
        raise ValueError(f"{option}: a parameter is given twice ({', '.join(keys)})")
    fixed = dict(fixed or {})
    clash = sorted(set(fixed) & set(keys))
    if clash:
        raise ValueError(f"{fixed_option} and {option} both give {', '.join(clash)}")
    runs: list[dict[str, Any]] = []
    for combo in itertools.product(*[values for _, values in axes]):
        settings = {**fixed, **dict(zip(keys, combo))}
        protocols.load_protocol(source, dict(settings))      # ProtocolError names the key
        if runs and rest is not None:
            runs.append({"rest": rest})
        runs.append({"protocol": source, "set": settings})
    return runs


# ---------------------------------------------------------------------- the state
def state_path(queue_path: str | Path) -> Path:
    """Where a queue's state is saved: beside the queue file, ``NAME.state.json``
    (``overnight.toml`` → ``overnight.state.json``)."""
    p = Path(queue_path)
    return p.with_name(f"{p.stem}.state.json")


@dataclass
class ItemRecord:
    """What happened to one entry: ``status`` "pending", "running" (the process stopped in
    it: a crash or ``kill -9``), "completed", "aborted", "failed" or "refused" (its
    pre-flight did not pass); ``folder`` its run folder, ``attempts`` every run folder it
    had (an interrupted attempt's folder is kept, not reused); times as ISO 8601 text."""

    index: int
    key: str
    describe: str
    status: str = "pending"
    reason: str = ""
    folder: str | None = None
    attempts: list[str] = field(default_factory=list)
    started_at: str | None = None
    ended_at: str | None = None


@dataclass
class QueueState:
    """A queue's progress, saved atomically to ``path`` (:func:`state_path`) by
    :meth:`save`: the queue file, the rig, every entry's :class:`ItemRecord`, and why the
    queue stopped (``stopped``: "" while it runs or when it completed)."""

    path: Path
    queue: str
    rig: str
    items: list[ItemRecord]
    stopped: str = ""

    @classmethod
    def new(cls, queue: Queue, rig: str) -> QueueState:
        """A fresh state for ``queue`` on ``rig`` (every entry pending)."""
        return cls(state_path(queue.path), str(queue.path), rig,
                   [ItemRecord(i.index, i.key, i.describe()) for i in queue.items])

    @classmethod
    def load(cls, path: str | Path) -> QueueState:
        """Read a saved state; QueueError naming the file when it is missing or damaged."""
        path = Path(path)
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            if raw.get("version") != STATE_VERSION:
                raise ValueError(f"version {raw.get('version')!r}, expected {STATE_VERSION}")
            items = [ItemRecord(**r) for r in raw["items"]]
            return cls(path, str(raw["queue"]), str(raw["rig"]), items,
                       str(raw.get("stopped", "")))
        except FileNotFoundError:
            raise QueueError(f"no saved state {path}: the queue has not been started "
                             "(start it without --resume)") from None
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise QueueError(f"{path}: damaged queue state ({exc}); remove it to start the "
                             "queue afresh (its run folders stay)") from None

    def save(self) -> None:
        """Write the state atomically (a reader or a crash sees the old or the new file)."""
        write_json(self.path, {"version": STATE_VERSION, "queue": self.queue, "rig": self.rig,
                               "stopped": self.stopped,
                               "items": [asdict(r) for r in self.items]})

    def merged(self, queue: Queue) -> QueueState:
        """This saved state applied to ``queue`` as read now: the records of entries at the
        same place doing the same thing are kept, the others start pending. QueueError when
        an entry recorded completed changed (it would not be repeated, nor was it run as
        written now)."""
        problems = []
        out = []
        for item in queue.items:
            old = self.items[item.index] if item.index < len(self.items) else None
            if old is not None and old.key == item.key:
                out.append(old)
                continue
            if old is not None and old.status == "completed":
                problems.append(f"{queue.path}:{item.line}: run[{item.index}]: changed since "
                                f"it completed ({old.describe} → {item.describe()})")
            out.append(ItemRecord(item.index, item.key, item.describe()))
        if problems:
            raise QueueError("\n".join(problems) + "\n  a completed run is never repeated: "
                             "restore those entries, or start afresh without --resume")
        return QueueState(self.path, self.queue, self.rig, out, "")


def pending(queue: Queue, state: QueueState) -> list[QueueItem]:
    """The entries still to do, in order: all but the completed ones (a rest recorded
    completed is not taken again; one cut short is taken again in full)."""
    return [i for i in queue.items if state.items[i.index].status != "completed"]


def _now_text() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


#: statuses of an entry that stop the queue unless it keeps going
STOPPING = ("aborted", "failed", "refused")


@dataclass(frozen=True)
class ItemOutcome:
    """How one entry ended: ``status`` (completed, aborted, failed, refused), ``reason``,
    ``folder`` (a run's folder, None for a rest or a refused run), ``interrupted``: a
    signal or an abort request ended it (the queue stops whatever ``keep_going`` says);
    ``signal``: the signal's name ("SIGTERM") when one did."""

    status: str
    reason: str = ""
    folder: str | None = None
    interrupted: bool = False
    signal: str = ""


def run_queue(queue: Queue, state: QueueState, do: Callable[[QueueItem], ItemOutcome], *,
              keep_going: bool = False, stop_requested: Callable[[], bool] = lambda: False
              ) -> list[tuple[QueueItem, ItemOutcome]]:
    """Do the pending entries of ``queue`` in order with ``do(item)`` (a run or a rest, the
    front end's), saving ``state`` before and after each (``do`` names a run's folder
    before the run starts with :func:`mark_folder`).

    Stops after the first entry that is not completed (unless ``keep_going``: then only an
    interrupted one stops it), or before the next entry once ``stop_requested()``. Returns
    what was done, in order; ``state.stopped`` says why it stopped ("" when everything was
    done)."""
    done: list[tuple[QueueItem, ItemOutcome]] = []
    state.stopped = ""
    for item in pending(queue, state):
        if stop_requested():
            state.stopped = "stopped on request before " + item.describe()
            break
        record = state.items[item.index]
        record.status, record.reason, record.started_at, record.ended_at = \
            "running", "", _now_text(), None
        state.save()
        outcome = do(item)
        record.status, record.reason, record.ended_at = outcome.status, outcome.reason, \
            _now_text()
        record.folder = outcome.folder
        record.attempts = [a for a in record.attempts          # a refused run made no folder
                           if a == outcome.folder or Path(a).exists()]
        if outcome.folder is not None and outcome.folder not in record.attempts:
            record.attempts.append(outcome.folder)
        done.append((item, outcome))
        if outcome.status != "completed" and (outcome.interrupted or not keep_going):
            state.stopped = (f"run[{item.index}] {item.describe()}: {outcome.status}"
                             + (f" ({outcome.reason})" if outcome.reason else ""))
            state.save()
            break
        state.save()
    return done


def mark_folder(state: QueueState, item: QueueItem, folder: str) -> None:
    """Record ``folder`` as ``item``'s run folder now (before its run starts), so a crash
    during the run leaves the folder named in the state."""
    record = state.items[item.index]
    record.folder = folder
    if folder not in record.attempts:
        record.attempts.append(folder)
    state.save()


# ---------------------------------------------------------------------- the schedule
def schedule(items: Sequence[QueueItem], start: _dt.datetime) -> list[_dt.datetime]:
    """The planned end of each entry when the first starts at ``start``: the protocols'
    durations and the rests added up (set-up, contact search and safe state not
    included)."""
    ends, t = [], start
    for item in items:
        t = t + _dt.timedelta(seconds=item.duration)
        ends.append(t)
    return ends


def clock_time(when: _dt.datetime, now: _dt.datetime) -> str:
    """``03:15`` for a time less than 20 h after ``now``, ``Wed 03:15`` within 6 days,
    else ``Wed 24 Dec 03:15``."""
    ahead = when - now
    if ahead < _dt.timedelta(hours=20):
        return when.strftime("%H:%M")
    if ahead < _dt.timedelta(days=6):
        return when.strftime("%a %H:%M")
    return when.strftime("%a %d %b %H:%M")


# ---------------------------------------------------------------------- one queue at a time
@contextmanager
def queue_lock(state_file: Path) -> Iterator[None]:
    """Hold the lock of a queue (``NAME.state.json.lock``, an advisory ``flock``) while it
    runs: a second ``softrig queue`` of the same file is refused (QueueError) instead of
    running the same entries twice. The lock dies with the process (also after
    ``kill -9``). Where ``fcntl`` does not exist (Windows) nothing is locked."""
    try:
        import fcntl
    except ImportError:    # pragma: no cover - not on Linux/macOS
        yield
        return
    lock_path = state_file.with_name(state_file.name + ".lock")
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise QueueError(f"{state_file}: this queue is running in another process "
                             f"(lock {lock_path}); wait for it or stop it") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)
