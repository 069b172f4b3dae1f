"""Inverse SDVES (stress control): displacement from an imposed force."""
from __future__ import annotations

import numpy as np
import pytest

import models
from models import PRESETS, DisplacementStream, displacement_from_force, preset, sdves_force
from models._codes import INVERSE
from models.sdves import KernelRun


def nonuniform(rng, n, mean_dt):
    dt = mean_dt * np.exp(rng.uniform(np.log(0.1), np.log(10.0), n))  # spacing varies 100×
    t = np.cumsum(dt)
    return t - t[0]


def loading_trace(t, amplitude):
    """Compression from 0, a hold, partial unloading: the force stays compressive."""
    T = t[-1]
    s = t / T
    shape = np.sin(np.pi * np.minimum(s, 0.5)) ** 2 * (1 - 0.4 * np.clip(s - 0.6, 0, 1))
    return amplitude * np.clip(shape, 0, None)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_round_trip_and_residual_on_every_table_ii_set(name):
    p = PRESETS[name]
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    t = nonuniform(rng, 3000, p.tau / 100)
    u = loading_trace(t, 0.5 * p.u_c)
    F = sdves_force(t, u, p, u_before=0.0)
    ui = displacement_from_force(t, F, p)
    assert np.all(np.isfinite(ui)) and np.all(ui >= 0)
    assert np.max(np.abs(ui - u)) <= 1e-8 * np.max(u)
    residual = sdves_force(t, ui, p, u_before=0.0) - F
    assert np.max(np.abs(residual)) <= 1e-9 * np.max(np.abs(F))


def test_stream_equals_batch():
    p = models.preset("2d-6d")
    rng = np.random.default_rng(3)
    t = nonuniform(rng, 2000, 1.0)
    F = 0.05 * (1 - np.cos(2 * np.pi * t / 300.0))
    batch = displacement_from_force(t, F, p)
    s = DisplacementStream(p)
    cuts = np.sort(rng.choice(np.arange(1, len(t)), 30, replace=False))
    parts = [s.push(a, b) for a, b in zip(np.split(t, cuts), np.split(F, cuts))]
    assert np.max(np.abs(np.concatenate(parts) - batch)) <= 1e-12 * batch.max()


def _step(p, force, t_on=10.0, t_off=None, dt=0.05, t_end=None):
    t_off = t_off if t_off is not None else t_on + 6 * p.tau
    t_end = t_end if t_end is not None else t_off + 6 * p.tau
    t = np.arange(0.0, t_end, dt)
    F = np.where((t >= t_on) & (t < t_off), force, 0.0)
    return t, F, displacement_from_force(t, F, p)


def test_step_in_pressure_jumps_creeps_and_recovers():
    p = models.preset("2d-6d")
    force = 0.04
    t, F, u = _step(p, force)
    elastic = (force / p.k) ** (1 / p.a)
    on = np.argmax(t >= 10.0)
    jump = u[on]
    assert 0 < jump < elastic                        # memory resists: less than elastic
    # jump: elastic force plus the memory term balance the step
    J_balance = sdves_force(t[: on + 1], u[: on + 1], p, u_before=0.0)[-1]
    assert J_balance == pytest.approx(force, rel=1e-9)
    loaded = (t >= 10.0) & (t < 10.0 + 6 * p.tau)
    assert np.all(np.diff(u[loaded]) >= -1e-15)      # creep is monotone
    after_tau = u[np.argmax(t >= 10.0 + 2 * p.tau)]
    assert after_tau == pytest.approx(elastic, rel=0.02)   # creeps to elastic within ~τ
    off = np.argmax(t >= 10.0 + 6 * p.tau)
    assert u[off] < u[off - 1]                       # instantaneous partial recovery
    assert u[-1] == 0.0                              # detached: no contact once unloaded


