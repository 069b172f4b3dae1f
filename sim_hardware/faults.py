"""Fault injection shared by every simulated device.

``device.faults.inject(kind, at=None, count=1)`` arms a fault; the device calls
``self.faults.check(operation)`` at the start of each operation, which raises the documented
exception once the fault is due (``at`` is a rig-clock time; None = the next operation).

Kinds and the exception they surface as:
    "disconnect"   → ConnectionLost, and on every later call until ``connect`` succeeds again
                     (a cable glitch or a USB reset: a reconnect brings the device back)
    "unplug"       → ConnectionLost for good: every later call and every ``connect`` fails
                     (the device is gone; a stage's motion in progress goes on)
    "timeout"      → DeviceTimeout
    "garbled"      → ReplyError (a reply that cannot be parsed)
    "stale"        → ReplyError (the same data again)
    "overflow"     → BufferOverflow (sensors only)
    "nan"          → the next ``count`` samples read are NaN (sensors: a dropped conversion,
                     a lost frame)
    "stuck"        → every reading from then on repeats the last one (a frozen ADC/tracker)
    "saturate"     → from then on the input reads at the end of its range (a short circuit)
State faults of a stage (``STAGE_FAULTS``) raise nothing: like on the controller, the axis
changes state at time ``at`` and only the controller's status tells (``Stage.health``):
    "motion_error" → the axis stops, the servo switches off, fault 1024; moves are refused
                     (code 5) until the stage's ``recover``
    "limit_switch" → the axis stops where it is (on a limit switch), fault 216
    "servo_off"    → the servo drops (no fault code): the axis stops, moves are refused
    "stall"        → the axis jams: it stops and moves no more, while the controller reports
                     nothing wrong (only the following error shows it)
A fault armed with ``count`` n fires on n operations (a ``connect`` counts as one).

A rig file may plan faults for a rehearsal (what does my protocol do when the DAQ drops out
40 s in?): ``faults = ["disconnect at 40 s", "nan at 20 s x 3", "garbled"]`` in a simulated
device's table (:data:`FAULT_PLAN`, armed by :func:`arm_plan` when the rig is built).
"""
from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from core.settings import Setting, quantity
from core.validate import ValidationError, closest
from drivers.clock import Clock
from drivers.errors import BufferOverflow, ConnectionLost, DeviceTimeout, ReplyError

#: faults that change a stage's state at a time instead of failing an operation
STAGE_FAULTS = ("motion_error", "limit_switch", "servo_off", "stall")
#: faults that corrupt a sensor's readings instead of failing an operation
READING_FAULTS = ("nan", "stuck", "saturate")
FAULT_KINDS = ("disconnect", "unplug", "timeout", "garbled", "stale", "overflow",
               *READING_FAULTS, *STAGE_FAULTS)


@dataclass
class _Armed:
    kind: str
    at: float | None
    count: int


