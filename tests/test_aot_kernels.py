"""The ahead-of-time kernels (models._kernels_aot) against the numba JIT kernels, and the loader.

Equality: every public model function run on the AOT back-end and on the JIT back-end in the
same process gives bit-identical outputs (compared as bytes) or the identical error, on a set
of cases that covers the stiff and extreme ones of the model tests: presets, every branch of
the exponents (half-integer, general, 0), |w| up to the kernel's limit, w = 0, τ far below the
sample step and below the time resolution, τ far above the run, contact loss, state growth,
NaN / inf samples, non-increasing times, the inverse (detachment included), sensitivities with
a covariance, PLM forward / inverse / contact, the classic models, the φ-functions. At the
kernel level: the return codes, the error model (numpy: 1/0 gives inf inside the SDVES
kernels; python: ZeroDivisionError in the PLM kernels, as in their JIT versions) and the
argument check.

The AOT module under test is the installed one when it is current, else one built from the
current sources into a temporary directory (about a minute), so the comparison always covers
the code as it is. The loader's choice (missing, stale, SOFTRIG_NO_AOT=1) runs in subprocesses
on a copy of the package.
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import models
from models import _kernels, build_kernels
from models.classic import kv_force, maxwell_force, sls_force
from models.plm import (
    PLMDisplacementStream,
    PLMParams,
    PLMStream,
    plm_displacement_from_force,
    plm_force,
)
from models.sensitivities import SensitivityStream, sensitivity

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def aot_path(tmp_path_factory) -> Path:
    """A current AOT module file: the installed one, or one built now from the sources."""
    installed = build_kernels.default_output()
    if installed.exists() and _load(installed).source_hash() == _kernels.source_hash():
        return installed
    return build_kernels.build(tmp_path_factory.mktemp("aot") / installed.name)


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"models.{_kernels.AOT_MODULE}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def backends(aot_path):
    """{"aot": Backend, "jit": Backend}; the loader's own choice is restored afterwards."""
    mod = _load(aot_path)
    assert tuple(mod.source_hash()) == _kernels.source_hash()
    yield {"aot": _kernels.Backend("aot", "test", mod), "jit": _kernels.Backend("jit", "test")}
    _kernels.set_backend(None)


def _outcome(fn):
    """The outputs of ``fn()`` as a tuple of arrays, or (type, message) of its exception."""
    try:
        out = fn()
    except (ValueError, TypeError, ZeroDivisionError) as exc:
        return ("error", type(exc).__name__, str(exc))
    out = out if isinstance(out, tuple) else (out,)
    return tuple(np.asarray(o) for o in out)


def _same(a, b) -> bool:
    if isinstance(a[0], str) or isinstance(b[0], str):
        return a == b
    return len(a) == len(b) and all(x.dtype == y.dtype and x.shape == y.shape
                                    and x.tobytes() == y.tobytes() for x, y in zip(a, b))


def run_both(backends, fn):
    """``fn()`` on each back-end; asserts bit-identical outcomes and returns the AOT one."""
    got = {}
    for name, b in backends.items():
        _kernels.set_backend(b)
        got[name] = _outcome(fn)
    assert _same(got["aot"], got["jit"]), f"AOT {got['aot']!r}\nJIT {got['jit']!r}"
    return got["aot"]


