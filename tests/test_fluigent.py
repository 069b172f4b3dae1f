"""Fluigent back-end against the test double of Fluigent.SDK (tests/fluigent_fake.py) and,
when Fluigent's real SDK is importable, against the real SDK's simulated instruments.

Every test taking the ``backend`` fixture runs twice: ``fake`` (always) and ``real`` (skipped
with the reason when ``Fluigent.SDK`` cannot be imported). Tests that need the double's call
log or fault switches say so and skip on ``real``.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import fluigent as fl
from drivers.clock import MonotonicClock, VirtualClock
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceNotAvailable,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
)
from drivers.fluigent import DeviceTimestampMap, FluigentPressureController
from rigs import RigConfigError, build_rig
from tests import fluigent_fake as ff
from tests import fluigent_sdk as fs
from tests.contracts import PressureControllerContract

LINEUP = 4


def _flow_ez_config(serial, ranges):
    config = []
    for i, code in enumerate(ranges):
        config += [1, serial * 10 + i, 0, code, 0, 0, 0, 0, 0, 0]
    return config


class FakeBackend:
    """The double, on a virtual clock (instant, deterministic)."""

    real = False

    def __init__(self):
        self.clock = VirtualClock()
        self.fake = ff.FakeFluigentSDK(time_source=self.clock.now)
        self._cm = ff.installed(self.fake)
        self.sdk = self._cm.__enter__()

    @property
    def calls(self):
        return self.fake.calls

    def add_lineup(self, serial=1001, ranges=(4,)):
        assert int(self.sdk.fgt_create_simulated_instr(LINEUP, serial, 0,
                                                       _flow_ez_config(serial, ranges))) == 0

    def unplug(self, serial=1001):
        assert int(self.sdk.fgt_remove_simulated_instr(LINEUP, serial)) == 0

    def need_fake(self, why):
        pass

    def finish(self):
        fl.SESSION.shutdown()
        self._cm.__exit__(None, None, None)


class RealBackend:
    """Fluigent's real SDK with simulated instruments, on wall time; every SDK call is recorded
    (same format as the double's ``calls``)."""

    real = True

    def __init__(self, sdk):
        self.clock = MonotonicClock()
        self.sdk = sdk
        self.serials = []
        sdk.fgt_close()                        # a clean session for every test
        self.recorder = fs.CallRecorder(sdk)

    @property
    def calls(self):
        return self.recorder.calls

    def add_lineup(self, serial=1001, ranges=(4,)):
        err = self.sdk.fgt_create_simulated_instr(LINEUP, serial, 0,
                                                  _flow_ez_config(serial, ranges))
        assert int(err) == 0, err
        self.serials.append(serial)

    def unplug(self, serial=1001):
        assert int(self.sdk.fgt_remove_simulated_instr(LINEUP, serial)) == 0
        self.serials.remove(serial)
        wait_unplugged(self.sdk, 0)

    def need_fake(self, why):
        pytest.skip(f"needs the test double: {why}")

    def finish(self):
        fl.SESSION.shutdown()
        for s in self.serials:
            self.sdk.fgt_remove_simulated_instr(LINEUP, s)
        self.sdk.fgt_close()
        self.recorder.restore()


def wait_unplugged(sdk, index, timeout=5.0):
    """Fluigent's library notices a removed (simulated) instrument after a moment: wait until
    channel ``index`` reports 1 (USB_error), at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while int(sdk.fgt_get_pressure(index, get_error=True)[0]) != 1 and \
            time.monotonic() < deadline:
        time.sleep(0.01)


def _real_sdk():
    try:
        return fs.import_real_sdk()
    except LookupError as exc:
        pytest.skip(f"{exc}; the same tests ran on the double")


@pytest.fixture(params=["fake", "real"])
def backend(request):
    if request.param == "real":
        be = RealBackend(_real_sdk())
    else:
        be = FakeBackend()
    try:
        yield be
    finally:
        be.finish()


def make(backend, **kw):
    kw.setdefault("clock", backend.clock)
    return FluigentPressureController(kw.pop("name", "pressure"), **kw)


def settle(backend, dev, target, tol, timeout=3.0):
    """Poll ``dev`` on the rig clock until its pressure is within ``tol`` Pa of ``target``;
    returns the last reading (Pa). Fails when it does not get there within ``timeout`` s."""
    deadline = backend.clock.now() + timeout
    while True:
        p = dev.pressure()[1]
        if abs(p - target) <= tol or backend.clock.now() > deadline:
            break
        backend.clock.sleep(0.02)
    assert abs(p - target) <= tol, (p, target)
    return p


def sdk_calls(backend, name):
    return [a for (_, n, a) in backend.calls if n == name]


@pytest.fixture
def ctl(backend):
    backend.add_lineup(1001, (4,))         # one Flow EZ 1000 mbar
    dev = make(backend)
    dev.connect()
    yield dev
    dev.close()


# ---------------------------------------------------------------------- connect and identity
def test_connect_reports_channel_range_and_limits(backend, ctl):
    assert ctl.connected
    assert ctl.pressure_range == pytest.approx((0.0, 100_000.0))
    assert ctl.limits == pytest.approx(ctl.pressure_range)
    info = ctl.connect()                      # idempotent
    assert info.extra["sdk_unit"].lower() == "mbar"
    assert info.extra["range_Pa"] == pytest.approx((0.0, 100_000.0))
    assert info.extra["controller_serial"] == 1001
    assert math.isnan(ctl.setpoint)            # connect changes nothing
    assert sdk_calls(backend, "fgt_set_pressure") == []


@pytest.mark.parametrize("unit", ["kPa", "psi", "Pa", "atm", "inH2O", "MBAR"])
def test_interface_is_in_pascal_whatever_the_channel_unit(backend, unit):
    backend.add_lineup(1001, (4,))
    with make(backend, unit=unit) as dev:
        assert dev.connect().extra["sdk_unit"] == unit
        assert dev.pressure_range == pytest.approx((0.0, 100_000.0), rel=1e-6)
        dev.set_pressure(30_000.0)
        settle(backend, dev, 30_000.0, 1000.0)
    sent = sdk_calls(backend, "fgt_set_pressure")[0]
    assert sent[1] == pytest.approx(30_000.0 / fl.UNIT_TO_PA[unit.lower()])
    # the unit is set on the driver's own channel, never for the whole session
    assert sdk_calls(backend, "fgt_set_sessionPressureUnit") == [("mbar",)]


# Flow EZ range codes: 3 = 345 mbar, 4 = 1000, 5 = 2000, 6 = 7000, 10 = -800..0, 11 = ±1000 mbar
MULTI = {
    2: [((5,), "mbar", 10_000.0), ((6,), "psi", 10_000.0)],
    4: [((3, 5), "kPa", 20_000.0), ((6,), "psi", 150_000.0), ((11,), "mbar", -40_000.0),
        ((10,), "Pa", -30_000.0)],
}


@pytest.mark.parametrize("n", sorted(MULTI))
def test_several_channels_with_different_units_all_honour_pascal(backend, n):
    """Issue 15: with one channel in mbar and another in psi, connecting the second must not
    rescale the first (it used to send a 10 kPa setpoint as 6894.6 mbar)."""
    plan = MULTI[n]
    serial = 3001
    layout = []                                 # (controller serial, position, unit, p)
    for ranges, unit, p in plan:
        backend.add_lineup(serial, ranges)
        for pos in range(len(ranges)):
            layout.append((serial, pos, unit, p if pos == 0 else 0.5 * p))
        serial += 1
    devs = [make(backend, name=f"p{i}", controller_serial=c, channel=pos, unit=unit)
            for i, (c, pos, unit, _) in enumerate(layout)]
    try:
        for d in devs:                          # connect all before any setpoint
            d.connect()
        assert len({d.connect().extra["sdk_unit"] for d in devs}) == len({u for *_, u, _ in
                                                                          layout})
        for d, (*_, unit, p) in zip(devs, layout):
            d.set_pressure(p)
        for d, (*_, unit, p) in zip(devs, layout):
            lo, hi = d.pressure_range
            settle(backend, d, p, 0.005 * (hi - lo))
            assert d.setpoint == p
        # what reached the SDK, per channel, in that channel's unit
        for d, (*_, unit, p) in zip(devs, layout):
            sent = [a[1] for a in sdk_calls(backend, "fgt_set_pressure") if a[0] == d.sdk_address]
            assert sent[-1] == pytest.approx(p / fl.UNIT_TO_PA[unit.lower()], rel=1e-9)
        if not backend.real:                    # the double's true state is in mbar
            for d, (*_, unit, p) in zip(devs, layout):
                ch = backend.fake.channels[d.sdk_address]
                assert ch.setpoint == pytest.approx(p / 100.0)
    finally:
        for d in devs:
            d.close()
    assert len(sdk_calls(backend, "fgt_init")) == 1          # one owner of the session
    assert sdk_calls(backend, "fgt_set_sessionPressureUnit") == [("mbar",)]


def test_a_session_unit_changed_behind_the_driver_is_read_back(backend):
    backend.add_lineup(1001, (5, 6))
    with make(backend, name="a", channel=0, unit="mbar") as a, \
            make(backend, name="b", channel=1, unit="psi") as b:
        assert int(backend.sdk.fgt_set_sessionPressureUnit("kPa")) == 0   # someone else
        a.set_pressure(50_000.0)
        b.set_pressure(120_000.0)
        settle(backend, a, 50_000.0, 2000.0)
        settle(backend, b, 120_000.0, 7000.0)
        sent = sdk_calls(backend, "fgt_set_pressure")
        assert sent[-2][1] == pytest.approx(50.0) and sent[-1][1] == pytest.approx(120.0)


def test_a_unit_the_sdk_refuses_or_the_driver_does_not_know_is_refused(backend):
    backend.add_lineup(1001, (4,))
    with pytest.raises(ValueError, match="unit must be one of"):
        make(backend, unit="cmHg")                           # driver: at construction
    dev = make(backend)
    dev._unit = "furlong"                                    # as if the table allowed it
    with pytest.raises(DeviceNotAvailable, match="refuses the pressure unit"):
        dev.connect()
    assert not dev.connected and fl.SESSION.sdk is None


def test_a_unit_the_sdk_converts_differently_is_refused_at_connect(backend, monkeypatch):
    backend.add_lineup(1001, (4,))
    monkeypatch.setitem(fl.UNIT_TO_PA, "psi", 6000.0)        # a wrong table entry
    with pytest.raises(DeviceNotAvailable, match="cannot honour unit 'psi'"):
        make(backend, unit="psi").connect()
    assert fl.SESSION.sdk is None


def test_one_channel_one_device(backend):
    backend.add_lineup(1001, (4,))
    with make(backend, name="a") as a:
        b = make(backend, name="b", channel_id=a.sdk_channel_id, unit="kPa")
        with pytest.raises(DeviceError, match="already used by device 'a'"):
            b.connect()
        assert a.connected and a.connect().extra["sdk_unit"] == "mbar"
    with make(backend, name="b", unit="kPa") as b:           # free again after a.close()
        assert b.connected


#: the ends (mbar) of the simulated Flow EZ ranges: code -> (low, high)
RANGE_ENDS_MBAR = {10: (-800.0, 0.0), 11: (-1000.0, 1000.0), 4: (0.0, 1000.0),
                   5: (0.0, 2000.0), 6: (0.0, 7000.0)}
#: the units of UNIT_TO_PA that Fluigent's SDK accepts (it refuses hPa and inH2O)
SDK_UNITS = ("mbar", "Pa", "kPa", "psi", "bar", "atm", "mmHg", "inHg", "mmH2O")


@pytest.mark.parametrize("unit", SDK_UNITS)
def test_a_setpoint_at_either_end_of_the_range_is_accepted_mid_run(backend, unit):
    """Issue 23: a range end lies inside the advertised limits, so it must be accepted while
    the channel runs (the driver's SDK limit, 1 ppm inside the range, used to make the SDK
    refuse it with 8; in some units the SDK also refuses the range end it reports)."""
    codes = tuple(RANGE_ENDS_MBAR)
    backend.add_lineup(4001, codes)
    devs = [make(backend, name=f"p{pos}", controller_serial=4001, channel=pos, unit=unit)
            for pos in range(len(codes))]
    try:
        for d in devs:
            d.connect()
        for d, code in zip(devs, codes):
            ends = tuple(100.0 * x for x in RANGE_ENDS_MBAR[code])
            assert d.pressure_range == pytest.approx(ends, abs=1e-3)
            assert d.limits == d.pressure_range           # the advertised limits: the range
            span = ends[1] - ends[0]
            d.set_pressure(0.5 * (ends[0] + ends[1]))     # mid-run: a setpoint in force first
            for end in (*d.limits, d.limits[0]):          # low, high and back, as requested
                d.set_pressure(end)
                assert d.setpoint == end
                sent = [a[1] for a in sdk_calls(backend, "fgt_set_pressure")
                        if a[0] == d.sdk_address][-1] * fl.UNIT_TO_PA[unit.lower()]
                # 1 ppm of the span inside the SDK's float32 range end in the unit, which
                # differs from the end in Pa by the SDK's own rounding and unit factor
                assert abs(sent - end) <= 2e-6 * span
            settle(backend, d, d.limits[0], 0.005 * span)  # the instrument got there
    finally:
        for d in devs:
            d.close()


def test_limits_are_enforced_and_sent_to_the_sdk(backend):
    backend.add_lineup(1001, (4,))
    with make(backend, limits=[0.0, 50_000.0]) as dev:
        assert dev.limits == (0.0, 50_000.0)
        dev.set_pressure(20_000.0)
        with pytest.raises(LimitExceeded):
            dev.set_pressure(60_000.0)
        with pytest.raises(ValueError):
            dev.set_pressure(float("inf"))
        with pytest.raises(ValueError):
            dev.set_pressure(float("nan"))      # the real SDK would accept NaN with OK
        assert dev.setpoint == 20_000.0
        with pytest.raises(ValueError):
            dev.set_limits(0.0, 200_000.0)          # beyond the range
        with pytest.raises(ValueError):
            dev.set_limits(40_000.0, 40_000.0)
        dev.set_limits(10_000.0, 90_000.0)
        assert dev.limits == (10_000.0, 90_000.0)
    assert (0, 0.0, 500.0) in sdk_calls(backend, "fgt_set_pressureLimit")
    sets = [a[1] for a in sdk_calls(backend, "fgt_set_pressure")]
    assert 600.0 not in sets and all(math.isfinite(x) for x in sets)   # refused before sending


def test_channel_selection_by_index_id_and_controller(backend):
    backend.add_lineup(2001, (3, 5))                # 345 and 2000 mbar
    backend.add_lineup(2002, (6,))                  # 7000 mbar
    with make(backend, channel=1) as dev:
        assert dev.pressure_range[1] == pytest.approx(200_000.0)
        uid = dev.connect().extra["channel_id"]
    with make(backend, channel_id=uid) as dev:
        assert dev.pressure_range[1] == pytest.approx(200_000.0)
        assert dev.sdk_address == uid
    with make(backend, controller_serial=2002, channel=0) as dev:
        assert dev.pressure_range[1] == pytest.approx(700_000.0)
    with pytest.raises(DeviceNotAvailable, match="available"):
        make(backend, channel=7).connect()
    with pytest.raises(ValueError):
        make(backend, channel=0, channel_id=uid)


def test_devices_on_two_controllers_share_one_initialisation(backend):
    """A second fgt_init (with a serial list or without) re-initialises Fluigent's instance and
    drops the other controller's channels and units; the session initialises once."""
    backend.add_lineup(2001, (5,))
    backend.add_lineup(2002, (6,))
    with make(backend, name="a", controller_serial=2001, unit="psi") as a, \
            make(backend, name="b", controller_serial=2002, unit="kPa") as b:
        a.set_pressure(100_000.0)
        b.set_pressure(300_000.0)
        settle(backend, a, 100_000.0, 2000.0)
        settle(backend, b, 300_000.0, 7000.0)
        assert a.connect().extra["sdk_unit"] == "psi"
    inits = sdk_calls(backend, "fgt_init")
    assert len(inits) == 1 and inits[0] in [(), (None,)]          # every instrument, once


def test_setpoints_are_rate_limited_to_the_lineup_refresh(backend):
    """On a virtual rig clock (for the real SDK too): the driver waits out 20 ms per setpoint."""
    backend.add_lineup(1001, (4,))
    clock = VirtualClock()
    with make(backend, clock=clock, use_device_timestamp=False) as ctl:
        t0 = clock.now()
        for i in range(10):
            ctl.set_pressure(1000.0 * i)
        assert clock.now() - t0 == pytest.approx(9 * 0.020)


def test_vent_sets_zero_and_waits_for_the_pressure(backend, ctl):
    ctl.set_pressure(80_000.0)
    settle(backend, ctl, 80_000.0, 1000.0)
    ctl.vent()
    assert ctl.setpoint == 0.0
    assert abs(ctl.pressure()[1]) <= 0.01 * 100_000.0


def test_vent_that_does_not_come_down_times_out(backend):
    backend.need_fake("a blocked outlet (the double's set_tau)")
    backend.add_lineup(1001, (4,))
    with make(backend, vent_timeout=1.0) as dev:
        dev.set_pressure(80_000.0)
        settle(backend, dev, 80_000.0, 1000.0)
        backend.fake.set_tau(100.0)                 # a blocked outlet
        with pytest.raises(DeviceTimeout, match="venting"):
            dev.vent()
        assert dev.setpoint == 0.0


def test_vent_is_allowed_outside_the_software_limits(backend):
    backend.add_lineup(1001, (4,))
    with make(backend, limits=[10_000.0, 50_000.0]) as dev:
        with pytest.raises(LimitExceeded):
            dev.set_pressure(0.0)
        dev.vent()
        assert dev.setpoint == 0.0


# ---------------------------------------------------------------------- errors
def test_unplugged_instrument_gives_connection_lost(backend, ctl):
    ctl.set_pressure(10_000.0)
    backend.unplug(1001)
    with pytest.raises(ConnectionLost) as exc:
        ctl.pressure()
    assert exc.value.code == 1 and exc.value.vendor_text == "USB_error"
    with pytest.raises(ConnectionLost):
        ctl.set_pressure(5000.0)
    assert ctl.setpoint == 10_000.0
    ctl.close()                                       # quiet, and fgt_close still runs
    assert not ctl.connected
    assert len(sdk_calls(backend, "fgt_close")) >= 1


def test_no_instrument(backend):
    detected, _ = backend.sdk.fgt_detect()
    if detected:
        pytest.skip(f"instruments {detected} are plugged in")
    dev = make(backend)
    with pytest.raises(ConnectionLost) as exc:
        dev.connect()
    assert exc.value.code == 11 and "No_instr_found" in str(exc.value)
    assert not dev.connected and fl.SESSION.sdk is None       # session closed again
    # what the SDK does without instruments, as documented (the double agrees)
    assert int(backend.sdk.fgt_init()) == 11
    assert backend.sdk.fgt_get_pressure(0) == 0.0
    assert int(backend.sdk.fgt_set_pressure(0, 10)) == 11


def test_every_return_code_is_checked_even_though_the_enum_is_truthy(backend, ctl,
                                                                      monkeypatch):
    assert bool(backend.sdk.fgt_ERROR.OK) is True              # the trap
    refused = backend.sdk.fgt_ERROR(8)
    ctl.set_pressure(10_000.0)
    monkeypatch.setattr(backend.sdk, "fgt_set_pressure", lambda idx, p: refused)
    with pytest.raises(LimitExceeded) as exc:
        ctl.set_pressure(20_000.0)
    assert exc.value.code == 8 and exc.value.vendor_text == "Wrong_parameter"
    assert ctl.setpoint == 10_000.0


@pytest.mark.parametrize("code,cls", [(14, NotReady), (1, ConnectionLost), (8, LimitExceeded),
                                      (5, NotReady), (15, DeviceNotAvailable)])
def test_error_code_mapping(code, cls):
    exc = fl.map_sdk_error(ff.fgt_ERROR(code), "testing", "p")
    assert isinstance(exc, cls) and exc.code == code
    assert exc.vendor_text == ff.ERROR_NAMES[code]
    assert fl.map_sdk_error(ff.fgt_ERROR(0), "testing", "p") is None


def test_calibrating_channel_is_not_ready(backend, ctl):
    """During fgt_calibratePressure (3–8 s) orders are refused with 14; Fluigent's library
    starts refusing a moment after the call, so poll (bounded) until it does."""
    assert int(backend.sdk.fgt_calibratePressure(ctl.sdk_address)) == 0
    caught = None
    for _ in range(200):
        try:
            ctl.set_pressure(1000.0)
        except NotReady as exc:
            caught = exc
            break
    assert caught is not None and caught.code == 14 and caught.vendor_text == "Calibrating"


# ---------------------------------------------------------------------- session
def test_fgt_close_runs_once_when_the_last_device_closes(backend):
    backend.add_lineup(1001, (4, 4))
    a = make(backend, name="a", channel=0)
    b = make(backend, name="b", channel=1)
    a.connect()
    b.connect()
    a.close()
    assert sdk_calls(backend, "fgt_close") == []
    b.close()
    b.close()
    assert sdk_calls(backend, "fgt_close") == [()]


def test_close_vents_and_atexit_hook_closes_everything(backend):
    backend.add_lineup(1001, (4,))
    dev = make(backend)
    dev.connect()
    dev.set_pressure(40_000.0)
    fl.SESSION.shutdown()                   # what atexit runs
    assert not dev.connected
    assert sdk_calls(backend, "fgt_close") == [()]
    assert sdk_calls(backend, "fgt_set_pressure")[-1] == (0, 0.0)


def test_missing_sdk_messages(monkeypatch):
    monkeypatch.setitem(sys.modules, "Fluigent", None)
    monkeypatch.setitem(sys.modules, "Fluigent.SDK", None)
    with pytest.raises(DeviceNotAvailable) as exc:
        FluigentPressureController("p", clock=MonotonicClock()).connect()
    msg = str(exc.value)
    assert "fgt-SDK" in msg and "placeholder" in msg and "setuptools<81" in msg

    def no_pkg_resources(name):
        raise ModuleNotFoundError("No module named 'pkg_resources'", name="pkg_resources")
    monkeypatch.setattr(fl.importlib, "import_module", no_pkg_resources)
    with pytest.raises(DeviceNotAvailable, match="setuptools<81"):
        fl.import_sdk("p")

    def placeholder(name):
        raise NotImplementedError("fluigent_sdk is a placeholder")
    monkeypatch.setattr(fl.importlib, "import_module", placeholder)
    with pytest.raises(DeviceNotAvailable, match="pip uninstall fluigent-sdk"):
        fl.import_sdk("p")


# ---------------------------------------------------------------------- timestamps
def test_pressure_times_follow_the_device_timer_across_wraps_and_gaps(backend, ctl):
    backend.need_fake("minutes of device time on a virtual clock")
    clock = backend.clock
    times = []
    for step in [0.007, 0.013, 0.02, 0.5, 1.0, 7.0, 70.0, 200.0, 0.003, 0.011] * 4:
        clock.sleep(step)
        t, _ = ctl.pressure()
        tick = math.floor(clock.now() / ff.REFRESH + 1e-9) * ff.REFRESH   # true measurement
        assert tick - 1e-9 <= t <= clock.now() + 1e-9
        assert t - tick <= 0.020 + 1e-9
        times.append(t)
    assert np.all(np.diff(times) >= 0)
    assert ctl._timemap.usable


def test_pressure_times_never_decrease_and_never_follow_the_reply(backend, ctl):
    prev = -math.inf
    for _ in range(50):
        t, _ = ctl.pressure()
        after = backend.clock.now()
        assert prev <= t <= after + 1e-9
        prev = t
        backend.clock.sleep(0.02)


@settings(max_examples=60, deadline=None)
@given(offset=st.floats(-1e4, 1e4), start_ms=st.integers(0, 65535),
       steps=st.lists(st.tuples(st.floats(0.001, 300.0), st.floats(0.0, 0.004)),
                      min_size=1, max_size=40))
def test_timestamp_map_property(offset, start_ms, steps):
    """Readings measured at device time d (ms, wrapping at 65536) and received latency L later:
    mapped times never decrease, are never before the measurement and never later than the
    measurement plus the largest latency seen."""
    m = DeviceTimestampMap()
    t_meas = 0.0
    prev = -math.inf
    worst = 0.0
    for gap, latency in steps:
        t_meas += gap
        ms = (start_ms + int(round(t_meas * 1000))) % 65536
        t_true = offset + (start_ms + round(t_meas * 1000)) / 1000.0
        t_call = t_true + latency
        worst = max(worst, latency)
        t = m.map(ms, t_call)
        assert t >= prev
        assert t_true - 1e-9 <= t <= t_true + worst + 1e-9
        prev = t
    assert m.usable


def test_timestamp_map_falls_back_to_the_rig_clock_when_the_timer_is_stuck():
    m = DeviceTimestampMap()
    for i in range(10):
        t = m.map(0, 10.0 + i)
    assert not m.usable and t == 19.0


def test_timestamp_map_gives_up_on_a_timer_of_another_rate_and_period():
    """Fluigent's simulated LineUP counts 4 per ms and wraps at 5120 (measured on the SDK):
    neither the per-call check (20 ms polls) nor the wrap catch that alone."""
    m = DeviceTimestampMap()
    ts = []
    for k in range(400):                       # 8 s of 20 ms polls
        t_call = 100.0 + 0.02 * k
        ts.append(m.map((80 * k) % 5120, t_call))
        if not m.usable:
            break
    assert not m.usable and k * 0.02 <= 4.0
    assert ts[-1] == 100.0 + 0.02 * k


def test_builder(backend):
    cfg = {"devices": {"pressure": {"backend": "fluigent", "channel": 0, "unit": "kPa",
                                    "limits": [0.0, 30_000.0]}}}
    rig = build_rig(cfg, clock=MonotonicClock())
    assert isinstance(rig.pressure, FluigentPressureController)
    assert backend.calls == []               # building touches no SDK
    with pytest.raises(RigConfigError, match=r"\[devices.pressure\] serial: unknown setting"):
        build_rig({"devices": {"pressure": {"backend": "fluigent", "serial": 1}}},
                  clock=MonotonicClock())
    with pytest.raises(RigConfigError, match="virtual"):
        build_rig(cfg, clock=VirtualClock())


# ---------------------------------------------------------------------- contract
class TestFluigentContract(PressureControllerContract):
    @pytest.fixture
    def clock(self, backend):
        return backend.clock

    @pytest.fixture
    def device(self, backend):
        backend.add_lineup(1001, (4,))
        dev = make(backend)
        dev.connect()
        yield dev
        dev.close()


def test_lab_2d_rig_file_builds_and_connects(backend, tmp_path):
    """drivers/rigs/lab-2d.toml with the tracking file redirected to a temporary folder."""
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "drivers" / "rigs" / "lab-2d.toml"
    backend.add_lineup(1001, (4,))
    rig = build_rig(path, overrides={"strain": {"path": str(tmp_path / "tracking.csv")}})
    assert set(rig.devices) == {"pressure", "strain"}
    infos = rig.connect()
    assert infos["pressure"].extra["limits_Pa"] == (0.0, 20_000.0)
    assert infos["strain"].extra["exists"] is False
    rig.close()
    assert sdk_calls(backend, "fgt_close") == [()]


def test_rig_clock_times_when_device_timestamps_are_off(backend):
    backend.add_lineup(1001, (4,))
    with make(backend, use_device_timestamp=False) as dev:
        before = backend.clock.now()
        t, _ = dev.pressure()
        assert before <= t <= backend.clock.now()


# ---------------------------------------------------------------------- double vs real SDK
def _observe(sdk):
    """What a client sees of the SDK for one fixed script (types, error enums, units)."""
    def kind(v):
        return (type(v).__name__, int(v)) if type(v).__name__ == "fgt_ERROR" else \
            type(v).__name__
    out = {}
    out["remove_unknown"] = int(sdk.fgt_remove_simulated_instr(LINEUP, 4242))
    assert int(sdk.fgt_create_simulated_instr(LINEUP, 4001, 0, _flow_ez_config(4001, (5, 11)))) \
        == 0
    assert int(sdk.fgt_create_simulated_instr(LINEUP, 4002, 0, _flow_ez_config(4002, (6,)))) == 0
    try:
        out["bad_range_code"] = int(sdk.fgt_create_simulated_instr(
            LINEUP, 4003, 0, _flow_ez_config(4003, (99,))))
        out["init"] = kind(sdk.fgt_init())
        out["count"] = sdk.fgt_get_pressureChannelCount(get_error=True)[1]
        err, infos = sdk.fgt_get_pressureChannelsInfo(get_error=True)
        out["info_types"] = sorted({(a, type(getattr(i, a)).__name__) for i in infos
                                    for a in ("ControllerSN", "DeviceSN", "index", "indexID",
                                              "position", "firmware")})
        out["info_int"] = [int(i) == i.indexID for i in infos]
        out["instr_type"] = [str(i.InstrType) for i in infos]
        out["ranges_mbar"] = [tuple(round(x, 3) for x in sdk.fgt_get_pressureRange(i))
                              for i in range(3)]
        out["unit_default"] = [sdk.fgt_get_pressureUnit(i) for i in range(3)]
        out["unit_set_case"] = (int(sdk.fgt_set_pressureUnit(0, "KPA")),
                                sdk.fgt_get_pressureUnit(0))
        out["range_kPa"] = [round(x, 3) for x in sdk.fgt_get_pressureRange(0)]
        out["units_refused"] = [int(sdk.fgt_set_pressureUnit(0, u)) for u in
                                ("cmHg", "torr", "furlong")]
        out["unit_kept"] = sdk.fgt_get_pressureUnit(0)
        out["session_unit"] = (int(sdk.fgt_set_sessionPressureUnit("psi")),
                               [sdk.fgt_get_pressureUnit(i) for i in range(3)])
        out["session_range_psi"] = round(sdk.fgt_get_pressureRange(0)[1], 3)
        sdk.fgt_set_sessionPressureUnit("mbar")
        out["set_ok"] = kind(sdk.fgt_set_pressure(0, 100.0))
        out["set_out_of_range"] = kind(sdk.fgt_set_pressure(0, 5000.0))
        out["limit_outside_range"] = int(sdk.fgt_set_pressureLimit(0, -10.0, 3000.0))
        out["limit_ok"] = int(sdk.fgt_set_pressureLimit(0, 0.0, 500.0))
        out["set_over_limit"] = int(sdk.fgt_set_pressure(0, 600.0))
        r = sdk.fgt_get_pressure(0, include_timestamp=True, get_error=True)
        out["get_ts"] = [kind(r[0]), type(r[1]).__name__, type(r[2]).__name__,
                         0 <= r[2] < 65536]
        out["get_plain"] = type(sdk.fgt_get_pressure(0)).__name__
        out["bad_index"] = (int(sdk.fgt_set_pressure(9, 1.0)),
                            sdk.fgt_get_pressure(9, get_error=True)[0] == 3,
                            sdk.fgt_get_pressureUnit(9, get_error=True)[1],
                            sdk.fgt_get_pressureRange(9))
        out["remove"] = int(sdk.fgt_remove_simulated_instr(LINEUP, 4002))
        wait_unplugged(sdk, 2)
        out["after_remove"] = (int(sdk.fgt_set_pressure(2, 1.0)),
                               sdk.fgt_get_pressure(2, get_error=True)[0] == 1)
        out["reinit_subset"] = (int(sdk.fgt_init([4001])), sdk.fgt_get_pressureChannelCount(),
                                round(sdk.fgt_get_pressureRange(1)[1], 3),
                                sdk.fgt_get_pressureUnit(0))
        out["close"] = int(sdk.fgt_close())
        out["enum"] = (bool(sdk.fgt_ERROR.OK), sdk.fgt_ERROR(8) == 8, str(sdk.fgt_ERROR(14)))
    finally:
        for s in (4001, 4002):
            sdk.fgt_remove_simulated_instr(LINEUP, s)
        sdk.fgt_close()
    return out


def test_the_double_agrees_with_the_real_sdk():
    real = _observe(_real_sdk())
    fake = ff.FakeFluigentSDK(time_source=VirtualClock().now)
    with ff.installed(fake) as mod:
        double = _observe(mod)
    assert double == real
