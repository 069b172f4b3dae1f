"""SDVES model core (issue 2, "Numerics" and "Bad input"): every requirement proven against an
independent reference.

References used here never share the implementation's closed forms:

* ``tests/reference.py``: mpmath Gauss–Legendre (cross-checked against mpmath's adaptive
  tanh–sinh ``mp.quad``) on the same piecewise-linear interpolant, split at every knot and at
  the window start;
* closed forms derived by hand for special inputs (window inside one linear segment: the
  viscous term is 2 c φ2(w) u̇ (u/u_c)^b; a step u_before → u[0] at t[0]: 2 c/τ φ1(w) Δu ...),
  evaluated in mpmath at 60 digits.

Errors are measured relative to max|F| of the reference over the checked indices (which always
include the implementation's argmax |F|), as the issue states them.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import mpmath as mp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from models import PRESETS, SDVESParams, SDVESStream, preset, sdves_force
from tests.reference import memory_integrals, sdves_reference

ACCURACY = 1e-10      # issue: ≤ 1e-10 relative to max|F| against the reference
STREAM_TOL = 1e-12    # issue: stream vs batch ≤ 1e-12 relative to max|F|
ROUNDOFF = 1e-13      # long runs: "stays at round-off" (≈ 450 ulp of the viscous scale)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def nonuniform_grid(rng, t_end, mean_dt, *, spread=100.0, t0=0.0):
    """Strictly increasing times from t0 to >= t_end, steps log-uniform over a factor
    ``spread`` (the smallest and largest steps are forced to the two ends of the range)."""
    n = int(1.3 * (t_end - t0) / mean_dt) + 16
    expo = rng.uniform(-0.5, 0.5, n)
    expo[rng.integers(n)] = -0.5
    expo[rng.integers(n)] = 0.5
    dt = spread ** expo
    dt *= mean_dt / dt.mean()
    t = t0 + np.concatenate([[0.0], np.cumsum(dt)])
    t = t[: int(np.searchsorted(t, t_end)) + 1]
    steps = np.diff(t)
    assert steps.max() / steps.min() >= 0.5 * spread
    return t


def protocol_1(t):
    """Table I Protocol 1: l = 88.15 mm, ε̇ = 3e-5 /s to 3 %, hold 1000 s, unload to 0 (m)."""
    height = 88.15e-3
    umax, v = 0.03 * height, 3e-5 * height
    tr = umax / v                                   # 1000 s
    return np.interp(t, [0.0, tr, tr + 1000.0, 2 * tr + 1000.0], [0.0, umax, umax, 0.0])


P1_END = 3000.0


def protocol_4(t, cycles=4):
    """Table I Protocol 4: l = 90.3 mm, ε̇ = 2e-3 /s, triangle cycles 0 → 5.5 % → 0, no wait."""
    height = 90.3e-3
    umax, v = 0.055 * height, 2e-3 * height
    tr = umax / v                                   # 27.5 s
    ph = np.mod(t, 2 * tr)
    u = np.where(ph < tr, v * ph, umax - v * (ph - tr))
    return np.where(t < 2 * tr * cycles, np.maximum(u, 0.0), 0.0)


P4_END = 4 * 55.0


def contact_loss_indices(u):
    """Indices around every sign change of u (last sample in contact, first out, next)."""
    pos = u > 0
    idx = set()
    for i in np.flatnonzero(pos[:-1] != pos[1:]):
        idx.update((int(i), int(i) + 1, int(i) + 2))
    return idx


def pick_indices(rng, t, u, tau, n_random=24, extra=()):
    """Bounded index set for the slow reference: the start, the ends, around contact loss,
    around t0 + τ (the initial state leaving the window) and random ones."""
    n = len(t)
    idx = {0, 1, 2, 3, n - 3, n - 2, n - 1}
    loss = sorted(contact_loss_indices(u))
    if len(loss) > 12:
        loss = [loss[i] for i in rng.choice(len(loss), 12, replace=False)]
    idx.update(loss)
    k = int(np.searchsorted(t, t[0] + tau))
    idx.update((k - 1, k, k + 1))
    idx.update(int(i) for i in rng.choice(n, size=min(n_random, n), replace=False))
    idx.update(int(i) for i in extra)
    return sorted(i for i in idx if 0 <= i < n)


def check_against_reference(t, u, params, indices, *, u_before=None, tol=ACCURACY,
                            F=None):
    """Batch force vs the reference at ``indices`` (plus argmax |F|); returns (err, scale)."""
    if F is None:
        F = sdves_force(t, u, params, u_before=u_before)
    assert F.shape == t.shape
    assert np.isfinite(F).all(), f"non-finite force at {np.flatnonzero(~np.isfinite(F))[:5]}"
    indices = sorted(set(indices) | {int(np.argmax(np.abs(F)))})
    R = sdves_reference(t, u, params, indices, u_before=u_before)
    scale = np.abs(R).max()
    err = np.abs(F[indices] - R)
    if scale == 0.0:
        assert (F[indices] == 0.0).all()
        return 0.0, 0.0
    worst = int(np.argmax(err))
    assert err.max() <= tol * scale, (
        f"error {err.max() / scale:.3e} relative to max|F| = {scale:.4g} at index "
        f"{indices[worst]} (t = {t[indices[worst]]!r}, u = {u[indices[worst]]!r}): "
        f"F = {F[indices[worst]]!r}, reference {R[worst]!r}")
    return err.max() / scale, scale


def mp_phi1(w):
    with mp.workdps(60):
        w = mp.mpf(w)
        return mp.mpf(1) if w == 0 else mp.expm1(w) / w


def mp_phi2(w):
    """φ2(w) = (e^w − 1 − w)/w² at 60 digits (1/2 at w = 0)."""
    with mp.workdps(60):
        w = mp.mpf(w)
        return mp.mpf(1) / 2 if w == 0 else (mp.expm1(w) - w) / w ** 2


def mp_pow(x, p):
    with mp.workdps(60):
        return mp.mpf(float(x)) ** mp.mpf(float(p))


def params(**kw):
    base = dict(a=2.0, k=1e3, c=10.0, tau=7.0, w=0.0, b=1.5, u_c=1e-3)
    base.update(kw)
    return SDVESParams(**base)


def random_trace(rng, n=300, mean_dt=1.0, spread=100.0, u0=1e-3, rel_noise=0.3):
    t = np.concatenate([[0.0], np.cumsum(spread ** rng.uniform(-0.5, 0.5, n - 1))])
    t *= mean_dt / np.diff(t).mean()
    t += 3.0
    u = u0 * (1 + np.sin(t / 3.0)) + rel_noise * u0 * rng.standard_normal(n)
    return t, u


# ---------------------------------------------------------------------------------------------
# the reference itself
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("w", [-50.0, -5.0, 0.0, 6.0, 50.0])
def test_reference_gauss_agrees_with_adaptive_quadrature(w):
    """The fast Gauss–Legendre reference equals mpmath's adaptive quadrature at 30 digits
    (u_before step, window start inside a segment, segments longer than τ)."""
    rng = np.random.default_rng(11)
    t = np.concatenate([[0.0], np.cumsum(10 ** rng.uniform(-1, 1, 39))])
    t[25:] += 9.0                          # one segment longer than τ
    u = 1e-3 * (1 + np.sin(t)) + 1e-4 * rng.standard_normal(40)
    idx = [0, 1, 7, 24, 25, 26, 39]
    g = memory_integrals(t, u, 4.5, w, idx, u_before=2e-3, dps=30)
    q = memory_integrals(t, u, 4.5, w, idx, u_before=2e-3, dps=30, method="quad")
    with mp.workdps(30):
        for a, b in zip(g, q):
            assert abs(a - b) <= mp.mpf(10) ** -24 * max(abs(b), mp.mpf(10) ** -30)


@pytest.mark.parametrize("w", [-50.0, -1e-9, 0.0, 1e-3, 6.0, 50.0])
def test_reference_single_segment_closed_form(w):
    """Window inside one segment of slope s: J = s τ² φ2(w) (derived by hand)."""
    t = np.array([0.0, 10.0, 20.0])
    u = np.array([1.0, 3.0, 2.0])
    tau = 0.37
    J = memory_integrals(t, u, tau, w, [1, 2], dps=40)
    with mp.workdps(40):
        for j, s in zip(J, (mp.mpf(2) / 10, -mp.mpf(1) / 10)):
            exact = s * mp.mpf(tau) ** 2 * mp_phi2(w)
            assert abs(j - exact) <= mp.mpf(10) ** -33 * abs(exact)


# ---------------------------------------------------------------------------------------------
# SDVESParams and Table II
# ---------------------------------------------------------------------------------------------

GOOD = dict(a=2.5, k=1e6, c=900.0, tau=1500.0, w=6.0, b=2.0, u_c=5.3e-3)
NONFINITE = [math.nan, math.inf, -math.inf]
OUT_OF_RANGE = {"a": [0.0, -1.0, -1e-300], "k": [-1.0, -1e-300], "c": [-1.0, -5e-324],
                "tau": [0.0, -1.0], "w": [], "b": [-1.0, -1e-12], "u_c": [0.0, -1e-3]}
WRONG_TYPE = ["1.0", None, True, False, 1j, [1.0], (1.0,)]


def _bad_cases():
    for field in GOOD:
        for v in NONFINITE + OUT_OF_RANGE[field] + WRONG_TYPE:
            yield pytest.param(field, v, id=f"{field}={v!r}")


@pytest.mark.parametrize("field,value", list(_bad_cases()))
def test_params_bad_value_names_field_and_value(field, value):
    with pytest.raises(ValueError) as exc:
        SDVESParams(**{**GOOD, field: value})
    msg = str(exc.value)
    assert re.search(rf"\b{field}\b", msg), msg
    assert repr(value) in msg or str(value) in msg, msg


def test_params_boundaries_and_conversion():
    p = SDVESParams(a=1, k=0, c=0, tau=1e-9, w=-300, b=0, u_c=1e-9)
    assert all(type(v) is float for v in p.as_dict().values())
    assert (p.k, p.c, p.b, p.w) == (0.0, 0.0, 0.0, -300.0)
    SDVESParams(**{**GOOD, "a": np.float64(3.0)})        # NumPy float64 is a float


def test_params_frozen_and_replace_validates():
    p = SDVESParams(**GOOD)
    with pytest.raises(Exception):
        p.a = 3.0                                         # frozen
    assert p.replace(w=-5.0).w == -5.0 and p.w == 6.0
    with pytest.raises(ValueError, match=r"\btau\b"):
        p.replace(tau=-1.0)


#: Table II (tab:parameters) transcribed verbatim: a, k_N [N/m^a] with SI prefix, c_N [Ns/m]
#: (k = 1e3), τ [s], w, b, u_c [mm]; keyed by the preset names of models.params.
TABLE_II = {
    "1a":     ("4",   "2.73G", "410", "1500", "6", "2",   "2.6"),
    "1a-alt": ("3",   "5.5M",  "700", "1500", "6", "2",   "2.6"),
    "2b":     ("3",   "5M",    "700", "1500", "6", "2",   "3.8"),
    "3c":     ("2.5", "0.39M", "900", "1500", "6", "2",   "5.3"),
    "6d":     ("4",   "2.73G", "410", "1500", "6", "2",   "2.6"),
    "6ef":    ("4",   "2.73G", "410", "1500", "6", "2",   "2.6"),
    "3g":     ("4",   "1.36M", "400", "1500", "6", "2",   "3.6"),
    "4h":     ("2.5", "0.39G", "900", "1500", "6", "2",   "5.3"),
    "5i":     ("2.5", "0.39G", "900", "1500", "6", "2",   "5.3"),
    "2d-6a":  ("2.5", "1.65G", "50k", "50",   "4", "2.5", "0.15"),
    "2d-6d":  ("2.5", "18M",   "20k", "50",   "4", "2.5", "1.2"),
}
_PREFIX = {"k": 1e3, "M": 1e6, "G": 1e9}


def _si(text):
    text = text.strip().strip("$").strip()
    if text[-1] in _PREFIX:
        return float(text[:-1]) * _PREFIX[text[-1]]
    return float(text)


def _row_si(row):
    a, k, c, tau, w, b, uc_mm = (_si(x) for x in row)
    return dict(a=a, k=k, c=c, tau=tau, w=w, b=b, u_c=uc_mm * 1e-3)


@pytest.mark.parametrize("name", list(TABLE_II))
def test_presets_are_table_ii_in_si(name):
    expected = _row_si(TABLE_II[name])
    got = preset(name).as_dict()
    assert got == pytest.approx(expected, rel=1e-14)
    assert PRESETS[name] is preset(name)


def test_presets_cover_table_ii_exactly():
    # plus the likely intended values of the suspect rows (models.PRESET_INFO), never printed
    from models import PRESET_INFO

    derived = {n for n, info in PRESET_INFO.items() if info.derived_from}
    assert set(PRESETS) == set(TABLE_II) | derived
    assert {PRESET_INFO[n].derived_from for n in derived} <= set(TABLE_II)
    with pytest.raises(KeyError, match="1a"):
        preset("no-such-set")


def test_table_ii_transcription_matches_paper():
    """The transcription above equals the paper's table (skipped where the paper is absent)."""
    tex = Path(__file__).resolve().parents[2] / "shared" / "paper" / "sdves-paper.tex"
    if not tex.exists():
        pytest.skip("paper not available")
    src = tex.read_text()
    body = src[src.index(r"\caption{\label{parameter_table}"):src.index(r"\label{tab:parameters}")]
    rows = []
    for line in body.splitlines():
        cells = [c.strip() for c in line.replace(r"\\", "").split("&")]
        if len(cells) == 10 and re.fullmatch(r"\d|x", cells[0]):
            rows.append(tuple(re.sub(r"[${}\s]", "", c) for c in cells[2:9]))
    assert len(rows) == 11
    assert [_row_si(r) for r in rows] == [_row_si(r) for r in TABLE_II.values()]


