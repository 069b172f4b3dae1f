"""Simulated rigs: contract suites, physics against the model, virtual time, faults, seeds."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import models
from drivers.errors import (
    BufferOverflow,
    ConnectionLost,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
    ReplyError,
)
from rigs import RigConfigError, build_rig
from tests.contracts import (
    ForceSensorContract,
    PressureControllerContract,
    StageContract,
    StrainSensorContract,
)


def _rig(name="sim-3d", seed=0):
    rig = build_rig(name, seed=seed)
    rig.connect()
    return rig


class _SimDevice:
    """Fixtures for a contract suite: ``device`` is the ``role`` device of a connected
    built-in rig ``rig_name``, ``clock`` its rig clock."""

    rig_name = "sim-3d"
    role = ""

    @pytest.fixture
    def rig(self):
        rig = _rig(self.rig_name)
        yield rig
        rig.close()

    @pytest.fixture
    def device(self, rig):
        return rig.devices[self.role]

    @pytest.fixture
    def clock(self, rig):
        return rig.clock


class TestSimStage(_SimDevice, StageContract):
    role = "stage"


class TestSimForceSensor(_SimDevice, ForceSensorContract):
    role = "force"


class TestSimPressure(_SimDevice, PressureControllerContract):
    rig_name, role = "sim-2d", "pressure"


class TestSimStrainSensor(_SimDevice, StrainSensorContract):
    rig_name, role = "sim-2d", "strain"

    @pytest.fixture
    def more_frames(self):
        return lambda n: None          # frames come as the rig clock runs


def _drive_p1_like(rig, rate=1000.0, depth=2.645e-3, ramp=1000.0, hold=1000.0):
    """Move in at constant velocity, hold, retract; return (t, F, true u)."""
    stage, force, clock = rig.stage, rig.force, rig.clock
    stage.keep_history = True            # the true path of the whole run is asked for below
    stage.reference()
    force.configure(rate=rate, block_size=int(rate // 10), calibration=2.0)
    force.tare(0.5)
    force.start()
    contact = rig.config["sim"]["contact_position"]
    start = stage.position()
    stage.set_velocity(depth / ramp)
    stage.move_to(contact + depth)
    t_back = clock.now() + (contact - start) / (depth / ramp) + ramp + hold
    ts, fs = [], []
    back = False
    t_end = t_back + (contact + depth - start) / (depth / ramp) + 10
    while clock.now() < t_end:
        block = force.read()
        ts.append(block.t)
        fs.append(block.values)
        if not back and clock.now() >= t_back:
            stage.move_to(start)
            back = True
    t = np.concatenate(ts)
    return t, np.concatenate(fs), stage.true_positions(t) - contact


def test_sim_3d_reproduces_sdves_within_noise_budget():
    rig = _rig(seed=3)
    t, F, u = _drive_p1_like(rig, rate=200.0)
    params = models.preset(rig.config["sim"]["params"])
    expected = models.sdves_force(t, u, params, u_before=0.0)
    force = rig.force
    # budget: 6 σ of the noise + 1 LSB of quantisation, in N, plus the filter lag
    lsb = 2 * force.v_range / 65536
    budget = force.calibration * (6 * force._noise + lsb) + 1e-3 * np.max(np.abs(np.diff(expected)))
    assert np.max(np.abs(F - expected)) < budget
    assert np.max(expected) > 50 * budget  # the check is not trivial
    before = u < 0
    assert before.sum() > 100
    assert np.max(np.abs(F[before])) < budget  # no force before contact


@pytest.mark.slow
def test_virtual_time_3000s_at_1khz_delivers_every_block():
    """3·10^6 samples of a Protocol-1-like run in virtual time (its speed is benchmarked by
    benchmarks/bench_sim.py)."""
    rig = _rig()
    t, F, u = _drive_p1_like(rig, rate=1000.0)
    assert t[-1] - t[0] > 3000
    assert len(t) > 3_000_000


def test_simulated_run_is_reproducible_to_the_bit():
    a = _drive_p1_like(_rig(seed=7), rate=100.0, ramp=50, hold=20)
    b = _drive_p1_like(_rig(seed=7), rate=100.0, ramp=50, hold=20)
    c = _drive_p1_like(_rig(seed=8), rate=100.0, ramp=50, hold=20)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[1], c[1])


def test_stage_errors_like_the_controller():
    rig = _rig()
    stage = rig.stage
    with pytest.raises(NotReady) as exc:
        stage.move_to(0.02)
    assert exc.value.code == 5
    stage.reference()
    with pytest.raises(LimitExceeded) as exc:
        stage.move_to(0.06)
    assert exc.value.code == 7
    with pytest.raises(LimitExceeded) as exc:
        stage.set_velocity(1.0)
    assert exc.value.code == 8


def test_force_buffer_overflows_when_nobody_reads():
    rig = _rig()
    force = rig.force
    force.configure(rate=1000.0, block_size=100)
    force.start()
    force.read()
    rig.clock.sleep(60.0)
    with pytest.raises(BufferOverflow):
        force.read()


@pytest.mark.parametrize("kind,exc", [("disconnect", ConnectionLost), ("timeout", DeviceTimeout),
                                      ("garbled", ReplyError), ("stale", ReplyError),
                                      ("overflow", BufferOverflow)])
def test_injected_sensor_faults_surface_as_documented(kind, exc):
    rig = _rig()
    force = rig.force
    force.start()
    force.read()
    force.faults.inject(kind, at=rig.clock.now() + 1.0)
    with pytest.raises(exc):
        for _ in range(100):
            force.read()


@pytest.mark.parametrize("kind,exc", [("disconnect", ConnectionLost), ("timeout", DeviceTimeout),
                                      ("garbled", ReplyError)])
def test_injected_stage_and_pressure_faults(kind, exc):
    rig = _rig()
    rig.stage.faults.inject(kind)
    with pytest.raises(exc):
        rig.stage.position()
    rig2 = _rig("sim-2d")
    rig2.pressure.faults.inject(kind)
    with pytest.raises(exc):
        rig2.pressure.set_pressure(1000.0)
    rig2.strain.start()
    rig2.strain.faults.inject(kind)
    with pytest.raises(exc):
        rig2.strain.read()


def test_disconnect_persists_until_cleared():
    rig = _rig()
    rig.stage.faults.inject("disconnect")
    for _ in range(3):
        with pytest.raises(ConnectionLost):
            rig.stage.position()
    rig.stage.faults.clear()
    rig.stage.position()


def _step_strain(rig, pressure=10e3, hold=180.0):
    pc, cam, clock = rig.pressure, rig.strain, rig.clock
    cam.start()
    pc.set_pressure(pressure)
    t, e = [], []
    while clock.now() < hold:
        b = cam.read()
        t.append(b.t)
        e.append(b.values)
    pc.set_pressure(0.0)
    while clock.now() < 2 * hold:
        b = cam.read()
        t.append(b.t)
        e.append(b.values)
    return np.concatenate(t), np.concatenate(e)


def test_sim_2d_strain_of_a_few_percent_at_10kPa_with_creep_and_recovery():
    rig = _rig("sim-2d")
    t, e = _step_strain(rig)
    assert np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t), 0.1)
    loaded = e[(t > 170) & (t < 180)].mean()
    assert 0.02 < loaded < 0.06
    early = e[(t > 1.0) & (t < 2.0)].mean()
    assert early < loaded  # creep
    packing = rig.context.shared["truth"].packing
    elastic = (10e3 * packing.effective_area / packing.params.k) ** (1 / packing.params.a)
    assert loaded == pytest.approx(-np.log1p(-elastic / packing.length), rel=0.02)
    assert e[-10:].mean() < 0.1 * loaded  # recovery


def test_pressure_first_order_response():
    rig = _rig("sim-2d")
    pc, clock = rig.pressure, rig.clock
    pc.set_pressure(10e3)
    clock.sleep(0.15 + 0.02)
    _, p = pc.pressure()
    assert p == pytest.approx(10e3 * (1 - np.exp(-1)), rel=0.05)
    clock.sleep(2.0)
    assert pc.pressure()[1] == pytest.approx(10e3, abs=20)


def test_rig_builds_only_named_devices_and_imports_no_vendor_library():
    code = ("import sys; from rigs import build_rig; r = build_rig('sim-3d'); "
            "print(sorted(r.devices)); "
            "print(any(m.startswith(('nidaqmx', 'Fluigent', 'serial')) for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["['force',", "'stage']", "False"]


@pytest.mark.parametrize("alpha", [1.0, 0.999999, 0.63, 0.05, 1e-3, 1e-6])
def test_load_cell_filter_scan_is_the_recurrence(alpha):
    """On noise, for fast and very slow filters: the doubling scan of a long block equals
    the recurrence y_k = y_{k-1} + α(x_k − y_{k-1}) run sample by sample."""
    from sim_hardware.load_cell import _lowpass

    x = np.random.default_rng(5).standard_normal(5000) + 3.0
    expected, prev = np.empty_like(x), -2.0
    for k, xk in enumerate(x):
        prev += alpha * (xk - prev)
        expected[k] = prev
    np.testing.assert_allclose(_lowpass(x, alpha, -2.0), expected, rtol=0, atol=1e-12)


def test_a_simulated_load_cell_does_not_import_scipy_signal():
    """scipy.signal's import takes about 1.5 s: the rig process of the GUI and every CLI run
    on a simulated rig would pay it before their first reading."""
    code = ("import sys; from rigs import build_rig; r = build_rig('sim-3d'); r.connect(); "
            "f = r.force; f.start(); b = f.read(); f.stop(); "
            "print(len(b.values), 'scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert int(out[0]) > 32 and out[1] == "False"       # a block long enough for the scan


def test_rig_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[devices.stage]\nbackend = "warp"\n')
    with pytest.raises(RigConfigError, match=r"devices.stage.*warp"):
        build_rig(bad)
    bad.write_text('[devices.laser]\nbackend = "sim"\n')
    with pytest.raises(RigConfigError, match="laser"):
        build_rig(bad)
    with pytest.raises(RigConfigError, match="not found"):
        build_rig(tmp_path / "missing.toml")


@pytest.mark.parametrize("n", [1, 5, 32, 33, 400])
def test_load_cell_filter_is_the_first_order_step_response_for_any_block(n):
    """The simulated cell's low-pass y_k = y_{k-1} + α(x_k − y_{k-1}): a step from y0 to x
    is x + (y0 − x)(1 − α)^(k+1) exactly, by the loop (small blocks) and by the doubling
    scan (long ones) alike."""
    from sim_hardware.load_cell import _lowpass

    alpha, y0, x = 0.37, -2.0, 3.0
    y = _lowpass(np.full(n, x), alpha, y0)
    k = np.arange(n)
    np.testing.assert_allclose(y, x + (y0 - x) * (1 - alpha) ** (k + 1), rtol=0, atol=1e-14)
    # continuing a block from its last value is the same as filtering in one go
    whole = _lowpass(np.sin(np.arange(2 * n)), alpha, y0)
    first = _lowpass(np.sin(np.arange(n)), alpha, y0)
    second = _lowpass(np.sin(np.arange(n, 2 * n)), alpha, float(first[-1]))
    np.testing.assert_allclose(np.concatenate([first, second]), whole, rtol=0, atol=1e-14)


@pytest.mark.parametrize("times", [
    np.linspace(3.0, 3.09, 10),                 # one piece (the fast path)
    np.linspace(0.0, 12.0, 500),                # every piece, longer than a list scan
    np.array([9.0, 0.05, 4.0, 0.3, 11.0]),      # several pieces, unordered
    np.array([-5.0, -4.0]),                      # before the first motion (-inf piece)
    np.array([-1.0, 0.01]),                      # the -inf piece and the first ramp
    np.array([[2.0, 2.5], [3.0, 3.5]]),          # 2-d, one piece
    np.array([2.0, np.nan, 3.0]),                # a NaN among times of one piece
])
def test_trajectory_positions_equal_the_state_at_each_time(times):
    """positions() of a block is state() at each of its times to the bit, whether the block
    lies in one piece (scalar path) or spans several (per-time lookup); NaN at a NaN time."""
    from sim_hardware.motion import Trajectory

    for start in (-np.inf, 1.0):   # a trajectory starting at rest forever, or at t = 1 s
        tr = Trajectory(0.02, t0=start)
        tr.move(0.0, 0.021, 2e-4, 0.05)
        tr.move(6.0, 0.0195, 1e-3, 0.05)
        expected = np.array([tr.state(t)[0] if t == t else np.nan
                             for t in times.ravel()]).reshape(times.shape)
        np.testing.assert_array_equal(tr.positions(times), expected)


def test_every_rig_role_is_a_property_of_the_rig():
    """rig.<role> for each of drivers.rig.ROLES, AttributeError naming it when missing."""
    from drivers.rig import ROLES

    rig = _rig("sim-2d")
    for role in ROLES:
        if role in rig.devices:
            assert getattr(rig, role) is rig.devices[role]
        else:
            with pytest.raises(AttributeError, match=f"no {role} device"):
                getattr(rig, role)


@pytest.mark.parametrize("kind, devices, role", [
    ("2d", {"stage": {"backend": "sim"}, "force": {"backend": "sim"}}, "force"),
    ("3d", {"pressure": {"backend": "sim"}, "strain": {"backend": "sim"}}, "strain"),
])
def test_a_simulated_sensor_refuses_a_packing_of_the_other_kind(kind, devices, role):
    """A load cell under a stage reads the force of a plate-compressed packing, a strain
    camera the strain of a pressure-driven one: the wrong [sim] kind is refused when the rig
    is built, naming the device and the setting (it used to fail at the first reading with
    an AttributeError)."""
    config = {"name": "mixed", "clock": {"type": "virtual"}, "sim": {"kind": kind},
              "devices": devices}
    with pytest.raises(RigConfigError, match=rf"{role}:.*\[sim\] kind"):
        build_rig(config)
