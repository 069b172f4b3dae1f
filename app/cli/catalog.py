"""``softrig runs list|search|show|note|reindex``: the run catalog of a runs folder (the index
is ``RUNS/catalog.sqlite``, :mod:`app.services.catalog`; the folders stay the truth)."""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
from typing import Any, Callable

from app.cli.errors import EXIT_OK
from app.cli.options import whole_number
from app.services.data_folder import runs_folder

#: the table's columns by default (``--columns`` chooses others)
DEFAULT_COLUMNS = ("started_at", "name", "protocol", "status", "sample", "operator",
                   "duration", "peak", "model_adequate", "notes")


def register(sub: Any, add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add ``runs`` and its sub-commands to the CLI's sub-commands."""
    runs = add(sub, "runs", help="the run catalog: list, search, show, add notes, reindex",
               description="An index of the run folders under --runs (default runs), in "
                           "RUNS/catalog.sqlite; updated by softrig run and softrig queue "
                           "when a run starts and ends, and brought up to date with the "
                           "folders before each list/search. Deleting it loses nothing: "
                           "`softrig runs reindex` rebuilds it from the folders.")
    runs_sub = runs.add_subparsers(dest="runs_command", required=True)

    def with_runs(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
        parser.add_argument("--runs", default=None, metavar="DIR",
                            help="the runs folder (default: the data folder's runs)")
        return parser

    for name, text in (("list", "list the runs (filters as search)"),
                       ("search", "runs whose notes, sample or reason hold every word")):
        p = with_runs(add(runs_sub, name, help=text))
        if name == "search":
            p.add_argument("words", nargs="*", help="words to find (case-insensitive)")
        p.add_argument("--sample", help="this sample (a * or ? makes it a pattern)")
        p.add_argument("--status", help="completed, aborted, failed, running, damaged, "
                                        "foreign (or a pattern)")
        p.add_argument("--protocol", help="e.g. p6 (or a pattern)")
        p.add_argument("--rig", help="the rig's name (or a pattern)")
        p.add_argument("--operator", help="who ran it (or a pattern)")
        p.add_argument("--since", metavar="DATE", help="started on or after, e.g. 2026-12-01 "
                                                       "or '2026-12-01 08:00' (local time)")
        p.add_argument("--until", metavar="DATE", help="started before this")
        p.add_argument("--sort", default="started", metavar="COLUMN",
                       help="sort by this column (default started: newest first)")
        p.add_argument("--ascending", action="store_true", help="smallest / oldest first")
        p.add_argument("--limit", type=whole_number(1), metavar="N")
        p.add_argument("--columns", metavar="A,B,…",
                       help=f"table columns (default {','.join(DEFAULT_COLUMNS)})")
        p.add_argument("--json", action="store_true", help="JSON rows instead of a table")
        p.add_argument("--no-sync", action="store_true",
                       help="do not look at the folders first (the index as it is)")
        p.set_defaults(func=cmd_list)

    show = with_runs(add(runs_sub, "show", help="a run's summary from the catalog"))
    show.add_argument("run", help="the run folder, or its name (e.g. 20261222-060533-p1)")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_show)

    note = with_runs(add(runs_sub, "note", help="add a note to a run (during or after it)"))
    note.add_argument("run", help="the run folder, or its name")
    note.add_argument("text", help="the note (recorded with the time in RUN/notes.txt)")
    note.set_defaults(func=cmd_note)

    reindex = with_runs(add(runs_sub, "reindex", help="rebuild the catalog from the folders"))
    reindex.set_defaults(func=cmd_reindex)


def _date(text: str | None, option: str) -> float | None:
    """A local date or date-time as s since the epoch; ValueError naming the option."""
    if text is None:
        return None
    try:
        when = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected a date such as 2026-12-01 or "
                         f"'2026-12-01 08:00'") from None
    return (when if when.tzinfo else when.astimezone()).timestamp()


