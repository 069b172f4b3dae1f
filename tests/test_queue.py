"""A queue of runs (``softrig queue``, :mod:`app.services.queue`): the queue file and its
errors, the schedule, the builder, a queue of short runs on sim-3d, a tripping run that stops
it, --keep-going, and a real ``kill -9`` of the queue process followed by ``--resume``.

Short runs: p1 at 1e-3 /s to 3 % with a 50 s hold (110 s of virtual time); the tripping run
is p1 to 20 % at 1e-2 /s, whose force crosses sim-3d's 15 N limit (measured: the trip is
reported at 14.6 N rising)."""
from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from app.services.catalog import Catalog, RunQuery
from app.services.queue import (
    QueueError,
    QueueState,
    clock_time,
    load_queue,
    parse_queue,
    pending,
    queue_text,
    schedule,
    state_path,
)

REPO = Path(__file__).resolve().parents[1]
SHORT = 'protocol = "p1"\nset = { rate = "1e-3 /s", hold = "50 s" }\n'
TRIP = 'protocol = "p1"\nset = { rate = "1e-2 /s", strain = 0.2, hold = "5 s" }\n'
LONG = 'protocol = "p1"\nset = { hold = 100000 }\n'     # outlasts any test in wall time


def _queue(tmp_path: Path, *entries: str, name: str = "q.toml") -> Path:
    path = tmp_path / name
    path.write_text('[defaults]\nsample = "HG-batch-7"\noperator = "tester"\n\n'
                    + "\n".join(f"[[run]]\n{e}" for e in entries))
    return path


def _state(path: Path) -> dict:
    return json.loads(state_path(path).read_text())


def _run_folders(tmp_path: Path) -> int:
    return sum(p.is_dir() for p in (tmp_path / "runs").iterdir())


def _meta(folder: str) -> dict:
    return json.loads((Path(folder) / "metadata.json").read_text())


# ---------------------------------------------------------------------- the file
def test_a_queue_file_reads_runs_rests_and_defaults(tmp_path):
    path = _queue(tmp_path, SHORT + 'notes = "first"\n', 'rest = "1 h"\n',
                  'protocol = "p2"\nsample = "other"\nlive_fit = "2 min"\n'
                  'record_rate = "2 Hz"\n')
    q = load_queue(path)
    assert [i.kind for i in q.items] == ["run", "rest", "run"]
    first, rest, third = q.items
    assert first.name == "p1" and dict(first.settings) == {"rate": "1e-3 /s", "hold": "50 s"}
    # p1: ramp to 3 % at 1e-3 /s (30 s), hold 50 s, ramp back (30 s)
    assert first.duration == pytest.approx(110.0)
    assert first.option("sample") == "HG-batch-7" and first.option("notes") == "first"
    assert rest.rest == rest.duration == 3600.0
    assert third.option("sample") == "other" and third.option("operator") == "tester"
    assert third.option("live_fit") == 120.0 and third.option("record_rate") == 2.0
    assert q.duration == pytest.approx(110.0 + 3600.0 + third.duration)


@pytest.mark.parametrize("entry,where,words", [
    ('protocol = "p1"\nrate = 3\n', ":6: run[0].rate:", "go in `set = {"),
    ('protocol = "p1"\nopertor = "x"\n', ":6: run[0].opertor:", "did you mean `operator`"),
    ('protocol = "p1"\nlive_fit = "2 kg"\n', ":6: run[0].live_fit:", "unit"),
    ('rest = "-1 h"\n', ":5: run[0].rest:", "must be > 0"),
    ('rest = "1 h"\nprotocol = "p1"\n', ":5: run[0].rest:", "not both"),
    ('sample = "x"\n', ":4: run[0]:", "missing `protocol`"),
    ('protocol = "p1"\nset = { rate = "fast" }\n', ":6: run[0].set:", "rate"),
    ('protocol = "p9"\n', ":5: run[0].protocol:", "unknown protocol"),
])
def test_every_bad_key_or_value_names_the_file_line_and_key(tmp_path, entry, where, words):
    path = tmp_path / "bad.toml"
    path.write_text('[defaults]\nsample = "s"\n\n[[run]]\n' + entry)
    with pytest.raises(QueueError) as err:
        load_queue(path)
    assert f"{path}{where}" in str(err.value) and words in str(err.value)