# ---------------------------------------------------------------------------------------------
# accuracy on the paper's protocols with every Table II set
# ---------------------------------------------------------------------------------------------

_PROTOCOL_CACHE: dict = {}


def protocol_trace(which, noisy):
    """(t, u, base indices) for Protocol 1 or 4 on a random grid with 100× step variation;
    noisy adds Gaussian noise (0.2 % of the amplitude) that takes u below 0 near contact."""
    key = (which, noisy)
    if key not in _PROTOCOL_CACHE:
        rng = np.random.default_rng({1: 101, 4: 404}[which] + noisy)
        if which == 1:
            t = nonuniform_grid(rng, P1_END * 1.04, 2.5)
            u = protocol_1(t)
        else:
            t = nonuniform_grid(rng, P4_END * 1.04, 0.2)
            u = protocol_4(t)
        if noisy:
            u = u + 2e-3 * u.max() * rng.standard_normal(u.shape)
            assert (u < 0).sum() > 5
        _PROTOCOL_CACHE[key] = (t, u, rng)
    return _PROTOCOL_CACHE[key]


@pytest.mark.parametrize("noisy", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["clean", "noisy"])     # noisy inputs: the slow job (CI) runs them
@pytest.mark.parametrize("which", [1, 4], ids=["P1", "P4"])
@pytest.mark.parametrize("name", list(PRESETS))
def test_protocol_accuracy_every_preset(name, which, noisy):
    t, u, rng = protocol_trace(which, noisy)
    p = preset(name)
    F = sdves_force(t, u, p)
    idx = pick_indices(np.random.default_rng(7), t, u, p.tau, n_random=16,
                       extra=(int(np.argmin(F)),))
    assert 20 <= len(idx) <= 45
    check_against_reference(t, u, p, idx, F=F)
    if noisy:
        assert (F[u <= 0] == 0.0).all()