def cmd_list(args: argparse.Namespace) -> int:
    """``softrig runs list`` / ``search``: the catalog's rows matching the filters."""
    from app.services.catalog import COLUMNS, Catalog, RunQuery

    catalog = Catalog(runs_folder(args.runs))
    if not args.no_sync:
        catalog.sync()
    columns = DEFAULT_COLUMNS if not args.columns else \
        tuple(c.strip() for c in args.columns.split(",") if c.strip())
    unknown = [c for c in columns if c not in COLUMNS]
    if unknown:
        raise ValueError(f"--columns: no column {', '.join(unknown)}; columns: "
                         f"{', '.join(COLUMNS)}")
    query = RunQuery(sample=args.sample, protocol=args.protocol, rig=args.rig,
                     operator=args.operator, status=args.status,
                     since=_date(args.since, "--since"), until=_date(args.until, "--until"),
                     text=" ".join(getattr(args, "words", []) or []) or None, sort=args.sort,
                     descending=not args.ascending, limit=args.limit)
    rows = catalog.search(query)
    if args.json:
        print(json.dumps([{c: r[c] for c in COLUMNS if c != "signature"} for r in rows],
                         indent=1))
        return EXIT_OK
    print(_table(rows, columns))
    print(f"{len(rows)} run folder{'s' if len(rows) != 1 else ''} ({catalog.path})",
          file=sys.stderr)
    return EXIT_OK


def _cell(row: dict[str, Any], column: str) -> str:
    """A value as the table shows it (SI values in display units)."""
    from core.units import fmt_duration, fmt_value

    value = row[column]
    if value is None:
        return "—" if column not in ("notes", "problem") else ""
    if column in ("peak", "final", "minimum", "model_rms_error"):
        return fmt_value(value, "N" if row["quantity"] == "force" else "%", 4)
    if column == "duration":
        return fmt_duration(value)
    if column == "band_outside_fraction":
        return fmt_value(value, "%", 3)
    if column == "model_adequate":
        return "yes" if value else "INADEQUATE"
    if column in ("started_at", "ended_at"):
        return str(value)[:16].replace("T", " ")
    if column == "status" and row["kind"] != "run":
        return f"{value}: {row['problem']}"[:40]
    text = str(value).replace("\n", " | ")
    return text if len(text) <= 40 else text[:39] + "…"


def _table(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    cells = [[_cell(r, c) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in cells]
    return "\n".join(lines)


def cmd_show(args: argparse.Namespace) -> int:
    """``softrig runs show RUN``: every catalog field of one run, its summary and notes."""
    from app.services.catalog import COLUMNS, Catalog, read_notes

    catalog = Catalog(runs_folder(args.runs))
    catalog.sync()
    row = catalog.find(args.run)
    summary = json.loads(row["summary"]) if row["summary"] else {}
    if args.json:
        print(json.dumps({**{c: row[c] for c in COLUMNS if c not in ("signature", "summary")},
                          "summary": summary}, indent=1))
        return EXIT_OK
    folder = catalog.root / row["name"]
    print(f"{row['name']}  ({folder})")
    for column in COLUMNS:
        if column in ("name", "summary", "signature", "notes", "started") or \
                row[column] is None:
            continue
        print(f"  {column:24s}{_cell(row, column) if column != 'problem' else row[column]}")
    notes = row["notes"]
    added = read_notes(folder)
    if notes:
        print("  notes")
        for line in notes.splitlines():
            print(f"    {line}")
    for key in sorted(summary):
        value = summary[key]
        if key == "coverage" or isinstance(value, (dict, list)):
            continue
        text = f"{value:.6g}" if isinstance(value, float) and math.isfinite(value) else value
        print(f"  summary.{key:32s}{text}")
    if added:
        print(f"  ({len(added)} note(s) added in {folder / 'notes.txt'})")
    return EXIT_OK


def cmd_note(args: argparse.Namespace) -> int:
    """``softrig runs note RUN TEXT``: the note appended with the time to RUN/notes.txt and
    the catalog updated."""
    from pathlib import Path

    from app.services.catalog import Catalog, add_note

    catalog = Catalog(runs_folder(args.runs))
    folder = Path(args.run)
    if not folder.is_dir():
        folder = catalog.root / catalog.find(args.run)["name"]
    elif not folder.resolve().is_relative_to(catalog.root.resolve()):
        catalog = Catalog(folder.parent)      # the catalog of the folder it is in
    line = add_note(folder, args.text)
    catalog.update(folder)
    print(f"{folder / 'notes.txt'}: {line}")
    return EXIT_OK


def cmd_reindex(args: argparse.Namespace) -> int:
    """``softrig runs reindex``: the catalog rebuilt from the folders."""
    import time

    from app.services.catalog import Catalog

    catalog = Catalog(runs_folder(args.runs))
    t0 = time.perf_counter()
    counts = catalog.rebuild()
    print(f"{catalog.path}: {counts['run']} run folders, {counts['damaged']} damaged, "
          f"{counts['foreign']} foreign, indexed in {time.perf_counter() - t0:.2f} s")
    return EXIT_OK
