"""Fuzzing the rig-file and protocol-file readers (hypothesis): arbitrary bytes and mutated
valid files give only the documented error (RigConfigError / ProtocolError, both
ValueErrors with a message naming the file), finish, and never modify the input file.
Examples per test: see ``EXAMPLES``."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocols
from protocols.files import dump_toml, load_toml
from protocols.plan import ProtocolError
from rigs import RigConfigError, build_rig, builtin_rig_path, read_rig_file

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = 150
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

RIG_SEEDS = [builtin_rig_path("sim-3d").read_text(), builtin_rig_path("sim-2d").read_text(),
             (REPO / "drivers" / "rigs" / "lab-3d.toml").read_text(),
             (REPO / "drivers" / "rigs" / "lab-2d.toml").read_text()]
PROTOCOL_SEEDS = [(REPO / "protocols" / "examples" / "two_step_relaxation.toml").read_text(),
                  *(dump_toml(protocols.standard(n)) for n in (1, 2, 7, 8))]

_SCALARS = st.one_of(
    st.integers(min_value=-10**12, max_value=10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda x: "nan" if x != x else ("inf" if x == float("inf") else
                                        ("-inf" if x == float("-inf") else repr(x)))),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=12).map(lambda t: '"' + t.replace("\\", "").replace('"', "") + '"'),
    st.sampled_from(['"50 N"', '"10 kPa"', '"4 %"', '"2e-3 /s"', '"1000 s"', '"1 mm"', "[]",
                     "[1.0, 2.0]", "{}", '"sim"', '"virtual"', "1e400", "-0.0", "0"]),
)


@st.composite
def mutated(draw, seeds: list[str]) -> str:
    """A valid file with 1–4 random edits: a line dropped, duplicated or swapped, a value
    replaced, a key renamed, a character inserted, the text cut."""
    lines = draw(st.sampled_from(seeds)).splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "dup", "swap", "value", "key", "char", "cut"]))
        if op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "value" and "=" in lines[i]:
            lines[i] = lines[i].split("=", 1)[0] + "= " + draw(_SCALARS)
        elif op == "key" and "=" in lines[i]:
            key = draw(st.from_regex(r"[a-z_]{1,12}", fullmatch=True))
            lines[i] = key + " =" + lines[i].split("=", 1)[1]
        elif op == "char":
            k = draw(st.integers(0, len(lines[i])))
            lines[i] = lines[i][:k] + draw(st.characters()) + lines[i][k:]
        elif op == "cut":
            lines = lines[:i]
    return "\n".join(lines) + "\n"


def _written(data: bytes) -> Path:
    fd, name = tempfile.mkstemp(suffix=".toml")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


def _read_unchanged(path: Path, read) -> None:
    before = (path.read_bytes(), path.stat().st_mtime_ns)
    try:
        read(path)
    finally:
        after = (path.read_bytes(), path.stat().st_mtime_ns)
        path.unlink()
    assert after == before


def _read_and_build_rig(path: Path) -> None:
    try:
        config, _ = read_rig_file(path)
    except RigConfigError as exc:
        assert str(exc)
        return
    if any(spec["backend"] not in ("sim",) for spec in config["devices"].values()):
        return                              # real back-ends: checking is enough here
    try:
        build_rig(path).close()
    except RigConfigError as exc:
        assert str(path) in str(exc)


def _read_protocol(path: Path) -> None:
    try:
        load_toml(path)
    except ProtocolError as exc:
        assert str(exc)


@FUZZ
@given(st.binary(max_size=3000))
def test_rig_reader_on_arbitrary_bytes(data):
    _read_unchanged(_written(data), _read_and_build_rig)


@FUZZ
@given(mutated(RIG_SEEDS))
def test_rig_reader_on_mutated_rig_files(text):
    _read_unchanged(_written(text.encode("utf-8", "surrogatepass")), _read_and_build_rig)


@FUZZ
@given(st.binary(max_size=3000))
def test_protocol_reader_on_arbitrary_bytes(data):
    _read_unchanged(_written(data), _read_protocol)


@FUZZ
@given(mutated(PROTOCOL_SEEDS))
def test_protocol_reader_on_mutated_protocol_files(text):
    _read_unchanged(_written(text.encode("utf-8", "surrogatepass")), _read_protocol)


@pytest.mark.parametrize("text", RIG_SEEDS)
def test_the_seed_files_are_valid(text):
    _read_unchanged(_written(text.encode()), lambda p: read_rig_file(p))
