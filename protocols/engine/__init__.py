"""The run engine: executes a protocol on a rig, records every sample, keeps the hardware safe.

- :class:`Runner` (``Runner(rig, protocol, options).run() -> RunResult``) is the one entry
  point every caller uses: the CLI's ``run`` and ``rerun``, ``sweep``, the GUI's rig process,
  protocol scripts and the dry run (:func:`dry_run`, on a rig's simulated twin).
- :mod:`.safety` is the safety monitor every reading passes; :mod:`.limits` its pre-flight
  and the checks a rig needs; :mod:`.manual` moves the stage by hand under the same monitor.
- :mod:`.strain_control` and :mod:`.stress_control` run the steps; :mod:`.recording` assembles
  and records rows; :mod:`.safe_state` ends every run safely; :mod:`.events` and
  :mod:`.result` are what callers get back.
"""
from .contact import contact_from_approach
from .events import Event, EventQueue
from .limits import STAGE_POLL, TRIP_CHUNK, PreflightError
from .recording import STRAIN_COLUMNS, STRESS_COLUMNS
from .result import Coverage, DryRunResult, RunResult, RunStatus, RunSummary, Trip
from .runner import RunAborted, Runner, RunOptions, dry_run
from .safety import LimitTripped

__all__ = ["Runner", "RunOptions", "RunResult", "RunStatus", "RunSummary", "DryRunResult",
           "Trip", "Coverage", "Event", "EventQueue", "LimitTripped", "RunAborted",
           "PreflightError", "dry_run", "STRAIN_COLUMNS", "STRESS_COLUMNS", "TRIP_CHUNK",
           "STAGE_POLL", "contact_from_approach"]
