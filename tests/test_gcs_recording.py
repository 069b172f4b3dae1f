"""The driver's reading of the C-863 data recorder (drivers/gcs_recording.py): the DRR? GCS
array (MS249E pp. 145-157, 185) with every malformed reply refused by name, the record rate
for a duration, and a move's following error and settling from a synthetic recording."""
from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import ReplyError
from drivers.gcs_recording import Recording, move_response, parse_drr, record_rate, sample_time_of

HEADER = ["# REM C-863", "#", "# VERSION = 1", "# TYPE = 1", "# SEPARATOR = 32", "# DIM = 2",
          "# SAMPLE_TIME = 0.000500", "# NDATA = 2", "#", "# NAME0 = Commanded Position",
          "# NAME1 = Real Position", "# END_HEADER"]


def test_a_drr_reply_is_read_with_its_header():
    header, data = parse_drr(HEADER + ["1.000000 0.999900", "1.100000 1.099800"], 2)
    assert header["NDATA"] == "2" and sample_time_of(header) == 5e-4
    assert data.tolist() == [[1.0, 0.9999], [1.1, 1.0998]]


@pytest.mark.parametrize("lines, match", [
    (HEADER[:-1] + ["1 2"], "END_HEADER"),
    (HEADER + ["1 2", "3"], "has 1 values"),
    (HEADER + ["1 2", "x y"], "not numbers"),
    (HEADER + ["1 2"], "NDATA = 2"),
    (HEADER + ["1 2", "nan 1"], "non-finite"),
])
def test_a_malformed_drr_reply_is_refused(lines, match):
    with pytest.raises(ReplyError, match=match):
        parse_drr(lines, 2)


def test_sample_time_must_be_there_and_positive():
    with pytest.raises(ReplyError, match="SAMPLE_TIME"):
        sample_time_of({"NDATA": "2"})
    with pytest.raises(ReplyError, match="not > 0"):
        sample_time_of({"SAMPLE_TIME": "0"})


def test_record_rate_covers_the_duration_with_the_table():
    assert record_rate(0.0512) == 1            # 1024 points of 50 µs
    assert record_rate(0.0513) == 2
    assert record_rate(1.02) == 20
    with pytest.raises(ValueError):
        record_rate(float("nan"))


def test_move_response_of_a_synthetic_lagging_move():
    """A profile that ramps over 10 points and rests; the stage lags by 3 units while it
    moves and comes within the window 4 points after the profile's end."""
    dt = 1e-3
    cmd = np.r_[np.linspace(0.0, 1.0, 11), np.ones(20)]
    real = cmd.copy()
    real[1:11] -= 0.003
    real[11:15] = 1.0 - np.array([0.002, 0.0015, 0.001, 0.0006])
    rec = Recording(dt, {1: cmd, 2: real, 3: cmd - real})
    r = move_response(rec, window=5e-4)
    assert r.profile_end == pytest.approx(10 * dt)
    assert r.following_error_max == pytest.approx(0.003)
    assert r.settling_time == pytest.approx(5 * dt)       # point 15 is the first inside
    never = Recording(dt, {1: cmd, 2: cmd - 0.01, 3: np.full(cmd.size, 0.01)})
    assert move_response(never, window=5e-4).settling_time is None
    with pytest.raises(ValueError, match="options 1, 2, 3"):
        move_response(Recording(dt, {1: cmd}), window=1e-3)
