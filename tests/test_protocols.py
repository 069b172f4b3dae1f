"""Protocol layer: the paper's Protocols 1–8, the plan/setpoint, scripting API, protocol files
(TOML with units) and scripts, overrides and validation against rig limits."""
from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

import protocols as P
from core.units import quantity_text
from protocols import ProtocolError, RigCapabilities
from protocols.files import key_lines

EXAMPLES = Path(P.__file__).parent / "examples"


def kinds(p):
    return [s.kind for s in p.steps]


def by_kind(p, kind):
    return [s for s in p.steps if s.kind == kind]


# ============================================================================ the paper
class TestProtocol1:
    def test_numbers_of_the_paper(self):
        p = P.standard(1)
        assert p.control == "strain" and p.required_roles == ("stage", "force")
        assert p.height == pytest.approx(88.15e-3, rel=1e-15)
        assert kinds(p) == ["ramp", "hold", "ramp"]
        load, relax, unload = p.steps
        assert p.peak * p.height == pytest.approx(2.645e-3, abs=1e-6)   # depth 2.645 mm
        assert load.duration == pytest.approx(1000.0, rel=1e-12)        # 0.03 / 3e-5
        assert relax.duration == 1000.0 and relax.start == 0.03
        assert unload.duration == pytest.approx(1000.0, rel=1e-12) and unload.end == 0.0
        assert load.rate == unload.rate == 3e-5
        assert p.duration == pytest.approx(3000.0, rel=1e-12)

    def test_setpoint_values(self):
        p = P.standard(1)
        t = np.array([-5.0, 0.0, 500.0, 1000.0, 1500.0, 2500.0, 3000.0, 4000.0])
        expect = [0.0, 0.0, 0.015, 0.03, 0.03, 0.015, 0.0, 0.0]
        assert p.setpoint(t) == pytest.approx(expect, abs=1e-12)

    def test_overrides(self):
        p = P.standard(1, rate=2e-3, strain=0.04, hold=500.0, height=0.09)
        assert p.steps[0].duration == pytest.approx(20.0) and p.steps[1].duration == 500.0
        assert p.params == {"height": 0.09, "rate": 2e-3, "strain": 0.04, "hold": 500.0,
                            "number": 1}
        same = P.standard("P1", rate="2e-3 /s", strain="4 %", hold="500 s", height="90 mm")
        assert same.steps == p.steps
        assert kinds(P.standard(1, hold=0)) == ["ramp", "ramp"]


class TestProtocol2:
    def test_structure_and_durations(self):
        p = P.standard(2)
        assert p.height == 0.0912
        stage = 20.0 + 3000 + 2.5 + 3000 + 3 * (2.5 + 3000 + 2.5 + 3000) + 17.5
        assert stage == 24055.0
        assert p.duration == pytest.approx(2 * stage + 8000.0, rel=1e-12)
        holds = by_kind(p, "hold")
        assert sum(1 for h in holds if h.duration == 3000.0) == 2 * 4 * 2
        wait = [h for h in holds if h.duration == 8000.0]
        assert len(wait) == 1 and wait[0].start == 0.0
        assert wait[0].t0 == pytest.approx(stage, rel=1e-12)
        assert all(r.rate == 2e-3 for r in by_kind(p, "ramp"))
        ends = {round(s.end, 12) for s in p.steps}
        assert ends == {0.0, 0.035, 0.04}
        assert p.peak * p.height == pytest.approx(3.648e-3, abs=1e-9)  # paper: 3.65 mm
        assert {s.repeat for s in p.steps} == {0, 1}
        t = np.linspace(stage + 1, stage + 7999, 50)
        assert np.all(p.setpoint(t) == 0.0)

    def test_counts_are_parameters(self):
        p = P.standard(2, cycles=2, stages=1, stage_wait=0, hold=10.0, hold_low=5.0)
        assert p.duration == pytest.approx(20 + 10 + 2.5 + 5 + 2.5 + 10 + 2.5 + 5 + 17.5)


class TestProtocols3to5:
    def test_p3_cycles_without_wait(self):
        p = P.standard(3)
        assert p.height == 0.0903 and not by_kind(p, "hold")
        highs = [s for s in p.steps if s.end == 0.04]
        lows = [s for s in p.steps if s.end == 0.035]
        assert len(highs) == len(lows) == 10
        assert p.steps[-1].end == 0.0
        assert p.peak * p.height == pytest.approx(3.612e-3, abs=1e-9)  # paper: 3.61 mm
        assert p.duration == pytest.approx(20 + 2.5 + 9 * 5 + 17.5)

    def test_p4_cycles_to_zero(self):
        p = P.standard(4, cycles=3)
        assert [round(s.end, 12) for s in p.steps] == [0.055, 0.0] * 3
        assert p.duration == pytest.approx(3 * 55.0)
        assert [s.cycle for s in p.steps] == [0, 0, 1, 1, 2, 2]

    def test_p5_amplitudes_and_history(self):
        p = P.standard(5)
        assert p.height == 0.088
        prep = [s for s in p.steps if s.segment == 0]
        assert len(prep) == 20 and all(s.history_only for s in prep)
        assert {round(s.end, 12) for s in prep} == {0.0, 0.055}
        rest = [s for s in p.steps if s.segment != 0]
        assert not any(s.history_only for s in rest)
        for r in range(3):
            stage = [s for s in p.steps if s.segment == 1 and s.repeat == r]
            ends = [round(s.end, 12) for s in stage]
            if r == 0:
                assert ends[0] == 0.005         # ramp to the baseline after preparation
                ends = ends[1:]
            assert ends[1::2] == [0.005] * 10
            assert ends[0::2] == pytest.approx([0.01 + 0.005 * k for k in range(10)],
                                               abs=1e-12)   # 1.0, 1.5, ..., 5.5 %
        assert p.steps[-1].end == 0.0
        assert p.duration == pytest.approx(550 + 2.5 + 3 * 275 + 2.5)
        assert p.history_mask(100.0) and not p.history_mask(600.0)

    def test_p5_relations_checked(self):
        with pytest.raises(ProtocolError, match=r"p5\.baseline: must be below strain"):
            P.standard(5, baseline=0.06)


