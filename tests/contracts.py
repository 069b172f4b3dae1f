"""Contract test suites for the device interfaces; every back-end must pass them.

Use by subclassing in a back-end's test module and providing two fixtures:

    class TestSimStage(StageContract):
        @pytest.fixture
        def device(self):            # a connected device (yield it, close afterwards)
            ...
        @pytest.fixture
        def clock(self):             # the clock the device runs on
            ...

The suites check behaviour any user of the interface relies on; they never look inside.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.errors import DeviceError, LimitExceeded, NotReady
from drivers.interfaces import DeviceInfo


class StageContract:
    """Behaviour of any ``Stage`` (device fixture: connected; referenced or referenceable)."""

    def _ready(self, device):
        if not device.referenced:
            device.reference(timeout=120.0)
        return device

    def test_connected_and_identity(self, device):
        assert device.connected
        lo, hi = device.travel_limits
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
        assert device.max_velocity > 0

    def test_move_reaches_target(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        target = lo + 0.25 * (hi - lo)
        stage.set_velocity(min(stage.max_velocity, 2e-3))
        stage.move_to(target)
        stage.wait_until_still(clock, timeout=(hi - lo) / 1e-3 + 10)
        assert stage.position() == pytest.approx(target, abs=2e-6)
        assert not stage.is_moving()

    def test_constant_velocity_ramp(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        start = lo + 0.1 * (hi - lo)
        v = min(stage.max_velocity, 1e-3)
        stage.set_velocity(stage.max_velocity)
        stage.move_to(start)
        stage.wait_until_still(clock, timeout=600)
        stage.set_velocity(v)
        stage.move_to(start + 2e-3)
        clock.sleep(1.0)
        p1, t1 = stage.position(), clock.now()
        clock.sleep(0.5)
        p2, t2 = stage.position(), clock.now()
        assert stage.is_moving()
        assert (p2 - p1) / (t2 - t1) == pytest.approx(v, rel=0.05)

    def test_move_beyond_limits_refused(self, device):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        with pytest.raises(LimitExceeded):
            stage.move_to(hi + 1e-3)
        with pytest.raises(LimitExceeded):
            stage.move_to(lo - 1e-3)

    def test_velocity_beyond_max_refused(self, device):
        with pytest.raises(LimitExceeded):
            device.set_velocity(device.max_velocity * 2)
        with pytest.raises((LimitExceeded, ValueError)):
            device.set_velocity(-1e-3)
        with pytest.raises((LimitExceeded, ValueError)):
            device.set_velocity(float("nan"))

    def test_stop_ends_motion_without_raising(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        stage.set_velocity(min(stage.max_velocity, 1e-3))
        stage.move_to(hi - 0.05 * (hi - lo))
        clock.sleep(0.2)
        stage.stop()
        clock.sleep(0.05)
        assert not stage.is_moving()
        p = stage.position()
        clock.sleep(0.5)
        assert stage.position() == pytest.approx(p, abs=2e-6)

    def test_halt_ends_motion_without_raising(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        stage.set_velocity(min(stage.max_velocity, 1e-3))
        stage.move_to(lo + 0.05 * (hi - lo))
        clock.sleep(0.2)
        stage.halt()
        stage.wait_until_still(clock, timeout=10)
        assert not stage.is_moving()

    def test_close_is_idempotent(self, device):
        device.close()
        device.close()
        assert not device.connected

    def test_check_value_refuses_without_moving(self, device):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        before = stage.position()
        for bad in (hi + 1e-3, lo - 1e-3, float("nan")):
            with pytest.raises(LimitExceeded):
                stage.check_value(bad)
        stage.check_value(0.5 * (lo + hi))
        assert not stage.is_moving()
        assert stage.position() == pytest.approx(before, abs=2e-6)

    def test_make_safe_stops_retracts_and_reads_back(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        home = lo + 0.2 * (hi - lo)
        stage.set_velocity(min(stage.max_velocity, 1e-3))
        stage.move_to(lo + 0.3 * (hi - lo))
        clock.sleep(0.2)                                    # moving when the stop comes
        outcome = stage.make_safe(clock, retract_to=home)
        assert outcome.completed and outcome.error == "", outcome
        assert outcome.actions[0] in ("stop", "halt") and "retract" in outcome.actions[-1]
        assert outcome.readback["moving"] is False and outcome.readback["retracted"] is True
        assert outcome.readback["position"] == pytest.approx(home, abs=5e-6)
        assert stage.position() == pytest.approx(home, abs=5e-6)

    def test_make_safe_immediate_stops_in_place(self, device, clock):
        stage = self._ready(device)
        lo, hi = stage.travel_limits
        stage.set_velocity(min(stage.max_velocity, 1e-3))
        stage.move_to(hi - 0.05 * (hi - lo))
        clock.sleep(0.2)
        outcome = stage.make_safe(clock, immediate=True, retract_to=lo)
        assert outcome.completed and outcome.readback["moving"] is False
        assert outcome.readback["retracted"] is False and "retract" not in outcome.actions


class ForceSensorContract:
    """Behaviour of any ``ForceSensor`` (device fixture: connected, stopped, unloaded)."""

    rate = 1000.0
    block = 100

    def test_blocks_are_hardware_timed(self, device):
        device.configure(rate=self.rate, block_size=self.block, v_range=10.0,
                         calibration=2.0, offset=0.0)
        device.start()
        try:
            b1 = device.read()
            b2 = device.read()
        finally:
            device.stop()
        assert len(b1) == self.block and len(b2) == self.block
        t = np.concatenate([b1.t, b2.t])
        np.testing.assert_allclose(np.diff(t), 1.0 / self.rate, rtol=1e-9)
        np.testing.assert_allclose(b1.values, 2.0 * b1.raw, rtol=1e-12, atol=1e-12)
        assert np.all(np.isfinite(b1.raw)) and np.all(np.abs(b1.raw) <= 10.0 + 1e-9)

    def test_several_blocks_at_once_continue_the_timeline(self, device):
        """``read(blocks=3)`` is the next three blocks as one: contiguous sample times, then
        a single block again."""
        device.configure(rate=self.rate, block_size=self.block, v_range=10.0,
                         calibration=2.0, offset=0.0)
        device.start()
        try:
            first = device.read()
            three = device.read(blocks=3)
            after = device.read()
        finally:
            device.stop()
        assert (len(first), len(three), len(after)) == (self.block, 3 * self.block, self.block)
        t = np.concatenate([first.t, three.t, after.t])
        np.testing.assert_allclose(np.diff(t), 1.0 / self.rate, rtol=1e-9)
        np.testing.assert_allclose(three.values, 2.0 * three.raw, rtol=1e-12, atol=1e-12)

    def test_tare_zeroes_unloaded_force(self, device):
        device.configure(rate=self.rate, block_size=self.block, v_range=10.0,
                         calibration=5.0, offset=0.0)
        offset = device.tare(duration=0.2)
        assert device.offset == pytest.approx(offset)
        device.start()
        try:
            block = device.read()
        finally:
            device.stop()
        np.testing.assert_allclose(block.values, 5.0 * (block.raw - offset), rtol=1e-12)
        assert abs(float(np.mean(block.values))) < 0.05 * 5.0

    def test_bad_configuration_refused(self, device):
        for bad in (dict(rate=-1.0, block_size=10), dict(rate=float("nan"), block_size=10),
                    dict(rate=1000.0, block_size=0)):
            with pytest.raises((ValueError, LimitExceeded)):
                device.configure(**bad)

    def test_make_safe_stops_acquisition(self, device):
        device.configure(rate=self.rate, block_size=self.block)
        device.start()
        device.read()
        outcome = device.make_safe(None)
        assert outcome.completed and outcome.actions == ("stop acquisition",)
        device.start()                      # stopped: it can be started again
        assert len(device.read()) == self.block
        device.stop()

    def test_stop_twice_and_close(self, device):
        device.configure(rate=self.rate, block_size=self.block)
        device.start()
        device.read()
        device.stop()
        device.stop()
        device.close()
        device.close()
        assert not device.connected


class PressureControllerContract:
    """Behaviour of any ``PressureController`` (device fixture: connected)."""

    def test_range_and_limits(self, device):
        lo, hi = device.pressure_range
        llo, lhi = device.limits
        assert lo <= llo < lhi <= hi

    def test_setpoint_is_reached(self, device, clock):
        lo, hi = device.limits
        target = 0.5 * hi
        device.set_pressure(target)
        assert device.setpoint == pytest.approx(target)
        clock.sleep(1.5)
        t, p = device.pressure()
        assert math.isfinite(t)
        assert p == pytest.approx(target, abs=0.02 * (hi - lo))

    def test_outside_limits_refused_and_old_setpoint_kept(self, device):
        lo, hi = device.limits
        device.set_pressure(0.25 * hi)
        with pytest.raises(LimitExceeded):
            device.set_pressure(hi * 1.5 + 1.0)
        with pytest.raises((LimitExceeded, ValueError)):
            device.set_pressure(float("nan"))
        assert device.setpoint == pytest.approx(0.25 * hi)

    def test_vent_brings_pressure_down(self, device, clock):
        lo, hi = device.limits
        device.set_pressure(0.5 * hi)
        clock.sleep(1.0)
        device.vent()
        clock.sleep(1.5)
        assert device.setpoint == 0.0
        assert abs(device.pressure()[1]) < 0.02 * (hi - lo)

    def test_close_is_idempotent(self, device):
        device.close()
        device.close()
        assert not device.connected

    def test_check_value_refuses_without_sending(self, device):
        lo, hi = device.limits
        device.set_pressure(0.25 * hi)
        for bad in (hi * 1.5 + 1.0, float("nan")):
            with pytest.raises(LimitExceeded):
                device.check_value(bad)
        device.check_value(0.5 * hi)
        assert device.setpoint == pytest.approx(0.25 * hi)

    def test_make_safe_vents_and_reads_back(self, device, clock):
        lo, hi = device.limits
        device.set_pressure(0.5 * hi)
        clock.sleep(1.0)
        outcome = device.make_safe(clock)
        assert outcome.completed and outcome.error == "", outcome
        assert outcome.readback["setpoint"] == 0.0
        assert abs(outcome.readback["pressure"]) <= 0.01 * (device.pressure_range[1]
                                                            - device.pressure_range[0])


class StrainSensorContract:
    """Behaviour of any ``StrainSensor``. Fixtures: ``device`` (connected, stopped, the packing
    at rest), ``clock``, and ``more_frames(n)``, which makes ``n`` more frames available to read
    (a no-op for a source that produces frames as its clock runs)."""

    def _blocks(self, device, more_frames, n_reads, frames_each=5):
        device.start()
        try:
            out = []
            for _ in range(n_reads):
                more_frames(frames_each)
                out.append(device.read(timeout=5.0))
            return out
        finally:
            device.stop()

    def test_identity_and_rate(self, device):
        assert device.connected
        assert math.isfinite(device.rate) and device.rate > 0

    def test_read_before_start_refused(self, device):
        with pytest.raises(NotReady):
            device.read(timeout=0.1)

    def test_frames_are_timed_and_increase_across_reads(self, device, more_frames):
        blocks = self._blocks(device, more_frames, 3)
        for b in blocks:
            assert len(b) >= 1 and len(b.values) == len(b.t) == len(b.raw)
            assert np.all(np.isfinite(b.values)) and np.all(np.isfinite(b.t))
        t = np.concatenate([b.t for b in blocks])
        assert np.all(np.diff(t) > 0)
        assert np.median(np.diff(t)) == pytest.approx(1.0 / device.rate, rel=1e-3)

    def test_packing_at_rest_reads_zero_strain(self, device, more_frames):
        values = np.concatenate([b.values for b in self._blocks(device, more_frames, 2)])
        assert np.max(np.abs(values)) < 1e-3

    def test_stop_restart_and_close(self, device, more_frames):
        self._blocks(device, more_frames, 1)
        device.stop()                              # a second stop is harmless
        with pytest.raises(NotReady):
            device.read(timeout=0.1)
        assert len(self._blocks(device, more_frames, 1)[0]) >= 1
        device.close()
        device.close()
        assert not device.connected


def assert_device_error(exc: BaseException, cls: type[DeviceError]) -> None:
    """Shared check that a fault surfaced as the documented exception type."""
    assert isinstance(exc, cls), f"expected {cls.__name__}, got {type(exc).__name__}: {exc}"


__all__ = ["StageContract", "ForceSensorContract", "PressureControllerContract",
           "StrainSensorContract", "assert_device_error", "DeviceInfo"]
