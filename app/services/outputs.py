"""Output locations checked before any long work: a fit is not computed only to fail at
writing, a run does not start only to fail at creating its folder.

Each check raises :class:`OutputError` (a ValueError: bad input, exit code 2) naming the path
and what to do; nothing is created or written by the checks.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["OutputError", "check_output_dir", "check_output_file"]


class OutputError(ValueError):
    """An output location that cannot be used (the message names it and what to do)."""


def _existing_ancestor(path: Path, what: str = "output", shown: Path | None = None) -> Path:
    """The nearest existing folder or file on the way up from ``path``. Raises OutputError
    for a symbolic link on the way that leads nowhere (a loop, a missing target): the
    folder could never be created through it."""
    p = path.absolute()
    while not p.exists():
        if p.is_symlink():
            raise OutputError(f"{what} {shown or path}: {p} is a symbolic link that leads "
                              f"nowhere (a loop of links or a missing target); choose "
                              f"another location")
        if p.parent == p:
            break
        p = p.parent
    return p


def _writable_folder(folder: Path, what: str, path: Path) -> None:
    if not folder.is_dir():
        raise OutputError(f"{what} {path}: {folder} is a file, not a folder; choose another "
                          f"location")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: no permission to write in {folder}; choose a "
                          f"folder you can write to")


def check_output_dir(path: str | Path, what: str = "output folder",
                     must_be_new: bool = False) -> Path:
    """``path`` can be used as a folder to write in: it is a writable folder, or it does not
    exist and can be created under its nearest existing parent (a folder, writable).
    ``must_be_new``: an existing non-empty folder is refused too."""
    path = Path(path)
    if path.exists():
        _writable_folder(path, what, path)
        if must_be_new and any(path.iterdir()):
            raise OutputError(f"{what} {path} already exists and is not empty; choose a new "
                              f"folder")
        return path
    _writable_folder(_existing_ancestor(path, what), what, path)
    return path


def check_output_file(path: str | Path, force: bool = False, what: str = "output file") -> Path:
    """``path`` can be written as a file: not a folder, its folder exists and is writable,
    and it does not exist yet unless ``force``."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{what} {path} is a folder; give a file name")
    if path.exists() and not force:
        raise OutputError(f"{what} {path} already exists; use --force to overwrite it")
    _existing_ancestor(path, what)          # a link that leads nowhere is refused by name
    parent = path.absolute().parent
    if not parent.exists():
        anc = _existing_ancestor(parent, what, path)
        if not anc.is_dir():
            raise OutputError(f"{what} {path}: {anc} is a file, not a folder")
        raise OutputError(f"{what} {path}: folder {parent} does not exist; create it first")
    _writable_folder(parent, what, path)
    return path
