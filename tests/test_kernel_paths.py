"""The SDVES kernel's uniform-step path (issue 28) against its general path and the mpmath
reference, the inlined exponential, and the loader's CPU check.

The uniform path takes its per-step factors from values computed once per block (see
models._sdves_kernel); it must compute the same numbers as the general path: bit for bit on
an exactly uniform grid, to the general path's own round-off on a clock t0 + i·dt as recorded,
and as close to the independent reference (tests/reference.py) as the general path is.

On a recorded clock the two paths round the kernel's exponents λ(t − A) differently (each
weight carries up to (1 + |w|)·2⁻⁵³ in either path), so they differ at the level of that
round-off: measured up to 1.4e-15 of max|F| (2.1e-15 of max|F_visc|) on the paper's protocols
with every Table II set, 2.2e-14 at w = 40 with 3000 samples per window, where the general
path's own error against the reference is 9e-15.
"""
from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from models import PRESETS, SDVESStream, preset, sdves_force
from models._codes import FORWARD
from models.sdves import KernelRun, initial_capacity
from tests.reference import sdves_reference
from tests.test_sdves import ACCURACY, STREAM_TOL, params, pick_indices, protocol_1, protocol_4

#: the uniform path against the general one on a recorded clock, relative to max|F| (and
#: max|F_visc|), for the Table II sets (w = 4, 6); per unit of 1 + |w| in the w sweep
PATH_TOL = 4e-15
PATH_TOL_PER_W = 1e-15


def general_path(t, u, p, u_before=None, viscous=False):
    """The batch force with the uniform-step path turned off (the general path's numbers)."""
    t = np.ascontiguousarray(t, dtype=float)
    u = np.ascontiguousarray(u, dtype=float)
    ub = float(u[0]) if u_before is None else float(u_before)
    run = KernelRun(p, u_before=ub, cap=initial_capacity(t, p.tau), uniform_path=False)
    out, visc = np.empty_like(t), np.empty_like(t)
    run.advance(FORWARD, t, u, out, visc)
    return (out, visc) if viscous else out


def clock(t0, dt, t_end):
    """A recorded sample clock: t0 + i·dt in double precision (steps equal to a few ulps)."""
    return t0 + np.arange(int(round((t_end - t0) / dt)) + 1) * dt


def test_a_recorded_clock_takes_the_uniform_path_an_irregular_one_does_not():
    """White-box: on t0 + i·dt the uniform path's result differs from the general path's
    (in the last bits); one step off by 1e-6 of the step sends the block to the general
    path, bit for bit."""
    t = clock(1e4, 1e-3, 1e4 + 20.0)
    u = protocol_1(np.linspace(0, 3000, t.size))
    p = params(tau=1.5, w=6.0)
    F, G = sdves_force(t, u, p), general_path(t, u, p)
    assert not np.array_equal(F, G)
    assert np.abs(F - G).max() <= PATH_TOL * np.abs(G).max()
    t2 = t.copy()
    t2[5000] += 1e-9
    assert np.array_equal(sdves_force(t2, u, p), general_path(t2, u, p))


@pytest.mark.parametrize("step", [1.0, 0.5, 2.0 ** -10, 3.0 * 2.0 ** -7])
@pytest.mark.parametrize("name", ["1a", "2d-6a", "4h"])
def test_exactly_uniform_grid_is_bit_for_bit_the_general_path(name, step):
    """Every step the same double (t = i·dt exactly, dt = step·2^k): nothing is expanded, the
    uniform path returns exactly the general path's force and viscous part."""
    p = preset(name)
    dt = step * 2.0 ** round(math.log2(p.tau / 100.0 / step))   # ~100 samples a window
    t = np.arange(int(12 * p.tau / dt)) * dt                     # every product exact
    assert len(np.unique(np.diff(t))) == 1
    u = protocol_4(np.linspace(0, 220, t.size))
    F, V = sdves_force(t, u, p, return_viscous=True)
    G, W = general_path(t, u, p, viscous=True)
    assert np.array_equal(F, G) and np.array_equal(V, W)


_CLOCKS = {   # (protocol, t0, dt): the rates of the runs, from 0 and from a late start
    "P1-10Sps": (1, 0.0, 0.1),
    "P1-100Sps-late": (1, 5e3, 0.01),
    "P4-100Sps": (4, 0.0, 0.01),
    "P4-1kSps-late": (4, 2e4, 1e-3),
}
#: coarser clocks for the mpmath reference (its cost grows with the samples in a window)
_REFERENCE_CLOCKS = {
    "P1-0.5Sps": (1, 0.0, 2.0),
    "P1-0.5Sps-late": (1, 1e5, 2.0),
    "P4-5Sps": (4, 0.0, 0.2),
    "P4-5Sps-late": (4, 2e4, 0.2),
}