# ---------------------------------------------------------------------------------------------
# stiff and extreme cases
# ---------------------------------------------------------------------------------------------

W_SWEEP = [-50.0, -20.0, -5.0, -1.0, -1e-7, 0.0, 1e-9, 1e-7, 1e-3, 0.5, 6.0, 20.0, 50.0]


def _window_inside_segment_expected(t, u, p, u_before=None):
    """k u₊^a + 2 c φ2(w) u̇ (u₊/u_c)^b, u̇ the slope of the segment ending at each sample
    (at t[0]: the step from u_before over the window, 2 c/τ φ1(w) Δu (u/u_c)^b)."""
    V = []
    F = []
    with mp.workdps(60):
        phi2 = mp_phi2(p.w)
        ub = u[0] if u_before is None else u_before
        for i in range(len(t)):
            ui = mp.mpf(float(u[i]))
            if ui <= 0:
                V.append(0.0)
                F.append(0.0)
                continue
            pre = (ui / mp.mpf(p.u_c)) ** mp.mpf(p.b)
            if i == 0:
                v = 2 * mp.mpf(p.c) / mp.mpf(p.tau) * mp_phi1(p.w) * (ui - mp.mpf(ub)) * pre
            else:
                dt = mp.mpf(float(t[i])) - mp.mpf(float(t[i - 1]))
                slope = (ui - mp.mpf(float(u[i - 1]))) / dt
                v = 2 * mp.mpf(p.c) * phi2 * slope * pre
            V.append(float(v))
            F.append(float(mp.mpf(p.k) * ui ** mp.mpf(p.a) + v))
    return np.array(F), np.array(V)