def test_all_problems_are_reported_at_once_and_syntax_errors_have_a_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[[run]]\nprotocol = "p1"\nsampel = "x"\n\n[[run]]\nrest = 5\n'
                    'nots = "y"\n')
    with pytest.raises(QueueError) as err:
        load_queue(path)
    lines = str(err.value).splitlines()
    assert lines[0].startswith(f"{path}:3: run[0].sampel:") and "`sample`" in lines[0]
    assert lines[1].startswith(f"{path}:7: run[1].nots:") and "`notes`" in lines[1]
    path.write_text('[[run]]\nprotocol = "p1\n')
    with pytest.raises(QueueError, match=rf"{path}:2: TOML syntax error"):
        load_queue(path)


def test_the_schedule_adds_the_durations_and_prints_clock_times(tmp_path):
    q = load_queue(_queue(tmp_path, SHORT, 'rest = "1 h"\n', SHORT))
    start = dt.datetime(2026, 12, 22, 1, 10)
    ends = schedule(q.items, start)
    assert [e.strftime("%H:%M:%S") for e in ends] == ["01:11:50", "02:11:50", "02:13:40"]
    assert clock_time(dt.datetime(2026, 12, 22, 21, 9), start) == "21:09"     # 19 h 59 min
    assert clock_time(dt.datetime(2026, 12, 23, 3, 15), start) == "Wed 03:15"  # 26 h 5 min
    assert clock_time(dt.datetime(2026, 12, 22, 20, 0), start) == "20:00"
    assert clock_time(dt.datetime(2026, 12, 24, 3, 15), start) == "Thu 03:15"
    assert clock_time(dt.datetime(2027, 1, 2, 3, 15), start) == "Sat 02 Jan 03:15"


def test_queue_build_writes_the_grid_as_a_queue(tmp_path, capsys):
    out = tmp_path / "day.toml"
    assert main(["queue", "build", "p1", "--vary", "rate=1e-3,2e-3", "--vary",
                 "hold=50 s,20 s", "--set", "strain=0.02", "--rest", "30 min",
                 "--sample", "HG-7", "-o", str(out)]) == 0
    q = load_queue(out)
    runs = [i for i in q.items if i.kind == "run"]
    assert [dict(i.settings) for i in runs] == [
        {"strain": 0.02, "rate": r, "hold": h} for r in ("1e-3", "2e-3")
        for h in ("50 s", "20 s")]
    assert [i.kind for i in q.items] == ["run", "rest"] * 3 + ["run"]
    assert all(i.rest == 1800.0 for i in q.items if i.kind == "rest")
    assert all(i.option("sample") == "HG-7" for i in runs)
    # p1 to 2 % at 1e-3 /s: 20 s up, the hold, 20 s down
    assert runs[0].duration == pytest.approx(90.0)
    assert "ends" in capsys.readouterr().out
    assert main(["queue", "build", "p1", "--vary", "rate=1e-3", "-o", str(out)]) == 2
    assert main(["queue", "build", "p1", "--vary", "rat=1e-3", "-o",
                 str(tmp_path / "x.toml")]) == 2
    assert not (tmp_path / "x.toml").exists()
    assert main(["queue", str(out), "--vary", "rate=1"]) == 2      # a build option


# ---------------------------------------------------------------------- running
def _run_queue(tmp_path: Path, path: Path, *extra: str) -> int:
    return main(["queue", str(path), "--rig", "sim-3d", "--runs", str(tmp_path / "runs"),
                 "--no-figure", *extra])


