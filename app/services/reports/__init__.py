"""Reports about the code itself (numerics of the models), with their own dependencies.

A report may import ``models`` and ``core``, never ``drivers``, ``sim_hardware`` or ``protocols``
(checked by the ``reports-on-models`` contract in ``pyproject.toml``). Its extra packages
are an install extra (``pip install 'softrig[report]'``); a report
module asks for them with :func:`require` so a plain install gets a message naming the extra
instead of a bare ``ModuleNotFoundError``.
"""
from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingDependency", "require"]


class MissingDependency(ImportError):
    """An optional package a report needs is not installed; the message says how to get it."""


def require(module: str, *, extra: str, needed_by: str) -> ModuleType:
    """The imported ``module``, or :class:`MissingDependency` naming the install ``extra``.

    Args:
        module: top-level package to import, e.g. ``"mpmath"``.
        extra: the softrig install extra that provides it, e.g. ``"report"``.
        needed_by: what needs it, for the message (e.g. ``"the numerics report"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependency(
            f"{needed_by} needs the package {module!r}, which is not installed; install it with "
            f"pip install 'softrig[{extra}]' (or pip install {module})") from exc
