"""Build the ahead-of-time kernel module ``models._kernels_aot`` with numba.pycc.

    python -m models.build_kernels            # build next to models/_kernels.py (~1 min)
    python -m models.build_kernels --status   # which back-end a process would use, and why
                                              # (exit status 0 only for the AOT module)

``pip install`` runs :func:`build` too (``setup.py``); this command is for developers, after
editing a kernel (the loader then reports the module stale and falls back to JIT until it is
rebuilt). It is a module of :mod:`models`, not a ``softrig`` subcommand, because it has to run
in pip's isolated build environment, where only numpy, numba and setuptools are installed and
the application layer's dependencies are not.

The exports, their signatures, the source hash and the target CPU come from
:mod:`models._kernels` (x86-64-v3 on x86-64: pycc's default generic x86-64 lacks SSE4.1's
rounding and blend instructions and made the SDVES kernel a quarter slower; x86-64-v3 takes
about 6 % more off on a uniform clock). Each
export is compiled from its Python source (the JIT dispatcher's ``py_func``, no copy) with the
numba options of its JIT version that change the arithmetic carried over: pycc's compiler
otherwise uses numba's default ``error_model="python"`` (a float division by zero raises
ZeroDivisionError), while the SDVES kernels are compiled with ``error_model="numpy"`` (inf/nan,
checked through return codes). Functions the exports call are compiled by their own
dispatchers, with their own options, and linked in.

Errors: RuntimeError for an export with a numba option the build does not know how to carry
over; numba's and the C toolchain's own errors (e.g. no C compiler) propagate.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from . import _kernels

#: JIT options carried over to the AOT compilation (when set, i.e. not None)
CARRIED_OPTIONS = ("error_model", "boundscheck")
#: JIT options that do not change the compiled code of a top-level export (pycc compiles in
#: nopython mode only, caches nothing, and inlines callees by their own options)
NEUTRAL_OPTIONS = ("cache", "nopython", "inline")


def default_output() -> Path:
    """models/_kernels_aot<EXT_SUFFIX>, the file the loader imports."""
    return _kernels.aot_path()


def _hash_function(words: tuple[int, int, int, int]) -> Callable[[], tuple[int, ...]]:
    """A function returning ``words``, for pycc to compile (closure values are constants)."""
    w0, w1, w2, w3 = words

    def source_hash() -> tuple[int, int, int, int]:
        return w0, w1, w2, w3

    return source_hash


def _carried(export: _kernels.Export, options: dict[str, Any]) -> dict[str, Any]:
    unknown = set(options) - set(CARRIED_OPTIONS) - set(NEUTRAL_OPTIONS)
    if unknown:
        raise RuntimeError(f"kernel {export.name} ({export.module}.{export.attr}) uses numba "
                           f"options {sorted(unknown)} that models.build_kernels does not "
                           "carry over to the AOT build; add them to CARRIED_OPTIONS")
    return {k: options[k] for k in CARRIED_OPTIONS if options.get(k) is not None}


@contextlib.contextmanager
def _jit_options_in_pycc(options: dict[Any, dict[str, Any]]) -> Iterator[None]:
    """While building, pycc compiles each exported function with ``options[py_func]`` set on
    its compiler flags (pycc builds one default ``Flags()`` for all exports and calls
    ``numba.core.compiler.compile_extra`` through its own module's name, patched here)."""
    from numba.pycc import compiler as pycc_compiler

    original = pycc_compiler.compile_extra

    # numba's compiler internals are untyped (no stubs): their objects pass through as Any
    def compile_extra(typingctx: Any, targetctx: Any, func: Callable[..., Any], args: Any,
                      return_type: Any, flags: Any, locals: Any, *rest: Any,
                      **kw: Any) -> Any:
        flags = flags.copy()
        for name, value in options.get(func, {}).items():
            setattr(flags, name, value)
        return original(typingctx, targetctx, func, args, return_type, flags, locals, *rest,
                        **kw)

    pycc_compiler.compile_extra = compile_extra
    try:
        yield
    finally:
        pycc_compiler.compile_extra = original


def build(output: Path | None = None) -> Path:
    """Compile every export of :data:`models._kernels.EXPORTS`, plus ``source_hash()``, into
    the extension module at ``output`` (default :func:`default_output`); the file is replaced
    atomically, so running processes keep the module they loaded. Returns the path."""
    output = Path(output) if output is not None else default_output()
    words = _kernels.source_hash()   # before reading the sources: an edit meanwhile is stale
    from numba.pycc import CC

    cc = CC(_kernels.AOT_MODULE, source_module=_kernels)
    cc.target_cpu = _kernels.aot_target_cpu()
    options: dict[Any, dict[str, Any]] = {}
    for e in _kernels.EXPORTS:
        d = _kernels.dispatcher(e)
        options[d.py_func] = _carried(e, d.targetoptions)
        cc.export(e.name, e.signature)(d.py_func)
    cc.export("source_hash", "UniTuple(int64, 4)()")(_hash_function(words))
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=output.parent, prefix=".build-kernels-") as tmp:
        cc.output_dir = tmp
        cc.output_file = output.name
        with _jit_options_in_pycc(options):
            cc.compile()
        os.replace(Path(tmp) / output.name, output)
    return output


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.build_kernels",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--output", type=Path, default=None,
                    help=f"module file to write (default {default_output()})")
    ap.add_argument("--status", action="store_true",
                    help="print the back-end a process would use now, and why; build nothing; "
                         "exit status 1 unless it is the AOT module")
    args = ap.parse_args(argv)
    if args.status:
        b = _kernels.backend()
        print(f"{b.name}: {b.reason}")
        return 0 if b.name == "aot" else 1
    t0 = time.perf_counter()
    try:
        path = build(args.output)
    except Exception as exc:  # the toolchain's errors are many; report them in one line
        print(f"models.build_kernels: build failed ({type(exc).__name__}: {exc}); the models "
              "use numba JIT", file=sys.stderr)
        return 1
    print(f"built {path} ({len(_kernels.EXPORTS)} kernels) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
