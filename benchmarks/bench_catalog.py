"""The run catalog at scale (issue 27): building the index of 1000 run folders and answering
queries, against a plain walk of the same folders measured in the same run.

The folders are written with the project's own recorder (:class:`rundata.recorder.Recorder`:
metadata.json, data.bin with 200 records of the strain-control columns, the final status and
summary), so they are real run folders; their start and end times are then spread over 90
days in metadata.json (as runs recorded on those days would have them), and every 97th is
damaged (its metadata.json cut short), a few are foreign (no softrig files), every 50th is
left "running" (as a ``kill -9`` leaves it). :func:`make_tree` returns what each folder holds,
which ``tests/test_catalog.py`` checks the searches against.

Figures (wall time, best of ``--repeat``):

    walk       the baseline: every folder listed and its metadata.json parsed (what a scan of
               the folders costs)
    build      Catalog.rebuild (``softrig runs reindex``): every folder read with open_run,
               its fits and notes, written to SQLite
    sync       Catalog.sync with nothing changed (what each ``softrig runs list`` adds)
    query      each of a few searches of the built index (median of 50)

Targets of the issue: the 1000-run index builds in under 10 s, a query answers in under
50 ms — printed against the figures, not asserted.

Usage: python benchmarks/bench_catalog.py [--runs 1000] [--repeat 3] [--keep DIR]
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import random
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):      # run as a script: the repository on the path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.services.catalog import Catalog, RunQuery  # noqa: E402
from core.jsonio import write_json  # noqa: E402
from protocols.engine.recording import columns_for  # noqa: E402
from rundata.recorder import Recorder  # noqa: E402

SAMPLES = ("HG-batch-7", "HG-batch-8", "PAAm-3", "disk-2d-1")
OPERATORS = ("ana", "ben", "chen")
PROTOCOLS = ("p1", "p2", "p3", "p5", "p6")
WORDS = ("bubble", "reloaded", "leak", "fresh", "temperature")
#: the first start time of the synthetic runs (local time)
T0 = dt.datetime(2026, 9, 1, 8, 0).astimezone()


def make_tree(root: Path, n: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    """Write ``n`` synthetic run folders under ``root`` (plus 3 foreign folders) and return
    what each holds: ``name``, ``kind`` (run, damaged, foreign), and for runs ``sample``,
    ``operator``, ``protocol``, ``rig``, ``status``, ``started`` (s since the epoch),
    ``peak`` [N], ``notes``."""
    rng = random.Random(seed)
    columns = columns_for("strain")
    truth: list[dict[str, Any]] = []
    for i in range(n):
        start = T0 + dt.timedelta(seconds=int(i * 90 * 86400 / n))
        name = f"{start.strftime('%Y%m%d-%H%M%S')}-{PROTOCOLS[i % len(PROTOCOLS)]}"
        folder = root / name
        words = rng.sample(WORDS, rng.randint(0, 2))
        row = {"name": name, "kind": "run", "sample": SAMPLES[i % len(SAMPLES)],
               "operator": OPERATORS[(i // 3) % len(OPERATORS)],
               "protocol": PROTOCOLS[i % len(PROTOCOLS)],
               "rig": "sim-3d" if i % 4 else "lab-3d",
               "started": start.timestamp(), "peak": round(rng.uniform(0.05, 12.0), 6),
               "notes": " ".join(["run", str(i), *words])}
        meta = {"protocol": {"name": row["protocol"], "title": f"Protocol {row['protocol']}",
                             "control": "strain", "height": 0.088, "params": {},
                             "duration": 600.0, "source": row["protocol"]},
                "rig": {"name": row["rig"], "source": "synthetic", "config": {}},
                "sample": row["sample"], "operator": row["operator"], "notes": row["notes"],
                "seed": i}
        rec = Recorder(folder, columns, meta)
        data = np.random.default_rng(i).normal(size=(200, len(columns)))
        data[:, 0] = np.arange(200) * 0.01
        rec.append(data)
        if i % 50 == 7:
            row["status"] = "running"           # never finished, as after a kill -9
        else:
            row["status"] = ("completed", "completed", "completed", "aborted", "failed")[
                rng.randrange(5)]
            rec.finish(row["status"], "" if row["status"] == "completed" else
                       "limit tripped: synthetic",
                       summary={"peak_force": row["peak"], "final_force": 0.0,
                                "min_force": -0.001, "model_rms_error": 0.001,
                                "samples": 200, "duration": 600.0, "coverage": {},
                                "model_adequate": bool(i % 3)})
        meta_path = folder / "metadata.json"
        written = json.loads(meta_path.read_text())
        written["started_at"] = start.strftime("%Y-%m-%dT%H:%M:%S%z")
        if "ended_at" in written:
            written["ended_at"] = (start + dt.timedelta(minutes=10)).strftime(
                "%Y-%m-%dT%H:%M:%S%z")
        write_json(meta_path, written)
        if i % 97 == 50:
            meta_path.write_text(meta_path.read_text()[:40])      # cut short: damaged
            row = {"name": name, "kind": "damaged"}
        truth.append(row)
    for k in range(3):
        foreign = root / f"notes-from-the-lab-{k}"
        foreign.mkdir()
        (foreign / "readme.txt").write_text("not a run")
        truth.append({"name": foreign.name, "kind": "foreign"})
    return truth


def _walk(root: Path) -> int:
    """The baseline: list the folders and parse each metadata.json."""
    n = 0
    for entry in os.scandir(root):
        if entry.is_dir():
            try:
                json.loads(Path(entry.path, "metadata.json").read_text())
                n += 1
            except (OSError, ValueError):
                pass
    return n


def _best(fn: Any, repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    """Write the tree, measure, print the figures and the targets."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keep", help="write the tree here and keep it")
    args = ap.parse_args(argv)
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-catalog-"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        truth = make_tree(root, args.runs)
        print(f"{len(truth)} folders written with the recorder in "
              f"{time.perf_counter() - t0:.1f} s under {root}")
        catalog = Catalog(root)
        walk, found = _best(lambda: _walk(root), args.repeat)
        build, counts = _best(catalog.rebuild, args.repeat)
        sync, _ = _best(catalog.sync, args.repeat)
        queries = {
            "--sample HG-batch-7 --status completed --since 2026-10-01 --protocol p6":
                RunQuery(sample="HG-batch-7", status="completed", protocol="p6",
                         since=dt.datetime(2026, 10, 1).astimezone().timestamp()),
            "search bubble leak": RunQuery(text="bubble leak"),
            "--operator ana --sort peak": RunQuery(operator="ana", sort="peak"),
            "all, newest first": RunQuery(),
        }
        print(f"\n  walk (baseline)  {walk * 1e3:9.1f} ms   ({found} metadata.json parsed)")
        print(f"  build            {build * 1e3:9.1f} ms   {build / walk:6.1f} × walk   "
              f"{counts}   target < 10 s: {'met' if build < 10 else 'NOT met'}")
        print(f"  sync, unchanged  {sync * 1e3:9.1f} ms   {sync / walk:6.1f} × walk")
        for label, query in queries.items():
            times = []
            for _ in range(50):
                t = time.perf_counter()
                rows = catalog.search(query)
                times.append(time.perf_counter() - t)
            q = statistics.median(times)
            print(f"  query            {q * 1e3:9.2f} ms   {q / walk:6.3f} × walk   "
                  f"{len(rows):4d} rows  {label}   target < 50 ms: "
                  f"{'met' if q < 0.05 else 'NOT met'}")
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"\n  load average {load:.2f} (a shared machine: compare ratios, not ms)")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
