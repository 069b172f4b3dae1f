"""The one place softrig writes to when no ``--out`` is given: the data folder.

``$SOFTRIG_DATA`` when set, else the platform's user data location:

    Linux and other Unix   ``$XDG_DATA_HOME/softrig`` (default ``~/.local/share/softrig``)
    macOS                  ``~/Library/Application Support/softrig``
    Windows                ``%LOCALAPPDATA%\\softrig``

Each kind of output has its sub-folder (:data:`KINDS`): ``runs`` (run and sweep folders),
``calibrations``, ``designs``, ``commissioning`` and ``reports``. :func:`default_folder`
creates the one asked for when it is missing; an explicit ``--out`` is the user's and is
never created beyond what the command itself writes.
"""
from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

__all__ = ["ENV", "KINDS", "data_folder", "default_folder"]

#: the environment variable that overrides the data folder
ENV = "SOFTRIG_DATA"

#: the sub-folders of the data folder, one per kind of output
KINDS = ("runs", "calibrations", "designs", "commissioning", "reports")


def data_folder(environ: Mapping[str, str] | None = None, platform: str | None = None) -> Path:
    """The data folder (see the module docstring); ``environ``/``platform`` stand in for
    ``os.environ``/``sys.platform`` (tests). Not created here."""
    env = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if env.get(ENV):
        return Path(env[ENV]).expanduser()
    home = Path(env.get("HOME") or Path.home())
    if platform == "darwin":
        return home / "Library" / "Application Support" / "softrig"
    if platform.startswith("win"):
        base = env.get("LOCALAPPDATA")
        return (Path(base) if base else home / "AppData" / "Local") / "softrig"
    base = env.get("XDG_DATA_HOME")
    return (Path(base) if base else home / ".local" / "share") / "softrig"


def default_folder(kind: str) -> Path:
    """The data folder's sub-folder for ``kind`` (one of :data:`KINDS`), created when
    missing. Raises ValueError for an unknown kind; OSError (with the path) when it cannot
    be created."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind of output {kind!r}; known: {', '.join(KINDS)}")
    folder = data_folder() / kind
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def runs_folder(given: str | Path | None) -> Path:
    """The runs folder a command works on: ``given`` (an ``--runs`` option) or the data
    folder's ``runs`` (created when missing; OSError with the path when it cannot be)."""
    return Path(given) if given else default_folder("runs")
