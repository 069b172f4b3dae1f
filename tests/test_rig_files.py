"""Rig files: one schema check of every table before anything connects, explicit [limits],
the registry both device packages declare into, the simulated twin."""
from __future__ import annotations

import inspect
import math
import re
from pathlib import Path

import pytest

import protocols
from drivers.limits import SafetyLimits
from protocols.engine import Runner, RunOptions
from protocols.engine.limits import (
    PreflightError,
    plan_travel_problem,
    preflight,
    preflight_devices,
)
from rigs import (
    BUILTIN_RIGS,
    RigConfigError,
    build_rig,
    builtin_rig_path,
    load_rig_config,
    read_rig_file,
    registry,
    twin_config,
    twin_factory,
)
from rigs.schema import check_config, device_settings

REPO = Path(__file__).resolve().parents[1]
LAB_3D = REPO / "drivers" / "rigs" / "lab-3d.toml"
LAB_2D = REPO / "drivers" / "rigs" / "lab-2d.toml"
SIM_3D = builtin_rig_path("sim-3d")


def _line_of(text: str, needle: str) -> int:
    """1-based line of the first line containing ``needle`` (independent of the reader)."""
    for n, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return n
    raise AssertionError(needle)


def _mutated(tmp_path, source: Path, old: str, new: str) -> tuple[Path, str]:
    text = source.read_text()
    assert old in text, old
    text = text.replace(old, new, 1)
    path = tmp_path / source.name
    path.write_text(text)
    return path, text


