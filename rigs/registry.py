"""Which back-ends exist: the registry both device packages register into.

``drivers`` and ``sim_hardware`` each declare their back-ends in a ``backends`` module
(``BACKENDS``: role → name → ``"module:function"``, and ``SIMULATED``); this layer, above
both, collects them. Neither package names the other.
"""
from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any, Callable

from core.settings import Setting
from drivers.rig import RigContext

__all__ = ["Backend", "PROVIDERS", "backends", "backend", "known_backends"]

#: the packages whose ``backends`` module is read, in order
PROVIDERS = ("drivers.backends", "sim_hardware.backends")


@dataclass(frozen=True)
class Backend:
    """One back-end: ``role`` and ``name`` as in a rig file, the builder's ``target``
    (``"module:function"``) and whether it is simulated (then it is its own twin)."""

    role: str
    name: str
    target: str
    simulated: bool

    def builder(self) -> Callable[[str, dict[str, Any], RigContext], object]:
        """Import the back-end module (and only then its vendor library) and return the
        builder ``function(role, settings, ctx)``; what it returns is checked to be a device
        of the role by the caller (:func:`rigs.compose.build_rig`)."""
        module_name, func_name = self.target.split(":")
        return getattr(importlib.import_module(module_name), func_name)

    def settings(self) -> Mapping[str, Setting]:
        """The rig-file settings the back-end declares beside its builder (``SETTINGS`` of
        its module; importing it imports no vendor library)."""
        module_name, _ = self.target.split(":")
        return getattr(importlib.import_module(module_name), "SETTINGS")


@cache
def backends() -> dict[tuple[str, str], Backend]:
    """(role, name) → Backend for every registered back-end."""
    out: dict[tuple[str, str], Backend] = {}
    for provider in PROVIDERS:
        module = importlib.import_module(provider)
        for role, entries in module.BACKENDS.items():
            for name, target in entries.items():
                if (role, name) in out:
                    raise RuntimeError(f"back-end {role}/{name} registered twice "
                                       f"({out[role, name].target} and {target})")
                out[role, name] = Backend(role, name, target, bool(module.SIMULATED))
    return out


def backend(role: str, name: str) -> Backend | None:
    """The back-end ``name`` of ``role``, or None when there is none."""
    return backends().get((role, name))


def known_backends(role: str) -> list[str]:
    """Names of the back-ends of ``role``, sorted."""
    return sorted(n for (r, n) in backends() if r == role)
