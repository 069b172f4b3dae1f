"""Where the CLI and the GUI put new run folders (and other named outputs): names that never
leave the folder they are made in."""
from __future__ import annotations

import re
import time
from pathlib import Path

__all__ = ["unique_run_folder", "safe_name"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def safe_name(name: str, fallback: str = "run") -> str:
    """``name`` as one file-name part: letters, digits and ``._+-`` kept, every other run of
    characters (``/``, spaces, NUL, ``..`` prefixes) one ``-``; never empty, never starting
    with a dot, at most 80 characters. ``"../../../x"`` → ``"x"``."""
    cleaned = _UNSAFE.sub("-", str(name)).strip("-.")
    cleaned = re.sub(r"-?\.\.+-?", "-", cleaned).strip("-.")
    return cleaned[:80] or fallback


def unique_run_folder(base: str | Path, protocol_name: str, suffix: str = "") -> Path:
    """``base/<date-time>-<protocol><suffix>`` that does not exist yet (``-1``, ``-2``…
    appended before ``suffix``, e.g. ``".toml"`` for a file); the protocol's name is made
    safe (:func:`safe_name`), so the path is always inside ``base``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    first = Path(base) / f"{stamp}-{safe_name(protocol_name, 'protocol')}"
    out, i = Path(f"{first}{suffix}"), 1
    while out.exists():
        out, i = Path(f"{first}-{i}{suffix}"), i + 1
    return out