# (file, text to replace, replacement, line marker, expected message) — each is one bad input
BAD_EDITS = [
    (SIM_3D, "max_force = 15.0", "max_froce = 50.0", "max_froce",
     r"\[limits\] max_froce: unknown key; did you mean `max_force`\?"),
    (SIM_3D, "start_position = 0.0175     # m: plate", "start_positon = 0.0175 #", "start_positon",
     r"\[experiment\] start_positon: unknown key; did you mean `start_position`\?"),
    (SIM_3D, "calibration = 2.0", "calibraton = 2.0", "calibraton",
     r"\[devices.force\] calibraton: unknown setting for back-end sim; did you mean "
     r"`calibration`\?"),
    (SIM_3D, 'type = "virtual"', 'type = "virtula"', "virtula",
     r"\[clock\] type: must be one of 'monotonic', 'virtual', got 'virtula' \(did you mean "
     r"`virtual`\?\)"),
    (SIM_3D, "[experiment]\n", "[experiment]\nmax_force = 15.0\n", "max_force = 15.0",
     r"\[experiment\] max_force: moved to \[limits\]"),
    (SIM_3D, "[experiment]\n", "[experiment]\nmax_froce = 0.1\n", "max_froce",
     r"\[experiment\] max_froce: unknown key; did you mean `max_force`\? \(it belongs in "
     r"\[limits\]\)"),
    (SIM_3D, "max_force = 15.0", 'max_force = "50 mm"', "max_force",
     r"\[limits\] max_force: unit 'mm' in '50 mm' is a length, but a force is expected"),
    (SIM_3D, "max_force = 15.0", "max_force = nan", "max_force", r"max_force: is NaN"),
    (SIM_3D, "max_force = 15.0", "max_force = -1.0", "max_force",
     r"max_force: must be > 0 N, got -1 N"),
    (SIM_3D, "max_force = 15.0", 'max_force = "lots"', "max_force",
     r"max_force: cannot read a number in 'lots'"),
    (SIM_3D, "max_force = 15.0", "max_force = true", "max_force", r"must be a number in N"),
    (SIM_3D, "max_force = 15.0", "max_force = 150.0", "max_force",
     r"max_force 150 N exceeds the load cell's capacity 100 N"),
    (SIM_3D, "max_force = 15.0", "max_force = 25.0", "max_force",
     r"max_force 25 N is beyond what the load cell can measure, 19.98 N \(±10 V input range"),
    (SIM_3D, "block_size = 50", "block_size = 2.5", "block_size",
     r"\[devices.force\] block_size: must be a whole number >= 1, got 2.5"),
    (SIM_3D, "block_size = 50", "block_size = 0", "block_size", r"block_size: must be >= 1"),
    (SIM_3D, 'backend = "sim"\nmin_position', 'backend = "sin"\nmin_position', '"sin"',
     r"\[devices.stage\] backend: unknown back-end 'sin' for stage; did you mean `sim`\?"),
    (SIM_3D, "[devices.stage]", "[devices.stag]", "[devices.stag]",
     r"\[devices\] stag: unknown device role; did you mean `stage`\?"),
    (SIM_3D, "[limits]", "[limit]", "[limit]", r"limit: unknown top-level key; did you mean "
                                                r"`limits`\?"),
    (SIM_3D, "travel_min = 0.005", "travel_min = 0.046", "travel_max",
     r"travel_max 0.045 m must be above travel_min 0.046 m"),
    (SIM_3D, "travel_max = 0.045", "travel_max = 0.06", "travel_max",
     r"travel_max 0.06 m lies outside the stage's travel \[0, 0.05\] m"),
    (SIM_3D, 'params = "1a"', "params = { a = 2.0 }", "params",
     r"\[sim\] params: missing SDVES parameter\(s\) k, c, tau, w, b, u_c"),
    (SIM_3D, 'params = "1a"', 'params = "1ab"', "params",
     r"\[sim\] params: unknown Table II preset '1ab'; did you mean `1a`\?"),
    (SIM_3D, 'params = "1a"', "params = { a = 2.0, k = -1.0, c = 1.0, tau = 1.0, w = 0.0, "
                              "b = 0.0, u_c = 0.001 }", "params",
     r"\[sim\] params: SDVESParams.k must be >= 0, got -1.0"),
    (SIM_3D, 'params = "1a"', "params = { a = 2.0, kk = 1.0 }", "params",
     r"\[sim\] params: unknown SDVES parameter 'kk'; did you mean `k`\?"),
    (LAB_3D, "rtscts = false", 'rtscts = "no"', "rtscts",
     r"\[devices.stage\] rtscts: must be true or false, got 'no'"),
    (LAB_3D, 'reference_method = "FRF"', 'reference_method = "FRX"', "reference_method",
     r"reference_method: must be one of 'FRF', 'FNL', 'FPL', got 'FRX' \(did you mean `FRF`"),
    (LAB_3D, 'terminal_config = "DIFF"', 'terminal_config = "diff"', "terminal_config",
     r"terminal_config: must be one of .* got 'diff' \(did you mean `DIFF`\?\)"),
    (LAB_3D, 'port = "/dev/ttyUSB0"', '# no port', "[devices.stage]",
     r"\[devices.stage\]: missing required setting for back-end pi_c863 `port`"),
    (LAB_3D, "baudrate = 115200", "baudrate = -9600", "baudrate", r"baudrate: must be >= 1"),
    (LAB_3D, "max_force = 20.0", "max_force = 50.0", "max_force",
     r"max_force 50 N exceeds the load cell's capacity 44.48 N"),
    (LAB_2D, "vent_timeout = 3.0", "vent_timeot = 3.0", "vent_timeot",
     r"vent_timeot: unknown setting for back-end fluigent; did you mean `vent_timeout`\?"),
    (LAB_2D, "limits = [0.0, 20000.0]", "limits = [20000.0, 0.0]", "limits = [",
     r"\[devices.pressure\] limits: low 20000 must be below high 0"),
    (LAB_2D, 'time_base = "unix"', 'time_base = "utc"', "time_base",
     r"time_base: must be one of 'unix', 'relative', got 'utc'"),
]


@pytest.mark.parametrize("source, old, new, marker, message", BAD_EDITS,
                         ids=[f"{s.stem}:{n}" for s, _, n, _, _ in BAD_EDITS])
def test_a_bad_rig_file_names_file_line_key_and_the_fix(tmp_path, source, old, new, marker,
                                                        message):
    path, text = _mutated(tmp_path, source, old, new)
    with pytest.raises(RigConfigError) as err:
        build_rig(path)
    (problem,) = err.value.problems
    assert re.search(message, problem), problem
    assert problem.startswith(f"{path}:{_line_of(text, marker)}: "), problem


def test_every_problem_is_reported_at_once(tmp_path):
    path, _ = _mutated(tmp_path, SIM_3D, "calibration = 2.0", "calibraton = 2.0\nrte = 10.0")
    text = path.read_text().replace("max_force = 15.0", "max_froce = 15.0")
    path.write_text(text)
    with pytest.raises(RigConfigError) as err:
        build_rig(path)
    assert len(err.value.problems) == 3
    assert "3 problems in the rig file" in str(err.value)
    assert {re.search(r"\] (\w+):", p)[1] for p in err.value.problems} == \
        {"calibraton", "rte", "max_froce"}


