"""A run folder's name never leaves the runs folder (issue 29): whatever a protocol is named,
the folder the CLI and the GUI make for it lies directly inside the folder they were given."""
from __future__ import annotations

import json
import re

import pytest

from app.cli import main
from app.services.run_folders import safe_name, unique_run_folder

HOSTILE = ["../../../x", "..", ".", "/etc/passwd", "a/../../b", "..\\..\\win", " ", "",
           "name with spaces", ".hidden", "-", "x" * 500, "pé/üx", "a\x00b", "~/home", "\n"]


@pytest.mark.parametrize("name", HOSTILE)
def test_every_name_makes_a_folder_directly_inside_the_base(tmp_path, name):
    folder = unique_run_folder(tmp_path, name)
    assert folder.resolve().parent == tmp_path.resolve()
    assert re.fullmatch(r"\d{8}-\d{6}-[A-Za-z0-9._+-]+", folder.name)
    assert not safe_name(name).startswith(".") and len(safe_name(name)) <= 80


def test_names_that_differ_only_in_unsafe_characters_get_their_own_folders(tmp_path):
    first = unique_run_folder(tmp_path, "../x")
    first.mkdir()
    second = unique_run_folder(tmp_path, "/x")
    assert second != first and second.parent == first.parent


def test_a_protocol_named_to_escape_is_run_inside_the_runs_folder(tmp_path, monkeypatch):
    data = tmp_path / "data"
    monkeypatch.setenv("SOFTRIG_DATA", str(data))
    monkeypatch.chdir(tmp_path)
    proto = tmp_path / "escape.toml"
    proto.write_text('[protocol]\nname = "../../../escaped"\ncontrol = "strain"\n'
                     'height = "88.15 mm"\n\n[[segment]]\ntype = "ramp"\nto = "0.2 %"\n'
                     'rate = "1e-2 /s"\n', encoding="utf-8")
    assert main(["run", str(proto), "--rig", "sim-3d", "--no-figure"]) == 0
    made = [p for p in (data / "runs").iterdir() if p.is_dir()]
    assert len(made) == 1 and made[0].name.endswith("-escaped")
    assert json.loads((made[0] / "metadata.json").read_text())["status"] == "completed"
    assert not list(tmp_path.glob("escaped*")) and not (tmp_path.parent / "escaped").exists()
