"""The power-law-memory (PLM) packing model: exactness against 40-digit references, stiff and
extreme cases, streaming, inverse round trips, contact loss, bad input."""
from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from models.plm import (
    PLMDisplacementStream,
    PLMParams,
    PLMStream,
    plm_displacement_from_force,
    plm_force,
    plm_params_from_spec,
)

LAB = dict(a=4.0, k=2.73e9, b=0.8, u_c=2.6e-3, G=100.0, beta=0.3, theta_min=0.01,
           theta_max=1e5, per_decade=3)


def reference_force(t, u, p: PLMParams, u_before=None) -> np.ndarray:
    """40-digit force of the piecewise-linear interpolant: each mode's memory
    m_i(t_n) = (u_0 − u_before) e^{−(t_n−t_0)/θ}
               + Σ_k s_k θ (e^{−(t_n−t_k)/θ} − e^{−(t_n−t_{k−1})/θ}),
    summed segment by segment (no recursion shared with the kernel)."""
    mp.mp.dps = 40
    T = [mp.mpf(float(x)) for x in t]
    U = [mp.mpf(float(x)) for x in u]
    ub = U[0] if u_before is None else mp.mpf(float(u_before))
    out = []
    for n in range(len(T)):
        visc = mp.mpf(0)
        for g, th in zip(p.g, p.theta):
            th = mp.mpf(th)
            m = (U[0] - ub) * mp.exp(-(T[n] - T[0]) / th)
            for k in range(1, n + 1):
                s = (U[k] - U[k - 1]) / (T[k] - T[k - 1])
                m += s * th * (mp.exp(-(T[n] - T[k]) / th) - mp.exp(-(T[n] - T[k - 1]) / th))
            visc += mp.mpf(g) * m
        un = U[n]
        if un <= 0:
            out.append(0.0)
            continue
        pre = (un / mp.mpf(p.u_c)) ** mp.mpf(p.b) if p.b else mp.mpf(1)
        out.append(float(mp.mpf(p.k) * un ** mp.mpf(p.a) + pre * visc))
    return np.array(out)


def graded_trace(n=60, seed=0):
    rng = np.random.default_rng(seed)
    dt = np.geomspace(1e-3, 10.0, n) * rng.uniform(0.5, 1.5, n)
    t = np.cumsum(dt)
    u = 2e-3 * (1 - np.cos(t / t[-1] * 3 * np.pi)) / 2 + 1e-4 + 2e-6 * rng.standard_normal(n)
    return t, u


@pytest.mark.parametrize("seed", [0, 1])
def test_force_is_exact_for_the_piecewise_linear_interpolant(seed):
    t, u = graded_trace(seed=seed)
    p = PLMParams.power_law(**LAB)
    F = plm_force(t, u, p, u_before=0.0)
    ref = reference_force(t, u, p, u_before=0.0)
    assert np.max(np.abs(F - ref)) <= 1e-13 * np.max(np.abs(ref))


@pytest.mark.parametrize("theta,expect", [(1e-12, "forgets"), (1e12, "spring")])
def test_stiff_mode_limits(theta, expect):
    """A mode far faster than the sampling forgets each step (m = Δu·θ/h); one far slower than
    the run is a spring (m = u − u_before)."""
    p = PLMParams(a=2.0, k=0.0, b=0.0, u_c=1e-3, g=(1.0,), theta=(theta,))
    t = np.linspace(0.0, 100.0, 101)
    u = 1e-3 * (1 + np.sin(t / 7.0))
    F = plm_force(t, u, p, u_before=0.0)
    if expect == "forgets":
        h = 1.0
        expected = np.diff(u) * theta / h
        assert np.allclose(F[1:], expected, rtol=1e-12, atol=0)
    else:
        assert np.max(np.abs(F - u)) <= 1e-9 * np.max(u)  # the mode decays by t/θ ~ 1e-10
    assert np.all(np.isfinite(F))