@pytest.mark.parametrize("w", W_SWEEP)
@pytest.mark.parametrize("ratio", [0.5, 1e-3, 1e-9])
def test_tau_far_below_step_is_phi2_closed_form(ratio, w):
    """τ below every sample step: the window lies inside the newest segment and the viscous
    term is exactly 2 c φ2(w) u̇ (u/u_c)^b (the general-w form of Eq. N4)."""
    rng = np.random.default_rng(21)
    t, u = random_trace(rng, n=200, mean_dt=0.5)
    u[50:55] = -2e-4
    u[80] = 0.0
    p = params(tau=ratio * np.diff(t).min(), w=w, c=3.0)
    F, V = sdves_force(t, u, p, return_viscous=True)
    EF, EV = _window_inside_segment_expected(t, u, p)
    assert np.isfinite(F).all()
    np.testing.assert_allclose(V[1:], EV[1:], rtol=1e-12, atol=1e-14 * np.abs(EV).max())
    np.testing.assert_allclose(F[1:], EF[1:], rtol=1e-12, atol=1e-14 * np.abs(EF).max())
    assert V[0] == 0.0 and F[0] == pytest.approx(p.k * u[0] ** p.a, rel=1e-14)


def test_tau_to_zero_is_paper_eq_n4():
    """w = 0, τ → 0: F_NM = c_N u̇ (u/u_c)^b, Eq. (N4) as printed."""
    rng = np.random.default_rng(22)
    t, u = random_trace(rng, n=100)
    p = params(tau=1e-6, w=0.0, c=123.0, b=2.0)
    F, V = sdves_force(t, u, p, return_viscous=True)
    ud = np.diff(u) / np.diff(t)
    expected = p.c * ud * (np.maximum(u[1:], 0) / p.u_c) ** p.b
    np.testing.assert_allclose(V[1:], expected, rtol=1e-12, atol=1e-15 * np.abs(expected).max())


@pytest.mark.parametrize("w", [-50.0, 0.0, 6.0])
def test_tau_below_time_resolution(w):
    """τ so far below the step that t − τ rounds to t (here t ≈ 1.7e9 s, Unix time stamps,
    1 ms steps, τ = 1e-7 s): the model is still the φ2 closed form; nothing may be NaN."""
    t = 1.7e9 + 1e-3 * np.arange(20)
    u = 1e-3 * (1.0 + 0.1 * np.sin(np.arange(20.0)))
    p = params(tau=1e-7, w=w, c=3.0)
    for ub in (None, 0.5e-3):
        F, V = sdves_force(t, u, p, u_before=ub, return_viscous=True)
        assert np.isfinite(F).all(), f"u_before={ub}: NaN at {np.flatnonzero(~np.isfinite(F))}"
        EF, EV = _window_inside_segment_expected(t, u, p, u_before=ub)
        np.testing.assert_allclose(V, EV, rtol=1e-9)


@pytest.mark.parametrize("tau", [1e-200, 1e-300])
def test_tau_squared_underflow_is_refused(tau):
    """τ² underflows double precision (τ < 1e-150): refused with an error naming τ rather than
    a silent NaN (a documented limit of the kernel, far outside physical memory times)."""
    t = np.array([0.0, 1.0, 2.0, 3.0])
    u = np.array([1.0, 2.0, 4.0, 3.0]) * 1e-3
    p = params(tau=tau, w=0.0, c=1.0, b=0.0, k=0.0)
    with pytest.raises(ValueError, match="tau"):
        sdves_force(t, u, p, return_viscous=True)
    with pytest.raises(ValueError, match="tau"):
        SDVESStream(p)


@pytest.mark.parametrize("u_before", [None, 0.0], ids=["held", "step"])
@pytest.mark.parametrize("w", [-50.0, 0.0, 6.0, 50.0])
@pytest.mark.parametrize("factor", [1e3, 1e12])
def test_tau_far_above_run_length(factor, w, u_before):
    rng = np.random.default_rng(23)
    t, u = random_trace(rng, n=120)
    tau = factor * (t[-1] - t[0])
    p = params(tau=tau, w=w, c=10.0 * tau, k=1.0)      # c ∝ τ keeps the viscous term O(1)
    F, V = sdves_force(t, u, p, u_before=u_before, return_viscous=True)
    idx = pick_indices(rng, t, u, tau, n_random=8)
    check_against_reference(t, u, p, idx, u_before=u_before, F=F)
    R, RV = sdves_reference(t, u, p, idx, u_before=u_before, viscous=True)
    assert np.abs(V[idx] - RV).max() <= ACCURACY * np.abs(RV).max()


@pytest.mark.parametrize("tau", [1e160, 1e300])
def test_tau_squared_overflow_is_refused(tau):
    """τ² overflows double precision (τ > 1e150): refused with an error naming τ."""
    t = np.array([0.0, 1.0, 2.0])
    u = np.array([1.0, 1.0, 1.0])
    p = params(tau=tau, w=0.0, c=tau, b=0.0, k=0.0, u_c=1.0)
    with pytest.raises(ValueError, match="tau"):
        sdves_force(t, u, p, u_before=0.0)


