"""NI USB-6211 back-end through the real nidaqmx package with a fake C layer
(tests/nidaqmx_fake.py)."""
from __future__ import annotations

import re

import numpy as np
import pytest

from drivers.clock import MonotonicClock, VirtualClock
from drivers.errors import (
    BufferOverflow,
    ConnectionLost,
    DeviceError,
    DeviceNotAvailable,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
)
from drivers.interfaces import device_report
from drivers.ni_usb6211 import DAQMX_ERRORS, NIUSB6211ForceSensor, map_daqmx_error
from rigs import RigConfigError, build_rig
from tests import nidaqmx_fake as nf
from tests.contracts import ForceSensorContract


@pytest.fixture
def fake():
    f = nf.FakeDAQmx()
    with f.installed():
        yield f


@pytest.fixture
def clock():
    return MonotonicClock()


def make(clock, **kw):
    kw.setdefault("calibration", 2.0)
    return NIUSB6211ForceSensor("force", clock=clock, **kw)


def ramp(k, t):
    """A test signal whose value tells the sample index: 1 mV per sample, wrapping at 8 V."""
    return 1e-3 * (k % 8000) - 4.0


def read_n(dev, n_blocks, timeout=5.0):
    return [dev.read(timeout=timeout) for _ in range(n_blocks)]


# ---------------------------------------------------------------------- C-level calls
def test_c_level_calls_channel_timing_buffer_and_reads(fake, clock):
    dev = make(clock, rate=2000.0, block_size=200)
    info = dev.connect()
    handle = fake.calls_of("create_task")[0] and 1
    assert fake.calls_of("create_ai_voltage_chan") == [
        (handle, "Dev1/ai0", "", nf.TERMINAL_DIFF, -10.0, 10.0, nf.VOLTS, "")]
    buf = dev.buffer_size
    assert buf == 10_000          # DAQmx minimum for 101 S/s - 10 kS/s
    assert fake.calls_of("cfg_samp_clk_timing") == [
        (handle, 2000.0, "", nf.EDGE_RISING, nf.CONTINUOUS, buf)]
    assert fake.calls_of("set_buffer_attribute_uint32") == [
        (handle, nf.ATTR_BUF_INPUT_BUF_SIZE, buf)]
    assert (handle, 3) in fake.calls_of("task_control")      # committed at connect
    assert info.model == "USB-6211" and info.serial == "1A2B3C4"
    assert info.extra["buffer_size"] == buf and info.extra["hardware_range_V"] == 10.0
    dev.start()
    read_n(dev, 2)
    dev.stop()
    assert fake.calls_of("start_task") == [(handle,)]
    reads = fake.calls_of("read_analog_f64")
    assert len(reads) >= 2
    for h, n, timeout, fill_mode, arr in reads:
        assert (h, n, fill_mode, arr) == (handle, 200, nf.GROUP_BY_CHANNEL, ("ndarray", 200))
        assert timeout == pytest.approx(200 / 2000 + 2.0)
    assert fake.calls_of("stop_task") == [(handle,)]
    dev.close()
    assert fake.calls_of("clear_task") == [(handle,)]


