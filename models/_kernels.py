"""The one loader of the compiled model kernels: ahead-of-time when possible, numba JIT otherwise.

Every caller gets its kernels from :func:`kernel` (``kernel("sdves_run")(...)``). The kernels
are listed once, in :data:`EXPORTS`, with the exact numba signature callers must pass
(C-contiguous float64 / int64 arrays, float64 and int64 scalars); adding a kernel is one line.

Two back-ends, chosen once per process at the first :func:`kernel` call (see :func:`backend`):

* **aot** — the extension module ``models._kernels_aot``, compiled ahead of time from the same
  Python sources by ``python -m models.build_kernels`` (also run by ``pip install``). It needs
  no numba at run time, so a process that calls a kernel skips numba's import and its one-time
  target set-up (seconds).
* **jit** — the numba dispatchers of the kernel modules (disk-cached), used when the AOT module
  is missing or fails to import, when it is *stale* (it carries the hash of the sources it was
  built from, :func:`source_hash`, and an edited kernel no longer matches), or when the
  environment sets ``SOFTRIG_NO_AOT=1``.

Both back-ends check the arguments against the exported types and raise the same TypeError
(:func:`kernel`); the AOT module itself would misread an array of another dtype or layout.

Importing this module does not import numba.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import platform
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

#: the AOT extension module (a sibling of this file)
AOT_MODULE = "_kernels_aot"
#: environment variable that forces the JIT back-end when set to anything but "" or "0"
NO_AOT_ENV = "SOFTRIG_NO_AOT"
#: numba options for exports whose source is a plain Python function (not yet a dispatcher)
JIT_OPTIONS: dict[str, Any] = {"cache": True, "error_model": "numpy"}


#: the argument types a kernel may take: numba spelling -> (dtype, ndim) of a C-contiguous
#: array, or the Python type of a scalar
ARG_TYPES: dict[str, tuple[type, int] | type] = {
    "float64[::1]": (np.float64, 1),
    "float64[:, ::1]": (np.float64, 2),
    "int64[::1]": (np.int64, 1),
    "float64": float,
    "int64": int,
}


@dataclass(frozen=True)
class Export:
    """One exported kernel: ``name`` (in the AOT module and for :func:`kernel`), the models
    submodule ``module`` and function ``attr`` holding its Python source, the numba type it
    ``returns`` and its argument types ``args`` (keys of :data:`ARG_TYPES`)."""

    name: str
    module: str
    attr: str
    returns: str
    args: tuple[str, ...]

    @property
    def signature(self) -> str:
        """The numba signature, e.g. ``UniTuple(int64, 2)(float64[::1], int64)``."""
        return f"{self.returns}({', '.join(self.args)})"


_F, _F2, _I = "float64[::1]", "float64[:, ::1]", "int64[::1]"
_CODE = "UniTuple(int64, 2)"   # (code, index), see models._codes
_STATE = f"Tuple(({_F2}, {_I}))"

EXPORTS: tuple[Export, ...] = (
    Export("phi12_psi", "_phi", "phi12_psi", "UniTuple(float64, 3)", ("float64",)),
    Export("sdves_make_state", "_sdves_kernel", "make_state", _STATE, ("int64",)),
    Export("sdves_run", "_sdves_kernel", "run", _CODE, (_F2, _I, _F, _F, _F, _F, _F, _I)),
    Export("sens_make_state", "_sens_kernel", "make_state", _STATE, ("int64", "int64")),
    Export("sens_run", "_sens_kernel", "run", _CODE, (_F2, _I, _F, _F, _F, _F2, _F2, _F, _F, _I)),
    Export("plm_forward", "_plm_kernel", "forward", _CODE, (_F,) * 8 + ("int64",)),
    Export("plm_inverse", "_plm_kernel", "inverse", _CODE, (_F,) * 8),
    Export("plm_modes", "_plm_kernel", "modes", _CODE, (_F, _F, _F2, _F, _F, _F)),
    Export("kv_loop", "classic", "kv_loop", _CODE, (_F, _F, "float64", "float64", _F)),
    Export("maxwell_loop", "classic", "maxwell_loop", _CODE,
           (_F, _F, "float64", "float64", "float64", _F)),
)

#: source files the compiled code depends on besides the exports' own modules (inlined
#: helpers, return codes, the build script that sets the compiler options)
DEPENDS = ("_phi.py", "_codes.py", "_blocks.py", "_powers.py", "build_kernels.py")

_HERE = Path(__file__).resolve().parent

#: the x86-64 micro-architecture level the AOT module is compiled for (AVX2, FMA, BMI2: x86-64
#: processors since about 2013-2015, Haswell and Zen; the SDVES kernel runs about 6 % faster
#: on a uniform clock than at x86-64-v2, whose SSE4.2 every processor since about 2009 has,
#: and 0-3 % on a non-uniform grid), and the /proc/cpuinfo
#: flags it needs; a CPU that lacks one gets the JIT kernels, compiled for it
X86_TARGET = "x86-64-v3"
X86_TARGET_FLAGS = ("cx16", "lahf_lm", "popcnt", "pni", "ssse3", "sse4_1", "sse4_2",
                    "avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave")


def aot_target_cpu() -> str:
    """LLVM's name of the CPU the AOT module is built for: :data:`X86_TARGET` on x86-64, else
    "" (the architecture's generic baseline)."""
    return X86_TARGET if platform.machine().lower() in ("x86_64", "amd64") else ""


def _cpu_lacks_target() -> str | None:
    """The first flag of :data:`X86_TARGET_FLAGS` this CPU lacks, when it is an x86-64 Linux
    machine whose /proc/cpuinfo says so (elsewhere the level is assumed)."""
    if aot_target_cpu() != X86_TARGET:
        return None
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            have = set(line.split(":", 1)[1].split())
            return next((f for f in X86_TARGET_FLAGS if f not in have), None)
    return None


def source_files() -> list[Path]:
    """The files whose content :func:`source_hash` covers, sorted."""
    names = {e.module + ".py" for e in EXPORTS} | set(DEPENDS)
    return [_HERE / n for n in sorted(names)]


def source_hash() -> tuple[int, int, int, int]:
    """SHA-256 of the kernel sources, the export list and the JIT options, as four signed
    64-bit integers (the form the AOT module returns it in)."""
    h = hashlib.sha256()
    for path in source_files():
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(repr((EXPORTS, sorted(JIT_OPTIONS.items()))).encode())
    d = h.digest()
    w = [int.from_bytes(d[i:i + 8], "little", signed=True) for i in range(0, 32, 8)]
    return w[0], w[1], w[2], w[3]


@dataclass(frozen=True)
class Backend:
    """The back-end in use: ``name`` "aot" or "jit", ``reason`` why (one line), and the AOT
    module when ``name`` is "aot"."""

    name: str
    reason: str
    module: Any = None


_backend: Backend | None = None
_loaded: dict[str, Callable[..., Any]] = {}


def aot_path() -> Path:
    """models/_kernels_aot<EXT_SUFFIX>: the one file the loader imports (and the build writes)."""
    return _HERE / (AOT_MODULE + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))