def _extreme_trace():
    """300 samples, steps 0.05–5 s, two gaps longer than τ = 7 s, contact lost twice
    (u exactly 0 and negative), noisy."""
    rng = np.random.default_rng(31)
    t, u = random_trace(rng, n=300, mean_dt=1.0)
    t[120:] += 1.5 * 7.0
    t[200:] += 3.0 * 7.0
    u[100:110] = -1e-4
    u[150] = 0.0
    u[151] = -0.0
    return t, u


EXTREME_IDX = [0, 1, 2, 3, 50, 99, 100, 105, 110, 111, 112, 119, 120, 121, 150, 151, 152,
               199, 200, 201, 250, 297, 298, 299]


@pytest.mark.parametrize("u_before", [None, 2e-3], ids=["held", "step"])
@pytest.mark.parametrize("w", W_SWEEP + [-300.0, -100.0, 100.0, 300.0])
def test_w_range_against_reference(w, u_before):
    t, u = _extreme_trace()
    p = params(w=w, tau=7.0, k=1.0)
    F, V = sdves_force(t, u, p, u_before=u_before, return_viscous=True)
    check_against_reference(t, u, p, EXTREME_IDX, u_before=u_before, F=F)
    R, RV = sdves_reference(t, u, p, EXTREME_IDX, u_before=u_before, viscous=True)
    assert np.abs(V[EXTREME_IDX] - RV).max() <= ACCURACY * np.abs(RV).max()


@pytest.mark.parametrize("b", [0.0, 0.5, 1.0, 2.0, 3.7, 20.0])
@pytest.mark.parametrize("a", [0.1, 0.5, 1.0, 2.5, 7.3, 20.0])
def test_exponents_a_b_against_reference(a, b):
    t, u = _extreme_trace()
    for w in (-5.0, 6.0):
        p = params(a=a, b=b, w=w, k=1e3 * 1e-3 ** (1 - a))   # elastic and viscous both O(1)
        F, V = sdves_force(t, u, p, return_viscous=True)
        check_against_reference(t, u, p, EXTREME_IDX, F=F)
        R, RV = sdves_reference(t, u, p, EXTREME_IDX, viscous=True)
        assert np.abs(V[EXTREME_IDX] - RV).max() <= ACCURACY * np.abs(RV).max()
        # the elastic term alone (c = 0) is k u₊^a per sample
        E = sdves_force(t, u, p.replace(c=0.0))
        pos = u > 0
        expected = np.array([float(p.k * mp_pow(x, a)) for x in u[pos]])
        np.testing.assert_allclose(E[pos], expected, rtol=1e-13)
        assert (E[~pos] == 0.0).all()


@pytest.mark.parametrize("a", [1.0, 2.5])
@pytest.mark.parametrize("k", [0.0, 1.0, 1e6, 1e9, 1e12])
def test_stiffness_up_to_1e12(k, a):
    t, u = _extreme_trace()
    p = params(k=k, a=a, w=6.0)
    check_against_reference(t, u, p, EXTREME_IDX)


@pytest.mark.parametrize("w", [-5.0, 6.0])
@pytest.mark.parametrize("b", [0.0, 2.0])
def test_no_contact_force_is_exactly_zero(b, w):
    """u exactly 0, −0.0 and negative: F and its viscous part are exactly 0 (also b = 0), even
    with a large memory integral; the memory runs over u as measured once contact returns."""
    t, u = _extreme_trace()
    p = params(b=b, w=w, c=1e3)
    F, V = sdves_force(t, u, p, return_viscous=True)
    off = u <= 0
    assert off.sum() >= 12
    assert (F[off] == 0.0).all() and (V[off] == 0.0).all()
    assert np.isfinite(F).all()
    check_against_reference(t, u, p, EXTREME_IDX)          # includes re-contact at 110, 152
    # all out of contact, and a first sample at 0 after a step from u_before > 0
    assert (sdves_force(t, -np.abs(u), p) == 0.0).all()
    F0 = sdves_force(t[:5], np.array([0.0, 1e-3, 0.0, -1e-3, 2e-3]), p, u_before=1e-3)
    assert F0[0] == 0.0 and F0[2] == 0.0 and F0[3] == 0.0