def test_quantities_may_carry_their_unit(tmp_path):
    path, _ = _mutated(tmp_path, SIM_3D, "max_force = 15.0", 'max_force = "15 N"')
    text = path.read_text().replace("travel_max = 0.045", 'travel_max = "45 mm"')
    text = text.replace("rate = 100.0", 'rate = "1 kHz"')
    path.write_text(text)
    rig = build_rig(path)
    assert rig.limits.max_force == 15.0 and rig.limits.travel_max == 0.045
    assert rig.force.rate == 1000.0
    rig.close()


@pytest.mark.parametrize("content, message", [
    (b"\xff\xfe not text", r"not a text \(UTF-8\) file: byte 0 is 0xff"),
    (b'name = "x"\n\n[clock\n', r"rig.toml:3: TOML syntax error: .*\(column \d+\)"),
    (b"name = \n", r"rig.toml:1: TOML syntax error: "),
    (b"", r"no \[devices.ROLE\] tables"),
    (b"devices = 3\n", r"no \[devices.ROLE\] tables"),
    (b'[devices]\nstage = "sim"\n', r"\[devices\] stage: must be a table"),
    (b'[devices.stage]\nmin_position = 0.0\n', r"missing `backend` \(one of c863_emulated, "
                                               r"pi_c863, sim\)"),
    (b'name = 5\n[devices.force]\nbackend = "sim"\n', r"name: must be a non-empty string"),
])
def test_damaged_rig_files(tmp_path, content, message):
    path = tmp_path / "rig.toml"
    path.write_bytes(content)
    with pytest.raises(RigConfigError, match=message):
        read_rig_file(path)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(RigConfigError, match="not found"):
        load_rig_config(tmp_path / "missing.toml")
    with pytest.raises(RigConfigError, match="is a folder"):
        load_rig_config(tmp_path)


# ------------------------------------------------------------------------ the shipped files
@pytest.mark.parametrize("spec", [*BUILTIN_RIGS, str(LAB_3D), str(LAB_2D)])
def test_shipped_rigs_pass_and_carry_every_limit_their_devices_need(spec):
    config, _ = load_rig_config(spec)
    roles = set(config["devices"])
    limits = SafetyLimits(**config["limits"])
    assert limits.missing(roles) == []
    if "force" in roles:
        assert limits.max_force <= config["devices"]["force"]["capacity"]


def test_schema_lists_every_keyword_the_back_ends_take():
    """Each back-end's constructor keywords are in its schema (so none can be dropped by a
    typo) and the schema offers nothing for back-ends that are not registered."""
    from drivers.fluigent import FluigentPressureController
    from drivers.ni_usb6211 import NIUSB6211ForceSensor
    from drivers.pi_c863 import C863Stage
    from drivers.tracking_file import TrackingFileStrainSensor
    from sim_hardware.load_cell import SimForceSensor
    from sim_hardware.pressure import SimPressureController
    from sim_hardware.stage import SimStage
    from sim_hardware.strain_camera import SimStrainSensor

    def keywords(cls, *skip):
        return {p for p in inspect.signature(cls.__init__).parameters
                if p not in {"self", "name", "clock", "truth", "seed", *skip}}

    driver_c863 = keywords(C863Stage, "serial_factory")
    expected = {
        ("stage", "pi_c863"): driver_c863,
        # the emulator's geometry keys, as sim_hardware.serial_stage documents them
        ("stage", "c863_emulated"): (driver_c863 - {"port"}) | {
            "min_position", "max_position", "max_velocity", "acceleration", "start_position",
            "reference_position", "resolution"},
        ("stage", "sim"): keywords(SimStage),
        ("force", "ni_usb6211"): keywords(NIUSB6211ForceSensor),
        ("force", "sim"): keywords(SimForceSensor),
        ("pressure", "fluigent"): keywords(FluigentPressureController),
        ("pressure", "sim"): keywords(SimPressureController),
        ("strain", "tracking_file"): keywords(TrackingFileStrainSensor),
        ("strain", "sim"): keywords(SimStrainSensor),
    }
    assert set(registry.backends()) == set(expected)
    for key, kws in expected.items():
        declared = set(device_settings(*key))   # the SETTINGS beside the back-end's builder
        assert kws <= declared, (key, kws - declared)


def test_drivers_never_name_sim_hardware():
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "drivers").rglob("*")
                 if p.suffix in (".py", ".toml") and "sim_hardware" in p.read_text()]
    assert offenders == []


