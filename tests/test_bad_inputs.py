"""Bad input across every sub-command, in one table: each case is what a user might type,
the exit code it must get and a pattern its message must match — a message that names the
thing typed (the option, the file and line, the key) and what is wrong.

Classes (the ``kind`` of a case):
    option   a bad option value: refused by the one reader of :mod:`app.cli.options` (or the
             command's own check) naming ``--OPTION``; exit 2 before any rig is built
    file     a rig or protocol file with a fault: the file, its line and key are named; exit 2
    source   a name or path that is not there (file, folder, preset, protocol); exit 2
    refuse   accepted before although wrong (issue 25): now refused naming both sides
    bounded  work beyond a documented maximum, or input that cannot be given (closed stdin)
    output   an output location that cannot be (a loop of symbolic links): named, exit 2

The table runs as in-process ``main([...])`` calls (speed); a handful run as subprocesses
for the exit-code path of the console command.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest

from app.cli import main

REPO = Path(__file__).resolve().parents[1]
LAB_3D = str(REPO / "drivers" / "rigs" / "lab-3d.toml")


@dataclass(frozen=True)
class Case:
    """One bad input: ``argv`` may hold ``{tmp}`` (a fresh folder), ``{files}`` (the folder
    of :func:`bad_files`) and ``{run}`` (a recorded run folder)."""

    kind: str
    argv: tuple[str, ...]
    code: int
    pattern: str
    before_rig: bool = True     # the refusal comes before any rig is built
    stdin: str | None = None    # what standard input holds (None: left as pytest has it)

    @property
    def command(self) -> str:
        words = [a for a in self.argv[:2] if not a.startswith("-")]
        two = {"rig", "calibrate", "model", "report", "emulate"}
        return " ".join(words[:2]) if words and words[0] in two else self.argv[0]

    @property
    def id(self) -> str:
        return " ".join(self.argv)[:90]


def option(argv: str | tuple[str, ...], pattern: str, code: int = 2, **kw) -> Case:
    return Case("option", tuple(argv.split(" ¦ ")) if isinstance(argv, str) else argv, code,
                pattern, **kw)


# ------------------------------------------------------------------ generated option cases
def _quantity(prefix: tuple[str, ...], opt: str, wrong_unit: str, *, zero_ok: bool = False
              ) -> list[Case]:
    """The bad values of a quantity option that must be > 0 (>= 0 with ``zero_ok``)."""
    a = f"argument {re.escape(opt)}: "
    values = [("-1", a + "must be >=? 0"), ("nan", a + "is NaN"), ("inf", a + "is infinite"),
              ("abc", a + "cannot read a number in 'abc'"),
              ("5 parsec", a + "unknown unit 'parsec'"),
              (wrong_unit, a + f"unit '{re.escape(wrong_unit.split()[-1])}' in .* but")]
    if not zero_ok:
        values.append(("0", a + "must be > 0"))
    return [option(prefix + (opt, v), p) for v, p in values]


def _count(prefix: tuple[str, ...], opt: str, minimum: int = 0) -> list[Case]:
    """The bad values of a whole-number option (>= ``minimum``)."""
    a = f"argument {re.escape(opt)}: "
    values = [(str(minimum - 1), a + f"must be >= {minimum}, got {minimum - 1}"),
              ("2.5", a + "must be a whole number"), ("nan", a + "must be a whole number"),
              ("seven", a + "must be a whole number")]
    return [option(prefix + (opt, v), p) for v, p in values]


def _number(prefix: tuple[str, ...], opt: str, low: str, low_pattern: str) -> list[Case]:
    a = f"argument {re.escape(opt)}: "
    return [option(prefix + (opt, "nan"), a + "must be a finite number"),
            option(prefix + (opt, "inf"), a + "must be a finite number"),
            option(prefix + (opt, "lots"), a + "must be a number, got 'lots'"),
            option(prefix + (opt, low), a + low_pattern)]


RUN = ("run", "p1", "--no-figure")
COMMISSION = ("rig", "commission", "sim-3d", "--out", "{tmp}/c")
CALIBRATE = ("calibrate", "force", "--rig", "sim-3d", "--simulate-masses", "--points",
             "100 g", "--out", "{tmp}/cal.json")
DESIGN = ("design", "--model", "1a", "--protocol", "p1", "--out", "{tmp}/d.toml")
SWEEP = ("sweep", "p1", "--out", "{tmp}/s")

GENERATED: list[Case] = [
    *_count(RUN, "--seed"),
    *_quantity(RUN, "--acquire-rate", "5 mm"),
    *_quantity(RUN, "--record-rate", "2 s"),
    *_quantity(RUN, "--live-fit", "5 mm"),
    *_count(("rerun", "{run}"), "--seed"),
    *_count(("gui",), "--seed"),
    *_count(("fit", "{run}"), "--multistart"),
    *_count(("fit", "{run}"), "--seed"),
    *_count(("fit", "{run}"), "--max-samples"),
    *_count(("analyze", "{run}"), "--max-samples"),
    *_quantity(COMMISSION, "--noise-time", "2 mm"),
    *_quantity(COMMISSION, "--drift-time", "10 N"),
    *_quantity(COMMISSION, "--move", "0.5 s"),
    *_quantity(COMMISSION, "--position-tolerance", "20 kPa"),
    *_quantity(COMMISSION, "--settle-window", "1 Hz"),
    *_quantity(("rig", "commission", "sim-2d", "--out", "{tmp}/c"), "--pressure-step",
               "5 mm"),
    *_count(COMMISSION, "--seed"),
    *_quantity(CALIBRATE, "--settle", "2 mm", zero_ok=True),
    *_quantity(CALIBRATE, "--average", "5 N"),
    *_count(CALIBRATE, "--seed"),
    *_number(CALIBRATE, "--max-nonlinearity", "-1", "must be > 0, got -1"),
    *_number(CALIBRATE, "--max-repeatability", "0", "must be > 0, got 0"),
    *_number(CALIBRATE, "--sim-true-error", "-1", "must be > -1, got -1"),
    *_count(SWEEP, "--jobs", minimum=1),
    *_count(SWEEP, "--seed"),
    *_quantity(DESIGN, "--budget", "2 mm"),
    *_quantity(DESIGN, "--sigma", "1 s"),
    *_count(DESIGN, "--show", minimum=1),
]

# ------------------------------------------------------------------ written by hand
A = "argument "
HAND: list[Case] = [
    # the option, not the built-in rig file (issue 25's first class)
    option(CALIBRATE[:4] + ("--seed", "-3"), A + "--seed: must be >= 0, got -3"),
    option(CALIBRATE[:4] + ("--sim-true-error", "1"), A + "--sim-true-error: must be < 1"),
    option(RUN + ("--acquire-rate", "1e12", "--out", "{tmp}/r"),
           r"^softrig: error: --acquire-rate 1e\+12 S/s: the rig sim-3d refuses it: force: "
           r"rate .* outside \(0, 250000\]", before_rig=False),
    option(("run", "p7", "--acquire-rate", "100", "--out", "{tmp}/r", "--rig", "sim-2d"),
           r"--acquire-rate 100 S/s: the rig sim-2d refuses it: .*at most 50 readings/s",
           before_rig=False),
    option(RUN + ("--acquire-rate", "100", "--out", "{tmp}/r", "--rig", "sim-2d"),
           r"--acquire-rate 100 S/s: the rig sim-2d has no force device for it to apply to "
           r"\(devices: pressure, strain\)", before_rig=False),
    option(CALIBRATE + ("--gravity", "981"), A + r"--gravity: must be <= 9\.9 m/s\^2"),
    option(CALIBRATE + ("--gravity", "9.81 m"), A + "--gravity: unit 'm' in '9.81 m'"),
    option(CALIBRATE + ("--gravity", "nan"), A + "--gravity: is NaN"),
    option(CALIBRATE[:4] + ("--points", "100 parsec"),
           r"--points: load: '100 parsec' is neither a mass"),
    option(CALIBRATE[:4] + ("--points", "-100 g"), r"--points: .*must not be negative"),
    option(CALIBRATE[:4] + ("--points", "1 kg, lots"), r"--points: load: 'lots'"),
    option(("calibrate", "force", "--rig", "sim-2d", "--simulate-masses", "--points",
            "100 g"), r"rig sim-2d has no force sensor to calibrate"),
    option(("calibrate", "force", "--rig", LAB_3D, "--simulate-masses", "--points", "100 g"),
           r"simulated rigs only; .*lab-3d.toml has a real force sensor \('ni_usb6211'\)"),
    option(("rig", "commission", "sim-3d", "--pressure-step", "1 kPa"),
           r"--pressure-step: rig sim-3d has no pressure controller"),
    option(("rig", "commission", "sim-3d", "--skip", "nope"),
           r"unknown step\(s\) nope for --skip; steps: identity"),
    option(("rig", "commission", "sim-3d", "--noise-time", "-inf"),
           A + "--noise-time: expected one argument"),
    option(RUN + ("--full-rate-segments", "a,b"),
           A + "--full-rate-segments: expects step indices like 0,2,5: .*'a'"),
    option(RUN + ("--full-rate-segments", "1,-2"),
           A + "--full-rate-segments: expects step indices .*must be >= 0, got -2"),
    option(RUN + ("--full-rate-segments", ","),
           A + "--full-rate-segments: expects step indices like 0,2,5, got ','"),
    option(RUN + ("--full-rate-segments", "1.5"),
           A + "--full-rate-segments: .*whole number"),
    option(("run", "p3", "--record-rate", "10", "--full-rate-segments", "99"),
           r"--full-rate-segments: step 99 is not a step of p3, which has 21 steps"),
    option(("run", "p1", "--full-rate-segments", "4,5", "--dry-run"),
           r"--full-rate-segments: step 4, 5 is not a step of p1, which has 3 steps"),
    option(RUN + ("--set", "rate"), r"--set expects key=value, got 'rate'"),
    option(RUN + ("--set", "rate=nan"), r"^softrig: error: --set rate: is NaN"),
    option(RUN + ("--set", "rate=inf"), r"--set rate: is infinite"),
    option(RUN + ("--set", "hold="), r"--set hold: empty value"),
    option(RUN + ("--set", "rate=-1"), r"^softrig: error: --set rate: must be > 0 \(/s\), "
                                       r"got -1"),
    option(RUN + ("--set", "rate=2 mm"), r"--set rate: unit 'mm' in '2 mm' is a length"),
    option(RUN + ("--set", "strain=200 %"), r"--set strain: must be < 100 %, got 200 %"),
    option(RUN + ("--set", "strain=-5 %"), r"--set strain: must be > 0 %, got -5 %"),
    option(RUN + ("--set", "rat=2e-3"), r"unknown parameter 'rat' for p1 \(valid: height, "
                                        r"rate, strain, hold\)"),
    option(RUN + ("--set", "cycles=2.5"), r"unknown parameter 'cycles' for p1"),
    option(("run", "p3", "--set", "cycles=2.5"), r"--set cycles: must be a whole number"),
    option(SWEEP + ("--vary", "rate"), r"--vary 'rate': expected KEY=VALUE"),
    option(SWEEP + ("--vary", "rate=nan,1e-3"), r"^softrig: error: --vary rate: is NaN"),
    option(SWEEP + ("--vary", "rate=1e-3,-1"), r"--vary rate: must be > 0"),
    option(SWEEP + ("--vary", "rate=1e-3,"), r"--vary 'rate=1e-3,': expected KEY=VALUE"),
    option(SWEEP + ("--truth", "params.Q=1"), r"--truth params.Q: .*sim-3d.toml \[sim\] has "
                                              r"no table 'params'"),
    option(SWEEP + ("--truth", "height=nan"), r"--truth value 'nan' is not a finite number"),
    option(SWEEP + ("--vary", "rate=1e-3", "--vary", "rate=2e-3"), r"an axis is given twice"),
    option(DESIGN[:5] + ("--budget", "-2h"), A + "--budget: expected one argument"),
    option(("design", "--model", "1a", "--protocol", "p7"), r"p7 is stress-controlled",
           before_rig=False),
    option(("fit", "{run}", "--model", "burgers"), A + r"--model: invalid choice: 'burgers'"),
    option(("fit", "{run}", "--fix", "u_c"), r"--fix expects NAME=VALUE"),
    option(("fit", "{run}", "--fix", "u_c=2.6parsec"), r"unknown unit"),
    option(("fit", "{run}", "--fix", "u_c=nan"), r"u_c.*NaN"),
    option(("fit", "{run}", "--model", "kv", "--fix", "tau=3s"), r"tau is not a parameter of "
                                                                 r"kv"),
    option(("fit", "{run}", "--bound", "tau=10s"), r"--bound expects NAME=LOW:HIGH"),
    option(("fit", "{run}", "--bound", "tau=1e4s:10s"), r"--bound tau: lower bound 1e4 s is "
                                                        r"not below upper bound 10 s"),
    option(("fit", "{run}", "--target", "position"), A + r"--target: invalid choice"),
    option(("export", "{run}"), r"one of the arguments --csv --hdf5 is required"),
    option(("protocols", "display"), A + r"action: invalid choice: 'display'"),
    option(("emulate", "c863", "--address", "abc"), A + "--address: invalid int value"),
    option(("emulate", "c863", "--max-velocity", "nan"), r"max_velocity must be > 0, got nan"),
    option(("emulate", "c863", "--max-velocity", "-1"), r"max_velocity must be > 0"),
    option(("run",), r"the following arguments are required: protocol"),
    option(("calibrate", "force"), r"the following arguments are required: --rig"),
    option(("frobnicate",), A + r"command: invalid choice: 'frobnicate'"),
    # a NUL byte in anything typed
    *[option(argv, r"holds a NUL byte \(\\x00\): no file name or value can")
      for argv in (("run", "p1\x00.toml"), ("run", "p1", "--rig", "sim\x00-3d"),
                   ("rig", "check", "a\x00.toml"), ("fit", "run\x00"), ("export", "r\x00",
                                                                          "--csv"),
                   ("protocols", "show", "p\x001"), ("run", "p1", "--set", "rate=1\x00"))],
    # a name or a path that is not there
    Case("source", ("run", "p9"), 2, r"unknown protocol 'p9': expected p1 … p8"),
    Case("source", ("run", "{tmp}/nothing.toml"), 2, r"nothing.toml: file not found"),
    Case("source", ("run", "{tmp}/nothing.py"), 2, r"nothing.py: file not found"),
    Case("source", ("run", "p1.txt"), 2, r"unknown protocol 'p1.txt'"),
    Case("source", RUN + ("--rig", "sim-4d"), 2, r"rig configuration 'sim-4d' not found "
                                                 r"\(built-in rigs: sim-3d"),
    Case("source", RUN + ("--rig", "{tmp}"), 2, r"is a folder, not a rig .toml file"),
    Case("source", ("run", "p1", "--model", "9z", "--dry-run"), 2,
         r"--model '9z' is neither a preset, a fit.json nor a run folder"),
    Case("source", ("rerun", "{tmp}/none"), 2, r"run folder .*none does not exist"),
    Case("source", ("protocols", "show", "p9"), 2, r"unknown protocol 'p9'"),
    Case("source", ("model", "demo", "--preset", "9z"), 2, r"unknown SDVES preset '9z'"),
    Case("source", ("export", "{tmp}/none", "--csv"), 2, r"run folder .*none does not exist"),
    Case("source", ("export", "{tmp}", "--csv"), 2, r"metadata.json"),
    Case("source", ("fit", "{tmp}/none"), 2, r"run folder .*none does not exist"),
    Case("source", ("fit", "{run}", "--validate-on", "{tmp}/none"), 2,
         r"run folder .*none does not exist"),
    Case("source", ("analyze", "{tmp}/none"), 2, r"run folder .*none does not exist"),
    Case("source", ("analyze", "{run}", "--preset", "nope"), 2, r"unknown SDVES preset"),
    Case("source", ("analyze", "{run}", "--params", "{tmp}/none.json"), 2, r"none.json"),
    Case("source", ("analyze", "{run}", "--params", "{files}/not-json.json"), 2,
         r"not-json.json: not a readable JSON file"),
    Case("source", ("rig", "check", "{tmp}/none.toml"), 2,
         r"^softrig: error: rig configuration '.*none.toml' not found"),
    Case("source", ("rig", "commission", "sim-4d"), 2, r"rig configuration 'sim-4d' not found"),
    Case("source", ("calibrate", "force", "--rig", "sim-4d"), 2, r"'sim-4d' not found"),
    Case("source", ("design", "--model", "9z", "--protocol", "p1", "--out", "{tmp}/d.toml"),
         2, r"--model '9z' is neither a preset"),
    Case("source", ("sweep", "p1", "--rig", "{tmp}/none.toml", "--out", "{tmp}/s"), 2,
         r"none.toml' not found"),
    Case("source", ("sweep", "p1", "--rig", LAB_3D, "--out", "{tmp}/s"), 2,
         r"sweeps run on simulated rigs with a virtual clock"),
    # rig and protocol files: the file, the line, the key
    Case("file", RUN + ("--rig", "{files}/plm-preset.toml"), 2,
         r"plm-preset.toml:6: \[sim\] params: truth = \"plm\" needs a table of "
         r"power-law-memory parameters"),
    Case("file", RUN + ("--rig", "{files}/sdves-plm.toml"), 2,
         r"sdves-plm.toml:5: \[sim\] params: power-law-memory parameters .* need truth = "
         r"\"plm\""),
    Case("file", RUN + ("--rig", "{files}/typo.toml"), 2,
         r"typo.toml:5: \[limits\] max_froce: unknown key; did you mean `max_force`\?"),
    Case("file", RUN + ("--rig", "{files}/syntax.toml"), 2, r"syntax.toml:2: "),
    Case("file", RUN + ("--rig", "{files}/unit.toml"), 2,
         r"unit.toml:5: \[limits\] max_force: unit 'mm'"),
    Case("file", RUN + ("--rig", "{files}/nan.toml"), 2, r"nan.toml:5: \[limits\] max_force: "
                                                         r"is NaN"),
    Case("file", RUN + ("--rig", "{files}/capacity.toml"), 2,
         r"capacity.toml: \[limits\] max_force = 500 N is beyond what force can measure"),
    Case("file", ("rig", "check", "{files}/typo.toml"), 2, r"typo.toml:5: \[limits\] "
                                                           r"max_froce"),
    Case("file", ("run", "{files}/bad-rate.toml", "--dry-run"), 2,
         r"bad-rate.toml:8: segment\[0\].rate: unit 'm' .*is a length, but a strain rate"),
    Case("file", ("run", "{files}/bad-key.toml", "--dry-run"), 2, r"bad-key.toml:8: "
                                                                  r".*rat"),
    Case("file", ("protocols", "show", "{files}/bad-rate.toml"), 2, r"bad-rate.toml:8: "),
    Case("file", ("run", "{files}/bad-height.toml", "--dry-run"), 2,
         r"bad-height.toml:4: .*height: unit 's'"),
    Case("source", ("report", "numerics", "--out", "{files}/not-json.json"), 2,
         r"report folder.*not-json.json is a file, not a folder"),
    option(("report",), r"the following arguments are required: report_command"),
]

# ------------------------------------------------------------------ refuse, don't guess
REFUSE: list[Case] = [
    Case("refuse", ("fit", "{run}", "{run}", "--joint", "--no-figure"), 2,
         r"run1 \(RUN_DIR\) is the run .*run1 \(RUN_DIR\) given again: each run may be "
         r"given once \(a run counted twice shrinks the standard errors by √2"),
    Case("refuse", ("fit", "{run}", "{run}/.", "--model", "kv", "--no-figure"), 2,
         r"given again"),
    Case("refuse", ("fit", "{run}", "--validate-on", "{run}", "--no-figure"), 2,
         r"run1 \(--validate-on\) is the run .* \(RUN_DIR\) given again.*validating on a "
         r"fitted run is no validation"),
    Case("refuse", RUN + ("--rig", "{files}/plm-modes.toml", "--dry-run"), 2,
         r"plm-modes.toml:6: \[sim\] params: per_decade = 100000 over 3 decades .* gives "
         r"300001 modes, more than the maximum 300"),
    Case("refuse", RUN + ("--rig", "{files}/plm-list.toml", "--dry-run"), 2,
         r"plm-list.toml:6: \[sim\] params: PLMParams: 301 modes, more than the maximum 300"),
    *[Case("refuse", argv, 2, r"lying: metadata.json lists the columns \['time', .*\] but "
                              r"data.bin's header \['time', .*\]: the folder contradicts "
                              r"itself")
      for argv in (("fit", "{lying}", "--no-figure"), ("analyze", "{lying}", "--no-figure"),
                   ("export", "{lying}", "--csv", "--output", "{tmp}/x.csv"),
                   ("rerun", "{lying}", "--out", "{tmp}/r"))],
    *[Case("refuse", ("run", "p1", "--model", f"{{files}}/{name}", "--dry-run"), 2,
           rf"{name} \(on .*run1\): the covariance {why}")
      for name, why in (("ragged-cov.json", r"has rows of different lengths \[1, \d+\]: not "
                                            r"a matrix"),
                        ("text-cov.json", r"holds entries that are not numbers"),
                        ("flat-cov.json", r"must be a list of rows \(a matrix\)"))],
]

# ------------------------------------------------------------------ bounded work
M = r"\(the documented maximum\), got "
BOUNDED: list[Case] = [
    *[Case("bounded", CALIBRATE + (opt, value), 2, rf"argument {opt}: must be <= {most} s {M}")
      for opt, most in (("--average", 600), ("--settle", 600))
      for value in ("1e9", "601", "11 min")],
    *[Case("bounded", COMMISSION + (opt, value), 2, rf"argument {opt}: must be <= {most} s {M}")
      for opt, most in (("--noise-time", 60), ("--drift-time", 600))
      for value in ("1e9", f"{most + 1}", "2 h")],
    *[Case("bounded", ("calibrate", "force", "--rig", "sim-3d", "--out", "{tmp}/c.json",
                       *extra), 2,
           r"standard input is closed, so nobody can answer 'remove every load from the "
           r"cell, then press Enter': the calibration stopped and nothing was written",
           stdin="") for extra in ((), ("--points", "100 g"))],
    Case("bounded", ("calibrate", "force", "--rig", "sim-3d", "--out", "{tmp}/c.json",
                     "--points", "100 g"), 2, r"standard input is closed, so nobody can answer "
                                              r"'place 100 g \(0.98067 N\) on the cell",
         stdin="\n"),
    *[Case("bounded", ("run", "p1", "--set", f"hold={hold}", "--dry-run"), 2,
           r"--dry-run: p1 lasts .*, [\d.e+]+ samples at 100 S/s on the simulated twin, more "
           r"than the maximum 2e\+07") for hold in ("1e9", "60 h")],
    Case("bounded", SWEEP + ("--scheduler", "tcp://127.0.0.1:{port}"), 2,
         r"--scheduler tcp://127.0.0.1:\d+: no dask scheduler there \(connection refused\); "
         r"start one"),
    Case("bounded", SWEEP + ("--scheduler", "tcp://127.0.0.1"), 2,
         r"--scheduler tcp://127.0.0.1: expected tcp://HOST:PORT"),
    Case("bounded", SWEEP + ("--scheduler", "tcp://127.0.0.1:99999"), 2,
         r"--scheduler tcp://127.0.0.1:99999: expected tcp://HOST:PORT"),
]

# ------------------------------------------------------------------ a lab's day
QUEUE_FILES = {
    "colour.toml": '[[run]]\nprotocol = "p1"\ncolour = "blue"\n',
    "parsec.toml": '[[run]]\nrest = "1 parsec"\n',
    "nan-rest.toml": '[[run]]\nrest = "nan s"\n',
    "no-protocol.toml": '[[run]]\nsample = "HG-7"\n',
}
LAB_DAY: list[Case] = [
    Case("source", ("queue", "{tmp}/none.toml", "--rig", "sim-3d"), 2,
         r"queue file .*none.toml not found"),
    Case("file", ("queue", "{files}/colour.toml", "--rig", "sim-3d"), 2,
         r"colour.toml:3: run\[0\].colour: unknown key"),
    Case("file", ("queue", "{files}/parsec.toml", "--rig", "sim-3d"), 2,
         r"parsec.toml:2: run\[0\].rest: unknown unit 'parsec'"),
    Case("file", ("queue", "{files}/nan-rest.toml", "--rig", "sim-3d"), 2,
         r"nan-rest.toml:2: run\[0\].rest: .*NaN"),
    Case("file", ("queue", "{files}/no-protocol.toml", "--rig", "sim-3d"), 2,
         r"no-protocol.toml:\d+: run\[0\]"),
    Case("option", ("queue", "build", "p1", "--vary", "rate=a,b", "-o", "{tmp}/q.toml"), 2,
         r"cannot read a number in 'a'"),
    Case("option", ("runs", "list", "--since", "notadate"), 2,
         r"--since 'notadate': expected a date"),
    Case("option", ("runs", "list", "--sort", "nosuch"), 2, r"--sort nosuch: not a column"),
    Case("option", ("runs", "list", "--limit", "-1"), 2, r"--limit: must be >= 1, got -1"),
    Case("source", ("runs", "show", "{tmp}/nothing"), 2, r"no run '.*nothing' in"),
    Case("source", ("runs", "note", "{tmp}/nothing", "hello"), 2, r"no run '.*nothing' in"),
    *[Case("option", ("watch", "{tmp}", "--interval", v), 2, rf"--interval: {m}")
      for v, m in (("nan", "is NaN"), ("0", "must be > 0 s"), ("-1 s", "must be > 0 s"),
                   ("1 m", "unit 'm' in '1 m' is a length, but a duration"))],
    Case("option", ("watch", "{tmp}", "--stale", "-1"), 2, r"--stale: must be > 0 s"),
]

# ------------------------------------------------------------------ output locations
LOOP = r"{what} .*loop/a(/\w+)?: .*loop/a is a symbolic link that leads nowhere \(a loop of links"
OUTPUTS: list[Case] = [
    Case("output", argv, 2, LOOP.replace("{what}", what))
    for what, argv in (
        ("run folder", RUN + ("--out", "{files}/loop/a")),
        ("run folder", RUN + ("--out", "{files}/loop/a/run")),
        ("run folder", ("rerun", "{run}", "--out", "{files}/loop/a")),
        ("protocol file", DESIGN + ("--out", "{files}/loop/a")),
        ("CSV file", ("export", "{run}", "--csv", "--output", "{files}/loop/a")),
        ("fit output folder", ("fit", "{run}", "--out", "{files}/loop/a")),
        ("analysis output folder", ("analyze", "{run}", "--out", "{files}/loop/a")),
        ("calibration file", CALIBRATE + ("--out", "{files}/loop/a")),
        ("commissioning folder", ("rig", "commission", "sim-3d", "--out", "{files}/loop/a")),
        ("report folder", ("report", "numerics", "--out", "{files}/loop/a")),
        ("sweep folder", ("sweep", "p1", "--out", "{files}/loop/a")))]

CASES = GENERATED + HAND + REFUSE + BOUNDED + LAB_DAY + OUTPUTS

RIG_HEAD = 'name = "bad"\n[clock]\ntype = "virtual"\n'
DEVICES = '[devices.stage]\nbackend = "sim"\n[devices.force]\nbackend = "sim"\n'
PLM = ('{a = 40.0, k = 2.7e9, b = 8.0, u_c = 0.0026, G = 30.0, beta = 0.3, theta_min = 1.0, '
       'theta_max = 1000.0}')
FILES = {
    "plm-preset.toml": RIG_HEAD + '[sim]\ntruth = "plm"\nparams = "1a"\n' + DEVICES,
    "sdves-plm.toml": RIG_HEAD + f'[sim]\nparams = {PLM}\n' + DEVICES,
    "typo.toml": RIG_HEAD + '[limits]\nmax_froce = 5.0\n' + DEVICES,
    "syntax.toml": 'name = "bad"\n[clock\n',
    "unit.toml": RIG_HEAD + '[limits]\nmax_force = "5 mm"\n' + DEVICES,
    "nan.toml": RIG_HEAD + '[limits]\nmax_force = nan\n' + DEVICES,
    "capacity.toml": RIG_HEAD + '[limits]\nmax_force = 500.0\n' + DEVICES,
    "bad-rate.toml": '[protocol]\nname = "x"\ncontrol = "strain"\nheight = "88 mm"\n'
                     '[[segment]]\ntype = "ramp"\nto = "3 %"\nrate = "2e-3 m"\n',
    "bad-key.toml": '[protocol]\nname = "x"\ncontrol = "strain"\nheight = "88 mm"\n'
                    '[[segment]]\ntype = "ramp"\nto = "3 %"\nrat = "2e-3 /s"\n',
    "bad-height.toml": '[protocol]\nname = "x"\ncontrol = "strain"\nheight = "88 s"\n'
                       '[[segment]]\ntype = "ramp"\nto = "3 %"\nrate = "2e-3 /s"\n',
    "not-json.json": "{nope",
    "plm-modes.toml": RIG_HEAD + '[sim]\ntruth = "plm"\nparams = ' + PLM.replace(
        "}", ", per_decade = 100000}") + "\n" + DEVICES,
    "plm-list.toml": RIG_HEAD + '[sim]\ntruth = "plm"\nparams = {a = 40.0, k = 2.7e9, '
                     'b = 8.0, u_c = 0.0026, g = [' + ", ".join(["1.0"] * 301) + '], theta = ['
                     + ", ".join(f"{1 + i}.0" for i in range(301)) + ']}\n' + DEVICES,
}


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("bad-files")
    for name, text in {**FILES, **QUEUE_FILES}.items():
        (folder / name).write_text(text)
    (folder / "loop").mkdir()
    (folder / "loop" / "a").symlink_to("b")       # a → b → a: a loop of links
    (folder / "loop" / "b").symlink_to("a")
    return folder


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> Path:
    from tests.test_fit import _write_strain_run

    return _write_strain_run(tmp_path_factory.mktemp("runs") / "run1")


@pytest.fixture(scope="module")
def lying_run(recorded_run: Path, tmp_path_factory) -> Path:
    """The recorded run with metadata.json's column list no longer data.bin's (two columns
    swapped): which one lies cannot be known."""
    import json
    import shutil

    folder = tmp_path_factory.mktemp("lie") / "lying"
    shutil.copytree(recorded_run, folder)
    meta = json.loads((folder / "metadata.json").read_text())
    cols = meta["columns"]
    cols[1], cols[2] = cols[2], cols[1]
    (folder / "metadata.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture(scope="module")
def fit_files(recorded_run: Path, bad_files: Path) -> Path:
    """fit.json of the recorded run (softrig fit), and copies with a malformed covariance."""
    import json

    out = bad_files / "fit"
    assert main(["fit", str(recorded_run), "--model", "sdves", "--no-figure", "--out",
                 str(out)]) == 0
    data = json.loads((out / "fit.json").read_text())
    fit = data["models"]["sdves"]
    good = fit["cov"]
    for name, cov in (("ragged-cov.json", [good[0][:1], *good[1:]]),
                      ("text-cov.json", [["x"] * len(row) for row in good]),
                      ("flat-cov.json", 5)):
        fit["cov"] = cov
        fit.pop("cov_factor", None)
        (bad_files / name).write_text(json.dumps(data))
    return bad_files


@pytest.fixture(scope="module")
def closed_port() -> int:
    """A local TCP port nothing listens at (bound, then released)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _argv(case: Case, tmp: Path, files: Path, run: Path, lying: Path, port: int) -> list[str]:
    return [a.replace("{tmp}", str(tmp)).replace("{files}", str(files))
            .replace("{run}", str(run)).replace("{lying}", str(lying))
            .replace("{port}", str(port)) for a in case.argv]


