"""core: the one unit table, the value checks and the strict JSON encoder."""
from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.jsonio import dumps, to_jsonable, write_json
from core.units import UNITS, UnitError, display_scale, format_quantity, parse_quantity, unit_factor
from core.validate import ValidationError, closest, count, finite, in_range, non_negative, positive


# ------------------------------------------------------------------------------ units
@pytest.mark.parametrize("text, dim, si", [
    ("2 mm", "length", 0.002), ("150 um", "length", 150e-6), ("150 µm", "length", 150e-6),
    ("3 nm", "length", 3e-9), ("10 kPa", "pressure", 10_000.0), ("200 mbar", "pressure", 2e4),
    ("4 %", "strain", 0.04), (0.04, "strain", 0.04), ("10 min", "time", 600.0),
    ("1 h", "time", 3600.0), ("2e-3 /s", "rate", 0.002), ("12 %/min", "rate", 0.12 / 60),
    ("50 mN", "force", 0.05), ("0.2 mm/s", "velocity", 2e-4), ("12 mm^2", "area", 12e-6),
    ("50 N/mm", "stiffness", 5e4), ("5 V", "voltage", 5.0), ("2 mV/V", "bridge", 2e-3),
    ("0.2 N/V", "sensitivity", 0.2), ("1/600 Hz", "frequency", 1 / 600),
    ("2.73G", "prefixed", 2.73e9), ("-4", "number", -4.0), ("1 kPa/s", "pressure_rate", 1e3),
])
def test_parse_quantity_si_values(text, dim, si):
    # the expected SI values are written out by hand from the unit definitions
    assert parse_quantity(text, dim) == pytest.approx(si, rel=1e-15)


def test_decimal_sub_units_read_back_to_the_nearest_double():
    # exact division: "3.5 %" is the double nearest 0.035, not 3.5 * 0.01
    assert parse_quantity("3.5 %", "strain") == 0.035
    assert parse_quantity("88.15 mm", "length") == 0.08815


@pytest.mark.parametrize("text, dim, match", [
    ("1000 s", "rate", "is a duration, but a strain rate is expected"),
    ("10 MHz", "frequency", "unknown unit 'MHz'"),
    ("1000", "time", "has no unit"),
    ("nan /s", "rate", "is NaN"),
    ("1e400 m", "length", "is infinite"),
    ("1e306 kN", "force", "is infinite"),       # finite number, infinite in SI
    ("fast", "rate", "cannot read a number"),
    (True, "time", "expected a duration"),
    ("1/0 Hz", "frequency", "division by zero"),
    ("3 mm", "number", "is a length, but a plain number is expected"),
    ([1], "length", "expected a length"),
])
def test_parse_quantity_errors_name_the_reason(text, dim, match):
    with pytest.raises(UnitError, match=match) as err:
        parse_quantity(text, dim, name="ramp.rate")
    assert isinstance(err.value, ValidationError)
    assert str(err.value).startswith("ramp.rate: ")


def test_bare_si_accepts_a_plain_number_only_when_asked():
    assert parse_quantity("0.0026", "length", bare_si=True) == 0.0026
    with pytest.raises(UnitError, match="has no unit"):
        parse_quantity("0.0026", "length")


def test_unknown_dimension_is_a_programming_error():
    with pytest.raises(ValueError, match="unknown dimension 'furlongs'"):
        parse_quantity("1 m", "furlongs")


def test_every_unit_of_every_dimension_parses_to_its_factor():
    for dim, table in UNITS.items():
        for unit, factor in table.items():
            assert parse_quantity(f"7 {unit}".strip(), dim) == pytest.approx(7 * float(factor))


@pytest.mark.parametrize("value, unit, text", [
    (0.0021, "mm", "2.1 mm"), (12_345.0, "kPa", "12.35 kPa"), (0.04, "%", "4 %"),
    (0.05, "mN", "50 mN"), (1.5, "N", "1.5 N"), (float("nan"), "mm", "nan mm"),
    (2.5e-4, "um", "250 um"), (3.0, "furlong", "3 furlong"),
])
def test_format_quantity(value, unit, text):
    assert format_quantity(value, unit) == text


def test_format_quantity_digits():
    assert format_quantity(math.pi * 1e-3, "mm", digits=7) == "3.141593 mm"


def test_display_scale_and_factor():
    assert display_scale("mm") == 1000.0 and display_scale("kPa") == 0.001
    assert display_scale("%") == 100.0 and display_scale("unknown") == 1.0
    assert float(unit_factor("mbar")) == 100.0
    with pytest.raises(KeyError):
        unit_factor("parsec")