def test_registry_marks_simulated_back_ends():
    assert registry.backend("stage", "sim").simulated
    assert not registry.backend("stage", "pi_c863").simulated
    assert registry.known_backends("force") == ["ni_usb6211", "sim"]
    assert registry.backend("stage", "warp") is None


# ------------------------------------------------------------------------ limits
def _lab_3d_without_limits() -> dict:
    config, _ = load_rig_config(LAB_3D)
    return {k: v for k, v in config.items() if k != "limits"}


def test_a_real_rig_cannot_run_without_its_limits(tmp_path):
    rig = build_rig(_lab_3d_without_limits())          # builds: nothing connects
    assert not rig.simulated
    out = tmp_path / "run"
    with pytest.raises(PreflightError) as err:
        Runner(rig, protocols.standard(1), RunOptions(out_dir=out)).run()
    assert "add to its [limits] table: max_force = <N>; travel_min = <m>; travel_max = <m>" \
        in str(err.value)
    assert not out.exists()                              # refused before anything started
    assert not rig.stage.connected


def test_a_real_pressure_rig_needs_max_pressure():
    config, _ = load_rig_config(LAB_2D)
    rig = build_rig({**config, "limits": {"max_strain": 0.25}})
    with pytest.raises(PreflightError, match=r"max_pressure = <Pa>"):
        preflight(rig, protocols.standard(7), rig.limits)


def test_simulated_rigs_without_limits_still_run_preflight():
    config, _ = load_rig_config("sim-3d")
    rig = build_rig({**config, "limits": {}})
    preflight(rig, protocols.standard(1), rig.limits)   # no error: simulated
    rig.close()


def test_plan_leaving_the_travel_window_is_refused_before_the_run(tmp_path):
    config, _ = load_rig_config("sim-3d")
    limits = {**config["limits"], "travel_max": 0.022}
    rig = build_rig({**config, "limits": limits})
    proto = protocols.standard(1)                       # 3 % of 88.15 mm = 2.64 mm
    with pytest.raises(PreflightError, match=r"moves the plate to 22.64 mm, outside the travel "
                                             r"window \[5 mm, 22 mm\] of \[limits\]"):
        Runner(rig, proto, RunOptions(out_dir=tmp_path / "r")).run()
    assert plan_travel_problem(rig.limits, proto, 0.019) is None     # 21.64 mm: inside
    rig.close()