def _call(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:         # a sub-command with its own parser (emulate c863)
        code = int(exc.code) if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, tmp_path, bad_files, recorded_run, lying_run, fit_files,
                   closed_port, capsys, monkeypatch):
    if case.before_rig and case.kind == "option":
        import rigs

        def no_rig(*args, **kwargs):
            raise AssertionError("a rig was built before the bad option was refused")
        monkeypatch.setattr(rigs, "build_rig", no_rig)
    if case.stdin is not None:
        import io

        monkeypatch.setattr(sys, "stdin", io.StringIO(case.stdin))
    code, err = _call(_argv(case, tmp_path, bad_files, recorded_run, lying_run, closed_port),
                      capsys)
    assert "Traceback" not in err and "internal error" not in err, err
    assert code == case.code, err
    assert re.search(case.pattern, err, re.MULTILINE), err


def test_the_table_covers_every_sub_command_and_is_large_enough():
    """At least 150 bad inputs (issue 25), every sub-command with some."""
    from app.cli import build_parser

    by_command = Counter(c.command for c in CASES)
    sub = build_parser()._subparsers._group_actions[0].choices   # type: ignore[union-attr]
    covered = {c.split()[0] for c in by_command}
    assert set(sub) <= covered, set(sub) - covered
    assert len(CASES) >= 150, len(CASES)
    assert len({(c.argv, c.stdin) for c in CASES}) == len(CASES), "a case is listed twice"


