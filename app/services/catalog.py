"""The run catalog: an index of the run folders under a runs folder, in one SQLite file.

The index is ``<runs folder>/catalog.sqlite`` (:data:`INDEX_NAME`; ``runs/catalog.sqlite``
for the default runs folder of ``softrig run``, the queue and the GUI). The folders stay the
truth: the index holds only what can be read back from them (deleting it loses nothing;
:meth:`Catalog.rebuild` makes it again, :meth:`Catalog.sync` brings it up to date with
folders that changed, appeared or vanished since). ``softrig run`` and ``softrig queue``
update it when a run starts and when it ends (:func:`catalog_hook`); the engine knows
nothing of it.

One row per folder (:data:`COLUMNS`): rig, protocol, status, reason, start and end time,
duration, sample, operator, notes (recorded with the run and added later, :func:`add_note`),
software version, the summary figures (``docs/run-format.md``), the live model's source and
adequacy, the fits made of the run (``fit.json``, ``live_fits.jsonl``) and the queue it came
from. A folder that cannot be read is a row too, ``kind`` "damaged" (a run folder whose
files :func:`rundata.runfile.open_run` refuses, with the reason) or "foreign" (a folder
holding nothing of softrig's); it never stops the index.

Notes added after a run go to ``RUN/notes.txt``, one line per note: the local time (ISO 8601
with its offset), a tab, the text (line breaks as spaces).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sqlite3
from collections.abc import Iterable, Iterator, Mapping
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

__all__ = ["INDEX_NAME", "NOTES_NAME", "COLUMNS", "Catalog", "CatalogError", "RunQuery",
           "add_note", "catalog_hook", "read_entry", "walk_run_folders", "parse_search",
           "search_runs", "row_summary", "list_runs"]

#: the index file inside a runs folder
INDEX_NAME = "catalog.sqlite"
#: notes added to a run after it started, inside its folder
NOTES_NAME = "notes.txt"
#: bump when the table changes: an index of another version is rebuilt from the folders
SCHEMA_VERSION = 1
#: how deep below the runs folder run folders are looked for (sweep points sit at depth 3)
MAX_DEPTH = 4
#: the files whose change makes a folder be read again by :meth:`Catalog.sync`
WATCHED = ("metadata.json", NOTES_NAME, "fit.json", "live_fits.jsonl")

#: column → (SQLite type, meaning with unit); ``name`` (the folder relative to the runs
#: folder) is the key
COLUMNS: dict[str, tuple[str, str]] = {
    "name": ("TEXT PRIMARY KEY", "the run folder, relative to the runs folder"),
    "kind": ("TEXT", "run, damaged (softrig files that cannot be read) or foreign"),
    "problem": ("TEXT", "why a folder is damaged or foreign"),
    "rig": ("TEXT", "the rig's name"),
    "protocol": ("TEXT", "the protocol's name (p1 … p8, or a file's)"),
    "title": ("TEXT", "the protocol's title"),
    "control": ("TEXT", "strain or stress"),
    "status": ("TEXT", "running (still, or cut off by a crash), completed, aborted, failed; "
                       "damaged/foreign for those folders"),
    "reason": ("TEXT", "why the run ended as it did"),
    "started_at": ("TEXT", "start, local time ISO 8601 as recorded"),
    "ended_at": ("TEXT", "end, local time ISO 8601 as recorded"),
    "started": ("REAL", "start, s since the epoch (for --since)"),
    "duration": ("REAL", "s of rig time from the protocol's start to its end"),
    "rows": ("INTEGER", "records in data.bin"),
    "sample": ("TEXT", "the sample"),
    "operator": ("TEXT", "who ran it"),
    "notes": ("TEXT", "the notes recorded with the run and those added since"),
    "software_version": ("TEXT", "the softrig that recorded it"),
    "quantity": ("TEXT", "what peak/final/minimum are of: force [N] or strain [1]"),
    "peak": ("REAL", "peak of the measured force [N] or strain [1]"),
    "final": ("REAL", "final value of it"),
    "minimum": ("REAL", "minimum of it"),
    "samples": ("INTEGER", "samples recorded"),
    "model_rms_error": ("REAL", "RMS of measured − live model [N or 1]"),
    "band_outside_fraction": ("REAL", "fraction of scored samples outside the ±2σ band"),
    "model_source": ("TEXT", "what the live overlay used"),
    "model_adequate": ("INTEGER", "1 adequate, 0 flagged inadequate, NULL not scored"),
    "model_inadequate_since": ("REAL", "s of rig time: the flag's change point"),
    "fits": ("TEXT", "the fits made of the run: fit.json's models, the live fits"),
    "queue": ("TEXT", "the queue file and entry the run came from"),
    "summary": ("TEXT", "metadata.json's summary (JSON)"),
    "signature": ("TEXT", "sizes and times of the watched files (sync)"),
}


class CatalogError(ValueError):
    """A catalog that cannot be used (its runs folder missing, an unknown column or run)."""


# ---------------------------------------------------------------------- reading folders
def _signature(folder: Path) -> str:
    parts = []
    for name in WATCHED:
        try:
            st = os.stat(folder / name)
        except OSError:
            parts.append("-")
            continue
        parts.append(f"{st.st_mtime_ns}:{st.st_size}")
    return " ".join(parts)


def _epoch(text: Any) -> float | None:
    if not isinstance(text, str):
        return None
    # ISO 8601 as the recorder writes it (%Y-%m-%dT%H:%M:%S%z), or without an offset (local
    # time); fromisoformat reads both (strptime's first call costs 0.03 s of a run's end)
    try:
        when = _dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return (when if when.tzinfo else when.astimezone()).timestamp()


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _text(value: Any) -> str | None:
    return value.strip() or None if isinstance(value, str) else None


def _table_of(meta: Mapping[str, Any], key: str) -> dict[str, Any]:
    """``meta[key]`` when it is a table, else an empty one."""
    value = meta.get(key)
    return value if isinstance(value, dict) else {}


def read_notes(folder: Path) -> list[tuple[str, str]]:
    """The notes added to a run: (time text, note) pairs, oldest first; [] without any."""
    try:
        lines = (folder / NOTES_NAME).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return []
    out = []
    for line in lines:
        when, sep, text = line.partition("\t")
        if sep and text.strip():
            out.append((when.strip(), text.strip()))
    return out


def _fits(folder: Path) -> str | None:
    parts = []
    try:
        fit = json.loads((folder / "fit.json").read_text(encoding="utf-8"))
        models = fit.get("models", {}) if isinstance(fit, dict) else {}
        if models:
            parts.append("fit.json: " + ", ".join(sorted(models)))
    except (OSError, ValueError):
        pass
    try:
        with open(folder / "live_fits.jsonl", "rb") as fh:
            n = sum(1 for line in fh if line.strip())
        if n:
            parts.append(f"{n} live fit{'s' if n > 1 else ''}")
    except OSError:
        pass
    return "; ".join(parts) or None


def read_entry(folder: str | Path, root: str | Path) -> dict[str, Any]:
    """The catalog row of one folder (:data:`COLUMNS`), read with
    :func:`rundata.runfile.open_run`; never raises for what the folder holds (a folder that
    cannot be read is a row of kind "damaged" with the reason)."""
    from rundata.runfile import RunFileError, open_run

    folder = Path(folder)
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row["name"] = os.path.relpath(folder, root)
    row["signature"] = _signature(folder)
    try:
        run = open_run(folder)
    except (RunFileError, OSError) as exc:
        row.update(kind="damaged", status="damaged", problem=str(exc))
        return row
    meta = run.metadata
    proto, rig = meta["protocol"], meta["rig"]
    summary = _table_of(meta, "summary")
    model = _table_of(meta, "model")
    control = _text(proto.get("control"))
    quantity = "strain" if control == "stress" else "force"
    added = read_notes(folder)
    notes = [n for n in [_text(meta.get("notes"))] if n] + [f"[{w}] {t}" for w, t in added]
    queue = _table_of(meta, "queue")
    adequate = summary.get("model_adequate")
    row.update(
        kind="run", rig=_text(rig.get("name")), protocol=_text(proto.get("name")),
        title=_text(proto.get("title")), control=control, status=meta["status"],
        reason=_text(meta.get("reason")), started_at=_text(meta.get("started_at")),
        ended_at=_text(meta.get("ended_at")), started=_epoch(meta.get("started_at")),
        duration=_number(summary.get("duration")), rows=run.rows,
        sample=_text(meta.get("sample")), operator=_text(meta.get("operator")),
        notes="\n".join(notes) or None, software_version=_text(meta.get("software_version")),
        quantity=quantity, peak=_number(summary.get(f"peak_{quantity}")),
        final=_number(summary.get(f"final_{quantity}")),
        minimum=_number(summary.get(f"min_{quantity}")),
        samples=summary.get("samples") if isinstance(summary.get("samples"), int) else None,
        model_rms_error=_number(summary.get("model_rms_error")),
        band_outside_fraction=_number(summary.get(
            "band_outside_fraction" if quantity == "force" else
            "strain_band_outside_fraction")),
        model_source=_text(model.get("note")) or _text(model.get("source")),
        model_adequate=None if not isinstance(adequate, bool) else int(adequate),
        model_inadequate_since=_number(summary.get("model_inadequate_since")),
        fits=_fits(folder),
        queue=(f"{queue.get('file')} entry {queue.get('entry')}" if queue else None),
        summary=json.dumps(summary) if summary else None)
    if run.warnings and row["status"] == "completed":
        row["problem"] = "; ".join(run.warnings)
    return row


def _foreign(folder: Path, root: Path) -> dict[str, Any]:
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row.update(name=os.path.relpath(folder, root), kind="foreign", status="foreign",
               problem="not a softrig run folder (no metadata.json or data.bin)",
               signature=_signature(folder))
    return row


def _is_run_folder(names: set[str]) -> bool:
    return "metadata.json" in names or "data.bin" in names


def walk_run_folders(root: str | Path) -> Iterator[tuple[Path, bool]]:
    """(folder, is a run folder) for every folder to index under ``root``: run folders (a
    metadata.json or a data.bin: not looked into further) at any depth up to
    :data:`MAX_DEPTH` (sweeps keep theirs in ``points/NNNN/run``), and the folders directly
    under ``root`` that hold no run at any depth (foreign). Hidden folders are skipped."""
    root = Path(root)

    def below(folder: Path, depth: int) -> Iterator[Path]:
        try:
            entries = [e for e in os.scandir(folder)
                       if e.is_dir(follow_symlinks=False) and not e.name.startswith(".")]
        except OSError:
            return
        for entry in sorted(entries, key=lambda e: e.name):
            path = Path(entry.path)
            try:
                names = set(os.listdir(path))
            except OSError:
                names = set()
            if _is_run_folder(names):
                yield path
            elif depth < MAX_DEPTH:
                yield from below(path, depth + 1)

    try:
        tops = sorted(e.name for e in os.scandir(root) if e.is_dir(follow_symlinks=False)
                      and not e.name.startswith("."))
    except FileNotFoundError:
        return
    for name in tops:
        top = root / name
        try:
            names = set(os.listdir(top))
        except OSError:
            names = set()
        if _is_run_folder(names):
            yield top, True
            continue
        found = False
        for run in below(top, 2):
            found = True
            yield run, True
        if not found:
            yield top, False


# ---------------------------------------------------------------------- the index
@dataclass(frozen=True)
class RunQuery:
    """A search of the catalog; every filter that is set must hold.

    Attributes:
        sample, protocol, rig, operator, status: equal (case-insensitive), or a glob
            pattern with ``*`` / ``?``.
        since, until: started at or after / before this time (s since the epoch).
        text: every word occurs in the notes, the sample or the reason (case-insensitive).
        sort: a column of :data:`COLUMNS` (default ``started``); ``descending``: largest
            first (default for ``started``: newest first).
        limit: at most this many rows (None: all).
    """

    sample: str | None = None
    protocol: str | None = None
    rig: str | None = None
    operator: str | None = None
    status: str | None = None
    since: float | None = None
    until: float | None = None
    text: str | None = None
    sort: str = "started"
    descending: bool = True
    limit: int | None = None

    def sql(self) -> tuple[str, list[Any]]:
        """The SELECT statement and its parameters."""
        where, params = [], []
        for column in ("sample", "protocol", "rig", "operator", "status"):
            value = getattr(self, column)
            if value is None:
                continue
            if any(c in value for c in "*?"):
                where.append(f"lower({column}) GLOB ?")
                params.append(value.lower())
            else:
                where.append(f"{column} = ? COLLATE NOCASE")
                params.append(value)
        if self.since is not None:
            where.append("started >= ?")
            params.append(self.since)
        if self.until is not None:
            where.append("started < ?")
            params.append(self.until)
        for word in (self.text or "").split():
            where.append("(ifnull(notes, '') || ' ' || ifnull(sample, '') || ' ' || "
                         "ifnull(reason, '')) LIKE ? ESCAPE '\\'")
            params.append("%" + word.replace("\\", "\\\\").replace("%", "\\%")
                          .replace("_", "\\_") + "%")
        if self.sort not in COLUMNS:
            raise CatalogError(f"--sort {self.sort}: not a column; columns: "
                               f"{', '.join(COLUMNS)}")
        order = f"{self.sort} IS NULL, {self.sort} {'DESC' if self.descending else 'ASC'}"
        sql = ("SELECT * FROM runs" + (" WHERE " + " AND ".join(where) if where else "")
               + f" ORDER BY {order}, name" + (" LIMIT ?" if self.limit is not None else ""))
        if self.limit is not None:
            params.append(int(self.limit))
        return sql, params


def _dict_row(cursor: sqlite3.Cursor, row: tuple[Any, ...]) -> dict[str, Any]:
    """A result row as a dict of its column names."""
    return dict(zip([d[0] for d in cursor.description], row))


class Catalog:
    """The index of the run folders under ``root`` (``root/catalog.sqlite``).

    Every method opens and closes its own connection (another process — a queue, the GUI
    — may write meanwhile; SQLite's locking keeps each statement whole)."""

    #: s a writer waits for another's lock before giving up
    TIMEOUT = 10.0

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.path = self.root / INDEX_NAME

    def _connect(self) -> sqlite3.Connection:
        if not self.root.is_dir():
            raise CatalogError(f"runs folder {self.root} does not exist (no runs recorded "
                               f"there yet; choose it with --runs)")
        con = sqlite3.connect(self.path, timeout=self.TIMEOUT)
        con.row_factory = _dict_row
        version = con.execute("PRAGMA user_version").fetchone()["user_version"]
        if version != SCHEMA_VERSION:
            con.execute("DROP TABLE IF EXISTS runs")
            columns = ", ".join(f"{c} {t}" for c, (t, _) in COLUMNS.items())
            con.execute(f"CREATE TABLE runs ({columns})")
            con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            con.commit()
        return con

    @staticmethod
    def _upsert(con: sqlite3.Connection, rows: Iterable[Mapping[str, Any]]) -> None:
        names = list(COLUMNS)
        con.executemany(f"INSERT OR REPLACE INTO runs ({', '.join(names)}) VALUES "
                        f"({', '.join('?' for _ in names)})",
                        ([row[c] for c in names] for row in rows))

    def rebuild(self) -> dict[str, int]:
        """Index every folder afresh (``softrig runs reindex``); returns the count of each
        kind (run, damaged, foreign)."""
        rows = [read_entry(f, self.root) if is_run else _foreign(f, self.root)
                for f, is_run in walk_run_folders(self.root)]
        with closing(self._connect()) as con:
            con.execute("DELETE FROM runs")
            self._upsert(con, rows)
            con.commit()
        counts = {"run": 0, "damaged": 0, "foreign": 0}
        for row in rows:
            counts[row["kind"]] += 1
        return counts

    def sync(self) -> dict[str, int]:
        """Bring the index up to date: folders new or changed since they were indexed
        (their watched files' sizes and times) read again, vanished ones removed. Returns
        {"read": n, "removed": m}."""
        with closing(self._connect()) as con:
            known = {r["name"]: r["signature"]
                     for r in con.execute("SELECT name, signature FROM runs").fetchall()}
            seen, rows = set(), []
            for folder, is_run in walk_run_folders(self.root):
                name = os.path.relpath(folder, self.root)
                seen.add(name)
                if known.get(name) != _signature(folder):
                    rows.append(read_entry(folder, self.root) if is_run
                                else _foreign(folder, self.root))
            gone = [n for n in known if n not in seen]
            self._upsert(con, rows)
            con.executemany("DELETE FROM runs WHERE name = ?", [(n,) for n in gone])
            con.commit()
        return {"read": len(rows), "removed": len(gone)}

    def update(self, folder: str | Path) -> dict[str, Any]:
        """Index one run folder now (a run started or ended, a note was added); returns
        its row."""
        row = read_entry(folder, self.root)
        with closing(self._connect()) as con:
            self._upsert(con, [row])
            con.commit()
        return row

    def search(self, query: RunQuery | None = None) -> list[dict[str, Any]]:
        """The rows matching ``query`` (all rows without one), as dicts of :data:`COLUMNS`."""
        sql, params = (query or RunQuery()).sql()
        with closing(self._connect()) as con:
            return list(con.execute(sql, params).fetchall())

    def find(self, run: str | Path) -> dict[str, Any]:
        """The row of one run: ``run`` a folder path, a name relative to the runs folder, or
        the unique end of one (``20261222-060533-p1``). CatalogError when none or several
        match."""
        path = Path(run)
        if not path.is_dir() and (self.root / path).is_dir():
            path = self.root / path           # a name relative to the runs folder
        if path.is_dir():
            rel = os.path.relpath(path.resolve(), self.root.resolve())
            if rel.startswith(".."):
                raise CatalogError(f"{run} is not under the runs folder {self.root} (choose "
                                   f"it with --runs)")
            return self.update(self.root / rel)
        with closing(self._connect()) as con:
            rows = list(con.execute(
                "SELECT * FROM runs WHERE name = ? OR name LIKE ? ESCAPE '\\'",
                (str(run), "%/" + str(run).replace("%", "\\%").replace("_", "\\_"))))
        if len(rows) == 1:
            return rows[0]
        if not rows:
            raise CatalogError(f"no run {run!r} in {self.path} (softrig runs list shows "
                               f"them; softrig runs reindex if it was copied in)")
        raise CatalogError(f"{run!r} names {len(rows)} runs: "
                           + ", ".join(r["name"] for r in rows))


def add_note(folder: str | Path, text: str, *, when: _dt.datetime | None = None) -> str:
    """Append ``text`` with the time (now, local, unless ``when``) to ``folder``'s
    :data:`NOTES_NAME` (during or after the run: the engine never writes that file);
    returns the line written. ValueError for empty text or a folder that is not a run."""
    folder = Path(folder)
    note = " ".join(str(text).split())
    if not note:
        raise ValueError("the note is empty")
    if not (folder / "metadata.json").is_file():
        raise ValueError(f"{folder} is not a run folder (no metadata.json)")
    stamp = (when or _dt.datetime.now()).astimezone().isoformat(timespec="seconds")
    line = f"{stamp}\t{note}\n"
    with open(folder / NOTES_NAME, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())
    return line.rstrip("\n")


def catalog_hook(root: str | Path) -> Callable[[Path], None]:
    """A run-folder hook (``app.cli.run.run_on_rig``): index the folder in the catalog of
    ``root`` when its run starts and when it ends."""
    catalog = Catalog(root)

    def update_catalog(folder: Path) -> None:
        """the run catalog's update"""
        catalog.update(folder)
    return update_catalog



#: the ``key:value`` filters of a search text (:func:`parse_search`)
SEARCH_KEYS = ("sample", "protocol", "rig", "operator", "status")


def parse_search(text: str) -> RunQuery:
    """A search box's text as a query: ``sample:HG-batch-7 status:completed bubble`` →
    the filters of :data:`SEARCH_KEYS` given as ``key:value``, the other words searched in
    the notes, sample and reason. CatalogError for an unknown ``key:``."""
    filters: dict[str, Any] = {}       # RunQuery's text fields of SEARCH_KEYS
    words = []
    for token in text.split():
        key, sep, value = token.partition(":")
        if sep and value and key.isalpha():
            if key.lower() not in SEARCH_KEYS:
                raise CatalogError(f"{key}: is not a filter; filters: "
                                   f"{', '.join(k + ':' for k in SEARCH_KEYS)}")
            filters[key.lower()] = value
        else:
            words.append(token)
    return RunQuery(text=" ".join(words) or None, **filters)


def row_summary(row: Mapping[str, Any], force_unit: str = "N") -> str:
    """A few lines about a catalog row (the GUI's history shows them on selection): the
    run's summary as `softrig run` printed it (:func:`app.services.run_summary
    .recorded_summary_lines`, from the summary the index holds; forces in
    ``force_unit``), with the rig, sample,
    operator, start, the live model's source, the fits made of the run and the notes."""
    from core.units import fmt_duration

    from .run_summary import recorded_summary_lines

    if row["kind"] != "run":
        return f"{row['name']}: {row['kind']}: {row['problem']}"
    adequate = {None: "not scored", 1: "adequate", 0: "INADEQUATE"}[row["model_adequate"]]
    recorded = {"protocol": {"name": row["protocol"], "control": row["control"]},
                "status": row["status"], "reason": row["reason"] or "",
                "summary": json.loads(row["summary"]) if row["summary"] else None}
    first, *figures = recorded_summary_lines(recorded, force_unit=force_unit)
    lines = [f"{first}  — on {row['rig']}",
             f"  sample {row['sample'] or '—'}, operator {row['operator'] or '—'}, started "
             f"{row['started_at'] or '—'}, {fmt_duration(row['duration'])}",
             *figures,
             f"  live model {adequate} ({row['model_source'] or 'none'})"]
    if row["fits"]:
        lines.append(f"fits: {row['fits']}")
    if row["notes"]:
        lines.append("notes: " + row["notes"].replace("\n", " | "))
    return "\n".join(lines)


def search_runs(root: str | Path, text: str) -> list[tuple[str, str]]:
    """The catalog of ``root`` brought up to date, then searched with a search box's
    ``text`` (:func:`parse_search`): (run folder, :func:`row_summary`) pairs, newest first."""
    catalog = Catalog(root)
    catalog.sync()
    return [(str(catalog.root / r["name"]), row_summary(r))
            for r in catalog.search(parse_search(text))]


def list_runs(root: str | Path) -> list[dict[str, Any]]:
    """Every run folder under ``root`` as the catalog lists it (brought up to date first):
    rows of :data:`COLUMNS` of kind run or damaged (foreign folders left out) plus
    ``folder``, the run folder's path; newest first. An empty list when ``root`` does not
    exist (no run recorded there yet)."""
    if not Path(root).is_dir():
        return []
    catalog = Catalog(root)
    catalog.sync()
    return [dict(r, folder=str(catalog.root / r["name"])) for r in catalog.search()
            if r["kind"] != "foreign"]
