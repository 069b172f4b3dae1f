"""Strain sensor reading a live particle-tracking CSV (drivers/tracking_file.py)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.clock import MonotonicClock, VirtualClock
from drivers.errors import ConnectionLost, DeviceNotAvailable, DeviceTimeout, NotReady, ReplyError
from drivers.interfaces import global_strain
from drivers.tracking_file import TrackingFileStrainSensor
from rigs import RigConfigError, build_rig
from tests.contracts import StrainSensorContract

X0 = np.array([800.0, 600.0, 450.0])


def positions(i):
    """Particle positions of frame i: a homogeneous compression of 0.2 % per frame."""
    return X0 * (1 - 0.002 * i)


def row(i, t0=1_700_000_000.0, rate=10.0, x=None):
    x = positions(i) if x is None else x
    cells = ["" if np.isnan(v) else f"{v:.6f}" for v in x]
    return f"{i},{t0 + i / rate:.6f}," + ",".join(cells) + "\n"


HEADER = "frame,time,x_0,x_1,x_2\n"


def write(path, text, mode="a"):
    with open(path, mode) as fh:
        fh.write(text)
        fh.flush()


def make(path, clock=None, **kw):
    dev = TrackingFileStrainSensor("strain", clock=clock or VirtualClock(), path=str(path), **kw)
    return dev


def test_replay_gives_paper_strain_and_unix_times(tmp_path):
    f = tmp_path / "track.csv"
    write(f, "# softrig tracking v1\n" + HEADER + "".join(row(i) for i in range(20)), "w")
    clock = MonotonicClock()
    dev = make(f, clock, replay=True)
    info = dev.connect()
    assert info.extra["particles"] == 3 and info.extra["frames_in_file"] == 20
    dev.start()
    b = dev.read(timeout=1.0)
    dev.close()
    assert len(b) == 20
    expected = global_strain(np.array([positions(i) for i in range(20)]), X0)
    np.testing.assert_allclose(b.values, expected, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(b.values, -np.log(1 - 0.002 * np.arange(20)), rtol=1e-5)
    assert b.values[0] == 0.0 and np.all(np.diff(b.values) > 0)   # compression is positive
    np.testing.assert_array_equal(b.raw, b.values)
    offset = clock.now() - time.time()
    np.testing.assert_allclose(b.t, 1_700_000_000.0 + np.arange(20) / 10 + offset, atol=0.05)


def test_live_tail_with_half_written_lines(tmp_path):
    """The tracker is caught mid-line: the half line is not delivered (the read times out on
    the rig clock) and comes whole with its second half; frames appended between two reads come
    as one block."""
    f = tmp_path / "track.csv"
    write(f, HEADER + row(0), "w")
    clock = VirtualClock()
    dev = make(f, clock, poll=0.005)
    dev.connect()
    dev.start()                               # frame 0 exists: reference, not delivered
    blocks = []
    for i in range(1, 11):                    # one frame at a time, each written in two halves
        text = row(i)
        write(f, text[:7])
        with pytest.raises(DeviceTimeout, match="no new complete frame"):
            dev.read(timeout=0.05)
        write(f, text[7:])
        blocks.append(dev.read(timeout=0.05))
        assert len(blocks[-1]) == 1
    write(f, "".join(row(i) for i in range(11, 31)))   # twenty frames between two reads
    blocks.append(dev.read(timeout=0.05))
    assert len(blocks[-1]) == 20
    dev.close()
    eps = np.concatenate([b.values for b in blocks])
    t = np.concatenate([b.t for b in blocks])
    np.testing.assert_allclose(eps, -np.log(1 - 0.002 * np.arange(1, 31)), rtol=1e-5)
    assert np.all(np.diff(t) > 0)


def test_file_appears_after_start_and_timeouts(tmp_path):
    f = tmp_path / "later.csv"
    dev = make(f)                             # virtual clock: waiting is instant
    assert dev.connect().extra["exists"] is False
    dev.start()
    with pytest.raises(DeviceTimeout, match="does not exist"):
        dev.read(timeout=0.5)
    write(f, HEADER + row(0) + row(1), "w")
    b = dev.read(timeout=0.5)
    assert len(b) == 2 and b.values[0] == 0.0
    with pytest.raises(DeviceTimeout, match="no new complete frame"):
        dev.read(timeout=0.5)
    write(f, row(2)[:5])                      # incomplete line is not a frame
    with pytest.raises(DeviceTimeout):
        dev.read(timeout=0.1)
    write(f, row(2)[5:])
    assert len(dev.read(timeout=0.1)) == 1


def test_existing_frames_are_skipped_but_first_row_is_reference(tmp_path):
    f = tmp_path / "t.csv"
    write(f, HEADER + "".join(row(i) for i in range(5)), "w")
    dev = make(f)
    dev.connect()
    dev.start()
    write(f, row(5))
    b = dev.read(timeout=0.1)
    assert len(b) == 1
    assert b.values[0] == pytest.approx(-np.log(1 - 0.002 * 5), rel=1e-5)


def test_reference_frame_setting(tmp_path):
    f = tmp_path / "t.csv"
    write(f, HEADER + "".join(row(i) for i in range(5)), "w")
    dev = make(f, replay=True, reference_frame=2)
    dev.connect()
    dev.start()
    with pytest.raises(ReplyError, match="reference frame 2 not found"):
        dev.read(timeout=0.1)


def test_lost_particle_averages_over_the_tracked_ones(tmp_path):
    f = tmp_path / "t.csv"
    x = positions(3).copy()
    x[1] = np.nan
    write(f, HEADER + row(0) + row(1, x=x), "w")
    dev = make(f, replay=True)
    dev.connect()
    dev.start()
    b = dev.read(timeout=0.1)
    assert b.values[1] == pytest.approx(-np.log(1 - 0.006), rel=1e-5)
    dev2 = make(f, replay=True, min_particles=3)
    dev2.connect()
    dev2.start()
    assert len(dev2.read(timeout=0.1)) == 1       # frame 0 is complete
    with pytest.raises(ReplyError, match="fewer than 3"):
        dev2.read(timeout=0.1)


def test_membrane_origin_and_direction(tmp_path):
    """Pixel coordinates with the membrane at x = 1000 px and particles below it."""
    f = tmp_path / "t.csv"
    d0 = np.array([300.0, 150.0])
    lines = "frame,time,x_0,x_1\n"
    for i in range(3):
        d = d0 * (1 - 0.01 * i)
        lines += f"{i},{i * 0.1},{1000 - d[0]},{1000 - d[1]}\n"
    write(f, lines, "w")
    dev = make(f, replay=True, origin=1000.0, direction=-1, time_base="relative")
    dev.connect()
    dev.start()
    b = dev.read(timeout=0.1)
    np.testing.assert_allclose(b.values, -np.log(1 - 0.01 * np.arange(3)), rtol=1e-9)
    with pytest.raises(ValueError):
        make(f, direction=2)


def test_relative_times_and_no_time_column(tmp_path):
    f = tmp_path / "t.csv"
    write(f, "frame,x_0\n" + "".join(f"{i},{100 - i}\n" for i in range(4)), "w")
    clock = VirtualClock(start=50.0)
    dev = make(f, clock, replay=True, frame_rate=25.0)
    dev.connect()
    dev.start()
    b = dev.read(timeout=0.1)
    np.testing.assert_allclose(b.t, 50.0 + np.arange(4) / 25.0)
    assert dev.rate == 25.0


def test_malformed_row_delivers_good_frames_first_then_sticks(tmp_path):
    f = tmp_path / "t.csv"
    write(f, HEADER + row(0) + row(1) + "2,abc,1,2,3\n" + row(3), "w")
    dev = make(f, replay=True)
    dev.connect()
    dev.start()
    assert len(dev.read(timeout=0.1)) == 2
    with pytest.raises(ReplyError, match=r"t\.csv:4"):
        dev.read(timeout=0.1)
    with pytest.raises(ReplyError):
        dev.read(timeout=0.1)


@pytest.mark.parametrize("bad", ["1,1.0,1,2\n",                 # wrong field count
                                 "0,2.0,1,2,3\n",               # frame not increasing
                                 "5,0.5,1,2,3\n"])              # time not increasing
def test_bad_rows(tmp_path, bad):
    f = tmp_path / "t.csv"
    write(f, HEADER + "0,1.0,1,2,3\n" + bad, "w")
    dev = make(f, replay=True, time_base="relative")
    dev.connect()
    dev.start()
    assert len(dev.read(timeout=0.1)) == 1        # the good frame first
    with pytest.raises(ReplyError, match=r"t\.csv:3"):
        dev.read(timeout=0.1)


def test_negative_distance_is_a_protocol_error(tmp_path):
    f = tmp_path / "t.csv"
    write(f, HEADER + row(0) + row(1, x=np.array([1.0, -2.0, 3.0])), "w")
    dev = make(f, replay=True)
    dev.connect()
    dev.start()
    assert len(dev.read(timeout=0.1)) == 1
    with pytest.raises(ReplyError, match="> 0"):
        dev.read(timeout=0.1)
    bad_ref = tmp_path / "r.csv"
    write(bad_ref, HEADER + row(0, x=np.array([1.0, 0.0, 3.0])), "w")
    dev = make(bad_ref, replay=True)
    dev.connect()
    dev.start()
    with pytest.raises(ReplyError, match="positive side"):
        dev.read(timeout=0.1)


@pytest.mark.parametrize("header", ["time,x_0\n", "frame,time,x_0,x_2\n", "frame,time,y\n"])
def test_bad_header(tmp_path, header):
    f = tmp_path / "t.csv"
    write(f, header, "w")
    with pytest.raises(ReplyError):
        make(f).connect()


def test_truncated_or_replaced_file_is_connection_lost(tmp_path):
    f = tmp_path / "t.csv"
    write(f, HEADER + row(0) + row(1), "w")
    dev = make(f)
    dev.connect()
    dev.start()
    write(f, HEADER, "w")                         # truncated by a restarted tracker
    with pytest.raises(ConnectionLost, match="truncated or replaced"):
        dev.read(timeout=0.1)
    dev.stop()
    f.unlink()
    dev.start()                                   # file gone: waits for it again
    with pytest.raises(DeviceTimeout):
        dev.read(timeout=0.1)


def test_life_cycle_errors(tmp_path):
    dev = make(tmp_path / "nodir" / "t.csv")
    with pytest.raises(DeviceNotAvailable):
        dev.connect()
    dev = make(tmp_path / "t.csv")
    with pytest.raises(NotReady):
        dev.start()
    dev.connect()
    with pytest.raises(NotReady):
        dev.read()
    dev.start()
    with pytest.raises(NotReady):
        dev.start()
    dev.close()
    dev.close()
    assert not dev.connected


def test_builder(tmp_path):
    f = tmp_path / "t.csv"
    rig = build_rig({"clock": {"type": "virtual"},
                     "devices": {"strain": {"backend": "tracking_file", "path": str(f),
                                            "frame_rate": 20.0}}})
    assert isinstance(rig.strain, TrackingFileStrainSensor) and rig.strain.rate == 20.0
    with pytest.raises(RigConfigError, match="path"):
        build_rig({"devices": {"strain": {"backend": "tracking_file"}}})
    with pytest.raises(RigConfigError):
        build_rig({"devices": {"strain": {"backend": "tracking_file", "path": str(f),
                                          "fps": 10}}})


class TestTrackingFileContract(StrainSensorContract):
    """The strain-sensor contract on a live-tailed tracking file whose particles stay where
    they were in the reference frame (the packing at rest); ``more_frames`` appends rows."""

    @pytest.fixture
    def clock(self):
        return VirtualClock()

    @pytest.fixture
    def path(self, tmp_path):
        f = tmp_path / "track.csv"
        write(f, HEADER + row(0, x=X0), "w")
        return f

    @pytest.fixture
    def device(self, path, clock):
        dev = make(path, clock, poll=0.01)
        dev.connect()
        yield dev
        dev.close()

    @pytest.fixture
    def more_frames(self, path):
        next_frame = [1]

        def append(n):
            first = next_frame[0]
            write(path, "".join(row(i, x=X0) for i in range(first, first + n)))
            next_frame[0] = first + n
        return append
