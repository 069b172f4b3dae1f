"""The figures the documentation quotes, computed again by the program and found in the
docs as printed: a change of the model, the presets or the run format that moves a quoted
number fails here, naming the doc and the figure, until the doc says what the program does.

Each test computes its figures with the public functions a user would call (SDVES, the
presets, the standard protocols, a run of the main job) and asserts that the quoted text,
with the figures formatted as the doc prints them, stands in the doc. Figures that take
minutes to compute (fits over several protocols, the lab rigs) are tied to the program by
their own tests (tests/test_lab_rigs.py, tests/test_honest_bands.py).
"""
from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

import models
import protocols
from protocols.engine import Runner, RunOptions
from protocols.standard import DEFAULT_P6_RATES
from rigs import build_rig
from rundata.recorder import read_run
from tests.doc_quotes import assert_quoted


def _phi2_twice(w: float) -> float:
    """2φ₂(w) = 2(e^w − 1 − w)/w², the fast-ramp limit of the viscous term over Eq. N4's."""
    return 2.0 * (math.expm1(w) - w) / (w * w)


def test_the_fast_ramp_limit_of_the_viscous_term():
    """docs/model.md: at τ ≪ the ramp's duration the viscous force is 2φ₂(w) times Eq. N4's
    c·u̇·(u/u_c)^b — measured on a 0.1 mm/s ramp with τ = 1 ms (set 1a otherwise)."""
    p = dataclasses.replace(models.preset("1a"), tau=1e-3, w=6.0)
    t = np.arange(0.0, 10.0, 0.01)
    u = 1e-4 * t
    _, viscous = models.sdves_force(t, u, p, return_viscous=True)
    n4 = p.c * 1e-4 * (u[-1] / p.u_c) ** p.b
    ratio = float(viscous[-1]) / n4
    assert ratio == pytest.approx(_phi2_twice(6.0), rel=1e-9)      # and it is the closed form
    assert_quoted("model.md", f"2φ₂(6) = {_phi2_twice(6.0):.2f} times N4")
    assert_quoted("model.md", f"ratio {ratio:.4f} against 2φ₂(6) = {_phi2_twice(6.0):.4f}")
    assert_quoted("model.md", f"at w = 2 it is {_phi2_twice(2.0):.2f}")


def test_protocol_6_peaks_of_set_1a():
    """docs/model.md: the peak force of each Protocol 6 compression (3 % of 88.15 mm at the 7
    default rates, from rest at contact since forever) with set 1a, their local log-slopes
    (centred differences in log rate), the elastic force at 3 %, the viscous term's spring
    limit and their sum (the saturation)."""
    p = models.preset("1a")
    height = protocols.standard(6).height
    peaks = []
    for rate in DEFAULT_P6_RATES:
        t = np.linspace(0.0, 0.03 / rate, 20001)
        peaks.append(float(models.sdves_force(t, rate * t * height, p, u_before=0.0).max()))
    slopes = np.gradient(np.log(peaks), np.log(DEFAULT_P6_RATES))
    u = 0.03 * height
    elastic = p.k * u ** p.a
    spring = 2.0 * p.c * math.expm1(p.w) / (p.w * p.tau) * (u / p.u_c) ** p.b * u
    assert_quoted("model.md", "its peaks are " + ", ".join(f"{x:.3f}" for x in peaks) + " N")
    assert_quoted("model.md", "local log-slopes " + ", ".join(f"{x:.3f}" for x in slopes))
    assert_quoted("model.md", f"(u/u_c)^b·u = {spring:.3f} N at 3 %")
    assert_quoted("model.md", f"elastic k u^a = {elastic:.3f} N the peak saturates at "
                              f"{elastic + spring:.3f} N (measured at 1.67·10⁻² /s: "
                              f"{peaks[-1]:.4f} N)")


def test_the_flagged_presets_peak():
    """docs/model.md: rows 4h and 5i give a 678 N peak on Protocol 4 against 1.01 N with row
    3c (the plan's ideal path, from rest)."""
    proto = protocols.standard(4)
    t = np.arange(0.0, proto.duration, 0.05)
    u = proto.setpoint(t) * proto.height
    peak = {name: float(models.sdves_force(t, u, models.preset(name), u_before=0.0).max())
            for name in ("4h", "5i", "3c")}
    assert peak["4h"] == peak["5i"]
    assert_quoted("model.md", f"give a {peak['4h']:.0f} N peak on Protocol 4 against "
                              f"{peak['3c']:.3g} N with row 3c")


@pytest.mark.slow
def test_the_main_jobs_data_file(tmp_path):
    """docs/run-format.md: the main job's run (Protocol 1 on sim-3d, seed 0) has the rows and
    columns the table gives, and its data.bin that size (header included)."""
    out = tmp_path / "run"
    res = Runner(build_rig("sim-3d", seed=0), protocols.standard(1),
                 RunOptions(out_dir=out)).run()
    assert res.status == "completed", res.reason
    data = read_run(out)
    rows, columns = len(data["time"]), len(data.data)
    size = (out / "data.bin").stat().st_size
    assert_quoted("run-format.md", f"| P1 | {rows:,} × {columns} | {size / 1e6:.1f} MB |"
                  .replace(",", " "))


