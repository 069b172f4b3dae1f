"""A full disk before and during a run.

On a real 3 MB tmpfs (mounted for the test; it needs the privilege to mount, which CI has):
the pre-flight refuses a run whose data cannot fit, naming both sizes; a disk filled by
another process mid-run ends the run ``failed`` with reason "disk full", exit 1, the safe
state done, and every whole row that fitted readable. Without the privilege the same
recorder paths are driven by a write that fails part-way (the short write and ENOSPC a full
disk gives), which always runs.
"""
from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from rundata.recorder import RESERVE_NAME, Recorder, read_run

REPO = Path(__file__).resolve().parents[1]
COLUMNS = [("time", "s"), ("force", "N"), ("position", "m")]
METADATA = {"rig": {"name": "test"}, "protocol": {"name": "t", "control": "strain"}}
SHORT_REALTIME = ["--realtime", "--set", "rate=1e-2", "--set", "hold=20", "--no-figure"]


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs mounted for the test (skipped where mounting is not permitted)."""
    mount = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.strip()}); the short-write "
                    f"tests below cover the recorder without it")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def _softrig(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app.cli", "run", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_preflight_refuses_a_run_that_cannot_fit(small_disk):
    child = _softrig("p1", "--rig", "sim-3d", "--out", str(small_disk / "run"))
    out, err = child.communicate(timeout=120)
    assert child.returncode == 2, err.decode()
    text = err.decode()
    assert re.search(r"the run would write about [0-9.]+ MB but .* has only 3.15 MB free",
                     text), text
    assert not (small_disk / "run" / "metadata.json").exists()


def test_a_disk_filled_mid_run_ends_failed_disk_full_with_every_row_that_fitted(small_disk):
    out = small_disk / "run"
    child = _softrig("p1", "--rig", "sim-3d", "--out", str(out), *SHORT_REALTIME)
    err = b""
    while b"% " not in err:                      # the protocol is running
        chunk = child.stderr.read1(4096)
        assert chunk, err.decode()
        err += chunk
    with open(small_disk / "filler", "wb") as fh:  # another program takes the rest
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    _, rest = child.communicate(timeout=120)
    err += rest
    assert child.returncode == 1, err.decode()
    assert "disk full" in err.decode()
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"] == "failed" and meta["reason"].startswith("disk full"), meta
    assert all(o["completed"] for o in meta["safe_state"]), meta["safe_state"]
    stage = next(o for o in meta["safe_state"] if o["device"] == "stage")
    assert stage["readback"]["retracted"] is True
    assert not (out / RESERVE_NAME).exists()
    run = read_run(out)
    assert len(run.data["time"]) == meta["rows"]
    assert np.isfinite(np.column_stack(list(run.data.values()))).all()
    body = (out / "data.bin").stat().st_size - 1024
    assert body == meta["rows"] * 8 * len(meta["columns"])   # no partial record


class _DiskFillsAfter:
    """``os.write`` as on a disk with ``room`` bytes left: a short write, then ENOSPC."""

    def __init__(self, room: int):
        self.room = room
        self.real = os.write

    def __call__(self, fd: int, data: bytes) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self.room)
        self.room -= n
        return self.real(fd, data[:n])


def test_a_short_write_keeps_the_whole_rows_and_the_final_status(tmp_path, monkeypatch):
    rec = Recorder(tmp_path / "run", COLUMNS, METADATA)
    rec.append(np.arange(30.0).reshape(10, 3))
    monkeypatch.setattr(os, "write", _DiskFillsAfter(room=5 * 24 + 7))   # 5 rows and a bit
    with pytest.raises(OSError) as caught:
        rec.append(np.arange(60.0).reshape(20, 3) + 100)
    assert caught.value.errno == errno.ENOSPC
    assert rec.rows == 15
    monkeypatch.undo()
    rec.finish("failed", "disk full: test")
    run = read_run(tmp_path / "run")
    assert run.metadata["status"] == "failed" and run.metadata["rows"] == 15
    assert run.data["time"][-1] == 112.0   # the 5th new row; the partial 6th is cut
    assert run.warnings == ["run: status 'failed' (not completed), reason: disk full: test"]


def test_the_reserve_is_taken_at_start_and_released_for_the_final_status(tmp_path):
    rec = Recorder(tmp_path / "run", COLUMNS, METADATA)
    reserve = tmp_path / "run" / RESERVE_NAME
    assert reserve.stat().st_size >= 1 << 18 and reserve.stat().st_blocks > 0   # not sparse
    rec.finish("completed")
    assert not reserve.exists()


def test_the_engine_reports_a_full_disk_as_failed(tmp_path, monkeypatch):
    import protocols
    from protocols.engine import Runner, RunOptions
    from rigs import build_rig

    rig = build_rig("sim-3d", seed=1)
    data_fds: set[int] = set()
    disk = _DiskFillsAfter(room=40_000)      # data.bin's header and about 500 rows

    def full_after_a_while(fd, data):
        return disk(fd, data) if fd in data_fds else disk.real(fd, data)

    real_open = os.open

    def track_open(path, flags, *a):
        fd = real_open(path, flags, *a)
        if str(path).endswith("data.bin"):
            data_fds.add(fd)
        return fd

    monkeypatch.setattr(os, "open", track_open)
    monkeypatch.setattr(os, "write", full_after_a_while)
    result = Runner(rig, protocols.standard(1, rate=1e-2, hold=5.0),
                    RunOptions(out_dir=tmp_path / "run")).run()
    monkeypatch.undo()
    assert result.status == "failed" and result.reason.startswith("disk full"), result.reason
    meta = json.loads((tmp_path / "run" / "metadata.json").read_text())
    assert meta["status"] == "failed"
    assert all(o["completed"] for o in meta["safe_state"]), meta["safe_state"]
    x, v = rig.stage.trajectory.state(rig.clock.now())   # the true plate: back and still
    assert x == pytest.approx(0.0175) and v == 0.0
    row = 8 * len(meta["columns"])
    assert meta["rows"] == (40_000 - 1024) // row
    assert (tmp_path / "run" / "data.bin").stat().st_size == 1024 + meta["rows"] * row
    assert len(read_run(tmp_path / "run").data["time"]) == meta["rows"]
