"""Smoke test of the numerics report (quick mode) and checks of the references it relies on."""
from __future__ import annotations

import json
import math
import re

import mpmath as mp
import numpy as np
import pytest

from app.services.reports.numerics import (
    CONV_PARAMS,
    COS_AMPLITUDE,
    COS_OMEGA,
    cosine_input_reference,
    direct_quadrature,
    fft_convolution,
    sdves_reference_mp,
    write_numerics_report,
)
from models import SDVESParams

EXPECTED_CASES = [
    "τ ≪ step (τ = 1e-6·min step), w = -50", "τ ≪ step (τ = 1e-6·min step), w = 0",
    "τ ≪ step (τ = 1e-6·min step), w = 6", "τ ≪ step (τ = 1e-6·min step), w = 50",
    "τ ≫ run (τ = 1e3·run length), w = 6", "w = 0", "w = -50", "w = 50", "b = 0", "b = 20",
    "a = 0.1", "a = 20", "u exactly 0 and negative", "k = 1e12",
    "long run: 10^4 windows, w = -5", "long run: 10^4 windows, w = 0",
    "long run: 10^4 windows, w = 6", "Protocol 1, Table II set 1a",
]
#: reported to the lead: round-off of the single-segment branch at MHz sampling (kernel)
ROUND_OFF_CASE = "τ ≪ step at 1 MHz sampling"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("numerics")
    md = write_numerics_report(out, quick=True)
    return out, md, md.read_text(encoding="utf-8")


def _case_rows(text):
    part2 = text.split("## 2. Stiff and extreme cases", 1)[1]
    rows = {}
    for line in part2.splitlines():
        if not line.startswith("| ") or line.startswith("| case"):
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows[cells[0]] = cells
    return rows