# ---------------------------------------------------------------------- sample-clock rate
def _divided(rate, timebase=20e6):
    """The rate a 20 MHz timebase divided by an integer gives for a request (divisor rounded
    down), written out independently of the fake."""
    return timebase / int(timebase // rate)


@pytest.mark.parametrize("requested", [3000.0, 7000.0, 1234.5, 9999.0])
def test_samples_are_timed_with_the_rate_daqmx_runs(fake, clock, requested):
    dev = make(clock, rate=requested, block_size=500)
    info = dev.connect()
    actual = _divided(requested)
    assert actual != requested
    assert dev.rate == pytest.approx(actual, rel=1e-12) and dev.requested_rate == requested
    assert info.extra["rate_Sps"] == pytest.approx(actual, rel=1e-12)
    assert info.extra["requested_rate_Sps"] == requested
    assert ("get_timing_attribute_double", (1, nf.ATTR_SAMP_CLK_RATE)) in fake.calls
    report = device_report(dev)
    assert report["rate"] == pytest.approx(actual) and report["requested_rate"] == requested
    dev.start()
    blocks = read_n(dev, 3)
    dev.stop()
    t = np.concatenate([b.t for b in blocks])
    np.testing.assert_allclose(np.diff(t), 1.0 / actual, rtol=1e-9)
    np.testing.assert_allclose(t - t[0], np.arange(t.size) / actual, rtol=0, atol=1e-12)
    # configure(rate=dev.rate) (as tare() does) keeps the request and the same clock
    dev.configure(rate=dev.rate, block_size=500)
    assert dev.requested_rate == requested and dev.rate == pytest.approx(actual)
    dev.close()


def test_a_rate_the_device_cannot_run_is_refused_with_the_achievable_one(fake, clock):
    dev = make(clock, rate=240_000.0, block_size=1000)
    achievable = _divided(240_000.0)                     # 20 MHz / 83 = 240 963.86 S/s
    with pytest.raises(LimitExceeded) as exc:
        dev.connect()
    assert f"{achievable:.10g}" in str(exc.value) and "240000" in str(exc.value)
    assert not dev.connected and fake.tasks == {}        # nothing left reserved
    ok = make(clock, rate=240_000.0, block_size=1000, rate_tolerance=0.01)
    ok.connect()
    assert ok.rate == pytest.approx(achievable)
    ok.close()
    with pytest.raises(ValueError, match="rate_tolerance"):
        make(clock, rate_tolerance=-1.0)


def test_terminal_config_range_and_explicit_buffer(fake, clock):
    dev = make(clock, channel="ai3", device="Dev1", terminal_config="rse", v_range=5.0,
               amplifier_output=5.0, rate=50_000.0, block_size=5000, buffer_size=20_000)
    dev.connect()
    (args,) = fake.calls_of("create_ai_voltage_chan")
    assert args[1:6] == ("Dev1/ai3", "", nf.TERMINAL_RSE, -5.0, 5.0)
    (timing,) = fake.calls_of("cfg_samp_clk_timing")
    assert timing[1] == 50_000.0 and timing[4] == nf.CONTINUOUS and timing[5] == 20_000
    assert fake.calls_of("set_buffer_attribute_uint32")[-1][2] == 20_000
    assert dev.hardware_range == 5.0
    dev.close()


def test_reconfigure_rebuilds_task_with_new_settings(fake, clock):
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.configure(rate=4000.0, block_size=400)
    dev.start()
    dev.read()
    dev.stop()
    assert len(fake.calls_of("create_task")) == 2
    assert fake.calls_of("cfg_samp_clk_timing")[-1][1] == 4000.0
    assert fake.calls_of("read_analog_f64")[-1][1] == 400
    dev.close()


# ---------------------------------------------------------------------- data
def test_synthetic_voltages_become_forces_with_sample_clock_times(fake, clock):
    fake.signal = ramp
    dev = make(clock, rate=1000.0, block_size=250, calibration=-3.5, offset=0.5)
    dev.connect()
    before = clock.now()
    dev.start()
    after = clock.now()
    blocks = read_n(dev, 4)
    dev.stop()
    assert before <= dev.t0 <= after
    raw = np.concatenate([b.raw for b in blocks])
    k = np.arange(raw.size)
    lsb = 20.0 / 65536
    np.testing.assert_allclose(raw, ramp(k, None), atol=lsb)           # contiguous, in order
    np.testing.assert_allclose(np.concatenate([b.values for b in blocks]),
                               -3.5 * (raw - 0.5), rtol=1e-12)
    np.testing.assert_allclose(np.concatenate([b.t for b in blocks]), dev.t0 + k / 1000.0,
                               rtol=0, atol=1e-12)
    dev.close()


def test_clipping_is_counted(fake, clock):
    fake.signal = lambda k, t: np.where(k % 10 == 0, 12.0, 1.0)
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.start()
    b = dev.read()
    dev.stop()
    assert np.max(b.raw) <= 10.0
    assert dev.clipped_samples >= 10
    dev.close()


def test_restart_begins_a_new_timeline(fake, clock):
    fake.signal = ramp
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.start()
    dev.read()
    t0_first = dev.t0
    dev.stop()
    dev.start()
    b = dev.read()
    dev.stop()
    assert dev.t0 > t0_first
    np.testing.assert_allclose(b.raw, ramp(np.arange(100), None), atol=1e-3)
    np.testing.assert_allclose(b.t, dev.t0 + np.arange(100) / 1000.0)
    dev.close()


# ---------------------------------------------------------------------- faults
@pytest.mark.parametrize("code", [nf.ERR_SAMPLES_NO_LONGER_AVAILABLE, nf.ERR_FIFO_OVERFLOW,
                                  -200010])   # -200010: the older DAQmx code for a FIFO overflow
def test_overflow_keeps_data_read_so_far_then_tells_runner(fake, clock, code):
    fake.signal = ramp
    fake.fail_at_sample(250, code)
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.start()
    b1, b2, b3 = read_n(dev, 3)
    assert (len(b1), len(b2), len(b3)) == (100, 100, 50)      # partial read delivered
    raw = np.concatenate([b1.raw, b2.raw, b3.raw])
    np.testing.assert_allclose(raw, ramp(np.arange(250), None), atol=1e-3)
    np.testing.assert_allclose(b3.t, dev.t0 + np.arange(200, 250) / 1000.0)
    with pytest.raises(BufferOverflow) as exc:
        dev.read()
    assert exc.value.samples_kept == 250 and exc.value.code == code
    assert exc.value.device == "force"
    with pytest.raises(BufferOverflow):           # sticky until stop
        dev.read(timeout=0.01)
    dev.stop()                                    # does not raise
    dev.start()                                   # and the sensor is usable again
    assert len(dev.read()) == 100
    dev.close()


def test_several_blocks_at_once_deliver_what_came_before_a_failure(fake, clock):
    """read(blocks=4) across an overflow at sample 250: the 250 samples read before it come
    as one block, the overflow with the next read."""
    fake.signal = ramp
    fake.fail_at_sample(250, nf.ERR_FIFO_OVERFLOW)
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.start()
    b = dev.read(blocks=4)
    assert len(b) == 250
    np.testing.assert_allclose(b.raw, ramp(np.arange(250), None), atol=1e-3)
    with pytest.raises(BufferOverflow) as exc:
        dev.read(blocks=4)
    assert exc.value.samples_kept == 250
    dev.stop()
    dev.close()


#: DAQmx's names (nidaqmx.error_codes.DAQmxErrors) of the acquisition errors that mean input
#: samples were lost (not the calibration-time FIFO overflows, -201188/-201189)
_SAMPLES_LOST = re.compile(r"INPUT_FIFO_OVERFLOW(_\d+)?|SAMPLES_NO_LONGER_AVAILABLE|"
                           r"ACQ_STOPPED_TO_PREVENT_(INPUT|INTERMEDIATE)_BUFFER_\w+|"
                           r"ACQ_STOPPED_DRIVER_CANT_XFER_DATA_FAST_ENOUGH")


def test_mapped_daqmx_codes_are_nidaqmx_codes_and_every_sample_loss_is_an_overflow():
    from nidaqmx.error_codes import DAQmxErrors
    from nidaqmx.errors import DaqError

    known = {e.value: e.name for e in DAQmxErrors}
    assert set(DAQMX_ERRORS) <= set(known), set(DAQMX_ERRORS) - set(known)
    lost = {code for code, name in known.items() if _SAMPLES_LOST.fullmatch(name)}
    assert {-200010, -200279, -200361, -200222, -200714} <= lost      # the pattern's sanity
    overflow = {code for code, (cls, _) in DAQMX_ERRORS.items() if cls is BufferOverflow}
    assert overflow == lost
    for code in DAQMX_ERRORS:           # as nidaqmx raises it: the enum name is the vendor text
        err = map_daqmx_error(DaqError("DAQmx says so", code), "force", samples_kept=7)
        assert (err.code, err.vendor_text) == (code, known[code])
        assert type(err) is DAQMX_ERRORS[code][0]
        assert "DAQmx says so" in str(err)
    assert map_daqmx_error(DaqError("x", -200010), "force", samples_kept=7).samples_kept == 7
    other = map_daqmx_error(DaqError("x", -200141), "force")          # COUNTER_OVERFLOW
    assert type(other) is DeviceError and other.vendor_text == "COUNTER_OVERFLOW"


def test_overflow_when_the_runner_falls_behind():
    """Paced hardware clock (manual fake time): a consumer that stops reading loses data
    through the real mechanism (queue full → DAQmx buffer overwritten → -200279), and still
    gets everything that was read before the loss."""
    fake = nf.FakeDAQmx(ramp, speed=1.0, manual_time=True)
    with fake.installed():
        dev = make(MonotonicClock(), rate=20_000.0, block_size=1000, buffer_size=4000,
                   queue_seconds=0.1)
        assert dev.queue_blocks == 4
        dev.connect()
        dev.start()
        task = next(iter(fake.tasks.values()))
        fake.advance(0.05)                       # 1000 samples
        first = dev.read()
        for k in range(2, 7):                    # 4 blocks queue up, the 5th waits in hand
            fake.advance(0.05)
            assert fake.wait_for(lambda: task.read_pos == 1000 * k)
        fake.advance(0.25)                       # 5000 more > the 4000-sample buffer
        blocks = [first]
        with pytest.raises(BufferOverflow) as exc:
            for _ in range(100):
                blocks.append(dev.read(timeout=5.0))
        kept = sum(len(b) for b in blocks)
        assert kept == 6000
        assert exc.value.samples_kept == kept and exc.value.code == -200279
        raw = np.concatenate([b.raw for b in blocks])
        np.testing.assert_allclose(raw, ramp(np.arange(kept), None), atol=1e-3)
        dev.close()


def test_unplugged_device_gives_connection_lost_and_close_is_quiet(fake, clock):
    dev = make(clock, rate=1000.0, block_size=100)
    dev.connect()
    dev.start()
    dev.read()
    fake.unplug("Dev1")
    with pytest.raises(ConnectionLost) as exc:
        for _ in range(1000):
            dev.read(timeout=2.0)
    assert exc.value.code == -201003
    dev.stop()
    dev.close()
    assert not dev.connected


def test_unplug_wakes_a_waiting_read():
    """Fake time stands still, so the waiting read can only end through the unplug."""
    fake = nf.FakeDAQmx(speed=1.0, manual_time=True)
    with fake.installed():
        dev = make(MonotonicClock(), rate=10.0, block_size=50)    # 5 s per block
        dev.connect()
        dev.start()
        assert fake.wait_for(lambda: fake.reads_waiting() == 1)
        fake.unplug()
        with pytest.raises(ConnectionLost):
            dev.read(timeout=10.0)
        dev.close()


def test_stalled_sample_clock_gives_device_timeout_with_partial_data():
    fake = nf.FakeDAQmx(ramp, speed=1.0, manual_time=True)
    with fake.installed():
        dev = make(MonotonicClock(), rate=1000.0, block_size=100, read_timeout=0.2)
        dev.connect()
        dev.start()
        fake.advance(0.15)                           # 150 samples
        assert len(dev.read(timeout=5.0)) == 100
        fake.stall()
        assert fake.wait_for(lambda: fake.reads_waiting() == 1)
        fake.advance(1.0)                            # past the DAQmx read timeout (0.3 s)
        got = []
        with pytest.raises(DeviceTimeout) as exc:
            for _ in range(50):
                got.append(dev.read(timeout=5.0))
        assert exc.value.code == -200284
        assert [len(b) for b in got] == [50]         # the partial block before the timeout
        dev.close()


def test_consumer_timeout_is_not_fatal_and_stop_aborts_a_waiting_read():
    fake = nf.FakeDAQmx(speed=1.0, manual_time=True)
    with fake.installed():
        dev = make(MonotonicClock(), rate=1000.0, block_size=300)    # 0.3 s per block
        dev.connect()
        dev.start()
        with pytest.raises(DeviceTimeout) as exc:
            dev.read(timeout=0.02)                   # fake time stands still: no block
        assert exc.value.code is None
        fake.advance(0.3)
        assert len(dev.read(timeout=5.0)) == 300
        assert fake.wait_for(lambda: fake.reads_waiting() == 1)
        reader = dev._thread
        dev.stop()                       # aborts the waiting DAQmx read (time stands still)
        assert not reader.is_alive()
        dev.close()


def test_bad_channel_and_unknown_device_are_reported(fake, clock):
    dev = make(clock, channel="Dev1/ai42")
    with pytest.raises(DeviceNotAvailable) as exc:
        dev.connect()
    assert exc.value.code == -200170 and "channel" in str(exc.value)
    assert not dev.connected and fake.tasks == {}          # nothing left reserved
    with pytest.raises(DeviceNotAvailable) as exc:
        make(clock, channel="Dev7/ai0").connect()
    assert exc.value.code == -200220


def test_device_reserved_by_another_task(fake, clock):
    first = make(clock)
    first.connect()
    second = make(clock)
    with pytest.raises(NotReady) as exc:
        second.connect()
    assert exc.value.code == -200022 and "reserved" in str(exc.value)
    first.close()
    second.connect()
    second.close()


def test_start_error_code_is_mapped(fake, clock):
    dev = make(clock)
    dev.connect()
    fake.fail_call("start_task", nf.ERR_RESERVED)
    with pytest.raises(NotReady):
        dev.start()
    assert not dev.running
    dev.start()
    dev.read()
    dev.close()


def test_missing_runtime_message(clock):
    with nf.no_runtime():
        dev = make(clock)
        with pytest.raises(DeviceNotAvailable) as exc:
            dev.connect()
    msg = str(exc.value)
    assert "NI-DAQmx" in msg and "installdriver" in msg and "--rig sim-3d" in msg
    assert not dev.connected
    dev.close()


def test_missing_runtime_without_patching(clock):
    """On a machine without NI-DAQmx the unpatched package raises DaqNotFoundError itself."""
    import nidaqmx
    from nidaqmx.errors import DaqNotFoundError
    try:
        nidaqmx.Task().close()
    except DaqNotFoundError:
        pass
    else:  # pragma: no cover - only on a machine with NI-DAQmx installed
        pytest.skip("NI-DAQmx runtime is installed here")
    with pytest.raises(DeviceNotAvailable, match="sim-3d"):
        make(clock).connect()


# ---------------------------------------------------------------------- configuration
def test_range_must_cover_amplifier_output(clock):
    with pytest.raises(LimitExceeded, match="amplifier"):
        make(clock, v_range=5.0)                       # CSG110 puts out ±10 V
    dev = make(clock, v_range=1.0, amplifier_output=1.0)
    assert dev.hardware_range == 1.0
    with pytest.raises(LimitExceeded):
        dev.configure(rate=1000.0, block_size=100, v_range=0.5)
    with pytest.raises(LimitExceeded):
        make(clock, v_range=20.0, amplifier_output=20.0)


def test_bad_settings(clock):
    with pytest.raises(LimitExceeded):
        make(clock, rate=300_000.0)
    with pytest.raises(ValueError):
        make(clock, terminal_config="PSEUDO_DIFF")
    with pytest.raises(ValueError):
        make(clock, calibration=0.0)
    with pytest.raises(ValueError):
        make(clock, block_size=100, buffer_size=150)
    with pytest.raises(ValueError, match="needs a sensitivity"):
        NIUSB6211ForceSensor("force", clock=clock)          # a sensitivity is required


# ---------------------------------------------------------------------- load cell settings
def test_mv_per_v_sensitivity_with_excitation_and_amplifier_gain(fake, clock):
    """Futek LSB210 10 lb: 2 mV/V at 10 V excitation, CSG110 gain 500 → 20 mV × 500 = 10 V at
    44.48 N, i.e. 4.448 N/V."""
    dev = NIUSB6211ForceSensor("force", clock=clock, capacity=44.48, sensitivity=2.0,
                               sensitivity_unit="mV/V", excitation=10.0, amplifier_gain=500.0)
    assert dev.calibration == pytest.approx(44.48 / (2e-3 * 10.0 * 500.0))
    assert dev.capacity == 44.48
    dev.connect()
    report = device_report(dev)
    assert report["capacity"] == 44.48
    assert report["calibration_source"]["source"] == "nominal"
    dev.close()
    n_per_v = NIUSB6211ForceSensor("force", clock=clock, sensitivity=4.0, sensitivity_unit="N/V")
    assert n_per_v.calibration == 4.0 and n_per_v.capacity is None


def test_a_range_that_cannot_reach_the_capacity_is_warned_about(clock, caplog):
    with caplog.at_level("WARNING"):
        NIUSB6211ForceSensor("force", clock=clock, capacity=100.0, sensitivity=4.448,
                             sensitivity_unit="N/V")      # ±10 V reach 44.48 N only
    assert "up to 44.48 N only, below the load cell's capacity 100 N" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        NIUSB6211ForceSensor("force", clock=clock, capacity=44.48, sensitivity=4.448,
                             sensitivity_unit="N/V")
    assert caplog.text == ""


@pytest.mark.parametrize("settings,match", [
    ({"sensitivity": 4.0, "sensitivity_unit": "N/V", "amplifier_gain": 100.0}, "DAQ input already"),
    ({"sensitivity": 2.0, "sensitivity_unit": "mV/V", "capacity": 44.48}, "excitation"),
    ({"sensitivity": 2.0, "sensitivity_unit": "mV/V", "excitation": 10.0}, "capacity"),
    ({"sensitivity": 2.0, "sensitivity_unit": "mV"}, "sensitivity_unit must be one of"),
    ({"sensitivity": 2.0, "sensitivity_unit": "N/V", "calibration": 2.0}, "not both"),
    ({"calibration": 2.0, "excitation": 10.0}, "without sensitivity"),
    ({"calibration": 2.0, "capacity": -5.0}, "capacity"),
    ({"calibration": 2.0, "calibration_max_age": float("nan")}, "calibration_max_age"),
])
def test_load_cell_settings_that_cannot_be_meant_are_refused(clock, settings, match):
    with pytest.raises(ValueError, match=match):
        NIUSB6211ForceSensor("force", clock=clock, **settings)


def _calibration_file(path, sensitivity, age_days, serial="1A2B3C4"):
    import datetime as dt

    from drivers.load_cell import CALIBRATION_FORMAT, write_calibration
    date = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=age_days)
    return write_calibration(path, {
        "format": CALIBRATION_FORMAT, "version": 1, "date": date.isoformat(), "rig": "t",
        "device": {"model": "USB-6211", "serial": serial, "channel": "Dev1/ai0"},
        "points": [], "result": {"sensitivity_N_per_V": sensitivity,
                                 "sensitivity_uncertainty_N_per_V": 0.001}})