@pytest.mark.parametrize("density", ["sparse", "dense"])
@pytest.mark.parametrize("w", [-5.0, 0.0, 6.0])
def test_long_run_stays_at_roundoff(w, density):
    """10^4 windows (τ = 1 s, a power of two so t − τ is exact): the error at the end equals
    the error at the start. A running exponential sum that subtracts the sample leaving the
    window blows up like e^{|w| t/τ} (w < 0) or drifts (w = 0) and fails this by far.
    sparse: ~5 samples per window, steps 0.045–4.5 τ (segments longer than τ included);
    dense: ~100 samples per window (10^6 samples). Held at 1 mm ± 3 %: the viscous term is
    set by the small variation, so round-off must be relative to it."""
    windows, per = 10_000, {"sparse": 5, "dense": 100}[density]
    rng = np.random.default_rng(41 + per)
    n = windows * per
    tau = 1.0
    dt = 10 ** rng.uniform(-1, 1, n)
    dt *= (tau / per) / dt.mean()
    t = np.cumsum(dt)
    u = 1e-3 * (1 + 0.02 * np.sin(2 * np.pi * t / 3.7) + 0.01 * np.sin(2 * np.pi * t / 0.61))
    u += 1e-6 * rng.standard_normal(n)
    p = params(a=2.0, k=1.0, c=10.0, tau=tau, w=w, b=1.0, u_c=1e-3)
    F, V = sdves_force(t, u, p, return_viscous=True)
    assert np.isfinite(F).all()
    assert t[-1] / tau >= 0.99 * windows
    early = list(range(1, 31))
    late = list(range(n // 2, n // 2 + 10)) + list(range(n - 30, n))
    idx = early + late
    R, RV = sdves_reference(t, u, p, idx, viscous=True)
    scale = np.abs(V).max()
    err = np.abs(V[idx] - RV) / scale
    e_early, e_late = err[:30].max(), err[30:].max()
    assert e_late <= ROUNDOFF, f"late error {e_late:.3e} (early {e_early:.3e})"
    assert e_late <= 20 * (e_early + 1e-15), f"error grew: early {e_early:.3e} late {e_late:.3e}"
    assert np.abs(F[idx] - R).max() <= ROUNDOFF * np.abs(F).max()


# ---------------------------------------------------------------------------------------------
# u_before
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("w", [-5.0, 0.0, 6.0])
def test_u_before_is_a_step_at_t0(w):
    rng = np.random.default_rng(51)
    t, u = random_trace(rng, n=200, mean_dt=0.3)
    ub = 2.5e-3
    p = params(w=w, tau=7.0, c=50.0)
    F, V = sdves_force(t, u, p, u_before=ub, return_viscous=True)
    # at t0 the window holds u_before only: F_NM = 2 c/τ φ1(w) (u0 − ub) (u0/u_c)^b
    with mp.workdps(60):
        u0 = mp.mpf(float(u[0]))
        exact = 2 * mp.mpf(p.c) / mp.mpf(p.tau) * mp_phi1(w) * (u0 - mp.mpf(ub)) \
            * (u0 / mp.mpf(p.u_c)) ** mp.mpf(p.b)
    assert V[0] == pytest.approx(float(exact), rel=1e-13)
    # the step stays in memory until t0 + τ, then leaves: afterwards the default is identical
    k = int(np.searchsorted(t, t[0] + p.tau, side="right"))
    idx = pick_indices(rng, t, u, p.tau, n_random=10, extra=(k - 2, k - 1, k, k + 1))
    check_against_reference(t, u, p, idx, u_before=ub, F=F)
    Fd = sdves_force(t, u, p)
    assert np.abs(F[:k] - Fd[:k]).max() > 1e-3 * np.abs(F).max()
    np.testing.assert_allclose(F[k:], Fd[k:], rtol=0, atol=1e-13 * np.abs(F).max())


def test_u_before_default_holds_u0():
    rng = np.random.default_rng(52)
    t, u = random_trace(rng, n=200, mean_dt=0.3)
    p = params(w=6.0)
    F, V = sdves_force(t, u, p, return_viscous=True)
    assert np.array_equal(F, sdves_force(t, u, p, u_before=u[0]))
    assert V[0] == 0.0
    check_against_reference(t, u, p, pick_indices(rng, t, u, p.tau, n_random=10))
    with mp.workdps(30):
        J = memory_integrals(t, u, p.tau, p.w, [0])[0]
    assert J == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_u_before_nonfinite_rejected(bad):
    p = params()
    with pytest.raises(ValueError, match="u_before"):
        sdves_force([0.0, 1.0], [1e-3, 1e-3], p, u_before=bad)
    with pytest.raises(ValueError, match="u_before"):
        SDVESStream(p, u_before=bad)


# ---------------------------------------------------------------------------------------------
# tensile force at the end of decompression (b < a): not clipped
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("which", [1, 4], ids=["P1", "P4"])
@pytest.mark.parametrize("name", ["1a", "3g"])
def test_tensile_force_near_end_of_decompression_not_clipped(name, which):
    p = preset(name)
    assert p.b < p.a
    t, u, _ = protocol_trace(which, False)
    F = sdves_force(t, u, p)
    end = {1: P1_END, 4: P4_END}[which]
    tail = np.flatnonzero((t > end - 0.3 * (55.0 if which == 4 else 1000.0)) & (t < end)
                          & (u > 0))
    idx = sorted(set(tail[np.linspace(0, len(tail) - 1, 10).astype(int)]) |
                 {int(np.argmin(F))})
    R = sdves_reference(t, u, p, idx)
    assert (R < 0).sum() >= 3, "the model itself predicts tension here"
    assert np.array_equal(np.sign(F[idx]), np.sign(R))
    assert F.min() < 0 and F.min() == pytest.approx(R.min(), rel=1e-8)
    scale = np.abs(F).max()
    assert np.abs(F[idx] - R).max() <= ACCURACY * scale


# ---------------------------------------------------------------------------------------------
# streaming
# ---------------------------------------------------------------------------------------------

def _splits(n, kind, rng):
    if kind == "ones":
        return list(range(1, n))
    if kind == "hundreds":
        return list(range(100, n, 100))
    cuts = np.sort(rng.choice(np.arange(1, n), size=n // 15, replace=False))
    return [int(c) for c in cuts]


def _stream_all(p, t, u, cuts, u_before):
    s = SDVESStream(p, u_before=u_before)
    parts = [s.push(tb, ub) for tb, ub in zip(np.split(t, cuts), np.split(u, cuts))]
    return np.concatenate(parts), s


@pytest.mark.parametrize("kind", ["ones", "hundreds", "random"])
@pytest.mark.parametrize("case", ["P4-4h-noisy", "w-5-short-tau", "P1-2d-6a-noisy"])
def test_stream_equals_batch(case, kind):
    rng = np.random.default_rng(61)
    if case == "P4-4h-noisy":
        t, u, _ = protocol_trace(4, True)
        p, ub = preset("4h"), 0.0
    elif case == "P1-2d-6a-noisy":
        t, u, _ = protocol_trace(1, True)
        p, ub = preset("2d-6a"), 1e-4
    else:
        t, u = random_trace(rng, n=3000, mean_dt=0.1)
        p, ub = params(w=-5.0, tau=2.0), 3e-3
    F = sdves_force(t, u, p, u_before=ub)
    S, _ = _stream_all(p, t, u, _splits(len(t), kind, rng), ub)
    assert S.shape == F.shape
    assert np.abs(S - F).max() <= STREAM_TOL * np.abs(F).max()


def test_stream_default_u_before_is_zero():
    rng = np.random.default_rng(62)
    t, u = random_trace(rng, n=300)
    p = params(w=6.0)
    s = SDVESStream(p)
    S = np.concatenate([s.push(t[:120], u[:120]), s.push(t[120:], u[120:])])
    F = sdves_force(t, u, p, u_before=0.0)
    assert np.abs(S - F).max() <= STREAM_TOL * np.abs(F).max()
    check_against_reference(t, u, p, [0, 1, 2, 100, 299], u_before=0.0, F=S)


@pytest.mark.parametrize("block,per,windows",
                         [(b, 50, 400) for b in (1, 7, 100, 1000)]
                         + [(b, 3000, 25) for b in (7, 100, 1000)])
def test_stream_memory_bounded(block, per, windows):
    """samples_held stays ≈ 2 windows over a long run (steps varying 100×; ~50 or ~3000
    samples per window, the latter beyond the initial state size) and does not grow with the
    run; the state arrays do not grow either."""
    rng = np.random.default_rng(63)
    tau = 5.0
    t = nonuniform_grid(rng, windows * tau, tau / per)
    u = 1e-3 * (1 + np.sin(t / 7.0))
    p = params(tau=tau, w=-5.0)
    s = SDVESStream(p)
    held = []
    for i in range(0, len(t), block):
        s.push(t[i:i + block], u[i:i + block])
        held.append((t[min(i + block, len(t)) - 1], s.samples_held))
    # most samples inside any window of length τ (the grid is non-uniform)
    per_window = int(np.max(np.searchsorted(t, t + tau) - np.arange(len(t))))
    h = np.array([x[1] for x in held])
    assert h.max() <= 2.5 * per_window + 8, (h.max(), per_window)
    half = len(h) // 2
    assert h[half:].max() <= 1.25 * h[:half].max() + 4       # no growth with run length
    # white-box: the kernel state (private) does not grow with the run either
    state = getattr(getattr(s, "_run", None), "f", None)
    if state is not None:
        assert state.shape[1] <= max(4096, 8 * per_window + 16)


BAD_BLOCKS = {
    "nan-u": (lambda t, u: (t, np.where(np.arange(len(u)) == 3, np.nan, u)), r"u_block\[3\]"),
    "nan-u-last": (lambda t, u: (t, np.where(np.arange(len(u)) == len(u) - 1, np.nan, u)),
                   r"u_block\[9\]"),
    "inf-t": (lambda t, u: (np.where(np.arange(len(t)) == 4, np.inf, t), u), r"t_block\[4\]"),
    "equal-t": (lambda t, u: (np.where(np.arange(len(t)) == 5, t[4], t), u), r"\b5\b"),
    "decreasing-t": (lambda t, u: (np.where(np.arange(len(t)) == 2, t[0] - 1e-3, t), u),
                     r"\b2\b"),
    "before-previous-end": ("special", r"t_block\[0\].*previous"),
    "at-previous-end": ("special", r"t_block\[0\].*previous"),
    "length-mismatch": (lambda t, u: (t, u[:-1]), r"length"),
    "empty": (lambda t, u: (t[:0], u[:0]), r"empty"),
    "2-d": (lambda t, u: (t.reshape(2, -1), u.reshape(2, -1)), r"1-d|shape"),
}


@pytest.mark.parametrize("kind", list(BAD_BLOCKS))
def test_stream_bad_block_raises_and_state_is_unchanged(kind):
    rng = np.random.default_rng(64)
    t, u = random_trace(rng, n=400, mean_dt=0.2)
    p = params(w=-5.0, tau=3.0)
    F = sdves_force(t, u, p, u_before=0.0)
    s = SDVESStream(p)
    first = s.push(t[:200], u[:200])
    held = s.samples_held
    make, pattern = BAD_BLOCKS[kind]
    tb, ubk = t[200:210].copy(), u[200:210].copy()
    if kind == "at-previous-end":
        tb[0] = t[199]                           # equal to the previous block's end
    elif kind == "before-previous-end":
        tb = tb - (tb[0] - t[199]) - 1e-3        # starts 1 ms before the previous end
    else:
        tb, ubk = make(tb, ubk)
    with pytest.raises(ValueError, match=pattern):
        s.push(tb, ubk)
    assert s.samples_held == held
    rest = s.push(t[200:], u[200:])
    S = np.concatenate([first, rest])
    assert np.abs(S - F).max() <= STREAM_TOL * np.abs(F).max()


def test_stream_block_before_previous_end_message():
    p = params()
    s = SDVESStream(p)
    s.push([0.0, 1.0, 2.0], [1e-3, 1e-3, 1e-3])
    for t0 in (2.0, 1.5, -5.0):
        with pytest.raises(ValueError) as exc:
            s.push([t0, 3.0], [1e-3, 1e-3])
        msg = str(exc.value)
        assert "t_block[0]" in msg and "previous" in msg and "2.0" in msg, msg
    s.push([2.5], [1e-3])                        # still usable


# ---------------------------------------------------------------------------------------------
# bad input (batch)
# ---------------------------------------------------------------------------------------------

T8 = np.arange(8, dtype=float)
U8 = np.full(8, 1e-3)


def _with(arr, i, v):
    arr = arr.copy()
    arr[i] = v
    return arr


@pytest.mark.parametrize("i", [0, 3, 7])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["t", "u"])
def test_nonfinite_sample_names_array_and_index(where, bad, i):
    t = _with(T8, i, bad) if where == "t" else T8
    u = _with(U8, i, bad) if where == "u" else U8
    with pytest.raises(ValueError) as exc:
        sdves_force(t, u, params())
    msg = str(exc.value)
    assert f"{where}[{i}]" in msg and "finite" in msg, msg
    with pytest.raises(ValueError, match=re.escape(f"{where}_block[{i}]")):
        SDVESStream(params()).push(t, u)


@pytest.mark.parametrize("t,u,index,word", [
    (_with(T8, 2, 1.0), U8, 2, "increasing"),               # equal times
    (_with(T8, 5, 3.5), U8, 5, "increasing"),               # decreasing
    (_with(T8, 1, -1.0), U8, 1, "increasing"),
    (_with(T8, 6, 5.0), _with(U8, 2, math.nan), 2, "u[2]"),  # first problem wins
    (_with(T8, 2, 1.0), _with(U8, 6, math.inf), 2, "increasing"),
    (_with(T8, 4, math.nan), _with(U8, 1, math.nan), 1, "u[1]"),
])
def test_first_offending_index_is_named(t, u, index, word):
    with pytest.raises(ValueError) as exc:
        sdves_force(t, u, params())
    msg = str(exc.value)
    assert word in msg and re.search(rf"\b{index}\b", msg), msg


@pytest.mark.parametrize("t,u,pattern", [
    (T8, U8[:5], r"length.*8.*5"),
    (T8[:3], U8, r"length.*3.*8"),
    ([], [], r"empty"),
    (T8.reshape(2, 4), U8.reshape(2, 4), r"1-d|shape \(2, 4\)"),
    (T8, U8.reshape(8, 1), r"1-d|shape \(8, 1\)"),
])
def test_malformed_arrays_rejected(t, u, pattern):
    with pytest.raises(ValueError, match=pattern):
        sdves_force(t, u, params())
    with pytest.raises(ValueError, match=pattern.replace("length", "length|mismatch")):
        SDVESStream(params()).push(t, u)


@pytest.mark.parametrize("t,u", [(1.0, 1e-3), (np.array(1.0), np.array(1e-3)),
                                 (np.array(1.0), U8[:1]), (T8[:1], np.array(1e-3))])
def test_zero_dimensional_input_rejected(t, u):
    """Issue: "empty or 0-d arrays → ValueError" (a 0-d array is not a 1-sample trace)."""
    with pytest.raises(ValueError, match=r"0-d|1-d|shape \(\)|dimension"):
        sdves_force(t, u, params())


def test_single_sample_is_fine():
    p = params()
    assert sdves_force([1.0], [2e-3], p) == pytest.approx([p.k * 2e-3 ** p.a])


@pytest.mark.parametrize("w", [300.5, -300.5, 1e3, -700.0])
def test_w_beyond_300_rejected(w):
    p = params(w=w)                      # w of any sign is a valid parameter ...
    with pytest.raises(ValueError, match="300"):
        sdves_force(T8, U8, p)           # ... but the kernel cannot carry e^{|w|} > e^300
    with pytest.raises(ValueError, match="300"):
        SDVESStream(p)


# ---------------------------------------------------------------------------------------------
# property test
# ---------------------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 70), seed=st.integers(0, 2 ** 32 - 1),
       w=st.floats(-50, 50), a=st.floats(0.1, 20), b=st.floats(0, 20),
       log_tau=st.floats(-3, 2.5), log_spread=st.floats(0, 2),
       step_before=st.booleans(), n_cuts=st.integers(0, 8))
def test_property_batch_equals_reference_and_stream(n, seed, w, a, b, log_tau, log_spread,
                                                     step_before, n_cuts):
    rng = np.random.default_rng(seed)
    spread = 10 ** log_spread
    dt = spread ** rng.uniform(-0.5, 0.5, n)
    t = 100.0 * rng.uniform() + np.cumsum(dt)
    u = 1e-3 * np.cumsum(rng.standard_normal(n)) + 5e-4      # crosses 0 now and then
    tau = 10 ** log_tau * dt.mean()
    p = SDVESParams(a=a, k=float(1e3 * 1e-3 ** (1 - a)), c=rng.uniform(0, 100),
                    tau=tau, w=w, b=b, u_c=1e-3)
    ub = float(rng.normal(0, 1e-3)) if step_before else None
    F = sdves_force(t, u, p, u_before=ub)
    assert np.isfinite(F).all()
    assert (F[u <= 0] == 0.0).all()
    idx = sorted({0, n - 1, int(rng.integers(n)), int(np.argmax(np.abs(F)))})
    R = sdves_reference(t, u, p, idx, u_before=ub)
    scale = np.abs(R).max()
    assert np.abs(F[idx] - R).max() <= ACCURACY * scale
    cuts = sorted(set(int(c) for c in rng.integers(1, max(n, 2), n_cuts) if 0 < c < n))
    S, _ = _stream_all(p, t, u, cuts, u[0] if ub is None else ub)
    assert np.abs(S - F).max() <= STREAM_TOL * np.abs(F).max()