def test_long_ramp_has_no_drift():
    """Ramp at velocity v: m = v θ (1 − e^{−t/θ}) exactly; 2·10⁵ steps stay at round-off."""
    v = 1e-6
    p = PLMParams(a=1.0, k=0.0, b=0.0, u_c=1.0, g=(1.0, 2.0, 3.0), theta=(0.5, 50.0, 5e4))
    t = np.linspace(0.0, 2e4, 200_001)
    F = plm_force(t, v * t, p)
    exact = sum(g * v * th * -np.expm1(-t / th) for g, th in zip(p.g, p.theta))
    assert np.max(np.abs(F[1:] - exact[1:])) <= 1e-13 * np.max(exact)


@pytest.mark.parametrize("case", [dict(a=0.5, b=0.0), dict(a=8.0, b=10.0), dict(a=2.5, b=2.5),
                                  dict(a=4.0, b=0.8, k=1e14)])
def test_extreme_exponents_and_stiffness_match_the_reference(case):
    t, u = graded_trace(n=40, seed=3)
    p = PLMParams.power_law(**{**LAB, **case})
    F = plm_force(t, u, p, u_before=0.0)
    ref = reference_force(t, u, p, u_before=0.0)
    assert np.all(np.isfinite(F))
    assert np.max(np.abs(F - ref)) <= 1e-13 * np.max(np.abs(ref))


def test_stream_equals_batch():
    t, u = graded_trace(n=500, seed=4)
    p = PLMParams.power_law(**LAB)
    stream = PLMStream(p, u_before=0.0)
    parts = [stream.push(t[i:i + 37], u[i:i + 37]) for i in range(0, t.size, 37)]
    assert np.array_equal(np.concatenate(parts), plm_force(t, u, p, u_before=0.0))


def test_prony_series_follows_the_truncated_power_law():
    """Σ g_i e^{−t/θ_i} against the 30-digit integral G/Γ(β) ∫_{θmin}^{θmax} θ^{−β} e^{−t/θ} dlnθ
    (the spectrum it discretises), and against G t^{−β} well inside the range."""
    p = PLMParams.power_law(**LAB)
    G, beta = LAB["G"], LAB["beta"]
    mp.mp.dps = 30
    for t in (0.1, 1.0, 10.0, 100.0, 1e3, 1e4):
        exact = G / mp.gamma(beta) * mp.quad(
            lambda x: mp.exp(-beta * x) * mp.exp(-t / mp.exp(x)),
            [math.log(LAB["theta_min"]), math.log(t), math.log(LAB["theta_max"])])
        assert float(p.relaxation_modulus(t)) == pytest.approx(float(exact), rel=0.03)
    # the truncation at θmax removes about (t/θmax)^β / (β Γ(β)) of the pure power law
    assert float(p.relaxation_modulus(1.0)) == pytest.approx(G, rel=0.1)


def test_inverse_round_trip():
    """Stress control: the displacement carrying a force (ramp, hold, partial unload) gives it
    back through the forward model, to 1e-10 of the peak force."""
    p = PLMParams.power_law(**{**LAB, "a": 2.5, "k": 18e6, "u_c": 1.2e-3, "G": 1000.0,
                               "beta": 0.5, "b": 0.5})
    t = np.linspace(0.0, 400.0, 4001)
    F = 0.04 * np.clip(t / 20.0, 0, 1) * np.where(t < 200, 1.0, 0.5)
    u = plm_displacement_from_force(t, F, p)
    back = plm_force(t, u, p, u_before=0.0)
    assert np.max(np.abs(back - F)) <= 1e-10 * 0.04
    stream = PLMDisplacementStream(p)
    parts = [stream.push(t[i:i + 100], F[i:i + 100]) for i in range(0, t.size, 100)]
    assert np.array_equal(np.concatenate(parts), u)