@given(st.text(max_size=40), st.sampled_from(sorted(UNITS)))
def test_parse_quantity_never_raises_anything_but_unit_error(text, dim):
    try:
        v = parse_quantity(text, dim)
    except UnitError:
        return
    assert math.isfinite(v)


# ------------------------------------------------------------------------------ validate
@pytest.mark.parametrize("check, args, match", [
    (finite, (float("nan"), "x"), "x: is NaN"),
    (finite, (math.inf, "x"), r"x: is infinite \(inf\)"),
    (finite, ("1.5", "x"), "x: must be a number, got '1.5'"),
    (finite, (True, "x"), "must be a number"),
    (positive, (0.0, "rate"), "rate: must be > 0, got 0"),
    (positive, (-2.0, "rate"), "must be > 0"),
    (non_negative, (-1e-9, "hold"), "hold: must be >= 0, got -1e-09"),
    (count, (-5, "multistart"), "multistart: must be >= 0, got -5"),
    (count, (2.5, "n"), "must be a whole number >= 0, got 2.5"),
    (count, (True, "n"), "must be a whole number"),
    (in_range, (2.0, 0.0, 1.0, "f"), "f: must be between 0 and 1, got 2"),
    (in_range, (float("nan"), 0.0, 1.0, "f"), "is NaN"),
])
def test_checks_refuse_with_the_name_and_reason(check, args, match):
    with pytest.raises(ValidationError, match=match):
        check(*args)


def test_checks_return_converted_values():
    assert finite(np.float32(0.5), "x") == 0.5 and type(finite(3, "x")) is float
    assert positive(1e-300, "x") == 1e-300
    assert non_negative(0, "x") == 0.0
    assert count(3.0, "n", minimum=1) == 3 and count(np.int64(4), "n") == 4
    assert in_range(1.0, 0.0, 1.0, "x") == 1.0 and in_range(-5.0, -math.inf, 0.0, "x") == -5.0


def test_validation_error_keeps_reason_and_name():
    with pytest.raises(ValidationError) as err:
        positive(-1, "max_force", unit="N")
    assert err.value.name == "max_force" and err.value.reason == "must be > 0 (N), got -1"
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("key, valid, expected", [
    ("max_froce", ["max_force", "max_strain", "start_position"], "max_force"),
    ("start_positon", ["max_force", "start_position"], "start_position"),
    ("MAX_FORCE", ["max_force"], "max_force"),
    ("travel-min", ["travel_min", "travel_max"], "travel_min"),
    ("zzzz", ["max_force", "travel_min"], None),
    ("x", [], None),
])
def test_closest(key, valid, expected):
    assert closest(key, valid) == expected


# ------------------------------------------------------------------------------ jsonio
def test_non_finite_values_become_null_and_numpy_is_converted():
    obj = {"a": float("nan"), "b": [np.inf, -np.inf, 1.5], 3: np.float32(0.25),
           "arr": np.array([[1.0, np.nan], [2.0, 3.0]]), "i": np.int16(-7), "f": np.bool_(True),
           "t": (1, "x", None)}
    text = dumps(obj)
    back = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert back == {"a": None, "b": [None, None, 1.5], "3": 0.25,
                    "arr": [[1.0, None], [2.0, 3.0]], "i": -7, "f": True, "t": [1, "x", None]}
    assert "NaN" not in text and "Infinity" not in text


def test_to_jsonable_refuses_unknown_types():
    with pytest.raises(TypeError, match="cannot write a object as JSON"):
        to_jsonable({"x": object()})


def test_write_json_is_atomic_and_strict(tmp_path):
    target = tmp_path / "m.json"
    target.write_text("old")
    os.chmod(target, 0o640)
    write_json(target, {"v": float("-inf")})
    assert json.loads(target.read_text()) == {"v": None}
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640
    with pytest.raises(TypeError):
        write_json(target, {"v": object()})
    assert json.loads(target.read_text()) == {"v": None}       # untouched on failure
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]   # no temporary left


def test_write_json_missing_folder_is_an_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_json(tmp_path / "nope" / "m.json", {})


@given(st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(),
                    lambda c: st.lists(c) | st.dictionaries(st.text(), c), max_leaves=20))
def test_dumps_is_always_strict_json(obj):
    json.loads(dumps(obj), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))


def test_core_is_the_lowest_layer():
    """Importing core loads no other softrig package and nothing beyond stdlib + numpy."""
    import subprocess
    import sys

    code = ("import sys, core.units, core.validate, core.jsonio, core.tomllines; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'models', 'drivers', "
            "'protocols', 'sim_hardware', 'app', 'rigs', 'scipy', 'numba', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