def test_a_queue_of_three_short_runs_completes(tmp_path, capsys):
    path = _queue(tmp_path, SHORT + 'notes = "one"\n', 'rest = "10 min"\n',
                  SHORT.replace("50 s", "20 s"), SHORT.replace("1e-3", "2e-3"))
    assert _run_queue(tmp_path, path) == 0
    out = capsys.readouterr().out
    assert "in virtual time" in out and "queue completed: 4 entries" in out
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed"] * 4 and not state["stopped"]
    folders = [r["folder"] for r in state["items"] if r["folder"]]
    assert len(folders) == 3 == _run_folders(tmp_path)
    metas = [_meta(f) for f in folders]
    assert [m["status"] for m in metas] == ["completed"] * 3
    assert [m["protocol"]["params"]["hold"] for m in metas] == [50.0, 20.0, 50.0]
    assert [m["queue"]["entry"] for m in metas] == [0, 2, 3]
    assert metas[0]["notes"] == "one" and all(m["sample"] == "HG-batch-7" for m in metas)
    # each run indexed in the runs folder's catalog as it ended (no sync asked for)
    rows = Catalog(tmp_path / "runs").search(RunQuery(sort="started", descending=False))
    assert [r["status"] for r in rows] == ["completed"] * 3
    assert [r["queue"] for r in rows] == [f"{path.absolute()} entry {i}" for i in (0, 2, 3)]
    # one rig for the whole queue: its clock runs on through the runs and the 10 min rest
    t0 = [m["protocol_start"] for m in metas]
    assert t0[1] - t0[0] > 110.0 + 600.0 and t0[2] > t0[1]
    # a finished queue is not started again by mistake
    assert _run_queue(tmp_path, path) == 2
    assert "--resume" in capsys.readouterr().err
    assert _run_queue(tmp_path, path, "--resume") == 0
    assert "nothing to do" in capsys.readouterr().out


def test_a_tripping_run_stops_the_queue_and_resume_starts_at_it(tmp_path, capsys):
    path = _queue(tmp_path, SHORT, TRIP, SHORT)
    assert _run_queue(tmp_path, path) == 1
    captured = capsys.readouterr()
    assert "limit tripped" in captured.out and "queue stopped: run[1]" in captured.err
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed", "aborted", "pending"]
    assert "limit tripped" in state["items"][1]["reason"] and state["stopped"]
    assert state["items"][2]["folder"] is None
    first = state["items"][0]["folder"]
    assert _run_queue(tmp_path, path, "--resume") == 1       # trips again: the same run
    state = _state(path)
    assert state["items"][0]["folder"] == first and len(state["items"][1]["attempts"]) == 2
    assert _run_folders(tmp_path) == 3     # the completed run not repeated
    # --keep-going goes on past the trip on a simulated rig
    assert _run_queue(tmp_path, path, "--resume", "--keep-going") == 1
    assert [r["status"] for r in _state(path)["items"]] == ["completed", "aborted",
                                                              "completed"]


def test_keep_going_is_refused_on_a_real_rig(tmp_path, capsys):
    path = _queue(tmp_path, SHORT)
    code = main(["queue", str(path), "--rig", str(REPO / "drivers" / "rigs" / "lab-3d.toml"),
                 "--keep-going"])
    err = capsys.readouterr().err
    assert code == 2 and "--keep-going is for simulated rigs only" in err, err
    assert not state_path(path).exists()


def test_a_changed_completed_entry_is_refused_on_resume(tmp_path):
    path = _queue(tmp_path, SHORT, TRIP)
    assert _run_queue(tmp_path, path) == 1
    path.write_text(path.read_text().replace("50 s", "60 s"))
    with pytest.raises(QueueError, match="changed since it completed"):
        QueueState.load(state_path(path)).merged(load_queue(path))
    path.write_text(path.read_text().replace("60 s", "50 s").replace("strain = 0.2",
                                                                        "strain = 0.03"))
    state = QueueState.load(state_path(path)).merged(load_queue(path))
    assert [i.index for i in pending(load_queue(path), state)] == [1]   # edited: runs anew


# ---------------------------------------------------------------------- kill -9, resume
class QueueChild:
    """``python -m app.entry queue ...`` with its stdout read up to a marker."""

    def __init__(self, cwd: Path, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "app.entry", "queue", *args,
                                      "--no-figure"], cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONPATH": str(REPO),
                                          "PYTHONUNBUFFERED": "1"})
        self.out = b""

    def wait_for(self, *markers: bytes) -> None:
        """Read until each marker has come, in this order (each after the one before)."""
        start = 0
        for marker in markers:
            while (found := self.out.find(marker, start)) < 0:
                chunk = self.proc.stdout.read1(4096)
                assert chunk, f"queue ended before {marker!r}: {self.out.decode()}"
                self.out += chunk
            start = found + len(marker)

    def finish(self) -> tuple[int, str]:
        out, _ = self.proc.communicate(timeout=120)
        return self.proc.returncode, (self.out + out).decode()