# ------------------------------------------------------------------------------ traces
def trace(kind: str, n: int = 400, seed: int = 0):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        t = np.linspace(0.0, 200.0, n)
        u = 1e-3 * (1.0 - np.cos(t / 15.0)) + 1e-6 * rng.standard_normal(n)
    elif kind == "graded":     # steps 0.01–10 s, two gaps far longer than τ
        t = np.cumsum(10.0 ** rng.uniform(-2, 1, n))
        t[n // 3:] += 50.0
        t[2 * n // 3:] += 200.0
        u = 1e-3 * np.abs(np.sin(t / 20.0)) + 1e-5 * rng.standard_normal(n)
    elif kind == "contact":    # contact lost: u exactly 0, -0.0 and negative
        t = np.linspace(0.0, 100.0, n)
        u = 1e-3 * np.sin(t / 10.0)
        u[n // 2] = 0.0
        u[n // 2 + 1] = -0.0
    elif kind == "dense":      # 20000 samples in one window: the state must grow
        t = np.linspace(0.0, 40.0, 40001)
        u = 1e-3 * t / 40.0
    else:
        raise ValueError(kind)
    return t, u


def sdves(**kw) -> models.SDVESParams:
    base = dict(a=2.5, k=1e6, c=50.0, tau=7.0, w=4.0, b=2.0, u_c=1e-3)
    base.update(kw)
    return models.SDVESParams(**base)


SDVES_CASES = {
    **{f"preset-{name}": (name, "graded") for name in sorted(models.PRESETS)},
    "half-powers": (sdves(a=2.5, b=1.5), "uniform"),
    "general-powers": (sdves(a=2.3, b=3.7), "graded"),
    "b0": (sdves(b=0.0), "contact"),
    "w0": (sdves(w=0.0), "graded"),
    "w-300": (sdves(w=-300.0), "graded"),
    "w+300": (sdves(w=300.0), "graded"),
    "tau-far-below-step": (sdves(tau=1e-9), "uniform"),
    "tau-below-resolution": (sdves(tau=1e-150), "uniform"),
    "tau-far-above-run": (sdves(tau=1e12), "graded"),
    "stiff-k1e12": (sdves(k=1e12, a=1.0), "contact"),
    "state-grows": (sdves(tau=30.0), "dense"),
}


def _params(spec):
    return models.preset(spec) if isinstance(spec, str) else spec


@pytest.mark.parametrize("case", list(SDVES_CASES))
def test_sdves_force_inverse_and_sensitivities_are_bit_identical(backends, case):
    spec, kind = SDVES_CASES[case]
    p = _params(spec)
    t, u = trace(kind)
    F, Fv = run_both(backends, lambda: models.sdves_force(t, u, p, u_before=0.0,
                                                          return_viscous=True))
    assert np.isfinite(F).all()
    run_both(backends, lambda: models.displacement_from_force(t, F, p, return_viscous=True))
    cov = np.diag([1e-4, 1.0, 1.0, 1e-2, 1e-2, 1e-4, 1e-10]) * 1e-2
    run_both(backends, lambda: sensitivity(t, u, p, u_before=0.0, cov=cov))


def test_streams_are_bit_identical(backends):
    t, u = trace("graded")
    p = models.preset("1a")

    def forward():
        s = models.SDVESStream(p)
        return np.concatenate([s.push(t[i:i + 37], u[i:i + 37]) for i in range(0, t.size, 37)])

    F = run_both(backends, forward)[0]

    def inverse():
        s = models.DisplacementStream(p)
        return np.concatenate([s.push(t[i:i + 37], F[i:i + 37]) for i in range(0, t.size, 37)])

    def sens():
        s = SensitivityStream(p, cov=np.eye(7) * 1e-6)
        parts = [s.push(t[i:i + 37], u[i:i + 37]) for i in range(0, t.size, 37)]
        return tuple(np.concatenate(col) for col in zip(*parts))

    run_both(backends, inverse)
    run_both(backends, sens)


def test_inverse_detachment_is_bit_identical(backends):
    t = np.linspace(0.0, 100.0, 501)
    F = 5.0 * np.sin(t / 8.0)          # negative half-waves: the packing detaches (u = 0)
    u = run_both(backends, lambda: models.displacement_from_force(t, F, models.preset("1a")))[0]
    assert (u == 0.0).any() and (u > 0.0).any()


BAD_INPUTS = {
    "nan-u": lambda t, u: (t, np.where(np.arange(t.size) == 17, np.nan, u)),
    "inf-t": lambda t, u: (np.where(np.arange(t.size) == 5, np.inf, t), u),
    "repeated-t": lambda t, u: (np.where(np.arange(t.size) == 9, t[8], t), u),
    "decreasing-t": lambda t, u: (t[::-1].copy(), u),
}


@pytest.mark.parametrize("bad", list(BAD_INPUTS))
def test_bad_samples_give_the_same_error_on_both(backends, bad):
    t, u = BAD_INPUTS[bad](*trace("uniform"))
    p = models.preset("1a")
    plm = PLMParams(a=2.0, k=1e6, b=1.0, u_c=1e-3, g=(1e4, 1e3), theta=(0.5, 50.0))
    calls = [lambda: models.sdves_force(t, u, p), lambda: models.displacement_from_force(t, u, p),
             lambda: sensitivity(t, u, p), lambda: plm_force(t, u, plm),
             lambda: plm_displacement_from_force(t, u, plm), lambda: kv_force(t, u, 1.0, 2.0),
             lambda: maxwell_force(t, u, 1.0, 2.0)]
    for call in calls:
        out = run_both(backends, call)
        assert out[:2] == ("error", "ValueError"), out


PLM_CASES = {
    "lab": PLMParams.power_law(a=4.0, k=2.73e9, b=0.8, u_c=2.6e-3, G=100.0, beta=0.3,
                               theta_min=0.01, theta_max=1e4),
    "fast-mode": PLMParams(a=2.0, k=0.0, b=0.0, u_c=1e-3, g=(1.0,), theta=(1e-12,)),
    "slow-mode": PLMParams(a=2.0, k=0.0, b=0.0, u_c=1e-3, g=(1.0,), theta=(1e12,)),
    "general": PLMParams(a=7.3, k=1e9, b=3.7, u_c=1e-3, g=(1e5, 1e4, 1e3), theta=(0.1, 3.0, 90.0)),
}


@pytest.mark.parametrize("case", list(PLM_CASES))
def test_plm_is_bit_identical(backends, case):
    p = PLM_CASES[case]
    t, u = trace("contact")
    F = run_both(backends, lambda: plm_force(t, u, p, u_before=0.0))[0]
    run_both(backends, lambda: plm_force(t, u, p, u_before=0.0, contact=True))
    Fpos = np.abs(F) + 1e-3
    run_both(backends, lambda: plm_displacement_from_force(t, Fpos, p))

    def streams():
        s, d = PLMStream(p, contact=True), PLMDisplacementStream(p)
        return (np.concatenate([s.push(t[i:i + 50], u[i:i + 50]) for i in range(0, t.size, 50)]),
                np.concatenate([d.push(t[i:i + 50], Fpos[i:i + 50])
                                for i in range(0, t.size, 50)]))

    run_both(backends, streams)


@pytest.mark.parametrize("k,c", [(1.0, 2.0), (1e12, 1e-12), (1e-12, 1e12), (0.0, 1.0), (1.0, 0.0)])
def test_classic_models_are_bit_identical(backends, k, c):
    t, u = trace("graded")
    run_both(backends, lambda: kv_force(t, u, k, c))
    run_both(backends, lambda: maxwell_force(t, u, k, c))
    run_both(backends, lambda: sls_force(t, u, 0.5, k, c))


def test_phi_functions_are_bit_identical(backends):
    ys = np.concatenate([[0.0, -0.0, 1e-300, -1e-300, 0.02, -0.02, 0.2, -0.2, 700.0, -700.0,
                          750.0, -750.0, np.inf, -np.inf, np.nan],
                         np.linspace(-5, 5, 1001), 10.0 ** np.linspace(-12, 2.8, 300)])

    def table():
        phi = _kernels.kernel("phi12_psi")
        return np.array([phi(float(y)) for y in ys])

    run_both(backends, table)


# --------------------------------------------------------------------------- kernel level
def _sdves_call(pf_overrides=None, t=None, x=None):
    """One raw sdves_run call: (code, index, out) on the current back-end."""
    k = _kernels.kernel
    f, ist = k("sdves_make_state")(64)
    t = np.linspace(0.0, 10.0, 11) if t is None else t
    x = np.linspace(0.0, 1e-3, 11) if x is None else x
    pf = np.array([2.5, 1e6, 50.0, 7.0, 4.0, 2.0, 1e-3, 0.0, 0.0])
    for i, v in (pf_overrides or {}).items():
        pf[i] = v
    pi = np.array([2, 1, 2, 0, 0, 0], dtype=np.int64)
    out = np.full_like(t, -1.0)
    code, index = k("sdves_run")(f, ist, t, x, out, np.empty(0), pf, pi)
    return np.array([code, index]), out


@pytest.mark.parametrize("case,expect", [
    ("ok", (models._codes.OK, 11)),
    ("nan", (models._codes.BAD_VALUE, 4)),
    ("order", (models._codes.NOT_INCREASING, 6)),
    ("room", (models._codes.NEED_ROOM, None)),
])
def test_return_codes_are_identical(backends, case, expect):
    t = np.linspace(0.0, 10.0, 11)
    x = np.linspace(0.0, 1e-3, 11)
    if case == "nan":
        x[4] = np.nan
    if case == "order":
        t[6] = t[5]

    def call():
        if case != "room":
            return _sdves_call(t=t, x=x)
        f, ist = _kernels.kernel("sdves_make_state")(8)
        tt = np.linspace(0.0, 1.0, 100)
        pf = np.array([2.5, 1e6, 50.0, 7.0, 4.0, 2.0, 1e-3, 0.0, 0.0])
        pi = np.array([2, 1, 2, 0, 0, 0], dtype=np.int64)
        out = np.empty(100)
        return np.array(_kernels.kernel("sdves_run")(f, ist, tt, tt * 1e-3, out, np.empty(0),
                                                     pf, pi)), ist.copy()

    codes = run_both(backends, call)[0]
    assert codes[0] == expect[0]
    if expect[1] is not None:
        assert codes[1] == expect[1]


def test_error_model_numpy_in_the_sdves_kernel(backends):
    """u_c = 0 (refused by the Python API, passed here straight to the kernel): 1/u_c is inf
    under error_model="numpy", so the kernel returns inf/nan forces instead of raising."""
    code, out = run_both(backends, lambda: _sdves_call({6: 0.0}))
    assert code[0] == models._codes.OK
    assert not np.isfinite(out[1:]).all()


def test_error_model_python_in_the_plm_kernel(backends):
    """The PLM kernels keep numba's default error model: (u/u_c)**b with u_c = 0 raises
    ZeroDivisionError, on the AOT back-end as on the JIT one."""
    def call():
        t = np.array([0.0, 1.0])
        u = np.array([1e-3, 2e-3])
        g, theta = np.array([1.0]), np.array([1.0])
        return _kernels.kernel("plm_forward")(t, u, np.empty(2), np.zeros(1), g, theta,
                                              np.array([np.nan, np.nan, 0.0]),
                                              np.array([2.0, 1.0, 1.0, 0.0]), 0)

    out = run_both(backends, call)
    assert out[:2] == ("error", "ZeroDivisionError")


@pytest.mark.parametrize("bad", ["float32", "strided", "2d", "list", "int-scalar", "count"])
def test_kernels_refuse_other_argument_types_on_both(backends, bad):
    """The AOT module would misread (or crash on) an argument of another type: the loader
    checks every argument against the export list, on either back-end."""
    t = np.linspace(0.0, 1.0, 5)
    args = [t, t.copy(), np.empty(5), 1.0, 2.0, np.empty(5)]
    if bad == "float32":
        args[0] = t.astype(np.float32)
    elif bad == "strided":
        args[0] = np.linspace(0.0, 1.0, 10)[::2]
    elif bad == "2d":
        args[0] = t[None, :]
    elif bad == "list":
        args[0] = list(t)
    elif bad == "int-scalar":
        args[3] = 1
    else:
        args = args[:5]
    out = run_both(backends, lambda: _kernels.kernel("maxwell_loop")(*args))
    assert out[:2] == ("error", "TypeError")
    assert "maxwell_loop" in out[2]


def test_export_list_matches_the_aot_module(backends):
    mod = backends["aot"].module
    for e in _kernels.EXPORTS:
        assert callable(getattr(mod, e.name)), e.name
        assert all(a in _kernels.ARG_TYPES for a in e.args), e
    with pytest.raises(KeyError, match="no kernel 'nope'"):
        _kernels.kernel("nope")


# ------------------------------------------------------------------ the loader's choice
#: model calls of the probe: every kernel family, or one small kernel (a JIT probe compiles it
#: into an empty numba cache)
EVERY_KERNEL = """
from models.plm import PLMParams, plm_force
from models.sensitivities import sensitivity
t, u = np.linspace(0, 1, 5), np.linspace(0, 1e-3, 5)
F = models.sdves_force(t, u, models.preset("1a"))
models.displacement_from_force(t, F, models.preset("1a"))
sensitivity(t, u, models.preset("1a"))
plm_force(t, u, PLMParams(a=2.0, k=1.0, b=0.0, u_c=1e-3, g=(1.0,), theta=(1.0,)))
models.sls_force(t, u, 1.0, 1.0, 1.0)
"""
ONE_KERNEL = "models.kv_force(np.linspace(0, 1, 5), np.zeros(5), 1.0, 1.0)"

PROBE = r"""
import sys
import numpy as np
import models
from models import _kernels
{calls}
b = _kernels.backend()
print(b.name, "numba" in sys.modules)
print(b.reason)
"""


@pytest.fixture(scope="module")
def package_copy(tmp_path_factory, aot_path):
    """A copy of the models and core packages with the current AOT module in place."""
    root = tmp_path_factory.mktemp("pkg")
    for pkg in ("models", "core"):
        shutil.copytree(ROOT / pkg, root / pkg, ignore=shutil.ignore_patterns(
            "__pycache__", f"{_kernels.AOT_MODULE}.*", ".build-kernels-*"))
    shutil.copy2(aot_path, root / "models" / build_kernels.default_output().name)
    return root


def _probe(root: Path, calls: str = ONE_KERNEL, **env) -> tuple[str, bool, str]:
    e = {k: v for k, v in os.environ.items() if k != _kernels.NO_AOT_ENV}
    e.update(PYTHONPATH=str(root), NUMBA_CACHE_DIR=str(root / ".numba"), **env)
    r = subprocess.run([sys.executable, "-c", PROBE.format(calls=calls)], cwd=root, env=e,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    first, reason = r.stdout.splitlines()[:2]
    name, numba_loaded = first.split()
    return name, numba_loaded == "True", reason


def test_current_aot_module_is_used_without_numba(package_copy):
    assert _probe(package_copy, EVERY_KERNEL)[:2] == ("aot", False)


def test_no_aot_env_forces_jit(package_copy):
    name, numba_loaded, reason = _probe(package_copy, SOFTRIG_NO_AOT="1")
    assert (name, numba_loaded) == ("jit", True) and "SOFTRIG_NO_AOT" in reason
    assert _probe(package_copy, SOFTRIG_NO_AOT="0")[0] == "aot"


def test_edited_kernel_makes_the_aot_module_stale(tmp_path, package_copy):
    root = tmp_path / "edited"
    shutil.copytree(package_copy, root)
    src = root / "models" / "_plm_kernel.py"
    src.write_text(src.read_text() + "\n# an edit\n")
    name, numba_loaded, reason = _probe(root)
    assert (name, numba_loaded) == ("jit", True)
    assert "stale" in reason and "python -m models.build_kernels" in reason


def test_missing_aot_module_falls_back_to_jit(tmp_path, package_copy):
    root = tmp_path / "bare"
    shutil.copytree(package_copy, root)
    (root / "models" / build_kernels.default_output().name).unlink()
    name, numba_loaded, reason = _probe(root)
    assert (name, numba_loaded) == ("jit", True)
    assert "no AOT module" in reason and "python -m models.build_kernels" in reason


def test_source_hash_covers_every_kernel_source():
    names = {p.name for p in _kernels.source_files()}
    assert {"_sdves_kernel.py", "_sens_kernel.py", "_plm_kernel.py", "_phi.py", "classic.py",
            "_codes.py", "build_kernels.py"} <= names


def test_damaged_aot_module_falls_back_to_jit(tmp_path, package_copy):
    root = tmp_path / "damaged"
    shutil.copytree(package_copy, root)
    (root / "models" / build_kernels.default_output().name).write_bytes(b"not a shared object")
    name, numba_loaded, reason = _probe(root)
    assert (name, numba_loaded) == ("jit", True)
    assert "does not load" in reason