def _choose() -> Backend:
    if os.environ.get(NO_AOT_ENV, "") not in ("", "0"):
        return Backend("jit", f"{NO_AOT_ENV} is set")
    hint = "build it with: python -m models.build_kernels"
    # only the module built beside these sources counts: loaded by its path, so that no
    # other copy on the import path (e.g. an editable install's finder) can stand in for it
    path = aot_path()
    if not path.is_file():
        return Backend("jit", f"no AOT module ({hint})")
    missing = _cpu_lacks_target()
    if missing is not None:
        return Backend("jit", f"this CPU lacks {missing}, which the AOT module's target "
                              f"{X86_TARGET} needs")
    name = f"{__package__}.{AOT_MODULE}"
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except ImportError as exc:   # built for another Python / numpy, or damaged
        return Backend("jit", f"the AOT module does not load ({exc}); re{hint}")
    sys.modules[name] = mod
    built_from = getattr(mod, "source_hash", None)
    if built_from is None or tuple(built_from()) != source_hash():
        return Backend("jit", f"the AOT module is stale (built from other kernel sources); "
                              f"re{hint}")
    return Backend("aot", f"AOT module {mod.__file__}", mod)


def backend() -> Backend:
    """The back-end of this process, chosen at the first call (see the module docstring)."""
    global _backend
    if _backend is None:
        _backend = _choose()
    return _backend