def test_sinusoid_reaches_a_limit_cycle_with_hysteresis():
    p = models.preset("2d-6d")
    period = 600.0
    t = np.arange(0.0, 5 * period, 0.5)
    F = 0.02 * (1 - np.cos(2 * np.pi * t / period))
    u = displacement_from_force(t, F, p)
    n = int(period / 0.5)
    c4, c5 = u[3 * n: 4 * n], u[4 * n: 5 * n]
    assert np.max(np.abs(c4 - c5)) < 1e-6 * c5.max()
    # hysteresis: loading and unloading branches differ at the same force
    up = np.interp(0.02, F[4 * n: 4 * n + n // 2], c5[: n // 2])
    down = np.interp(0.02, F[4 * n + n // 2: 5 * n][::-1], c5[n // 2:][::-1])
    assert down > up


@pytest.mark.parametrize("tau", [1e-3, 1e-6])
def test_steps_far_larger_than_tau_start_from_zero(tau):
    """τ → 0: the model becomes the ODE k u^a + 2cφ2(w) u̇ (u/u_c)^b = F, singular at u = 0
    for b > 0; starting from u = 0 must work and give a finite monotone creep."""
    p = models.preset("2d-6d").replace(tau=tau)
    t = np.linspace(0.0, 20.0, 401)
    F = np.full_like(t, 0.04)
    u = displacement_from_force(t, F, p)
    assert np.all(np.isfinite(u)) and np.all(np.diff(u) >= -1e-15)
    resid = sdves_force(t, u, p, u_before=0.0) - F
    assert np.max(np.abs(resid)) <= 1e-9 * 0.04


@pytest.mark.parametrize("changes", [dict(a=8.0, b=10.0), dict(a=1.5, b=6.0), dict(w=-20.0),
                                     dict(w=-50.0), dict(w=30.0), dict(w=50.0), dict(b=0.0)])
def test_extreme_parameters_stay_finite_with_small_residual(changes):
    p = models.preset("2d-6d").replace(**changes)
    rng = np.random.default_rng(5)
    t = nonuniform(rng, 1500, 0.5)
    F = 0.03 * (1 - np.cos(2 * np.pi * t / (t[-1] / 3))) + 1e-4
    u = displacement_from_force(t, F, p)
    assert np.all(np.isfinite(u)) and np.all(u >= 0)
    resid = sdves_force(t, u, p, u_before=0.0) - F
    contact = u > 0
    assert np.max(np.abs(resid[contact])) <= 1e-9 * np.max(F)


def test_detachment_rule_zero_force_means_no_contact():
    p = models.preset("2d-6d")
    t = np.linspace(0.0, 100.0, 1001)
    assert np.all(displacement_from_force(t, np.zeros_like(t), p) == 0.0)
    F = np.where(t < 50, -0.01, 0.0)                 # tension on a free packing: no contact
    assert np.all(displacement_from_force(t, F, p) == 0.0)


def test_bad_input():
    p = models.preset("2d-6d")
    with pytest.raises(ValueError, match=r"F\[2\]"):
        displacement_from_force([0, 1, 2], [0.0, 1.0, np.nan], p)
    with pytest.raises(ValueError, match="increasing"):
        displacement_from_force([0, 1, 1], [0.0, 1.0, 1.0], p)
    with pytest.raises(ValueError, match="mismatch"):
        displacement_from_force([0, 1], [0.0], p)
    with pytest.raises(ValueError, match="u0"):
        displacement_from_force([0, 1], [0.0, 1.0], p, u0=np.inf)


def test_forward_force_from_a_step_in_strain_overshoots_and_undershoots():
    """The paper's consistency check (Fig. 6e): the model force computed from a measured
    strain that steps faster than the model's own response overshoots at the start of the
    compression and undershoots at the start of the decompression, then relaxes within τ."""
    p = models.preset("2d-6d")
    t = np.arange(0.0, 600.0, 0.1)
    u_hi, u_lo = 3e-4, 1.5e-4
    u = np.where(t < 10, 0.0, np.where(t < 300, u_hi, u_lo))
    F = sdves_force(t, u, p, u_before=0.0)
    el_hi, el_lo = p.k * u_hi ** p.a, p.k * u_lo ** p.a
    on, off = np.argmax(t >= 10), np.argmax(t >= 300)
    assert F[on] > 1.5 * el_hi                               # overshoot
    assert F[on + int(2 * p.tau / 0.1)] == pytest.approx(el_hi, rel=1e-9)
    assert F[off] < el_lo                                    # undershoot
    assert F[off + int(2 * p.tau / 0.1)] == pytest.approx(el_lo, rel=1e-9)


def test_the_inverse_does_not_depend_on_the_state_it_starts_with():
    """A state too small for the first block makes the kernel stop for room part-way and
    resume: the sample it resumes at goes on from the displacement before it, as in one
    pass (it went on from ``u_start`` when the first block was cut, off in the last bits)."""
    p = preset("1a").replace(tau=30.0)
    t = np.arange(400) * 0.5
    u = 1e-3 * (1.2 + np.sin(t / 7.0))
    F = sdves_force(t, u, p)
    outs = []
    for cap in (8, 4096):
        run = KernelRun(p, u_before=float(u[0]), u_start=float(u[0]), cap=cap)
        out = np.empty_like(t)
        run.advance(INVERSE, t, F, out, np.empty(0), ("t", "F"))
        outs.append(out)
    np.testing.assert_array_equal(outs[0], outs[1])