class TestProtocol6:
    def test_rates_slowest_first(self):
        p = P.standard(6)
        rates = p.params["rates"]
        assert list(rates) == sorted(rates) and len(rates) >= 5
        assert rates[0] == 3e-5 and rates[-1] == 1.67e-2
        assert all(3e-5 <= r <= 1.67e-2 for r in rates)
        ratios = np.diff(np.log(rates))
        assert np.allclose(ratios, ratios.mean(), rtol=0.02)   # log-spaced
        run_rates = [s.rate for s in by_kind(p, "ramp")][::2]
        assert run_rates == list(rates)
        assert p.height == 0.08815

    def test_each_run_is_protocol_1_and_recovery_between(self):
        p = P.standard(6, rates=[1e-3, 1e-2], recovery=600.0)
        assert kinds(p) == ["ramp", "hold", "ramp", "hold", "ramp", "hold", "ramp"]
        assert [s.duration for s in p.steps] == pytest.approx([30, 1000, 30, 600, 3, 1000, 3])
        assert p.peak == 0.03

    def test_rates_must_be_ascending(self):
        with pytest.raises(ProtocolError, match=r"p6\.rates: must be ascending"):
            P.standard(6, rates=[1e-2, 1e-3])
        p = P.standard(6, rates="1e-4 /s, 1e-3 /s")
        assert p.params["rates"] == (1e-4, 1e-3)


class TestStressProtocols:
    def test_p7_steps_and_holds(self):
        p = P.standard(7)
        assert p.control == "stress" and p.required_roles == ("pressure", "strain")
        assert kinds(p) == ["step", "hold", "step", "hold"]
        assert [s.duration for s in p.steps] == [0, 180.0, 0, 180.0]
        assert p.steps[0].end == 10e3 and p.steps[2].end == 0.0
        assert p.frame_rate == 10.0 and p.duration == 360.0
        v = p.setpoint(np.array([-1.0, 0.0, 179.99, 180.0, 359.0, 400.0]))
        assert list(v) == [0.0, 10e3, 10e3, 0.0, 0.0, 0.0]   # right-continuous steps

    def test_p8_sine_frequency_and_history(self):
        p = P.standard(8)
        sines = p.steps
        assert all(s.kind == "sine" for s in sines) and len(sines) == 5
        assert all(s.frequency == 1 / 600 for s in sines)
        assert [s.history_only for s in sines] == [True, False, False, False, False]
        assert all(s.duration == pytest.approx(600.0) for s in sines)
        t = np.linspace(0.0, p.duration, 7777)
        pa = 10e3
        assert p.setpoint(t) == pytest.approx(-pa * np.cos(2 * np.pi * t / 600) + pa,
                                              abs=1e-6)
        assert p.peak == 2 * pa and p.frame_rate == pytest.approx(120 / 600)
        assert p.history_mask(t).sum() == np.count_nonzero(t < 600.0)

    def test_p8_overrides(self):
        p = P.standard(8, amplitude="5 kPa", frequency="1/300 Hz", cycles=2)
        assert len(p.steps) == 3 and p.duration == pytest.approx(900.0)
        assert p.peak == 10e3


def test_list_standard():
    info = P.list_standard()
    assert [d["name"] for d in info] == [f"p{i}" for i in range(1, 9)]
    p1 = info[0]
    assert p1["params"] == {"height": 0.08815, "rate": 3e-5, "strain": 0.03, "hold": 1000.0}
    assert p1["units"]["rate"] == "/s" and p1["units"]["height"] == "m"
    assert "Table I" in p1["docs"]["rate"]
    assert p1["duration"] == pytest.approx(3000.0)
    assert info[6]["control"] == "stress"


def test_describe_lists_segments_and_durations():
    text = P.standard(5).describe()
    assert "Protocol 5" in text and "88 mm" in text and "1380 s" in text
    assert "10 × cycle 0 ↔ 5.5 %" in text and "[history only]" in text
    assert "repeat 3 ×" in text and text.count("ramp to 0.5 %") == 11  # baseline + 10 returns