class FaultInjector:
    """Armed faults of one simulated device (see module docstring)."""

    def __init__(self, device: str, clock: Clock):
        self.device = device
        self.clock = clock
        self._armed: list[_Armed] = []
        self.disconnected = False   # until the next successful connect
        self.unplugged = False      # for good

    def inject(self, kind: str, at: float | None = None, count: int = 1) -> None:
        """Arm ``kind`` to fire at rig time ``at`` (None: the next operation) on ``count``
        operations. ValueError for an unknown kind or a count < 1."""
        if int(count) < 1:
            raise ValueError(f"fault count must be >= 1, got {count!r}")
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
        self._armed.append(_Armed(kind, self.clock.now() if at is None and kind in
                                  (*STAGE_FAULTS, *READING_FAULTS) else at, int(count)))

    def clear(self) -> None:
        """Disarm every fault and end their effects (reconnected, plugged in, recovered)."""
        self._armed.clear()
        self.disconnected = self.unplugged = False

    @property
    def link_down(self) -> bool:
        """True while a disconnect or an unplug keeps the device unreachable."""
        return self.disconnected or self.unplugged

    def due(self) -> str | None:
        """The kind of the first operation fault due now (consuming one count), else None."""
        now = self.clock.now()
        for armed in self._armed:
            if armed.kind in STAGE_FAULTS or armed.kind in READING_FAULTS:
                continue
            if armed.at is None or now >= armed.at:
                armed.count -= 1
                if armed.count <= 0:
                    self._armed.remove(armed)
                return armed.kind
        return None

    def take(self, kinds: tuple[str, ...], until: float) -> list[tuple[str, float, int]]:
        """The armed faults among ``kinds`` due at or before rig time ``until``, as (kind,
        time, count), in the order of their times; they are disarmed."""
        found = [(a.at, a) for a in self._armed if a.kind in kinds and a.at is not None
                 and a.at <= until]
        for _, armed in found:
            self._armed.remove(armed)
        return [(a.kind, float(at), a.count) for at, a in sorted(found, key=lambda x: x[0])]

    @property
    def armed(self) -> bool:
        """True while any fault is armed (cheap; the devices skip fault work otherwise)."""
        return bool(self._armed)

    def check(self, operation: str) -> None:
        """Raise the due fault's exception for ``operation`` (see module docstring)."""
        if self.unplugged:
            raise ConnectionLost(f"{operation}: device unplugged", device=self.device)
        if self.disconnected:
            if operation != "connect":
                raise ConnectionLost(f"{operation}: device disconnected", device=self.device)
            self.disconnected = False
        if not self._armed:   # nothing armed (nearly always): no clock read, no search
            return
        kind = self.due()
        if kind is None:
            return
        if kind in ("disconnect", "unplug"):
            self.disconnected = kind == "disconnect"
            self.unplugged = kind == "unplug"
            gone = "unplugged" if self.unplugged else "disconnected"
            raise ConnectionLost(f"{operation}: device {gone} (injected)", device=self.device)
        if kind == "timeout":
            raise DeviceTimeout(f"{operation}: no reply (injected timeout)", device=self.device)
        if kind == "garbled":
            raise ReplyError(f"{operation}: garbled reply (injected)", device=self.device)
        if kind == "stale":
            raise ReplyError(f"{operation}: stale data (injected)", device=self.device)
        raise BufferOverflow(f"{operation}: acquisition buffer overflowed (injected)",
                             device=self.device)


_PLANNED = re.compile(r"^\s*(?P<kind>[a-z_]+)(?:\s+at\s+(?P<at>.+?))?"
                      r"(?:\s+x\s*(?P<count>\d+))?\s*$")
_time = quantity("time", lo=0.0)


def planned_fault(text: Any) -> tuple[str, float | None, int]:
    """One planned fault, ``"kind [at TIME] [x COUNT]"`` (``"nan at 20 s x 3"``), as
    (kind, rig time s or None for the next operation, count). ValidationError saying the
    form and the known kinds for anything else."""
    match = _PLANNED.match(text) if isinstance(text, str) else None
    if match is None or match["kind"] not in FAULT_KINDS:
        guess = closest(match["kind"], FAULT_KINDS) if match is not None else None
        hint = f" (did you mean {guess!r}?)" if guess else ""
        raise ValidationError("", f"a planned fault is \"KIND [at TIME] [x COUNT]\" with KIND "
                                  f"one of {', '.join(FAULT_KINDS)}, got {text!r}{hint}")
    at = None if match["at"] is None else _time(match["at"])
    count = 1 if match["count"] is None else int(match["count"])
    if count < 1:
        raise ValidationError("", f"a planned fault's count must be >= 1, got {text!r}")
    return match["kind"], at, count


def fault_plan(value: Any) -> list[tuple[str, float | None, int]]:
    """A list of :func:`planned_fault` strings."""
    if not isinstance(value, list):
        raise ValidationError("", f"must be a list of planned faults such as "
                                  f"[\"disconnect at 40 s\"], got {value!r}")
    return [planned_fault(item) for item in value]


#: the rig-file setting every simulated device accepts
FAULT_PLAN = Setting(fault_plan, "faults to rehearse, e.g. [\"disconnect at 40 s\", "
                                 "\"nan at 20 s x 3\"] (simulated devices only)")


def arm_plan(faults: FaultInjector, plan: Iterable[tuple[str, float | None, int]]) -> None:
    """Arm every planned (kind, at, count) on ``faults``."""
    for kind, at, count in plan:
        faults.inject(kind, at=at, count=count)