def set_backend(chosen: Backend | None) -> None:
    """Use ``chosen`` for the kernels looked up from now on (None: choose again at the next
    :func:`kernel` call). For tests and benchmarks that compare the back-ends in one process;
    objects that already hold a kernel (a stream) keep theirs."""
    global _backend
    _backend = chosen
    _loaded.clear()


def dispatcher(export: Export) -> Any:
    """The numba dispatcher of an export (imports numba): the module's own when the function
    is already one, else the function compiled with :data:`JIT_OPTIONS`."""
    fn = getattr(importlib.import_module(f"{__package__}.{export.module}"), export.attr)
    if hasattr(fn, "py_func"):
        return fn
    import numba

    return numba.njit(**JIT_OPTIONS)(fn)


def _export(name: str) -> Export:
    for e in EXPORTS:
        if e.name == name:
            return e
    raise KeyError(f"no kernel {name!r}; the kernels are {', '.join(e.name for e in EXPORTS)}")


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        layout = "" if value.flags.c_contiguous else ", not C-contiguous"
        return f"a {value.ndim}-d {value.dtype} array{layout}"
    return type(value).__name__


def _checked(export: Export, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` behind a check that every argument has its exported type: the AOT module does
    not check (another dtype or layout is misread, or crashes the process)."""
    want = [ARG_TYPES[a] for a in export.args]
    ints = (int, np.integer)

    def call(*args: Any) -> Any:
        if len(args) != len(want):
            raise TypeError(f"kernel {export.name} takes {len(want)} arguments, got "
                            f"{len(args)}")
        for i, (a, w) in enumerate(zip(args, want)):
            if isinstance(w, tuple):
                ok = (type(a) is np.ndarray and a.dtype == w[0] and a.ndim == w[1]
                      and a.flags.c_contiguous)
            else:
                ok = isinstance(a, ints if w is int else w)
            if not ok:
                raise TypeError(f"kernel {export.name}: argument {i} must be "
                                f"{export.args[i]}, got {_describe(a)}")
        return fn(*args)

    call.__name__ = call.__qualname__ = export.name
    return call


def raw_kernel(name: str) -> Callable[..., Any]:
    """The compiled kernel ``name`` without :func:`kernel`'s argument check, for callers that
    build every argument themselves with exactly the exported types (models.sdves.KernelRun:
    its state from the kernels' own constructors, the samples from ``as_arrays``). The check
    costs more than a 100-sample block of the SDVES kernel; on the AOT back-end an argument
    of another type is misread or crashes the process. Raises KeyError for an unknown name."""
    e = _export(name)
    b = backend()
    return getattr(b.module, e.name) if b.name == "aot" else dispatcher(e)


def kernel(name: str) -> Callable[..., Any]:
    """The compiled kernel ``name`` of :data:`EXPORTS`, from the back-end of this process.

    Raises KeyError for an unknown name; the kernel raises TypeError for arguments of other
    types than its signature (arrays: exactly the dtype and number of dimensions, C-contiguous;
    float64 scalars: float; int64 scalars: int).
    """
    fn = _loaded.get(name)
    if fn is None:
        e = _export(name)
        b = backend()
        fn = _checked(e, getattr(b.module, e.name) if b.name == "aot" else dispatcher(e))
        _loaded[name] = fn
    return fn
