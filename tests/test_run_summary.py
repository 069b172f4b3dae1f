"""A run's summary text (app.services.run_summary), shared by `softrig run`, the GUI's Run
panel and History: the recorded summary read back is the summary the run ended with."""
from __future__ import annotations

import json
import math

import pytest

from app.cli import main
from app.services.run_summary import recorded_summary_lines, summary_lines
from protocols.engine import RunSummary
from protocols.engine.result import Coverage

SUMMARY = RunSummary(
    "strain", peak=0.125, final=1e-3, minimum=-2e-4, model_rms_error=4e-4, samples=1000,
    duration=10.0, coverage={"force": Coverage("force", 10.0, 9.5, 1000, 2, ((3.0, 3.5),))},
    model={"band_outside_fraction": 0.05, "parameter_band_outside_fraction": 0.5,
           "rms_standardised_residual": 1.1, "max_standardised_residual": 4.0,
           "model_band_samples": 990, "model_adequate": False, "model_inadequate_since": 2.0,
           "model_inadequate_first_flagged": 3.5, "model_inadequate_residual_sigma": 3.2})


def test_a_summary_survives_its_json_round_trip():
    recorded = json.loads(json.dumps(SUMMARY.as_dict()))
    back = RunSummary.from_dict("strain", recorded)
    assert back == SUMMARY and back.as_dict() == SUMMARY.as_dict()
    stress = RunSummary("stress", peak=0.02, samples=5, duration=1.0)
    assert RunSummary.from_dict("stress", json.loads(json.dumps(stress.as_dict()))) == stress


def test_the_lines_hold_every_figure_in_its_unit():
    lines = summary_lines("p1", "aborted", "limit tripped: force", SUMMARY, "/runs/x")
    text = "\n".join(lines)
    assert lines[0] == "p1: aborted (limit tripped: force)"
    assert "peak force      0.125 N" in text and "min force       -0.0002 N" in text
    assert "outside ±2σ band 5 % of 990 samples" in text and "50 % outside the parameter" in text
    assert "MODEL INADEQUATE since t = 2.0 s (flagged at 3.5 s), residuals 3.2 σ" in text
    assert "checked         force 95 % of the watched time" in text
    assert lines[-2:] == ["  samples 1000, duration 10.0 s", "  run folder      /runs/x"]
    empty = summary_lines("p8", "failed", "", RunSummary("stress"))
    assert empty[:2] == ["p8: failed", "  no samples recorded"]


def test_a_run_cut_off_has_no_summary_and_says_so():
    lines = recorded_summary_lines({"protocol": {"name": "p6"}, "status": "running"}, "/r")
    assert lines == ["p6: running", "  no summary recorded (the run did not end through "
                     "softrig)", "  run folder      /r"]


def test_a_recorded_run_reads_back_as_softrig_run_printed_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SOFTRIG_DATA", str(tmp_path))
    out = tmp_path / "run"
    assert main(["run", "p3", "--rig", "sim-3d", "--set", "cycles=1", "--out", str(out),
                 "--no-figure"]) == 0
    printed = capsys.readouterr().out.splitlines()
    meta = json.loads((out / "metadata.json").read_text())
    lines = recorded_summary_lines(meta, out)
    assert printed[-len(lines):] == lines
    assert not math.isnan(meta["summary"]["peak_force"])
    assert pytest.approx(meta["summary"]["peak_force"], rel=1e-5) == float(
        lines[1].split()[2])


def test_a_summary_of_an_older_version_or_edited_by_hand_still_reads():
    old = {"protocol": {"name": "p1", "control": "strain"}, "status": "completed",
           "summary": {"peak_force": 0.1, "samples": 10, "model_adequate": False,
                       "model_band_samples": 10}}
    text = "\n".join(recorded_summary_lines(old))
    assert "MODEL INADEQUATE since t = nan s" in text and "outside ±2σ band nan" in text
    edited = {**old, "summary": {"peak_force": "a lot", "samples": 10}}
    assert recorded_summary_lines(edited)[1].startswith("  summary unreadable: ")