# ============================================================================ plan & setpoint
@pytest.mark.parametrize("n", range(1, 9))
def test_setpoint_is_continuous_except_at_pressure_steps(n):
    p = P.standard(n, **({"cycles": 2} if n in (2, 3, 4, 8) else {}))
    t = np.linspace(0.0, p.duration, 200_001)
    dt = t[1] - t[0]
    t = np.concatenate([[-dt], t])            # a step at t = 0 shows as a jump from -dt
    v = p.setpoint(t)
    jumps = np.abs(np.diff(v))
    if p.control == "strain":
        assert jumps.max() <= max(s.rate for s in p.steps) * dt * (1 + 1e-9) + 1e-15
    else:
        steps = by_kind(p, "step")
        big = np.flatnonzero(jumps > 2 * np.pi * 10e3 / 600 * dt * 1.01)
        assert len(big) == len(steps)
        for i, s in zip(big, steps):
            assert t[i] <= s.t0 <= t[i + 1]


def test_step_boundaries_match_setpoint():
    p = P.standard(2, cycles=2)
    for s in p.steps:
        if s.kind == "ramp":
            assert p.setpoint(s.t0 + 1e-9) == pytest.approx(s.start, abs=1e-10)
            assert p.setpoint(s.t1) == pytest.approx(s.end, abs=1e-15)
            assert p.setpoint(s.t0 + s.duration / 2) == pytest.approx((s.start + s.end) / 2)
    assert [s.t0 for s in p.steps[1:]] == pytest.approx([s.t1 for s in p.steps[:-1]])


def test_setpoint_vectorised_any_shape():
    p = P.standard(8)
    t = np.random.default_rng(1).uniform(-100, 3100, size=(7, 11))
    v = p.setpoint(t)
    assert v.shape == (7, 11)
    assert v == pytest.approx(np.vectorize(lambda x: p.setpoint(float(x)))(t))
    assert isinstance(p.setpoint(12.0), float)
    assert p.step_index(np.array([0.0, 599.9, 600.0, 1e9])).tolist() == [0, 0, 1, 4]


def test_preview_shows_steps_as_vertical_edges():
    t, v = P.standard(7).preview(100)
    i = np.flatnonzero(t == 0.0)
    assert list(v[i]) == [0.0, 10e3]
    assert np.all(np.diff(t) >= 0)


def test_scripting_api_composes():
    p = P.strain_protocol("demo", [
        P.ramp(0.02, 1e-3, "first"),
        [P.hold(60.0), P.cycle(0.01, 0.03, 2e-3, 2, hold_high=5.0)],
        P.repeat([P.ramp(0.0, 1e-3), P.ramp(0.02, 1e-3)], 2, wait=30.0, name="block"),
    ], height=0.09, title="a demo", operator="me")
    assert p.params == {"height": 0.09, "operator": "me"}
    assert p.steps[0].name == "first"
    assert kinds(p) == ["ramp", "hold", "ramp", "hold", "ramp", "ramp", "hold", "ramp",
                        "ramp", "ramp", "hold", "ramp", "ramp"]
    assert [s.segment for s in p.steps] == [0, 1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3]
    assert [s.repeat for s in p.steps if s.segment == 3] == [0, 0, 0, 1, 1]  # wait in rep 0
    assert p.steps[-1].name == "block 2/2: ramp 0 to 2 %"
    assert p.segment_times()[0] == (0.0, 20.0)
    with pytest.raises(AttributeError):
        p.name = "other"


def test_stress_protocol_frame_rate_rules():
    sine_only = P.stress_protocol("s", [P.sine(1e3, 0.01, 1)])
    assert sine_only.frame_rate == pytest.approx(1.2)
    stepped = P.stress_protocol("s", [P.pressure_step(1e3), P.sine(1e3, 0.01, 1, offset=1e3)])
    assert stepped.frame_rate == 10.0
    assert P.stress_protocol("s", [P.sine(1e3, 0.01, 1)], frame_rate=3.0).frame_rate == 3.0