def test_inverse_detaches_after_unloading():
    p = PLMParams.power_law(**{**LAB, "a": 2.5, "k": 18e6, "u_c": 1.2e-3})
    t = np.linspace(0.0, 100.0, 1001)
    F = np.where(t < 50, 0.04, 0.0)
    u = plm_displacement_from_force(t, F, p)
    assert u[400] > 0
    assert np.all(u[t >= 50] >= 0)
    assert u[-1] < 0.2 * u[400]  # recovers towards no contact


def test_contact_never_pulls_and_agrees_while_in_contact():
    """Fast unloading: without contact the model pulls on the plate; with contact the packing
    separates (force 0) and the force equals the free model until the first separation."""
    p = PLMParams.power_law(**LAB)
    t = np.linspace(0.0, 4.0, 4001)
    u = 2.6e-3 * np.where(t < 2, t / 2, (4 - t) / 2)  # 2.6 mm in 2 s and back
    free = plm_force(t, u, p, u_before=0.0)
    held = plm_force(t, u, p, u_before=0.0, contact=True)
    assert free.min() < -0.01
    assert held.min() == 0.0
    first = int(np.argmax(free < 0))
    assert np.array_equal(held[:first], free[:first])


@pytest.mark.parametrize("bad,match", [
    (dict(t=[0.0, 1.0, 1.0]), "strictly increasing"),
    (dict(u=[0.0, math.nan, 1.0]), r"u\[1\] is nan"),
])
def test_bad_samples_name_the_index(bad, match):
    t = np.asarray(bad.get("t", [0.0, 1.0, 2.0]))
    u = np.asarray(bad.get("u", [0.0, 1e-4, 2e-4]))
    with pytest.raises(ValueError, match=match):
        plm_force(t, u, PLMParams.power_law(**LAB))


def test_rejected_block_leaves_the_stream_unchanged():
    p = PLMParams.power_law(**LAB)
    s1, s2 = PLMStream(p), PLMStream(p)
    s1.push([0.0, 1.0], [0.0, 1e-4])
    s2.push([0.0, 1.0], [0.0, 1e-4])
    with pytest.raises(ValueError):
        s1.push([2.0, 2.0], [2e-4, 3e-4])
    assert np.array_equal(s1.push([2.0, 3.0], [2e-4, 3e-4]), s2.push([2.0, 3.0], [2e-4, 3e-4]))


@pytest.mark.parametrize("spec,match", [
    (dict(LAB, beta=1.2), "beta"),
    (dict(LAB, theta_min=10.0, theta_max=1.0), "theta_min"),
    (dict(LAB, G=-1.0), "G"),
    (dict(LAB, Gee=1.0), "unknown PLM parameter"),
    ({k: v for k, v in LAB.items() if k != "k"}, "incomplete"),
    (dict(a=1.0, k=1.0, b=0.0, u_c=1.0, g=[1.0], theta=[1.0, 2.0]), "equal length"),
    (dict(a=1.0, k=1.0, b=0.0, u_c=1.0, g=[math.inf], theta=[1.0]), r"g\[0\]"),
    (dict(a=-1.0, k=1.0, b=0.0, u_c=1.0, g=[1.0], theta=[1.0]), "PLMParams.a"),
])
def test_bad_parameters_are_refused_by_name(spec, match):
    with pytest.raises(ValueError, match=match):
        plm_params_from_spec(spec)