def test_calibration_file_is_used_recorded_and_flagged_when_old(fake, clock, tmp_path, caplog):
    old = _calibration_file(tmp_path / "old.json", 4.5, age_days=40)
    dev = make(clock, calibration=None, capacity=44.48, sensitivity=2.0,
               sensitivity_unit="mV/V", excitation=10.0, amplifier_gain=500.0,
               calibration_file=str(old), calibration_max_age=30 * 86400.0)
    assert dev.calibration == 4.5
    with caplog.at_level("WARNING"):
        dev.connect()
    assert "40.0 days old" in caplog.text
    src = device_report(dev)["calibration_source"]
    assert src["calibration_file"] == str(old) and src["stale"] is True
    assert src["age_s"] == pytest.approx(40 * 86400, abs=600) and src["serial_matches"]
    dev.close()
    caplog.clear()
    fresh = _calibration_file(tmp_path / "fresh.json", 4.5, age_days=1, serial="FFFF")
    dev = make(clock, calibration=None, calibration_file=str(fresh),
               calibration_max_age=30 * 86400.0)
    with caplog.at_level("WARNING"):
        dev.connect()
    src = dev.calibration_source
    assert src["stale"] is False and src["serial_matches"] is False
    assert "made with device FFFF" in caplog.text and "days old" not in caplog.text
    dev.close()