@pytest.mark.parametrize("make, key, reason", [
    (lambda: P.ramp(0.03, 0.0), "ramp.rate", "must be > 0"),
    (lambda: P.ramp(0.03, -2e-3), "ramp.rate", "must be > 0"),
    (lambda: P.ramp(float("nan"), 1e-3), "ramp.to", "is NaN"),
    (lambda: P.ramp(0.03, math.inf), "ramp.rate", "is infinite"),
    (lambda: P.hold(0.0), "hold.duration", "must be > 0"),
    (lambda: P.hold(-5.0), "hold.duration", "must be > 0"),
    (lambda: P.cycle(0.04, 0.035, 2e-3, 3), "cycle.low", "must be below high"),
    (lambda: P.cycle(0.0, 0.04, 2e-3, 0), "cycle.n", "must be >= 1"),
    (lambda: P.cycle(0.0, 0.04, 2e-3, 2.5), "cycle.n", "whole number"),
    (lambda: P.cycle(0.0, 0.04, 2e-3, 2, hold_low=-1), "cycle.hold_low", "must be >= 0"),
    (lambda: P.sine(-1e3, 1 / 600, 3), "sine.amplitude", "must be > 0"),
    (lambda: P.sine(1e3, 0.0, 3), "sine.frequency", "must be > 0"),
    (lambda: P.repeat([], 2), "repeat.segments", "at least one segment"),
    (lambda: P.repeat([P.hold(1.0)], 2, wait=float("nan")), "repeat.wait", "is NaN"),
    (lambda: P.ramp("3 %", 1e-3), "ramp.to", "must be a number"),
    (lambda: P.ramp(0.03, True), "ramp.rate", "must be a number"),
])
def test_constructor_errors_name_parameter_and_reason(make, key, reason):
    with pytest.raises(ProtocolError) as info:
        make()
    assert info.value.key == key and reason in info.value.reason
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("segments, key, reason", [
    ([P.ramp(1.2, 1e-3)], "segment[0].to", "outside [0, 1)"),
    ([P.ramp(1.0, 1e-3)], "segment[0].to", "outside [0, 1)"),
    ([P.ramp(-0.01, 1e-3)], "segment[0].to", "outside [0, 1)"),
    ([P.ramp(0.01, 1e-3), P.repeat([P.cycle(0.0, 2.0, 1e-3, 1)], 2)],
     "segment[1].segment[0].high", "outside [0, 1)"),
    ([P.pressure_step(1e3)], "segment[0]", "needs a stress-controlled protocol"),
    ([P.pressure_hold(10.0)], "segment[0]", "use hold"),
    ([P.sine(1e3, 0.01, 1)], "segment[0]", "needs a stress-controlled"),
    ([P.ramp(0.0, 1e-3)], "protocol.segments", "plan is empty"),
    ([P.repeat(P.cycle(0, 0.01, 1e-3, 1000), 10_000)], "protocol.segments", "steps"),
])
def test_strain_protocol_errors(segments, key, reason):
    with pytest.raises(ProtocolError) as info:
        P.strain_protocol("x", segments, height=0.09)
    assert info.value.key == key and reason in info.value.reason


def test_stress_protocol_errors():
    with pytest.raises(ProtocolError, match=r"segment\[1\]\.offset: .*add pressure_step"):
        P.stress_protocol("x", [P.pressure_step(2e3), P.sine(1e3, 0.01, 1)])
    with pytest.raises(ProtocolError, match="protocol.height"):
        P.Protocol("x", "x", "stress", 0.09, (P.hold(1.0),))
    with pytest.raises(ProtocolError, match="protocol.control"):
        P.Protocol("x", "x", "temperature", None, (P.hold(1.0),))
    with pytest.raises(ProtocolError, match=r"protocol\.height: must be > 0"):
        P.strain_protocol("x", [P.ramp(0.01, 1e-3)], height=-0.09)


def test_unknown_override_lists_valid_ones():
    with pytest.raises(ProtocolError) as info:
        P.standard(1, speed=3)
    msg = str(info.value)
    assert "unknown parameter 'speed' for p1" in msg
    for name in ("height", "rate", "strain", "hold"):
        assert name in msg
    with pytest.raises(ProtocolError, match="unknown standard protocol"):
        P.standard(9)


@pytest.mark.parametrize("overrides, match", [
    ({"rate": -1e-3}, r"p1\.rate: must be > 0"),
    ({"rate": "1000 s"}, r"p1\.rate: unit 's' .* is a duration, but a strain rate"),
    ({"strain": 1.5}, r"p1\.strain: must be < 100 %, got 150 %"),
    ({"strain": float("nan")}, r"p1\.strain: is NaN"),
    ({"hold": -1.0}, r"p1\.hold: must be >= 0"),
    ({"height": 0}, r"p1\.height: must be > 0"),
])
def test_bad_override_values(overrides, match):
    with pytest.raises(ProtocolError, match=match):
        P.standard(1, **overrides)
    with pytest.raises(ProtocolError, match=r"p4\.cycles: must be a whole number"):
        P.standard(4, cycles=2.5)


