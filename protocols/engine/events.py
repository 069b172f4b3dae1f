"""Run events for the CLI and the GUI: one typed event per thing that happens, in order.

The engine never blocks on a consumer: events go into a bounded deque (the oldest fall out
first when nobody reads) and consumers poll. Every event has ``t`` (rig time, s), a ``kind``
(its name in logs and over the GUI's pipe) and ``data`` (its fields but ``t``, for generic
consumers such as a log line).
"""
from __future__ import annotations

import collections
import dataclasses
import threading
from dataclasses import dataclass
from typing import Any, ClassVar

from .result import RunStatus, RunSummary, Trip

__all__ = ["Event", "Started", "Notice", "SetupPhase", "SegmentStarted", "Progress", "Paused",
           "Resumed", "ContactFound", "LimitTrip", "Failure", "SafeStateStarted", "Finished",
           "EventQueue"]


@dataclass(frozen=True)
class Event:
    """Something that happened at rig time ``t`` (s)."""

    t: float
    kind: ClassVar[str] = "event"

    @property
    def data(self) -> dict[str, Any]:
        """The event's fields but ``t`` (name → value)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "t"}


@dataclass(frozen=True)
class Started(Event):
    """The run started: ``protocol`` name, its planned ``duration`` (s)."""

    protocol: str = ""
    duration: float = 0.0
    kind: ClassVar[str] = "started"


@dataclass(frozen=True)
class Notice(Event):
    """Something the user should know about the run before it goes on (a limit that holds
    only so far, ...): ``message``."""

    message: str = ""
    kind: ClassVar[str] = "notice"


@dataclass(frozen=True)
class SetupPhase(Event):
    """A set-up phase before the protocol (referencing, tare, contact search, ...)."""

    phase: str = ""
    kind: ClassVar[str] = "setup"


@dataclass(frozen=True)
class SegmentStarted(Event):
    """Step ``index`` (``name``, of ``step_kind``) started."""

    index: int = 0
    name: str = ""
    step_kind: str = ""
    history_only: bool = False
    kind: ClassVar[str] = "segment"


@dataclass(frozen=True)
class Progress(Event):
    """Where the run is: step ``index`` (``segment``), ``elapsed`` s of protocol time, the
    ``fraction`` done, the latest ``value`` (force N, or pressure Pa) and ``strain``."""

    index: int = 0
    segment: str = ""
    elapsed: float = 0.0
    fraction: float = 0.0
    value: float = 0.0
    strain: float = 0.0
    kind: ClassVar[str] = "progress"


@dataclass(frozen=True)
class Paused(Event):
    """Paused before step ``segment`` (data keep being acquired and checked)."""

    segment: str = ""
    kind: ClassVar[str] = "paused"


@dataclass(frozen=True)
class Resumed(Event):
    """Resumed with step ``segment``."""

    segment: str = ""
    kind: ClassVar[str] = "resumed"


@dataclass(frozen=True)
class ContactFound(Event):
    """The contact search's approach ``cycle`` found the contact at ``position`` (m)."""

    cycle: int = 0
    position: float = 0.0
    kind: ClassVar[str] = "contact"


@dataclass(frozen=True)
class LimitTrip(Event):
    """The safety monitor stopped the run: ``message`` and the ``trip``."""

    message: str = ""
    trip: Trip | None = None
    kind: ClassVar[str] = "limit"


@dataclass(frozen=True)
class Failure(Event):
    """A device, the disk or the engine failed: ``message`` (and the engine's
    ``traceback`` for an internal error)."""

    message: str = ""
    traceback: str = ""
    kind: ClassVar[str] = "error"


@dataclass(frozen=True)
class SafeStateStarted(Event):
    """The safe state started (stage stopped and retracted, pressure vented, sensors
    stopped)."""

    kind: ClassVar[str] = "safe_state"


@dataclass(frozen=True)
class Finished(Event):
    """The run ended with ``status`` (``reason`` when it did not complete) and its
    ``summary``."""

    status: RunStatus = RunStatus.COMPLETED
    reason: str = ""
    summary: RunSummary | None = None
    kind: ClassVar[str] = "finished"


class EventQueue:
    """Non-blocking for the producer; ``get`` waits up to ``timeout`` for the consumer."""

    def __init__(self, maxlen: int = 10000) -> None:
        self._items: collections.deque[Event] = collections.deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0

    def put(self, event: Event) -> None:
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(event)
            self._cond.notify_all()

    def get(self, timeout: float | None = None) -> Event | None:
        """The oldest event, waiting up to ``timeout`` s for one — not at all once the
        producer has said it is done (:meth:`close`); None when there is none."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """The producer puts no more events: a waiting :meth:`get` returns at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        with self._cond:
            return self._closed

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def drain(self) -> list[Event]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items
