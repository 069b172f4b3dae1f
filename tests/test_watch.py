"""``softrig watch``: a run followed from its folder only. A real ``softrig run`` in another
process on sim-3d with its virtual clock slowed to 25× real time (p1 at 1e-3 /s with a 50 s
hold: 110 s of rig time, some 5 s of wall time) is watched to its end; a partial last record
and a run that stopped without a final status are read as they are."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from app.cli import main
from app.services.watch import newest_run, snapshot
from protocols.engine.recording import columns_for
from rundata.recorder import Recorder

REPO = Path(__file__).resolve().parents[1]


def test_watch_follows_a_run_of_another_process_to_its_end(tmp_path, capsys):
    rig = tmp_path / "slow.toml"
    rig.write_text((REPO / "sim_hardware" / "rigs" / "sim-3d.toml").read_text().replace(
        'type = "virtual"', 'type = "virtual"\nspeed = 25.0'))
    out = tmp_path / "runs" / "watched"
    proc = subprocess.Popen([sys.executable, "-m", "app.entry", "run", "p1", "--rig", str(rig),
                             "--out", str(out), "--set", "rate=1e-3/s", "--set", "hold=50s",
                             "--no-figure"], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ,
                                                            "PYTHONPATH": str(REPO)})
    try:
        code = main(["watch", "--runs", str(tmp_path / "runs"), str(out), "--interval",
                     "0.25"])
    finally:
        proc.wait(timeout=60)
    text = capsys.readouterr().out
    assert code == 0 and proc.returncode == 0
    meta = json.loads((out / "metadata.json").read_text())
    progress = [line for line in text.splitlines() if line.startswith("[")]
    rows = [int(re.search(r"rows (\d+)", line)[1]) for line in progress]
    fractions = [float(re.search(r"\]\s+([\d.]+)%", line)[1]) for line in progress]
    assert len(progress) >= 4, text                      # it saw the run going on
    assert rows == sorted(rows) and rows[-1] > rows[0] > 0
    assert fractions == sorted(fractions) and 0 < fractions[-1] <= 100
    assert rows[0] < meta["rows"] and fractions[0] < 100  # seen before it ended
    assert any("'relax'" in line for line in progress)   # the hold, by its step name
    assert all("adequate" in line for line in progress)  # sim-3d's live model: the packing
    assert f"p1 ended {meta['ended_at']}: completed" in text
    assert f"rows {meta['rows']}; folder {out}" in text


def _folder(path: Path, rows: int, status: str | None) -> Path:
    columns = columns_for("strain")
    rec = Recorder(path, columns, {"protocol": {"name": "p1", "control": "strain",
                                                "duration": 100.0},
                                   "rig": {"name": "sim-3d"}})
    block = np.zeros((rows, len(columns)))
    block[:, 0] = np.arange(rows) * 0.5                  # time, s
    block[:, [c for c, _ in columns].index("force")] = np.arange(rows) * 1e-3
    rec.append(block)
    if status is not None:
        rec.finish(status)
    return path


def test_a_partial_last_record_is_left_out_and_a_silent_run_is_given_up(tmp_path, capsys):
    folder = _folder(tmp_path / "runs" / "cut", 21, None)
    with open(folder / "data.bin", "ab") as fh:          # half a record: an append under way
        fh.write(b"\0" * 20)
    snap = snapshot(folder)
    assert snap.rows == 21 and snap.elapsed == 10.0 and snap.fraction == 0.1
    assert snap.latest["force"] == 0.020 and snap.status == "running"
    assert any("partial" in w for w in snap.warnings)
    old = time.time() - 3600
    os.utime(folder / "data.bin", (old, old))
    assert main(["watch", str(folder), "--stale", "30", "--interval", "0.01"]) == 1
    assert "giving up: no new data for 1 h 00 min" in capsys.readouterr().out


def test_the_newest_run_is_watched_by_default(tmp_path, capsys):
    runs = tmp_path / "runs"
    first = _folder(runs / "b-first", 3, "completed")
    second = _folder(runs / "a-second", 3, "aborted")
    for folder, started in ((first, "2026-12-01T08:00:00+0000"),
                            (second, "2026-12-02T08:00:00+0000")):
        meta = json.loads((folder / "metadata.json").read_text())
        meta["started_at"] = started
        (folder / "metadata.json").write_text(json.dumps(meta))
    assert newest_run(runs) == second
    assert main(["watch", "--runs", str(runs)]) == 1      # it ended aborted
    assert f"watching {second}" in capsys.readouterr().out
    assert main(["watch", "--runs", str(tmp_path / "none")]) == 2
