"""setuptools hook: build the ahead-of-time model kernels during ``pip install`` (also ``-e``).

Everything else about the package is in pyproject.toml. The extension ``models._kernels_aot``
is produced by :func:`models.build_kernels.build` (numba.pycc), not by compiling C sources
listed here. It is optional: when the build fails (no C compiler, say) the installation still
succeeds, the models use numba's JIT, and a one-line note says how to build the module later.
"""
from __future__ import annotations

import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent


class BuildKernels(build_ext):
    """build_ext that compiles the kernels with numba.pycc and never fails the install."""

    def build_extension(self, ext: Extension) -> None:
        sys.path.insert(0, str(HERE))   # the source tree's models package, not an installed one
        try:
            from models.build_kernels import build

            path = build(Path(self.get_ext_fullpath(ext.name)))
            print(f"softrig: built the ahead-of-time model kernels {path}")
        except Exception as exc:  # any failure: keep the JIT fallback, install anyway
            why = (str(exc).splitlines() or [""])[0][:120]
            print(f"softrig: NOTE the ahead-of-time model kernels were not built "
                  f"({type(exc).__name__}: {why}); the models will use numba JIT (slower "
                  "start-up). Build them with: python -m models.build_kernels", file=sys.stderr)
        finally:
            sys.path.remove(str(HERE))


setup(ext_modules=[Extension("models._kernels_aot", sources=[], optional=True)],
      cmdclass={"build_ext": BuildKernels})
