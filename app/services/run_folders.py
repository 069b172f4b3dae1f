"""Where the CLI and the GUI put new run folders."""
from __future__ import annotations

import time
from pathlib import Path

__all__ = ["unique_run_folder"]


def unique_run_folder(base: str | Path, protocol_name: str) -> Path:
    """``base/<date-time>-<protocol>`` that does not exist yet (``-1``, ``-2``… appended)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    first = Path(base) / f"{stamp}-{protocol_name}"
    out, i = first, 1
    while out.exists():
        out, i = Path(f"{first}-{i}"), i + 1
    return out