# ============================================================================ validation
class TestValidate:
    def test_strain_beyond_travel(self):
        p = P.standard(4)
        with pytest.raises(ProtocolError) as info:
            p.validate(RigCapabilities(max_strain=0.05))
        msg = str(info.value)
        assert "step[0] 'cycles: cycle 1/10: ramp 0 to 5.5 %'" in msg
        assert "strain 0.055" in msg and "exceeds the rig's maximum 0.05" in msg
        assert "4.967 mm" in msg
        assert len(info.value.problems) == 20       # every ramp up to and down from 5.5 %
        assert [i for i, _ in info.value.problems] == list(range(20))

    def test_for_stage_and_passing_limits(self):
        p = P.standard(4)
        limits = RigCapabilities.for_stage(travel=5e-3, max_velocity=1.5e-3, height=p.height)
        assert limits.max_strain == pytest.approx(5e-3 / 0.0903)
        assert p.validate(limits) is p
        assert P.standard(1).validate(RigCapabilities()) is not None

    def test_rate_beyond_velocity(self):
        p = P.standard(6)
        with pytest.raises(ProtocolError, match=r"strain rate 0.0167 /s exceeds the rig's "
                                                r"maximum 0.01 /s"):
            p.validate(RigCapabilities(max_rate=1e-2))

    def test_pressure_range(self):
        with pytest.raises(ProtocolError, match=r"step\[0\] 'compress'.*pressure 10000 Pa is "
                                                r"outside the controller's range \[0, 5000\]"):
            P.standard(7).validate(RigCapabilities(pressure_range=(0.0, 5e3)))
        with pytest.raises(ProtocolError, match=r"pressure 20000 Pa"):
            P.standard(8).validate(RigCapabilities(pressure_range=(0.0, 15e3)))
        assert P.standard(8).validate(RigCapabilities(pressure_range=(-1e3, 2e4)))
        with pytest.raises(ProtocolError, match="outside"):
            P.stress_protocol("neg", [P.pressure_step(-2e3), P.pressure_hold(1.0)]).validate(
                RigCapabilities(pressure_range=(0.0, 1e4)))

    def test_bad_limits(self):
        with pytest.raises(ProtocolError, match="limits.max_strain"):
            RigCapabilities(max_strain=-1)
        with pytest.raises(ProtocolError, match="limits.pressure_range"):
            RigCapabilities(pressure_range=(5.0, 1.0))


# ============================================================================ units
@pytest.mark.parametrize("text, dim, value", [
    ("2e-3 /s", "rate", 2e-3), ("3e-5/s", "rate", 3e-5), ("0.2 %/s", "rate", 2e-3),
    ("6 /min", "rate", 0.1), ("1000 s", "time", 1000.0), ("5 min", "time", 300.0),
    ("1 h", "time", 3600.0), ("250 ms", "time", 0.25), ("4 %", "strain", 0.04),
    ("3.5 %", "strain", 0.035), (0.04, "strain", 0.04), ("0.04", "strain", 0.04),
    ("88.15 mm", "length", 0.08815), ("10 kPa", "pressure", 1e4),
    ("200 mbar", "pressure", 2e4), ("1/600 Hz", "frequency", 1 / 600),
    ("1.667 mHz", "frequency", 1.667e-3), ("50 mN", "force", 0.05),
    ("1 kPa/s", "pressure_rate", 1e3),
])
def test_parse_quantity(text, dim, value):
    assert P.parse_quantity(text, dim) == value


@pytest.mark.parametrize("raw, dim, value", [(1000, "time", 1000.0), ("2e-3", "rate", 2e-3),
                                             (1e4, "pressure", 1e4), ("0.03", "strain", 0.03)])
def test_a_bare_number_in_a_protocol_is_si(raw, dim, value):
    """The one rule of every input (CLI options, --set, rig files, protocol files): a number
    without a unit is in the dimension's SI unit."""
    assert P.parse_quantity(raw, dim, key="segment[0].x") == value


