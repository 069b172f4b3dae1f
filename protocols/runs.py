"""Recorded runs as inputs: the protocol a run folder recorded (to re-run it, or to know which
of its samples belong to history-only steps).

The fit trace of a recorded run is built above, in :mod:`app.services.run_traces`, which knows both
the run folders and the models.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .plan import Protocol


def protocol_of_run(metadata: dict[str, Any]) -> Protocol:
    """The protocol a run folder recorded, rebuilt exactly from its source when the run
    recorded one, else from the standard protocol's name and parameters.

    Raises ValueError when neither is possible (no source, not a standard protocol)."""
    from . import STANDARD_NAMES, protocol_from_source, standard, standard_parameters

    proto = metadata.get("protocol", {})
    source = proto.get("source")
    if source is not None:
        return protocol_from_source(source)
    name = proto.get("name", "")
    if name in STANDARD_NAMES:
        allowed = standard_parameters(name)
        params = {k: (tuple(v) if isinstance(v, list) else v)
                  for k, v in proto.get("params", {}).items() if k in allowed}
        return standard(name, **params)
    raise ValueError(f"the run recorded no protocol source and {name!r} is not a standard "
                     f"protocol: it cannot be re-run")


def history_flags(metadata: dict) -> tuple[np.ndarray | None, str]:
    """history_only flag of every step of the run's recorded protocol, or (None, why not)."""
    try:
        proto = protocol_of_run(metadata)
    except Exception as exc:  # noqa: BLE001 - best effort: fit everything instead
        return None, f"protocol not rebuilt ({type(exc).__name__}: {exc})"
    return np.array([s.history_only for s in proto.steps], dtype=bool), ""