@pytest.mark.slow
def test_the_offset_fit_of_the_main_jobs_run(tmp_path):
    """docs/model.md: SDVES fitted to the main job's run (all six parameters free) with the
    force offset and without it — the fitted offset, the truth's distance in standard
    errors, and the residual mean the fit without an offset warns about."""
    from app.cli import main

    truth = models.preset("1a")
    run = tmp_path / "p1"
    assert main(["run", "p1", "--rig", "sim-3d", "--seed", "0", "--out", str(run),
                 "--no-figure"]) == 0
    fits = {}
    for name, extra in (("with", []), ("without", ["--no-offset"])):
        assert main(["fit", str(run), "--model", "sdves", "--no-figure", "--out",
                     str(tmp_path / name), *extra]) == 0
        fits[name] = json.loads((tmp_path / name / "fit.json").read_text())["models"]["sdves"]

    def z(fit, p):
        return abs(fit["params"][p] - getattr(truth, p)) / fit["stderr"][p]
    with_, without = fits["with"], fits["without"]
    offset = with_["offsets"][0]
    viscous = max(z(with_, p) for p in ("c", "tau", "w"))
    assert_quoted("model.md", f"(fitted {offset['value'] * 1e6:.0f} µN ± "
                              f"{offset['stderr'] * 1e6:.1f} µN) the truth (set 1a) is within "
                              f"{z(with_, 'a'):.1f}σ in a, {z(with_, 'k'):.1f}σ in k, "
                              f"{viscous:.1f}σ in c, τ and w, {z(with_, 'b'):.1f}σ in b; "
                              f"without it a is off by {z(without, 'a'):.0f}σ, k by "
                              f"{z(without, 'k'):.0f}σ and c by {z(without, 'c'):.1f}σ")
    mean = re.search(r"residual mean of trace p1 is (\S+) N \((\S+) standard errors\)",
                     " ".join(without["warnings"]))
    assert mean, without["warnings"]
    micro = f"{float(mean[1]) * 1e6:.0f}".replace("-", "−")      # the doc's minus sign
    assert_quoted("model.md", f"the residual mean ({micro} µN) is "
                              f"{abs(float(mean[2])):.0f} standard errors from 0")


@pytest.mark.slow
def test_the_loop_energy_analysis_of_a_simulated_protocol_5(tmp_path, capsys):
    """docs/model.md: `softrig analyze` of Protocol 5 on sim-3d — the loops left out by
    kind, the loops used, their range and the power law's exponent."""
    from app.cli import main

    run = tmp_path / "p5"
    assert main(["run", "p5", "--rig", "sim-3d", "--out", str(run), "--no-figure"]) == 0
    capsys.readouterr()
    assert main(["analyze", str(run)]) == 0
    out = capsys.readouterr().out
    law = re.search(r"power law \(data\): W ∝ strain_max\^α, α = (\S+) ± (\S+) \(weighted "
                    r"linear-scale fit over (\d+) closed in-contact loop\(s\), strain_max "
                    r"(\S+)–(\S+) %; left out: (\d+) loop not closed, (\d+) the plate was off "
                    r"the packing for most of the loop, (\d+) negative dissipation, (\d+) "
                    r"final unloading ramp\)", out)
    assert law, out
    cycles = re.search(r"dissipation per cycle \(∮F du\), (\d+) cycle\(s\)", out)[1]
    alpha, se, used, lo, hi, opened, off, negative, final = law.groups()
    assert_quoted("model.md", f"{cycles} cycles, {opened} open, {final} final ramp, {off} out "
                              f"of contact (1–2 %), {negative} with negative dissipation "
                              f"(2.5 %), {used} used over {lo}–{hi} %: α = {float(alpha):.2f} "
                              f"± {float(se):.2f}")


def _viscous_window_cut(t: np.ndarray, u: np.ndarray, p: models.SDVESParams, i: int) -> float:
    """The viscous force (N) at sample ``i`` with the memory window cut at the first sample
    (the other history convention): 2c/τ²·(u/u_c)^b·∫ (u_i − u(α)) e^{w(α − t_i + τ)/τ} dα
    over [max(t_i − τ, t_0), t_i], by the trapezoid rule on the samples (an independent
    quadrature, not the kernel)."""
    lo = int(np.searchsorted(t, t[i] - p.tau))
    a = t[lo:i + 1]
    g = (u[i] - u[lo:i + 1]) * np.exp(p.w * (a - t[i] + p.tau) / p.tau)
    return 2.0 * p.c / p.tau ** 2 * (max(u[i], 0.0) / p.u_c) ** p.b * float(np.trapezoid(g, a))


@pytest.mark.slow
def test_the_two_history_conventions_on_protocol_3():
    """docs/model.md: on Protocol 3 with set 3c the viscous force at the force peak with
    u_before held since forever (softrig) against the window cut at the first sample, and
    the two conventions' peak forces."""
    proto, p = protocols.standard(3), models.preset("3c")
    t = np.arange(0.0, proto.duration, 0.02)
    u = proto.setpoint(t) * proto.height
    force, viscous = models.sdves_force(t, u, p, u_before=0.0, return_viscous=True)
    peak = int(np.argmax(force))
    elastic = p.k * np.maximum(u, 0.0) ** p.a
    around = np.unique(np.concatenate([np.arange(0, t.shape[0], 50),
                                       np.arange(max(0, peak - 2000),
                                                 min(t.shape[0], peak + 2000), 5)]))
    cut_peak = max(elastic[j] + _viscous_window_cut(t, u, p, j) for j in around)
    ratio = viscous[peak] / _viscous_window_cut(t, u, p, peak)
    assert_quoted("model.md", f"viscous force at the force peak is {ratio:.1f} times larger")
    assert_quoted("model.md", f"the total peak force differs by {force[peak] / cut_peak:.1f}× "
                              f"on Protocol 3 ({force[peak]:.4f} N against {cut_peak:.4f} N)")