@pytest.mark.parametrize("raw, dim, match", [
    ("1000 s", "rate", "is a duration, but a strain rate is expected"),
    ("2e-3 /s", "time", "is a strain rate, but a duration is expected"),
    ("10 MHz", "frequency", "unknown unit 'MHz'"),
    ("1000 m", "time", "is a length, but a duration is expected"),
    ("nan /s", "rate", "is NaN"),
    (float("nan"), "strain", "is NaN"),
    ("fast", "rate", "cannot read a number"),
    (True, "time", "expected a duration"),
])
def test_parse_quantity_errors(raw, dim, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.parse_quantity(raw, dim, key="segment[0].x")


@pytest.mark.parametrize("value, dim", [
    (0.035, "strain"), (0.1 + 0.2, "strain"), (0.08815, "length"), (1 / 600, "frequency"),
    (2.47e-4, "rate"), (12345.678, "pressure"), (1 / 3, "time"), (0.0, "strain"),
])
def test_format_quantity_reads_back_exactly(value, dim):
    assert P.parse_quantity(quantity_text(value, dim), dim) == value


# ============================================================================ protocol files
def write(tmp_path, text, name="proto.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return path


P1_TOML = """
[protocol]
name = "relax"
control = "strain"
height = "88.15 mm"

[[segment]]
type = "ramp"
to = "3 %"
rate = "3e-5 /s"

[[segment]]
type = "hold"
duration = "1000 s"

[[segment]]
type = "ramp"
to = "0 %"
rate = "3e-5 /s"
"""


def test_toml_file_equals_standard_protocol(tmp_path):
    p = P.load_protocol(write(tmp_path, P1_TOML))
    q = P.standard(1)
    assert [(s.kind, s.t0, s.duration, s.start, s.end, s.rate) for s in p.steps] == \
           [(s.kind, s.t0, s.duration, s.start, s.end, s.rate) for s in q.steps]
    assert p.height == q.height and p.name == "relax"
    assert p.origin == str(tmp_path / "proto.toml")


def test_toml_base_with_overrides(tmp_path):
    path = write(tmp_path, """
        [protocol]
        base = "p2"
        name = "p2-slow"
        rate = "1e-3 /s"
        height = "90 mm"
        cycles = 2
        """)
    p = P.load_protocol(path)
    assert p.name == "p2-slow" and p.height == 0.09 and p.params["rate"] == 1e-3
    assert p.steps == P.standard(2, rate=1e-3, height=0.09, cycles=2).steps
    q = P.load_protocol(path, {"stages": 1, "hold": "10 min"})
    assert q.params["stages"] == 1 and q.params["hold"] == 600.0


def test_counts_follow_one_rule_in_files_and_parameters(tmp_path):
    """A count is a whole number, written 2 or 2.0 — in a segment, in [contact] and in a
    standard protocol's parameters alike (core.validate.count); 2.5 names its line."""
    cycle = """
        [protocol]
        control = "strain"
        height = "88 mm"
        [[segment]]
        type = "cycle"
        low = "0 %"
        high = "1 %"
        rate = "1e-3 /s"
        n = {n}
        """
    assert P.load_protocol(write(tmp_path, cycle.format(n="2.0"))).steps == \
        P.load_protocol(write(tmp_path, cycle.format(n="2"))).steps
    with pytest.raises(P.ProtocolError, match=r":9: segment\[0\]\.n: must be a whole"):
        P.load_protocol(write(tmp_path, cycle.format(n="2.5")))
    base = write(tmp_path, '[protocol]\nbase = "p2"\ncycles = 2.0\n')
    assert P.load_protocol(base).params["cycles"] == 2


def test_example_files_load():
    p = P.load_protocol(EXAMPLES / "two_step_relaxation.toml")
    assert p.control == "strain" and p.peak == pytest.approx(0.04)
    assert p.contact == P.ContactSearch(threshold=0.05)
    assert p.steps[2].rate == pytest.approx(1e-3)          # "0.1 %/s"
    s = P.load_protocol(EXAMPLES / "pressure_staircase.py", {"levels": "2", "step": "5 kPa"})
    assert s.control == "stress" and s.peak == 10e3
    assert [st.history_only for st in by_kind(s, "sine")] == [True, False, False, False]


@pytest.mark.parametrize("n", range(1, 9))
def test_dump_and_dict_round_trip(tmp_path, n):
    p = P.standard(n, **({"cycles": 2} if n in (3, 4) else {}))
    q = P.load_toml(P.save_toml(p, tmp_path / f"p{n}.toml"))
    assert q.steps == p.steps and q.height == p.height and q.frame_rate == p.frame_rate
    r = P.protocol_from_dict(json.loads(json.dumps(p.to_dict())))
    assert r == p


def test_key_lines_map_nested_tables():
    text = P.dump_toml(P.standard(2))
    lines = key_lines(text)
    rows = text.splitlines()
    assert rows[lines["segment[0].segment[1].to"] - 1].startswith("to = ")
    assert rows[lines["segment[0].segment[0]"] - 1] == "[[segment.segment]]"
    assert rows[lines["protocol.height"] - 1] == 'height = "91.2 mm"'


BAD_FILES = [
    # (text, line, key or None, reason)
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rate =
     """, 6, None, "TOML syntax error"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "hold"
     duration = "10 s"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rate = "-2e-3 /s"
     """, 9, "segment[1].rate", "must be > 0"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rate = "0 /s"
     """, 6, "segment[0].rate", "must be > 0"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rate = nan
     """, 6, "segment[0].rate", "is NaN"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rat = "1e-3 /s"
     """, 6, "segment[0].rat", "unknown key 'rat' for a ramp segment"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "ramp"
     to = "3 %"
     rate = "1000 s"
     """, 6, "segment[0].rate", "is a duration, but a strain rate is expected"),
    ("""
     [protocol]
     control = "strain"

     [[segment]]
     type = "ramp"
     to = "3 %"
     """, 4, "segment[0]", "missing key 'rate'"),
    ("""
     [protocol]
     name = "x"
     [[segment]]
     type = "hold"
     duration = "1 s"
     """, 1, "protocol", "missing key 'control'"),
    ("""
     [protocol]
     control = "strain"
     height = "88 mm"
     [[segment]]
     type = "ramp"
     to = "150 %"
     rate = "1e-3 /s"
     """, 6, "segment[0].to", "outside [0, 1)"),
    ("""
     [protocol]
     control = "strain"
     speed = "2 mm/s"
     [[segment]]
     type = "hold"
     duration = "1 s"
     """, 3, "protocol.speed", "unknown key 'speed'"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "wiggle"
     """, 4, "segment[0].type", "unknown segment type 'wiggle'"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "sine"
     amplitude = "10 kPa"
     frequency = "1/600 Hz"
     cycles = 2
     """, 3, "segment[0]", "needs a stress-controlled protocol"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "cycle"
     low = "0 %"
     high = "4 %"
     rate = "2e-3 /s"
     n = 1.5
     """, 8, "segment[0].n", "whole number"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "repeat"
     n = 2
       [[segment.segment]]
       type = "hold"
       duration = "1 s"
       [[segment.segment]]
       type = "hold"
       duration = "-1 s"
     """, 11, "segment[0].segment[1].duration", "must be > 0"),
    ("""
     [protocol]
     base = "p1"
     speed = "1 /s"
     """, 3, "protocol.speed", "unknown parameter 'speed' for p1 (valid: height, rate"),
    ("""
     [protocol]
     base = "p1"
     rate = "-1e-3 /s"
     """, 3, "protocol.rate", "must be > 0"),
    ("""
     [protocol]
     base = "p7"
     control = "strain"
     """, 3, "protocol.control", "p7 is stress-controlled"),
    ("""
     [protocol]
     control = "strain"
     [[segment]]
     type = "hold"
     duration = "1 s"
     [extras]
     a = 1
     """, 6, "extras", "unknown table or key 'extras'"),
    ("""
     [protocol]
     control = "stress"
     [[segment]]
     type = "pressure_step"
     to = "10 mm"
     """, 5, "segment[0].to", "is a length, but a pressure is expected"),
    ("""
     [protocol]
     control = "strain"
     [contact]
     threshold = "-5 mN"
     [[segment]]
     type = "hold"
     duration = "1 s"
     """, 4, "contact.threshold", "must be > 0"),
    ("""
     [protocol]
     control = "strain"
     """, 1, None, "no [[segment]] tables"),
]


@pytest.mark.parametrize("text, line, key, reason", BAD_FILES)
def test_bad_files_name_file_line_key_reason(tmp_path, text, line, key, reason):
    path = write(tmp_path, text, "bad.toml")
    with pytest.raises(ProtocolError) as info:
        P.load_protocol(path)
    err = info.value
    assert err.file == str(path) and err.line == line and err.key == key
    assert reason in err.reason
    assert str(err).startswith(f"{path}:{line}: ")
    if key:
        assert f": {key}: " in str(err)


def test_bad_value_error_shows_the_written_text(tmp_path):
    path = write(tmp_path, P1_TOML.replace('rate = "3e-5 /s"', 'rate = "-3e-5 /s"', 1))
    with pytest.raises(ProtocolError, match=r"proto\.toml:9: segment\[0\]\.rate: must be > 0 "
                                            r".*written '-3e-5 /s'"):
        P.load_protocol(path)


def test_load_protocol_sources(tmp_path):
    assert P.load_protocol("p3").name == "p3" and P.load_protocol("5").name == "p5"
    assert P.load_protocol("p1", {"rate": "2e-3 /s"}).params["rate"] == 2e-3
    with pytest.raises(ProtocolError, match="file not found"):
        P.load_protocol(tmp_path / "missing.toml")
    with pytest.raises(ProtocolError, match="expected p1 … p8"):
        P.load_protocol("p9")
    with pytest.raises(ProtocolError, match="cannot be set on a protocol defined by segments"):
        P.load_protocol(write(tmp_path, P1_TOML), {"rate": 1e-3})


# ============================================================================ scripts
def test_script_with_protocol_function(tmp_path):
    path = write(tmp_path, """
        from protocols import strain_protocol, ramp, hold

        def protocol(rate=3e-5, wait=1000.0):
            return strain_protocol("scripted", [ramp(0.03, rate), hold(wait), ramp(0.0, rate)],
                                   height=0.08815)
        """, "mine.py")
    p = P.load_protocol(path)
    plan = [(s.kind, s.t0, s.duration, s.start, s.end, s.rate) for s in p.steps]
    assert plan == [(s.kind, s.t0, s.duration, s.start, s.end, s.rate)
                    for s in P.standard(1).steps]
    assert p.origin == str(path) and p.name == "scripted"
    q = P.load_protocol(path, {"wait": 10.0})
    assert q.duration == pytest.approx(2010.0)
    with pytest.raises(ProtocolError, match=r"mine\.py:3: protocol\(\) does not take the "
                                            r"parameters \['speed'\]"):
        P.load_protocol(path, {"speed": 1})


@pytest.mark.parametrize("body, line, match", [
    ("x = 1\n", None, "defines no protocol() function"),
    ("protocol = 3\n", None, "'protocol' must be a function"),
    ("def protocol():\n    return 42\n", 1, "returned int, not a Protocol"),
    ("import math\nraise RuntimeError('boom')\n", 2, "RuntimeError while running the "
                                                    "script: boom"),
    ("def protocol():\n    x = 1\n    return 1 / 0\n", 3, "ZeroDivisionError in protocol()"),
    ("def protocol(:\n    pass\n", 1, "Python syntax error"),
    ("from protocols import ramp, strain_protocol\n\ndef protocol():\n"
     "    return strain_protocol('x', [ramp(0.03, -1.0)])\n", 4, "ramp.rate: must be > 0"),
])
def test_script_errors_name_file_and_line(tmp_path, body, line, match):
    path = tmp_path / "bad_script.py"
    path.write_text(body)
    with pytest.raises(ProtocolError) as info:
        P.load_protocol(path)
    err = info.value
    assert err.file == str(path) and err.line == line
    assert match in str(err)


# ============================================================================ more cases
def test_step_value_agrees_with_protocol_setpoint():
    for n in (2, 5, 7, 8):
        p = P.standard(n, **({"cycles": 1} if n in (2, 8) else {}))
        for s in p.steps:
            if s.duration == 0:
                continue
            t = np.linspace(s.t0, s.t1, 9)[1:-1]
            assert s.value(t) == pytest.approx(p.setpoint(t), abs=1e-9)


def test_cli_style_string_overrides_are_si_when_bare():
    p = P.standard(1, height="0.09", rate="0.002")
    assert p.height == 0.09 and p.params["rate"] == 2e-3
    assert len(P.standard(4, cycles="5").steps) == 10
    assert P.standard(6, rates="3e-5, 1e-3").params["rates"] == (3e-5, 1e-3)


def test_strain_written_as_percent_number_gets_a_hint():
    with pytest.raises(ProtocolError, match=r"did you mean '4 %'\?"):
        P.strain_protocol("x", [P.ramp(4, 1e-3)])


def test_stress_file_with_pressure_ramps_and_inline_tables(tmp_path):
    path = write(tmp_path, """
        segment = [   # top-level keys come before the first table
            {type = "ramp", to = "20 mbar", rate = "1 kPa/s"},
            {type = "pressure_hold", duration = "1 min"},
            {type = "cycle", low = "1 kPa", high = "4 kPa", rate = "500 Pa/s", n = 2},
        ]
        [protocol]
        control = "stress"
        frame_rate = "5 Hz"
        """)
    p = P.load_protocol(path)
    assert p.name == "proto" and p.frame_rate == 5.0
    assert kinds(p) == ["ramp", "hold", "ramp", "ramp", "ramp", "ramp"]
    assert p.steps[0].duration == pytest.approx(2.0) and p.steps[0].end == 2e3
    assert p.steps[1].duration == 60.0 and p.peak == 4e3
    bad = write(tmp_path, """
        segment = [
            {type = "ramp", to = "2 kPa", rate = "1 /s"},
        ]
        [protocol]
        control = "stress"
        """, "bad.toml")
    with pytest.raises(ProtocolError, match=r"bad\.toml:1: segment\[0\]\.rate: unit '/s' .* "
                                            r"is a strain rate, but a pressure rate"):
        P.load_protocol(bad)


def test_describe_shows_contact_search():
    text = P.load_protocol(EXAMPLES / "two_step_relaxation.toml").describe()
    assert "contact search: approach at 0.002 /s" in text and "0.05 N" in text


class _Dev:
    def __init__(self, **attrs):
        self.__dict__.update(attrs)


class _Rig:
    def __init__(self, **devices):
        self.devices = devices
        for role, dev in devices.items():
            setattr(self, role, dev)


def test_rig_capabilities_from_device_interfaces():
    p4 = P.standard(4)
    rig = _Rig(stage=_Dev(travel_limits=(0.0, 0.025), max_velocity=1.5e-3), force=_Dev())
    lim = P.rig_capabilities(rig, p4)
    assert lim.max_strain == pytest.approx(0.025 / 0.0903)
    assert lim.max_rate == pytest.approx(1.5e-3 / 0.0903)
    near = P.rig_capabilities(rig, p4, contact_position=0.021)      # 4 mm left below contact
    with pytest.raises(ProtocolError, match="exceeds the rig's maximum"):
        p4.validate(near)
    p7 = P.standard(7)
    stress_rig = _Rig(pressure=_Dev(limits=(0.0, 8e3)), strain=_Dev())
    assert P.rig_capabilities(stress_rig, p7).pressure_range == (0.0, 8e3)
    with pytest.raises(ProtocolError, match="outside the controller's range"):
        p7.validate(P.rig_capabilities(stress_rig, p7))
    with pytest.raises(ProtocolError, match="needs pressure \\+ strain but the rig has no "
                                            "pressure, strain device"):
        P.rig_capabilities(rig, p7)
    ranges = P.DeviceRanges(frozenset({"stage", "force"}), travel_limits=(0.0, 0.025),
                            max_velocity=1.5e-3)               # as the GUI's devices report
    assert P.rig_capabilities(ranges, p4) == lim
    with pytest.raises(ValueError, match="pressure controller's limits are not known"):
        P.rig_capabilities(P.DeviceRanges(frozenset({"pressure", "strain"})), p7)


@pytest.mark.parametrize("text, value", [
    ("5", 5), ("0.09", 0.09), ("true", True), ("2e-3 /s", "2e-3 /s"), ("4 %", "4 %"),
    (" 3e-5, 1e-3 ", "3e-5, 1e-3"),
])
def test_parse_override(text, value):
    assert P.parse_override("k", text) == value


def test_cli_round_trip_of_overrides_and_sources(tmp_path):
    sets = {k: P.parse_override(k, v) for k, v in
            [("rate", "2e-3 /s"), ("cycles", "3"), ("height", "0.09")]}
    p = P.load_protocol("p4", **sets)
    assert p.params["rate"] == 2e-3 and p.params["cycles"] == 3 and p.height == 0.09
    recorded = json.loads(json.dumps(p.source()))
    assert P.protocol_from_source(recorded) == p
    assert P.protocol_from_source("p4", **sets).steps == p.steps
    script = EXAMPLES / "pressure_staircase.py"
    assert P.protocol_from_source(str(script), levels=1).peak == 10e3
    with pytest.raises(ProtocolError, match="recorded no protocol source"):
        P.protocol_from_source(None)
