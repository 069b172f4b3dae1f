"""The run catalog (``softrig runs``, :mod:`app.services.catalog`): searches of a tree of
synthetic run folders written with the recorder (``benchmarks/bench_catalog.make_tree``)
checked against what the tree's own generator says each folder holds; damaged and foreign
folders; notes; the index rebuilt after deletion; and the index updated by a real
``softrig run`` when the run starts and when it ends."""
from __future__ import annotations

import datetime as dt
import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from app.services.catalog import (
    INDEX_NAME,
    Catalog,
    RunQuery,
    add_note,
    list_runs,
    read_notes,
)
from benchmarks.bench_catalog import make_tree

REPO = Path(__file__).resolve().parents[1]
N = 80


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    truth = make_tree(root, N)
    Catalog(root).rebuild()
    return root, truth


def _names(rows):
    return sorted(r["name"] for r in rows)


def _runs(truth, **match):
    return sorted(t["name"] for t in truth if t["kind"] == "run"
                  and all(t[k] == v for k, v in match.items()))


def test_every_folder_is_listed_damaged_and_foreign_ones_as_such(tree):
    root, truth = tree
    rows = {r["name"]: r for r in Catalog(root).search()}
    assert sorted(rows) == sorted(t["name"] for t in truth)
    for t in truth:
        assert rows[t["name"]]["kind"] == t["kind"]
        if t["kind"] == "damaged":
            assert "metadata.json" in rows[t["name"]]["problem"]
        if t["kind"] == "foreign":
            assert "not a softrig run folder" in rows[t["name"]]["problem"]
    assert {t["kind"] for t in truth} == {"run", "damaged", "foreign"}


@pytest.mark.parametrize("query,match", [
    (RunQuery(sample="HG-batch-7"), {"sample": "HG-batch-7"}),
    (RunQuery(sample="hg-batch-7"), {"sample": "HG-batch-7"}),          # case-insensitive
    (RunQuery(status="running"), {"status": "running"}),
    (RunQuery(protocol="p6", operator="ben"), {"protocol": "p6", "operator": "ben"}),
    (RunQuery(rig="lab-3d", status="completed"), {"rig": "lab-3d", "status": "completed"}),
])
def test_filters_match_the_generators_values(tree, query, match):
    root, truth = tree
    expected = _runs(truth, **match)
    assert expected, "the tree has such runs"
    assert _names(Catalog(root).search(query)) == expected