def _clock_case(which):
    proto, t0, dt = {**_CLOCKS, **_REFERENCE_CLOCKS}[which]
    end = 3000.0 if proto == 1 else 220.0
    t = clock(t0, dt, t0 + end)
    u = (protocol_1 if proto == 1 else protocol_4)(t - t0)
    return t, u


@pytest.mark.parametrize("which", list(_CLOCKS))
@pytest.mark.parametrize("name", list(PRESETS))
def test_recorded_clock_uniform_path_equals_general_path(name, which):
    """The paper's protocols on a recorded clock with every Table II set: the uniform path
    within PATH_TOL of the general path, force and viscous part."""
    t, u = _clock_case(which)
    p = preset(name)
    F, V = sdves_force(t, u, p, return_viscous=True)
    G, W = general_path(t, u, p, viscous=True)
    assert np.abs(F - G).max() <= PATH_TOL * np.abs(G).max()
    assert np.abs(V - W).max() <= PATH_TOL * np.abs(W).max()


@pytest.mark.parametrize("which", list(_REFERENCE_CLOCKS))
@pytest.mark.parametrize("name", ["1a", "2d-6a", "4h", "3c"])
def test_recorded_clock_uniform_path_against_the_reference(name, which):
    """Both paths against the mpmath reference at the same indices: the uniform path meets
    the accuracy bound and is as close to the reference as the general path (to 1e-15 of
    max|F|)."""
    t, u = _clock_case(which)
    p = preset(name)
    F, G = sdves_force(t, u, p), general_path(t, u, p)
    idx = pick_indices(np.random.default_rng(5), t, u, p.tau, n_random=12,
                       extra=(int(np.argmax(np.abs(F))), int(np.argmin(F))))
    R = sdves_reference(t, u, p, idx)
    scale = np.abs(R).max()
    err_u, err_g = (np.abs(X[idx] - R).max() / scale for X in (F, G))
    assert err_u <= ACCURACY
    assert err_u <= err_g + 1e-15


@pytest.mark.parametrize("w", [-40.0, -5.0, 0.0, 6.0, 40.0])
@pytest.mark.parametrize("per_window", [3, 40, 3000])
def test_uniform_path_over_w_and_window_density(w, per_window):
    """Steep kernels, few and many samples per window (3000: the state grows, dropping the
    weight table), a clock late in the run: within (1 + |w|)·PATH_TOL_PER_W of the general
    path, and against the reference at its accuracy and as close as the general path
    (within half its error, plus 1e-15)."""
    tau = 2.0
    dt = tau / per_window
    t = clock(7e3, dt, 7e3 + 8 * tau)
    u = 1e-3 * (1.2 + np.sin(2 * np.pi * (t - t[0]) / 3.3))
    p = params(tau=tau, w=w, k=1.0, c=5.0)
    F = sdves_force(t, u, p)
    G = general_path(t, u, p)
    diff = np.abs(F - G)
    assert diff.max() <= (1 + abs(w)) * PATH_TOL_PER_W * np.abs(G).max()
    idx = sorted({1, 2, t.size // 3, t.size // 2, t.size - 2, t.size - 1,
                  int(np.argmax(np.abs(F))), int(np.argmax(diff))})
    R = sdves_reference(t, u, p, idx)
    scale = np.abs(R).max()
    err_u, err_g = (np.abs(X[idx] - R).max() / scale for X in (F, G))
    assert err_u <= ACCURACY
    assert err_u <= 1.5 * err_g + 1e-15


@pytest.mark.parametrize("block", [2, 7, 100, 1000])
def test_stream_on_a_clock_equals_batch(block):
    """Blocks of a recorded clock (each block decides its path; blocks of two steps cannot
    be uniform) give the batch force, as on any grid."""
    t, u = _clock_case("P4-1kSps-late")
    p = preset("4h")
    F = sdves_force(t, u, p, u_before=0.0)
    s = SDVESStream(p)
    S = np.concatenate([s.push(t[i:i + block], u[i:i + block])
                        for i in range(0, t.size, block)])
    assert np.abs(S - F).max() <= STREAM_TOL * np.abs(F).max()


def test_inline_exp_is_within_half_an_ulp_of_the_exact_value():
    """models._phi.exp_inline against 40-digit mpmath: < 0.51 ulp on [−700, 700], [−1, 1]
    and tiny arguments; the edges (overflow, underflow, NaN) as the C library's exp."""
    import numba as nb

    from models._phi import exp_inline

    @nb.njit
    def many(y):
        out = np.empty_like(y)
        for i in range(y.shape[0]):
            out[i] = exp_inline(y[i])
        return out

    rng = np.random.default_rng(9)
    ys = np.concatenate([rng.uniform(-700, 700, 4000), rng.uniform(-1, 1, 4000),
                         rng.uniform(-1e-6, 1e-6, 500),
                         [0.0, -0.0, 5e-324, 700.0, -700.0, math.log(2) / 256, 1.0, 88.0]])
    got = many(ys)
    with mp.workdps(40):
        worst = max(float(abs(mp.mpf(float(g)) - mp.exp(mp.mpf(float(y))))
                          / math.ulp(float(mp.exp(mp.mpf(float(y))))))
                    for y, g in zip(ys, got))
    assert worst < 0.51
    edges = many(np.array([710.0, -760.0, np.nan, np.inf, -np.inf]))
    assert edges[0] == np.inf and edges[1] == 0.0 and np.isnan(edges[2])
    assert edges[3] == np.inf and edges[4] == 0.0


