"""`softrig rig commission` (app/commission.py) on every built-in simulated rig, skipping,
stopping at the first failure with what to check, and the safe state it leaves."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.cli import main
from app.services import commission as cm
from rigs import build_rig, load_rig_config

STAGE_STEPS = ["stage-servo", "stage-reference", "stage-move", "stage-travel"]
FORCE_STEPS = ["force-noise", "force-rate", "force-drift"]
WALKS = {"sim-3d": ["identity", *STAGE_STEPS, *FORCE_STEPS],
         "sim-3d-serial": ["identity", *STAGE_STEPS, *FORCE_STEPS],
         "sim-2d": ["identity", "pressure-step"]}


def spy(rig, role, action, calls):
    """Record (role, action, connected at the time) whenever ``action`` of a device runs."""
    dev = rig.devices[role]
    real = getattr(dev, action)

    def recorded(*args, **kwargs):
        calls.append((role, action, dev.connected))
        return real(*args, **kwargs)
    setattr(dev, action, recorded)


def _read(out):
    report = json.loads((out / "commissioning.json").read_text(),
                        parse_constant=lambda c: pytest.fail(f"{c} in strict JSON"))
    return report, {s["step"]: s for s in report["steps"]}, (out / "commissioning.txt").read_text()


@pytest.mark.parametrize("rig_name", sorted(WALKS))
def test_every_builtin_simulated_rig_commissions(tmp_path, capsys, rig_name):
    out = tmp_path / "report"
    assert main(["rig", "commission", rig_name, "--out", str(out)]) == 0, \
        capsys.readouterr().err
    report, steps, text = _read(out)
    assert [s["step"] for s in report["steps"]] == WALKS[rig_name]
    assert all(s["status"] == "passed" for s in report["steps"]) and report["passed"]
    assert "result: PASSED" in text and report["safe_state_problems"] == []
    config, _ = load_rig_config(rig_name)
    identity = steps["identity"]["result"]
    assert set(identity) == set(config["devices"])             # identity of every device
    assert all(identity[role]["model"] and identity[role]["serial"] for role in identity)
    if "stage-move" in steps:
        move = steps["stage-move"]["result"]
        assert [leg["target_m"] for leg in move["legs"]] == pytest.approx([0.017, 0.0175])
        assert move["max_error_m"] <= move["tolerance_m"]
        vmax = identity["stage"]["report"]["max_velocity"]
        assert move["velocity_m_per_s"] == pytest.approx(0.1 * vmax)
        assert steps["stage-reference"]["result"]["reference_method"] == \
            config["devices"]["stage"].get("reference_method", "FRF")
        assert steps["stage-travel"]["result"]["window_used_m"] == [0.005, 0.045]
    if "force-rate" in steps:
        r = steps["force-rate"]["result"]
        # the virtual rig clock delivers each block at its last sample's time
        assert r["measured_rate_Sps"] == pytest.approx(r["requested_rate_Sps"], rel=1e-9)
        noise = steps["force-noise"]["result"]
        # 2e-4 V rms at 2 N/V plus quantisation (20 V / 2**16 / sqrt(12)) at the input
        expected = 2.0 * (2e-4 ** 2 + (20 / 2**16) ** 2 / 12) ** 0.5
        assert noise["noise_rms_N"] == pytest.approx(expected, rel=0.15)
        assert abs(steps["force-drift"]["result"]["drift_over_window_N"]) < 3 * expected
    if "pressure-step" in steps:
        p = steps["pressure-step"]["result"]
        assert 0 < p["rise"]["response_time_90_s"] < 5.0
        assert 0 < p["vent"]["response_time_90_s"] < 5.0
        assert abs(p["vent"]["pressure_Pa"]) <= 0.1 * p["step_Pa"]


def test_steps_can_be_skipped(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["rig", "commission", "sim-3d", "--out", str(out), "--skip", "identity",
                 "stage-move", "force-drift"]) == 0, capsys.readouterr().err
    _, steps, text = _read(out)
    assert {k for k, s in steps.items() if s["status"] == "skipped"} == \
        {"identity", "stage-move", "force-drift"}
    assert steps["force-rate"]["status"] == "passed" and "[skipped] stage-move" in text
    assert main(["rig", "commission", "sim-3d", "--out", str(tmp_path / "x"), "--skip",
                 "stage-dance"]) == 2
    assert "unknown step(s) stage-dance" in capsys.readouterr().err


def test_the_first_failure_stops_the_walk_with_what_to_check():
    rig = build_rig("sim-3d", overrides={"stage": {"noise": 1e-5}})
    calls = []
    spy(rig, "stage", "stop", calls)
    report = cm.commission(rig, cm.Settings(position_tolerance=1e-9), say=lambda _: None)
    steps = {s["step"]: s for s in report["steps"]}
    assert steps["stage-move"]["status"] == "failed" and not report["passed"]
    assert "position error" in steps["stage-move"]["error"]
    assert "servo tuning" in steps["stage-move"]["check"]
    assert [steps[s]["status"] for s in ["stage-travel", *FORCE_STEPS]] == ["not run"] * 4
    assert not rig.stage.connected and not rig.force.connected   # closed in the end
    # the safe state stopped the stage while it was still connected, then the rig closed
    assert ("stage", "stop", True) in calls
    text = cm.report_text(report)
    assert "result: FAILED" in text and "check:   servo tuning" in text


def test_a_pressure_that_does_not_follow_fails_and_is_vented():
    rig = build_rig("sim-2d", overrides={"pressure": {"response_tau": 100.0}})
    report = cm.commission(rig, cm.Settings(pressure_timeout=1.0), say=lambda _: None)
    step = {s["step"]: s for s in report["steps"]}["pressure-step"]
    assert step["status"] == "failed" and "1 s after the step" in step["error"]
    assert "tubing" in step["check"]
    assert rig.pressure.setpoint == 0.0                       # the safe state vented it


def test_a_lab_rig_without_its_hardware_stops_at_identity(tmp_path, capsys):
    out = tmp_path / "lab"
    rc = main(["rig", "commission", "drivers/rigs/lab-3d.toml", "--out", str(out)])
    assert rc == 1
    report, steps, _ = _read(out)
    assert steps["identity"]["status"] == "failed" and "rig check" in steps["identity"]["check"]
    assert all(s["status"] == "not run" for s in report["steps"][1:])


def test_lab_2d_commissions_against_fluigents_real_sdk(tmp_path):
    """The lab rig file itself, with Fluigent's real SDK and a simulated LineUP (Flow EZ
    1000 mbar) in place of the hardware; the tracking file is redirected to a temporary one."""
    from drivers import fluigent
    from tests import fluigent_sdk as fs
    try:
        sdk = fs.import_real_sdk()
    except LookupError as exc:
        pytest.skip(str(exc))
    sdk.fgt_close()
    assert int(sdk.fgt_create_simulated_instr(4, 1001, 0, [1, 10010, 0, 4] + [0] * 6)) == 0
    try:
        rig = build_rig("drivers/rigs/lab-2d.toml",
                        overrides={"strain": {"path": str(tmp_path / "tracking.csv")}})
        report = cm.commission(rig, cm.Settings(pressure_step=2000.0), say=lambda _: None)
    finally:
        fluigent.SESSION.shutdown()
        sdk.fgt_remove_simulated_instr(4, 1001)
        sdk.fgt_close()
    steps = {s["step"]: s for s in report["steps"]}
    assert report["passed"], report["steps"]
    ident = steps["identity"]["result"]["pressure"]
    assert ident["serial"] == "10010" and ident["extra"]["controller_serial"] == 1001
    assert ident["extra"]["range_Pa"] == pytest.approx([0.0, 100_000.0])
    p = steps["pressure-step"]["result"]
    assert p["target_Pa"] == 2000.0 and abs(p["rise"]["pressure_Pa"] - 2000.0) <= 200.0
    assert abs(p["vent"]["pressure_Pa"]) <= 200.0


def test_lab_3d_commissions_through_the_real_drivers():
    """The lab rig file itself: the real C-863 driver on the C-863 emulator's pty (wall time)
    and the real NI driver on nidaqmx with the fake C layer. The measured sample rate is left
    out here (wall-clock jitter on a loaded machine; checked on the virtual clock above)."""
    from drivers.clock import MonotonicClock
    from sim_hardware.c863_emulator import C863Emulator
    from tests import nidaqmx_fake as nf

    emulator = C863Emulator(MonotonicClock(), travel=(0.0, 50.0), initial_position=17.5,
                            reference_position=17.5)
    emulator.start()
    fake = nf.FakeDAQmx(speed=1.0)
    try:
        with fake.installed():
            rig = build_rig("drivers/rigs/lab-3d.toml", overrides={"stage": {"port":
                                                                             emulator.port}})
            report = cm.commission(rig, cm.Settings(noise_time=0.2, drift_time=0.3,
                                                    reference_timeout=30.0),
                                   skip={"force-rate"}, say=lambda _: None)
    finally:
        emulator.stop()
    steps = {s["step"]: s for s in report["steps"]}
    assert report["passed"], report["steps"]
    assert steps["identity"]["result"]["stage"]["model"].startswith("C-863")
    assert steps["identity"]["result"]["force"]["model"] == "USB-6211"
    assert steps["stage-reference"]["result"]["reference_method"] == "FRF"
    assert steps["stage-move"]["result"]["max_error_m"] <= 20e-6
    assert steps["stage-travel"]["result"]["window_used_m"] == [0.005, 0.045]
    assert fake.tasks == {}                                      # the task was released


def test_the_c863_records_the_small_move_following_error_and_settling():
    """sim-3d-serial: the C-863 (emulated, 20 Hz servo) records each leg of the small move at
    its own rate; the report's following error is the closed-loop lag of a critically damped
    servo accelerating at A for T = v/A, A/ω²·(1 − (1 + ωT)·e^(−ωT)) (quantised by the
    0.1 µm POS? resolution), and its settling time is when the emulated stage stays within
    the window."""
    rig = build_rig("sim-3d-serial")
    model = rig.stage.emulator.model
    settings = cm.Settings(settle_window=1e-6)
    report = cm.commission(rig, settings, skip=set(FORCE_STEPS), say=lambda _: None)
    move = {s["step"]: s for s in report["steps"]}["stage-move"]
    assert move["status"] == "passed", move
    result = move["result"]
    assert result["recorded"] == "by the controller's data recorder"
    v = result["velocity_m_per_s"] * 1e3                 # mm/s
    accel = 50.0                                         # mm/s² (rig file: 0.05 m/s²)
    omega, duration = 2 * math.pi * 20.0, v / accel
    lag = accel / omega ** 2 * (1 - (1 + omega * duration) * math.exp(-omega * duration))
    for leg in result["legs"]:
        assert leg["following_error_max_m"] == pytest.approx(lag * 1e-3, abs=0.11e-6)
        assert leg["recorded_points"] == 1024 and leg["sample_time_s"] == pytest.approx(1e-3)
        assert 0 < leg["settling_time_s"] < 0.2
    # the last leg against the emulator's stage: first time it stays within the window
    last = result["legs"][-1]
    t_end = model.recorder.t0 + last["profile_end_s"]
    goal = last["target_m"] * 1e3
    dt = last["sample_time_s"]
    times = t_end + dt * np.arange(0, 200)
    inside = np.array([abs(model.physical_position(t) - goal) <= 1e-3 for t in times])
    first = int(np.flatnonzero(~inside)[-1]) + 1
    assert last["settling_time_s"] == pytest.approx(first * dt, abs=1.01 * dt)
    assert result["settling_time_s"] == max(leg["settling_time_s"] for leg in result["legs"])


def test_a_long_reading_says_how_far_it_is(tmp_path, capsys):
    """A 30 s noise reading (real time on a real rig) says how far it is every 5 s of
    samples — 5, 10, ..., 25 of 30 s — so the command never goes silent; a 2 s one says
    nothing extra."""
    assert main(["rig", "commission", "sim-3d", "--out", str(tmp_path / "r"), "--skip",
                 "stage-move", "force-drift", "--noise-time", "30"]) == 0
    out = [ln.strip() for ln in capsys.readouterr().out.splitlines()]
    noise_step = out[out.index("stage-travel: passed") + 1:out.index("force-noise: passed")]
    assert noise_step == [f"reading the force: {s} / 30 s" for s in (5, 10, 15, 20, 25, 30)]
    short = tmp_path / "s"                       # (30 of the 30 s and one block read first)
    assert main(["rig", "commission", "sim-3d", "--out", str(short), "--skip", "stage-move",
                 "force-drift", "force-rate"]) == 0
    assert "reading the force" not in capsys.readouterr().out


def test_acquisition_progress_counts_samples_not_time():
    from app.services.progress import AcquisitionProgress

    said: list[str] = []
    p = AcquisitionProgress("averaging", total=1200, rate=100.0, say=said.append)
    for _ in range(12):
        p.advance(100)                                     # 1 s of samples at a time
    assert said == ["    averaging: 5 / 12 s", "    averaging: 10 / 12 s"]
    said.clear()
    AcquisitionProgress("short", total=400, rate=100.0, say=said.append).advance(400)
    assert said == []
    p = AcquisitionProgress("jump", total=10_000, rate=100.0, say=said.append)
    p.advance(1700)                                        # one big block: one line
    assert said == ["    jump: 17 / 100 s"]