def test_an_unusable_calibration_file_is_refused_before_any_hardware(clock, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "softrig-force-calibration", "date": "2026-01-01", '
                   '"result": {"sensitivity_N_per_V": NaN}}')
    with pytest.raises(ValueError, match="NaN is not allowed"):
        make(clock, calibration=None, calibration_file=str(bad))
    with pytest.raises(ValueError, match="cannot be read"):
        make(clock, calibration=None, calibration_file=str(tmp_path / "missing.json"))
    other = tmp_path / "other.json"
    other.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a softrig force calibration"):
        make(clock, calibration=None, calibration_file=str(other))


def test_configure_only_while_stopped(fake, clock):
    dev = make(clock)
    dev.connect()
    dev.start()
    with pytest.raises(NotReady):
        dev.configure(rate=500.0, block_size=50)
    with pytest.raises(NotReady):
        dev.start()
    dev.close()
    with pytest.raises(NotReady):
        dev.read()


def test_sustains_250_kSps():
    """The device's aggregate maximum, hardware-paced in real time for 0.6 s: no sample lost
    and every block in order (the driver's own overhead; USB itself is not simulated)."""
    fake = nf.FakeDAQmx(ramp, speed=1.0)
    with fake.installed():
        dev = make(MonotonicClock(), rate=250_000.0)
        assert dev.block_size == 25_000 and dev.buffer_size >= 1_250_000
        dev.connect()
        dev.start()
        blocks = read_n(dev, 6, timeout=2.0)
        dev.stop()
        raw = np.concatenate([b.raw for b in blocks])
        np.testing.assert_allclose(raw, ramp(np.arange(raw.size), None), atol=1e-3)
        t = np.concatenate([b.t for b in blocks])
        np.testing.assert_allclose(np.diff(t), 4e-6, rtol=1e-6)
        dev.close()