def test_travel_window_checked_after_a_contact_search(tmp_path):
    """Without a known contact the plan is checked once the contact is found: the run ends
    aborted with the reason, before the protocol moves."""
    config, _ = load_rig_config("sim-3d")
    experiment = {k: v for k, v in config["experiment"].items() if k != "contact_position"}
    rig = build_rig({**config, "experiment": experiment,
                     "limits": {**config["limits"], "travel_max": 0.0215}})
    res = Runner(rig, protocols.standard(1), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "aborted"
    assert "outside the travel window" in res.reason
    assert res.summary.samples == 0
    rig.close()


def test_start_position_outside_the_window_is_refused():
    config, _ = load_rig_config("sim-3d")
    rig = build_rig({**config, "limits": {**config["limits"], "travel_min": 0.018}})
    with pytest.raises(PreflightError, match=r"start position: target position 17.5 mm outside"):
        preflight(rig, protocols.standard(1), rig.limits)
    rig.close()


def test_plate_parked_outside_the_window_is_not_moved(tmp_path):
    """Without a start position in the file the run starts where the stage is: outside the
    window the run is refused at once, the stage stays put and the safe state does not try
    to return it there."""
    config, _ = load_rig_config("sim-3d")
    experiment = {k: v for k, v in config["experiment"].items() if k != "start_position"}
    rig = build_rig({**config, "experiment": experiment,
                     "limits": {**config["limits"], "travel_min": 0.018}})
    rig.connect()
    before = rig.stage.position()                     # 17.5 mm: the simulated power-on spot
    res = Runner(rig, protocols.standard(1), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "aborted" and "outside the travel window" in res.reason
    assert "safe state incomplete" not in res.reason
    assert rig.stage.position() == pytest.approx(before, abs=1e-6)
    rig.close()


def test_force_trip_comes_from_the_limits_table(tmp_path):
    """Issue 16: Protocol 3 with max_force 0.1 N trips (with the typo it used to complete at
    a 0.71 N peak)."""
    config, _ = load_rig_config("sim-3d")
    rig = build_rig({**config, "limits": {**config["limits"], "max_force": 0.1}})
    res = Runner(rig, protocols.standard(3), RunOptions(out_dir=tmp_path / "r")).run()
    assert res.status == "aborted" and "limit tripped: force" in res.reason
    # at most 2 % beyond the limit; the runner may stop just before a predicted crossing
    assert 0.097 < res.summary.peak <= 0.102
    rig.close()


def test_pressure_limit_beyond_the_channel_range_is_refused_at_connect():
    """The file does not state the channel range (sim default 34.5 kPa): known at connect."""
    config, _ = load_rig_config("sim-2d")
    pressure = {k: v for k, v in config["devices"]["pressure"].items() if k != "max_pressure"}
    rig = build_rig({**config, "devices": {**config["devices"], "pressure": pressure},
                     "limits": {**config["limits"], "max_pressure": 40_000.0}})
    rig.connect()
    with pytest.raises(PreflightError, match=r"max_pressure = 40000 Pa lies outside the "
                                             r"pressure channel's range \[0, 34500\] Pa"):
        preflight_devices(rig, protocols.standard(7), rig.limits)
    rig.close()


def test_pressure_limit_beyond_the_declared_range_is_refused_in_the_file():
    config, _ = load_rig_config("sim-2d")
    with pytest.raises(RigConfigError, match=r"max_pressure 40000 Pa exceeds the channel's "
                                             r"range 34500 Pa"):
        build_rig({**config, "limits": {**config["limits"], "max_pressure": 40_000.0}})


def test_stress_plan_above_max_pressure_is_refused():
    config, _ = load_rig_config("sim-2d")
    rig = build_rig({**config, "limits": {**config["limits"], "max_pressure": 15_000.0}})
    with pytest.raises(PreflightError, match=r"pressure 20000 Pa above \[limits\] max_pressure "
                                             r"= 15000 Pa"):
        preflight(rig, protocols.standard(8), rig.limits)
    rig.close()


def test_travel_problem_and_missing():
    lim = SafetyLimits(travel_min=0.005, travel_max=0.045)
    assert lim.travel_problem(0.02) is None and lim.travel_problem(0.045) is None
    assert "46 mm outside" in lim.travel_problem(0.046)
    assert lim.missing({"stage", "force"}) == ["max_force = <N>"]
    assert SafetyLimits().missing({"pressure", "strain"}) == ["max_pressure = <Pa>"]
    assert SafetyLimits().travel_problem(-math.inf) is None


# ------------------------------------------------------------------------ twin
def test_twin_of_a_real_rig_is_simulated_with_the_same_limits():
    config, _ = load_rig_config(LAB_3D)
    twin = twin_config(config)
    assert twin["clock"] == {"type": "virtual"}
    assert {spec["backend"] for spec in twin["devices"].values()} == {"sim"}
    assert twin["limits"] == config["limits"]
    assert twin["devices"]["force"]["capacity"] == 44.48
    load_cell = ("sensitivity", "sensitivity_unit", "excitation", "amplifier_gain",
                 "calibration_max_age")
    assert {k: twin["devices"]["force"][k] for k in load_cell} == \
        {k: config["devices"]["force"][k] for k in load_cell}
    assert "port" not in twin["devices"]["stage"]
    rig = build_rig(config)
    twin_rig = twin_factory(rig)(3)
    assert twin_rig.simulated and twin_rig.limits == rig.limits
    # 44.48 N / (2 mV/V × 10 V × 500) in the twin as in the real rig
    assert twin_rig.force.calibration == pytest.approx(4.448, rel=1e-12)
    assert twin_rig.context.seed == 3
    twin_rig.close()


@pytest.mark.parametrize("speed, ok", [("inf", True), ("1.0", True), ("0.0", False),
                                       ("-inf", False), ("nan", False)])
def test_clock_speed(tmp_path, speed, ok):
    path, _ = _mutated(tmp_path, SIM_3D, 'type = "virtual"', f'type = "virtual"\nspeed = {speed}')
    if ok:
        rig = build_rig(path)
        assert rig.clock.speed == float(speed)
        rig.close()
    else:
        with pytest.raises(RigConfigError, match=r"\[clock\] speed: "):
            build_rig(path)


def test_check_config_is_idempotent_on_its_output():
    config, _ = load_rig_config("sim-2d")
    assert check_config(config, "<again>") == config