def test_loader_falls_back_to_jit_on_a_cpu_below_the_aot_target(monkeypatch, tmp_path):
    """A CPU whose /proc/cpuinfo lacks a flag of the AOT module's target level gets the JIT
    kernels with a reason naming the flag (the module would die on an illegal instruction)."""
    from models import _kernels

    if _kernels.aot_target_cpu() != _kernels.X86_TARGET or not _kernels.aot_path().is_file():
        pytest.skip("no x86-64 AOT module here")
    flags = " ".join(f for f in _kernels.X86_TARGET_FLAGS if f != "sse4_2")
    fake = tmp_path / "cpuinfo"
    fake.write_text(f"processor\t: 0\nflags\t\t: fpu sse sse2 {flags}\n")
    real_path = _kernels.Path
    monkeypatch.setattr(_kernels, "Path",
                        lambda p, *a: real_path(fake) if p == "/proc/cpuinfo" else
                        real_path(p, *a))
    monkeypatch.delenv(_kernels.NO_AOT_ENV, raising=False)
    chosen = _kernels._choose()
    assert chosen.name == "jit" and "sse4_2" in chosen.reason
    fake.write_text(f"processor\t: 0\nflags\t\t: fpu sse sse2 {flags} sse4_2\n")
    assert _kernels._cpu_lacks_target() is None


#: every form of the force laws' exponents: the multiples of 1/2 the power loops are
#: compiled for (0 … 4.5), one repeated-squaring power (6.5) and a general one (2.3)
EXPONENTS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 6.5, 2.3)


def _streamed(params, t, u, cuts):
    """(F, F_visc) of an SDVESStream pushed the blocks t[cuts[i]:cuts[i+1]]."""
    stream = SDVESStream(params, u_before=float(u[0]))
    parts = [stream.push(t[i:j], u[i:j], return_viscous=True) for i, j in zip(cuts, cuts[1:])]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@pytest.mark.parametrize("exponent", EXPONENTS)
def test_every_exponent_form_gives_the_force_law_to_a_few_ulps(exponent):
    """The forward kernel writes its forces a chunk at a time, with one loop per exponent
    form: against mpmath's powers, the elastic force k u^a (c = 0) and the viscous part's
    (u/u_c)^b (its memory term from the b = 0 run, which has no power) agree to 4 ulps
    (times 1 + |a ln u| for the general power, which rounds a·ln u), on
    a trace that leaves contact (u <= 0: no force) and crosses the chunk and regrowth
    boundaries (1300 samples, a window of 600), in one batch and in a stream of odd
    blocks."""
    t = np.arange(1300) * 0.05
    u = 1e-3 * np.sin(t / 9.0) + 2e-4          # negative from t ≈ 29 s to 55 s
    contact = u > 0
    assert not contact.all() and contact.any()
    base = preset("1a").replace(tau=30.0)
    memory = sdves_force(t, u, base.replace(b=0.0), return_viscous=True)[1]
    a_law = base.replace(a=max(exponent, 0.5), c=0.0)  # a > 0; no viscous part
    b_law = base.replace(b=exponent)
    with mp.workdps(30):
        elastic = np.array([float(a_law.k * mp.mpf(x) ** mp.mpf(a_law.a)) for x in u[contact]])
        viscous = np.array([float(mp.mpf(m) * (mp.mpf(x) / mp.mpf(b_law.u_c))
                                  ** mp.mpf(exponent))
                            for m, x in zip(memory[contact], u[contact])])
    ulp = np.finfo(float).eps
    # e^{a ln u} for an a that is no multiple of 1/2 carries the rounding of a·ln u
    general = 2 * exponent != round(2 * exponent)
    amplification = 1 + np.abs(a_law.a * np.log(u[contact])) if general else 1.0
    cuts = np.cumsum([0, 7, 300, 1, 256, 513, 223])
    for how, run in (("batch", lambda p: sdves_force(t, u, p, return_viscous=True)),
                     ("stream", lambda p: _streamed(p, t, u, cuts))):
        f, fv = run(a_law)
        fb, fvb = run(b_law)
        assert np.all(f[~contact] == 0.0) and np.all(fvb[~contact] == 0.0), how
        err = np.max(np.abs(f[contact] - elastic) / np.abs(elastic) / amplification)
        assert err <= 4 * ulp, (how, err / ulp)
        err = np.max(np.abs(fvb[contact] - viscous)) / np.max(np.abs(viscous))
        assert err <= 4 * ulp, (how, err / ulp)