@pytest.mark.slow   # writes the whole (quick) report
def test_files_are_written(report):
    out, md, text = report
    assert md == out / "numerics.md" and md.is_file()
    png = (out / "numerics.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    data = json.loads((out / "numerics.json").read_text())
    assert data["quick"] is True
    assert "](numerics.png)" in text


@pytest.mark.slow   # writes the whole (quick) report
def test_convergence_table_and_orders(report):
    _, _, text = report
    part1 = text.split("## 1. Error against run time", 1)[1].split("## 2.", 1)[0]
    rows = [line for line in part1.splitlines() if re.match(r"\| \d+ \|", line)]
    assert [int(r.split("|")[1]) for r in rows] == [16, 32, 64, 128, 256]
    for r in rows:
        errs = [float(x) for x in r.split("|")[4:11:2]]       # (a), (b), (c) errors
        assert all(0 < e < 1e-2 for e in errs)
    orders = dict(re.findall(r"\| \(\w\) ([^|]+?) \| (-?\d+\.\d+) \|", part1))
    assert set(orders) == {"sdves_force", "direct quadrature", "FFT convolution",
                           "on the graded grid (against its largest step)"}
    for name, value in orders.items():
        assert abs(float(value) - 2.0) <= 0.3, (name, value)


@pytest.mark.slow   # writes the whole (quick) report
def test_extreme_table_rows(report):
    _, _, text = report
    rows = _case_rows(text)
    for name in EXPECTED_CASES:
        assert any(r.startswith(name) for r in rows), name
    for name, cells in rows.items():
        assert cells[6] == "yes", f"{name}: not all outputs finite"
        err = float(cells[5])
        assert math.isfinite(err)
        assert err <= 1e-10, (name, err)
        assert cells[7] == "yes"
    assert "the force is exactly 0 at all of them: yes" in text


@pytest.mark.slow   # writes the whole (quick) report
def test_mhz_sampling_short_memory_row_is_present(report):
    _, _, text = report
    rows = _case_rows(text)
    assert [n for n in rows if n.startswith(ROUND_OFF_CASE)]


# ------------------------------------------------------------- the references themselves
def test_cosine_closed_form_matches_quadrature_of_eq_n3():
    """The closed form derived in the report against mp.quad of Eq. (N3) on the exact
    continuous input (window split at 0 where u starts)."""
    p, A, om = CONV_PARAMS, COS_AMPLITUDE, COS_OMEGA
    times = [0.3, 0.999, 1.0, 1.7, 3.2, 3.9]
    got = cosine_input_reference(times, p, A, om)
    mp.mp.dps = 30
    for t, f in zip(times, got):
        t = mp.mpf(t)
        def u(x):
            return A * (1 - mp.cos(om * x)) if x > 0 else mp.mpf(0)

        def g(x, t=t):
            return (u(t) - u(x)) * mp.exp(p.w * (x - t + p.tau) / p.tau)
        lo = t - p.tau
        pts = [lo, 0, t] if lo < 0 else [lo, t]
        J = mp.quad(g, pts)
        F = p.k * u(t) ** p.a + 2 * p.c / p.tau ** 2 * (u(t) / p.u_c) ** p.b * J
        assert abs(f - float(F)) <= 1e-14 * abs(float(F))


def test_cosine_closed_form_w_zero_branch():
    p = CONV_PARAMS.replace(w=0.0)
    t = 2.5
    got = cosine_input_reference([t], p, COS_AMPLITUDE, COS_OMEGA)[0]
    mp.mp.dps = 30
    def u(x):
        return COS_AMPLITUDE * (1 - mp.cos(COS_OMEGA * x))

    J = mp.quad(lambda x: u(t) - u(x), [t - p.tau, t])
    F = p.k * u(t) ** p.a + 2 * p.c / p.tau ** 2 * (u(t) / p.u_c) ** p.b * J
    assert got == pytest.approx(float(F), rel=1e-14)


@pytest.mark.parametrize("w", [-50.0, 0.0, 6.0, 50.0])
def test_gauss_reference_matches_adaptive_quadrature(w):
    rng = np.random.default_rng(3)
    p = SDVESParams(a=2.5, k=1e7, c=2e4, tau=2.0, w=w, b=2.5, u_c=1e-3)
    t = np.cumsum(10.0 ** rng.uniform(-2, 0, 40))
    u = 1e-3 + 1e-4 * np.cumsum(rng.standard_normal(40))
    idx = [0, 5, 20, 39]
    got = sdves_reference_mp(t, u, p, idx, u_before=0.5e-3)
    mp.mp.dps = 30
    for n, f in zip(idx, got):
        tn, un = mp.mpf(t[n]), mp.mpf(u[n])

        def ua(x):
            if x < t[0]:
                return mp.mpf(0.5e-3)
            i = min(int(np.searchsorted(t, float(x), side="right")) - 1, len(t) - 2)
            return u[i] + (mp.mpf(u[i + 1]) - u[i]) * (x - t[i]) / (mp.mpf(t[i + 1]) - t[i])

        lo = tn - p.tau
        pts = sorted({lo, tn, *(mp.mpf(x) for x in t[:n] if x > lo)})
        J = mp.quad(lambda x: (un - ua(x)) * mp.exp(w * (x - lo) / p.tau), pts)
        F = p.k * un ** p.a + 2 * p.c / p.tau ** 2 * (un / p.u_c) ** p.b * J
        assert abs(f - float(F)) <= 1e-13 * abs(float(F))


def test_direct_and_fft_methods_agree_and_converge():
    p = CONV_PARAMS
    errs = []
    for M in (64, 128):
        h = p.tau / M
        t = np.arange(3 * M + 1) * h
        u = COS_AMPLITUDE * (1 - np.cos(COS_OMEGA * t))
        Fd = direct_quadrature(u, h, M, p)
        Ff = fft_convolution(u, h, M, p)
        assert np.max(np.abs(Fd - Ff)) <= 1e-12 * np.max(np.abs(Fd))
        idx = np.arange(0, 3 * M + 1, M // 16)
        ref = cosine_input_reference(t[idx], p, COS_AMPLITUDE, COS_OMEGA)
        errs.append(np.max(np.abs(Fd[idx] - ref)) / np.max(np.abs(ref)))
    assert 3.6 < errs[0] / errs[1] < 4.4          # second order


def test_report_without_mpmath_names_the_extra(tmp_path, monkeypatch, capsys):
    """A plain install (no mpmath): the command says which extra to install, writes nothing."""
    import sys

    from app.cli import main

    monkeypatch.setitem(sys.modules, "mpmath", None)      # import mpmath -> ImportError
    monkeypatch.delitem(sys.modules, "app.services.reports.numerics", raising=False)
    assert main(["report", "numerics", "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "mpmath" in err and "softrig[report]" in err
    assert not (tmp_path / "r").exists()


# ------------------------------------------------ part 1b: the hard cases, converging
HARD_REGIMES = ["benign", "τ → 0", "τ → ∞", "w = +40", "w = −40", "b ≫ a", "k = 1e14, a = 8",
                "k = 1e14, a = 1", "u crossing zero", "graded grid", "random grid"]


@pytest.fixture(scope="module")
def hard():
    from app.services.reports.numerics import hard_cases_study

    return {r["regime"].split(":")[0].split(" (")[0]: r for r in hard_cases_study()}


def test_hard_cases_cover_every_regime_and_converge(hard):
    """The full part 1b (as `softrig report numerics` prints it, about a second): every regime
    of issue 28, each error against the continuous input's exact force finite and
    decreasing with the step; second order wherever it is not the τ ≪ h limit or round-off."""
    assert [any(k.startswith(name) for k in hard) for name in HARD_REGIMES] == \
        [True] * len(HARD_REGIMES)
    for name, r in hard.items():
        errs = [x["err"] for x in r["rows"]]
        assert all(x["finite"] for x in r["rows"]) and all(math.isfinite(e) for e in errs)
        assert errs[-1] < errs[0], name
        if name.startswith(("τ → 0", "k = 1e14, a = 1")):
            continue
        assert abs(r["fine"] - 2.0) <= 0.15, (name, r["fine"])
        assert abs(r["coarse"] - 2.0) <= 0.15, (name, r["coarse"])
        assert r["changes_at"] is None, name


def test_short_memory_is_first_order_until_the_step_is_below_tau(hard):
    """τ = 1 ms: order 1 while h ≫ τ (the backward-difference velocity of the Kelvin–Voigt
    limit), 2 once h < τ; the change is found within a factor 4 of τ."""
    r = next(v for k, v in hard.items() if k.startswith("τ → 0"))
    tau = r["params"]["tau"]
    assert abs(r["coarse"] - 1.0) <= 0.15 and abs(r["fine"] - 2.0) <= 0.15
    assert tau / 4 <= r["changes_at"] <= 4 * tau
    coarse = [x for x in r["rows"] if x["h"] >= 8 * tau]
    assert len(coarse) >= 4 and all(o == pytest.approx(1.0, abs=0.15) for o in
                                    r["local_orders"][:len(coarse) - 1])


def test_a_dominating_spring_leaves_round_off(hard):
    r = next(v for k, v in hard.items() if k.startswith("k = 1e14, a = 1"))
    from app.services.reports.numerics import ROUND_OFF

    assert max(x["err"] for x in r["rows"]) < 1e-12
    assert r["rows"][-1]["err"] <= ROUND_OFF and r["round_off_below"] is not None


@pytest.mark.parametrize("w", [-40.0, 4.0, 40.0])
def test_cosine_reference_crossing_zero_matches_quadrature(w):
    """The closed form for u = A(L − cos ωt) held at A(L − 1) before 0 (L = 0.5: u crosses
    zero) against mp.quad of Eq. (N3) on that continuous input; F = 0 where u <= 0."""
    p, A, om, L = CONV_PARAMS.replace(w=w), COS_AMPLITUDE, COS_OMEGA, 0.5
    times = [0.05, 0.3, 0.999, 1.0, 1.7, 2.9, 3.2, 3.9]
    got = cosine_input_reference(times, p, A, om, level=L)
    mp.mp.dps = 30

    def u(x):
        return A * (L - mp.cos(om * x)) if x > 0 else A * (L - 1)

    for t, f in zip(times, got):
        t = mp.mpf(t)
        if u(t) <= 0:
            assert f == 0.0
            continue
        lo = t - p.tau
        pts = [lo, 0, t] if lo < 0 else [lo, t]
        J = mp.quad(lambda x: (u(t) - u(x)) * mp.exp(p.w * (x - t + p.tau) / p.tau), pts)
        F = p.k * u(t) ** p.a + 2 * p.c / p.tau ** 2 * (u(t) / p.u_c) ** p.b * J
        assert abs(f - float(F)) <= 1e-14 * abs(float(F)), (t, f, float(F))
    assert any(v == 0.0 for v in got) and any(v > 0 for v in got)


@pytest.mark.slow   # writes the whole (quick) report
def test_report_has_the_hard_cases_part(report):
    out, _, text = report
    part3 = text.split("## 1b. Error against run time on the hard cases", 1)[1].split(
        "## 2.", 1)[0]
    assert "continuous" in part3 and "Kelvin–Voigt-like limit" in part3
    rows = [line for line in part3.splitlines() if line.startswith("| ") and not line.startswith(
        "| regime")]
    assert sum(1 for name in HARD_REGIMES if any(r.startswith(f"| {name}") for r in rows)) \
        == len(HARD_REGIMES)
    assert (out / "numerics_hard.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_docs_quote_the_orders_and_errors_the_report_measures(hard):
    """docs/model.md quotes part 1b: the short memory's orders and where they change, the
    errors at h ≈ 1 ms (benign case) and at 16 ms and h ≈ τ (τ = 1 ms)."""
    from tests.doc_quotes import assert_quoted

    short = next(v for k, v in hard.items() if k.startswith("τ → 0"))
    benign = next(v for k, v in hard.items() if k.startswith("benign"))
    tau = short["params"]["tau"]

    def err_at(r, h):
        return min(r["rows"], key=lambda x: abs(math.log(x["h"] / h)))["err"]

    assert_quoted("model.md", f"order {short['coarse']:.2f} for h ≫ τ, {short['fine']:.2f} for "
                              f"h ≪ τ, the change near h ≈ {short['changes_at'] / tau:.1f} τ")
    mantissa, exponent = f"{err_at(benign, 1e-3):.1e}".split("e")
    assert_quoted("model.md", f"the error is {mantissa}e{int(exponent)} of max|F| at h = 1 ms")
    assert_quoted("model.md", f"{100 * err_at(short, 0.016):.1f} % of max|F| at h = 16 ms, "
                              f"{100 * err_at(short, tau):.1f} % at h = τ")