# ------------------------------------------------------------------ the console command
def _softrig(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.entry", *argv], cwd=REPO,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})


@pytest.mark.parametrize("argv, code, pattern", [
    (("run", "p1", "--seed", "-3"), 2, r"argument --seed: must be >= 0, got -3"),
    (("rig", "commission", "sim-3d", "--noise-time", "nan"), 2, r"--noise-time: is NaN"),
    (("rig", "check", "none.toml"), 2, r"'none.toml' not found"),
    (("run", "p1", "--rig", LAB_3D, "--no-figure"), 1, r"device not available: stage"),
])
def test_console_exit_codes(argv, code, pattern, tmp_path):
    done = _softrig(*argv)
    assert done.returncode == code, done.stderr
    assert re.search(pattern, done.stderr) and "Traceback" not in done.stderr


def test_a_missing_optional_package_exits_1_as_the_readme_says(tmp_path):
    """README: a missing optional package is a failure at run time (1), not bad input."""
    fake = tmp_path / "site"
    (fake / "mpmath").mkdir(parents=True)
    (fake / "mpmath" / "__init__.py").write_text("raise ImportError('no mpmath here')\n")
    done = _softrig("report", "numerics", "--out", str(tmp_path / "r"),
                    env={"PYTHONPATH": f"{fake}{os.pathsep}{REPO}"})
    assert done.returncode == 1, done.stderr
    assert "softrig[report]" in done.stderr and not (tmp_path / "r").exists()


def test_gui_without_pyqt_exits_1(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "PyQt6", None)
    code, err = _call(["gui"], capsys)
    assert code == 1 and "pip install 'softrig[gui]'" in err


def test_readme_states_the_exit_codes_the_code_uses():
    from app.cli import errors

    readme = " ".join((REPO / "README.md").read_text().split())
    assert re.search(r"`1` failure at run time \([^)]*missing optional package", readme)
    assert "`2` bad input or usage" in readme
    assert (errors.EXIT_OK, errors.EXIT_FAILURE, errors.EXIT_USAGE) == (0, 1, 2)


def test_commissioning_an_unreferenced_axis_names_the_cause(tmp_path, capsys):
    """--skip stage-reference leaves the axis unreferenced: the move step says so (it said
    "no room for a 0.5 mm move inside the travel window")."""
    code = main(["rig", "commission", "sim-3d", "--skip", "stage-reference", "--out",
                 str(tmp_path / "c")])
    out = capsys.readouterr().out
    assert code == 1 and "no room" not in out
    assert "stage-move: FAILED: the axis is not referenced, so its position means nothing: " \
           "do not skip stage-reference" in out