def test_kill_9_mid_run_then_resume_starts_at_the_interrupted_run(tmp_path):
    path = _queue(tmp_path, SHORT, LONG, SHORT)
    child = QueueChild(tmp_path, str(path), "--rig", "sim-3d", "--runs", str(tmp_path / "runs"))
    child.wait_for(b"=== [2/3]", b"% ")            # the second run's protocol is under way
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed", "running", "pending"]
    child.proc.kill()                               # SIGKILL: nothing can be saved
    child.finish()
    interrupted = state["items"][1]["folder"]
    assert _meta(interrupted)["status"] == "running"    # what kill -9 leaves
    resumed = QueueChild(tmp_path, str(path), "--resume", "--runs", str(tmp_path / "runs"))
    resumed.wait_for(b"1 completed earlier (resuming)", b"=== [2/3]", b"% ")
    assert b"=== [1/3]" not in resumed.out
    resumed.proc.send_signal(signal.SIGTERM)        # the queue stops after the safe state
    code, out = resumed.finish()
    assert code == 143 and "Traceback" not in out, out
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["completed", "aborted", "pending"]
    second = state["items"][1]
    assert second["attempts"][0] == interrupted and second["folder"] != interrupted
    meta = _meta(second["folder"])
    assert meta["status"] == "aborted" and "interrupted (SIGTERM)" in meta["reason"]
    assert _run_folders(tmp_path) == 3   # run 0 once, run 1 twice


def test_sigterm_during_a_rest_stops_the_queue(tmp_path):
    """A rest of 1 h on sim-3d slowed to 25x (144 s of wall time): SIGTERM ends it at once,
    the queue stops with 143 and the next run never starts."""
    rig = tmp_path / "slow.toml"
    rig.write_text((REPO / "sim_hardware" / "rigs" / "sim-3d.toml").read_text().replace(
        'type = "virtual"', 'type = "virtual"\nspeed = 25.0'))
    path = _queue(tmp_path, 'rest = "1 h"\nnotes = "let it recover"\n', SHORT)
    child = QueueChild(tmp_path, str(path), "--rig", str(rig), "--runs", str(tmp_path / "runs"))
    child.wait_for(b"=== [1/2] rest 1 h 00 min at zero strain (let it recover)")
    assert _state(path)["items"][0]["status"] == "running"
    child.proc.send_signal(signal.SIGTERM)
    code, out = child.finish()
    assert code == 143 and "Traceback" not in out, out
    state = _state(path)
    assert [r["status"] for r in state["items"]] == ["aborted", "pending"]
    assert "rest interrupted" in state["items"][0]["reason"]
    assert not (tmp_path / "runs").exists()


def test_entries_as_tables_read_back_and_text_is_checked_like_a_file(tmp_path):
    """QueueItem.table() through queue_text reads back to the same entries (defaults
    applied, options in SI, a protocol file by its resolved path); parse_queue checks a text
    with load_queue's messages, naming the file it would be."""
    (tmp_path / "two_step.toml").write_text((REPO / "protocols" / "examples" /
                                             "two_step_relaxation.toml").read_text())
    path = tmp_path / "day.toml"
    path.write_text('[defaults]\nsample = "S"\nlive_fit = "2 min"\n\n[[run]]\n' + SHORT
                    + 'record_rate = "2 Hz"\nfind_contact = false\n\n[[run]]\nrest = "1 h"\n'
                    'notes = "settle"\n\n[[run]]\nprotocol = "two_step.toml"\n')
    queue = load_queue(path)
    again = tmp_path / "again.toml"
    again.write_text(queue_text([i.table() for i in queue.items]))
    read = load_queue(again)
    assert [i.key for i in read.items] == [i.key for i in queue.items]
    assert read.items[0].option("live_fit") == 120.0 and read.items[1].rest == 3600.0
    assert parse_queue(again.read_text(), again).items == read.items
    with pytest.raises(QueueError, match=r"^unsaved\.toml:2: run\[0\]\.sett: unknown key"):
        parse_queue('[[run]]\nsett = 1\nprotocol = "p1"\n', "unsaved.toml")
    with pytest.raises(QueueError, match=r"^unsaved\.toml:1: TOML syntax error"):
        parse_queue("[[run]\n", "unsaved.toml")