# ---------------------------------------------------------------------- rig builder
def _rig_dict(**force):
    return {"name": "t", "clock": {"type": "monotonic"},
            "devices": {"force": {"backend": "ni_usb6211", "calibration": 4.448,
                                  "capacity": 44.48, **force}}}


def test_builder_from_rig_configuration(fake):
    rig = build_rig(_rig_dict(channel="Dev1/ai1", rate=500.0))
    assert isinstance(rig.force, NIUSB6211ForceSensor)
    assert rig.force.channel == "Dev1/ai1" and rig.force.rate == 500.0
    assert fake.calls == []                     # building touches no hardware
    with pytest.raises(RigConfigError,
                       match=r"\[devices.force\] chanel: unknown setting.*did you mean `channel`"):
        build_rig(_rig_dict(chanel="Dev1/ai0"))
    with pytest.raises(RigConfigError, match="virtual"):
        build_rig(_rig_dict(), clock=VirtualClock())
    no_capacity = _rig_dict()
    del no_capacity["devices"]["force"]["capacity"]
    with pytest.raises(RigConfigError, match=r"missing required setting .*`capacity`"):
        build_rig(no_capacity)          # a real cell states what it can measure


# ---------------------------------------------------------------------- contract
class TestNIForceSensor(ForceSensorContract):
    @pytest.fixture
    def clock(self):
        return MonotonicClock()

    @pytest.fixture
    def device(self, clock):
        fake = nf.FakeDAQmx(speed=1.0)
        with fake.installed():
            dev = make(clock)
            dev.connect()
            yield dev
            dev.close()


def test_lab_3d_rig_file_force_device(fake):
    """drivers/rigs/lab-3d.toml: its force device builds and connects (stage: drivers.pi_c863,
    checked when that back-end exists)."""
    import importlib.util
    from pathlib import Path

    from rigs import load_rig_config
    path = Path(__file__).resolve().parents[1] / "drivers" / "rigs" / "lab-3d.toml"
    config, _ = load_rig_config(path)
    assert config["devices"]["stage"]["backend"] == "pi_c863"
    force_only = {**config, "devices": {"force": config["devices"]["force"]}}
    rig = build_rig(force_only)
    info = rig.connect()["force"]
    assert info.model == "USB-6211" and info.extra["channel"] == "Dev1/ai0"
    # 44.48 N / (2 mV/V × 10 V × gain 500) from the file's load-cell settings
    assert info.extra["calibration_N_per_V"] == pytest.approx(4.448, rel=1e-12)
    assert rig.force.capacity == 44.48
    rig.close()
    if importlib.util.find_spec("drivers.pi_c863") is not None:
        full = build_rig(path)
        assert set(full.devices) == {"stage", "force"}