def reference_contact_force(t, u_plate, p: PLMParams, dps: int = 30) -> tuple[list, list]:
    """The documented contact rule, written independently of the kernel (30 digits): the
    packing's deformation u_p follows the plate while the plate pushes it (force >= 0);
    otherwise — the force at the plate would be negative, or the plate is at or above the
    contact point while the packing is still deformed — it recovers freely at zero force
    along the zero-force root of k u^a + (u/u_c)^b Σ g_i m_i(u) = 0 that continues the
    branch (the first sign change scanning from the previous deformation towards 0; none:
    fully recovered), until the plate reaches it again. Each mode's memory over a step in
    which u_p moves linearly: m ← e^{−h/θ} m + Δu_p (1 − e^{−h/θ}) θ/h.
    Returns (force, u_p) per sample."""
    mp.mp.dps = dps
    a, k, b, uc = (mp.mpf(x) for x in (p.a, p.k, p.b, p.u_c))
    gs = [mp.mpf(g) for g in p.g]
    ths = [mp.mpf(th) for th in p.theta]
    m = [mp.mpf(0)] * len(gs)
    t_prev, u_prev = None, mp.mpf(0)
    forces, ups = [], []
    for tn, un_plate in zip(t, u_plate):
        tn = mp.mpf(float(tn))
        h = mp.mpf(0) if t_prev is None else tn - t_prev
        keep = [mp.exp(-h / th) for th in ths]
        q = [mp.mpf(1) if h == 0 else (1 - e) * th / h for e, th in zip(keep, ths)]

        def force_at(x):
            if x <= 0:
                return mp.mpf(0)
            mem = sum(g * (e * mi + (x - u_prev) * qi) for g, e, mi, qi in zip(gs, keep, m, q))
            return k * x ** a + (x / uc) ** b * mem

        x = max(mp.mpf(float(un_plate)), mp.mpf(0))
        F = force_at(x)
        if F < 0 or (x == 0 and u_prev > 0):
            grid = [u_prev * mp.mpf(1 - j / 200) for j in range(201)]
            values = [force_at(g) if g > 0 else mp.mpf(-1) for g in grid]
            root = mp.mpf(0)
            for lo_i in range(1, len(grid)):
                if values[lo_i] <= 0 < values[lo_i - 1] or values[lo_i] >= 0 > values[lo_i - 1]:
                    if grid[lo_i] > 0:
                        root = mp.findroot(force_at, (grid[lo_i], grid[lo_i - 1]),
                                           solver="bisect")
                    break
            x, F = max(root, x), mp.mpf(0)
        m = [e * mi + (x - u_prev) * qi for e, mi, qi in zip(keep, m, q)]
        t_prev, u_prev = tn, x
        forces.append(float(F))
        ups.append(float(x))
    return forces, ups


def test_contact_loss_recovers_along_the_zero_force_root_while_the_plate_is_away():
    """A fast unload to 0.5 mm *above* the contact point, a wait there, a new approach: while
    the plate is away the packing recovers slowly at zero force (it does not jump back to
    u = 0), so the plate meets it again before the contact point, and the force of the new
    loading follows from the recovered deformation and memory — as the independent
    reference of the documented rule says, to 1e-9 of the peak force."""
    p = PLMParams.power_law(**{**LAB, "theta_min": 1.0, "theta_max": 1e4, "per_decade": 2})
    t = np.concatenate([np.linspace(0.0, 4.0, 41)[:-1], np.linspace(4.0, 64.0, 21)[:-1],
                        np.linspace(64.0, 70.0, 31)])
    u = np.interp(t, [0.0, 2.0, 4.0, 64.0, 70.0], [2.6e-3, 2.6e-3, -0.5e-3, -0.5e-3, 2.6e-3])
    u[: 21] = np.linspace(0.0, 2.6e-3, 21)        # the first loading ramp
    force = plm_force(t, u, p, u_before=0.0, contact=True)
    ref_force, ref_up = reference_contact_force(t, u, p)
    assert np.max(np.abs(force - np.array(ref_force))) <= 1e-9 * max(ref_force)
    away = (t > 4.0) & (t <= 64.0)
    ups = np.array(ref_up)
    assert np.all(force[away] == 0.0) and np.all(ups[away] > 0.05e-3)  # still deformed
    retouch = int(np.argmax((t > 64.0) & (force > 0)))
    assert u[retouch] > 0.05e-3         # the plate meets the packing before the contact point
    assert u[retouch - 1] <= ups[retouch - 1] * (1 + 1e-12)
