"""Run events for the CLI and the GUI. The engine never blocks on a consumer: events go into a
bounded deque (the oldest progress events fall out first) and consumers poll."""
from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Event:
    """kind: "started", "setup" (phase before the protocol: referencing, tare, contact search),
    "segment", "progress", "paused", "resumed", "contact", "limit", "error", "finished";
    t: rig time in s; data: details (segment name, progress fraction, values)."""

    kind: str
    t: float
    data: dict = field(default_factory=dict)


class EventQueue:
    """Non-blocking for the producer; ``get`` waits up to ``timeout`` for the consumer."""

    def __init__(self, maxlen: int = 10000):
        self._items: collections.deque[Event] = collections.deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, event: Event) -> None:
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(event)
            self._cond.notify_all()

    def get(self, timeout: float | None = None) -> Event | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def drain(self) -> list[Event]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items