def test_since_until_text_sort_and_the_cli_json(tree, capsys):
    root, truth = tree
    since = dt.datetime(2026, 10, 1).astimezone()
    until = dt.datetime(2026, 11, 1).astimezone()
    runs = [t for t in truth if t["kind"] == "run"]
    expected = sorted(t["name"] for t in runs if t["sample"] == "HG-batch-7"
                      and t["status"] == "completed" and since.timestamp() <= t["started"])
    assert main(["runs", "list", "--runs", str(root), "--sample", "HG-batch-7", "--status",
                 "completed", "--since", "2026-10-01", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert sorted(r["name"] for r in got) == expected
    window = Catalog(root).search(RunQuery(since=since.timestamp(), until=until.timestamp()))
    assert _names(window) == sorted(t["name"] for t in runs
                                    if since.timestamp() <= t["started"] < until.timestamp())
    words = Catalog(root).search(RunQuery(text="bubble LEAK"))
    assert _names(words) == sorted(t["name"] for t in runs if "bubble" in t["notes"].split()
                                   and "leak" in t["notes"].split())
    # a run cut off (status running) has no summary: it sorts last
    by_peak = Catalog(root).search(RunQuery(operator="ben", sort="peak", descending=False))
    ben = [t for t in runs if t["operator"] == "ben"]
    cut = sum(t["status"] == "running" for t in ben)
    assert cut >= 1
    assert [r["peak"] for r in by_peak] == sorted(t["peak"] for t in ben
                                                  if t["status"] != "running") + [None] * cut
    newest = Catalog(root).search(RunQuery(limit=3))
    assert [r["name"] for r in newest] == [t["name"] for t in sorted(
        runs, key=lambda t: -t["started"])][:3]
    assert main(["runs", "search", "--runs", str(root), "bubble", "--columns",
                 "name,sample,notes"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["name", "sample", "notes"]
    assert len(table) - 1 == len(Catalog(root).search(RunQuery(text="bubble")))
    assert main(["runs", "list", "--runs", str(root), "--sort", "colour"]) == 2
    assert main(["runs", "list", "--runs", str(root), "--since", "yesterday"]) == 2


def test_notes_go_to_the_folder_and_the_index_and_reindex_loses_nothing(tmp_path, capsys):
    truth = make_tree(tmp_path, 6)
    name = next(t["name"] for t in truth if t["kind"] == "run")
    assert main(["runs", "note", "--runs", str(tmp_path), name, "sample\nre-seated"]) == 0
    line = capsys.readouterr().out
    assert line.rstrip().endswith("sample re-seated")
    (when, text), = read_notes(tmp_path / name)
    assert text == "sample re-seated" and dt.datetime.fromisoformat(when).tzinfo is not None
    hits = Catalog(tmp_path).search(RunQuery(text="re-seated"))
    assert [h["name"] for h in hits] == [name]
    Catalog(tmp_path).sync()
    before = Catalog(tmp_path).search()
    assert len(before) == 9
    (tmp_path / INDEX_NAME).unlink()
    assert main(["runs", "reindex", "--runs", str(tmp_path)]) == 0
    assert "6 run folders, 0 damaged, 3 foreign" in capsys.readouterr().out
    assert Catalog(tmp_path).search() == before
    assert main(["runs", "show", "--runs", str(tmp_path), name]) == 0
    shown = capsys.readouterr().out
    assert "re-seated" in shown and "summary.peak_force" in shown
    with pytest.raises(ValueError, match="empty"):
        add_note(tmp_path / name, "  ")


def test_sync_follows_new_changed_and_vanished_folders(tmp_path):
    truth = make_tree(tmp_path, 4)
    catalog = Catalog(tmp_path)
    catalog.rebuild()
    assert catalog.sync() == {"read": 0, "removed": 0}
    gone, changed = [t["name"] for t in truth if t["kind"] == "run"][:2]
    import shutil

    shutil.rmtree(tmp_path / gone)
    add_note(tmp_path / changed, "looked at it")
    make_tree(tmp_path / "later", 1)       # a nested folder of runs (as a sweep's)
    assert catalog.sync() == {"read": 2, "removed": 1}   # the note, the nested run; gone
    names = _names(catalog.search())
    assert gone not in names and any(n.startswith("later/") for n in names)
    assert "looked at it" in catalog.find(changed)["notes"]


def test_an_index_of_another_version_is_rebuilt(tmp_path):
    make_tree(tmp_path, 2)
    with sqlite3.connect(tmp_path / INDEX_NAME) as con:
        con.execute("CREATE TABLE runs (name TEXT)")
        con.execute("PRAGMA user_version = 99")
    catalog = Catalog(tmp_path)
    catalog.sync()
    assert len(catalog.search()) == 5


def test_a_run_is_indexed_when_it_starts_and_when_it_ends(tmp_path):
    """A real ``softrig run`` in another process: listed as running (without any sync) while
    it runs, aborted after SIGTERM."""
    out = tmp_path / "runs" / "long"
    proc = subprocess.Popen([sys.executable, "-m", "app.entry", "run", "p1", "--out", str(out),
                             "--set", "hold=100000", "--no-figure", "--sample", "HG-9"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    err = b""
    while b"% " not in err:
        chunk = proc.stderr.read1(4096)
        assert chunk, err.decode()
        err += chunk
    catalog = Catalog(tmp_path / "runs")
    row, = catalog.search(RunQuery(sample="HG-9"))
    assert row["name"] == "long" and row["status"] == "running"
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    row, = catalog.search(RunQuery(sample="HG-9"))
    assert row["status"] == "aborted" and "SIGTERM" in row["reason"]
    assert row["rig"] == "sim-3d" and row["protocol"] == "p1" and row["rows"] > 0


def test_list_runs_gives_the_runs_and_damaged_folders_newest_first(tree, tmp_path):
    """What the GUI's history lists: every run folder (damaged ones too, foreign ones not),
    newest first, each with its path; an absent runs folder lists nothing."""
    root, truth = tree
    rows = list_runs(root)
    assert sorted(Path(r["folder"]).name for r in rows) == sorted(
        t["name"] for t in truth if t["kind"] != "foreign")
    assert all(Path(r["folder"]).parent == root for r in rows)
    started = [r["started"] for r in rows if r["kind"] == "run"]
    assert started == sorted(started, reverse=True)
    assert list_runs(tmp_path / "absent") == []
