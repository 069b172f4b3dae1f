"""The safe state of a rig at the end of a run (or an emergency stop): every device's
``make_safe`` (stage stopped and retracted, pressure vented, sensors stopped), each retried
until a read-back confirms it or its time budget is spent."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

from drivers.interfaces import SafeOutcome
from drivers.rig import Rig

__all__ = ["make_rig_safe", "unconfirmed", "incomplete_note", "SAFE_ORDER",
           "SAFE_RETRY_PAUSE"]

SAFE_RETRY_PAUSE = 0.5  # s (rig clock) between two safe-state attempts on one device
#: the order devices are made safe in: what moves or loads the sample first
SAFE_ORDER = ("stage", "pressure", "force", "strain")


def make_rig_safe(rig: Rig, *, immediate: Callable[[], bool], retract_to: float | None,
                  budget: float) -> list[SafeOutcome]:
    """Every device of ``rig`` in :data:`SAFE_ORDER`, each retried every
    :data:`SAFE_RETRY_PAUSE` s of rig time for up to ``budget`` s of both wall and rig time,
    whichever ends first; while ``immediate()`` is True (asked for at any time, e.g. by a
    second Ctrl-C) the stage stops where it is and the pressure is vented without waiting;
    ``retract_to``: where the stage goes (m). Never raises."""
    return [_make_safe(rig, role, immediate, retract_to if role == "stage" else None, budget)
            for role in SAFE_ORDER if role in rig.devices]


def _make_safe(rig: Rig, role: str, immediate: Callable[[], bool], retract_to: float | None,
               budget: float) -> SafeOutcome:
    device = rig.devices[role]
    clock = rig.clock
    wall_end, rig_end = time.monotonic() + budget, clock.now() + budget
    outcome: SafeOutcome | None = None
    while True:
        attempt = device.make_safe(clock, immediate=immediate(), retract_to=retract_to)
        outcome = attempt if outcome is None else attempt.after(outcome)
        if outcome.completed or (time.monotonic() + SAFE_RETRY_PAUSE > wall_end
                                 or clock.now() + SAFE_RETRY_PAUSE > rig_end):
            return outcome
        clock.sleep(SAFE_RETRY_PAUSE)


def unconfirmed(outcomes: list[SafeOutcome], device: str, why: str) -> list[SafeOutcome]:
    """``outcomes`` with ``device``'s marked incomplete because its read-back cannot be
    trusted (``why``: e.g. the reading the safety monitor found frozen): what was commanded
    stays, nothing counts as confirmed."""
    return [replace(o, completed=False, confirmed=(), error=o.error or why)
            if o.device == device else o for o in outcomes]


def incomplete_note(outcomes: list[SafeOutcome]) -> str:
    """One line per device whose safe state is incomplete: the failure and what was read
    back ("" when every device is safe)."""
    notes = []
    for o in outcomes:
        if o.completed:
            continue
        where = ", ".join(f"{k} {'unknown' if v is None else v}" for k, v in o.readback.items())
        notes.append(f"{o.device} safe state incomplete after {o.attempts} attempt(s): "
                     f"{o.error or 'read-back not safe'}" + (f" ({where})" if where else ""))
    return "; ".join(notes)
