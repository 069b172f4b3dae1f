"""Fault injection shared by every simulated device.

``device.faults.inject(kind, at=None, count=1)`` arms a fault; the device calls
``self.faults.check(operation)`` at the start of each operation, which raises the documented
exception once the fault is due (``at`` is a rig-clock time; None = the next operation).

Kinds and the exception they surface as:
    "disconnect" → ConnectionLost (and every later call too, until reconnect)
    "timeout"    → DeviceTimeout
    "garbled"    → ProtocolError (a reply that cannot be parsed)
    "stale"      → ProtocolError (the same data again)
    "overflow"   → BufferOverflow (sensors only)
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.clock import Clock
from drivers.errors import BufferOverflow, ConnectionLost, DeviceTimeout, ProtocolError

FAULT_KINDS = ("disconnect", "timeout", "garbled", "stale", "overflow")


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
        self.disconnected = False

    def inject(self, kind: str, at: float | None = None, count: int = 1) -> None:
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
        self._armed.append(_Armed(kind, at, int(count)))

    def clear(self) -> None:
        self._armed.clear()
        self.disconnected = False

    def due(self) -> str | None:
        """The kind of the first fault due now (consuming one count), else None."""
        now = self.clock.now()
        for armed in self._armed:
            if armed.at is None or now >= armed.at:
                armed.count -= 1
                if armed.count <= 0:
                    self._armed.remove(armed)
                return armed.kind
        return None

    def check(self, operation: str) -> None:
        """Raise the due fault's exception for ``operation`` (see module docstring)."""
        if self.disconnected:
            raise ConnectionLost(f"{operation}: device disconnected", device=self.device)
        kind = self.due()
        if kind is None:
            return
        if kind == "disconnect":
            self.disconnected = True
            raise ConnectionLost(f"{operation}: device disconnected (injected)",
                                 device=self.device)
        if kind == "timeout":
            raise DeviceTimeout(f"{operation}: no reply (injected timeout)", device=self.device)
        if kind == "garbled":
            raise ProtocolError(f"{operation}: garbled reply (injected)", device=self.device)
        if kind == "stale":
            raise ProtocolError(f"{operation}: stale data (injected)", device=self.device)
        raise BufferOverflow(f"{operation}: acquisition buffer overflowed (injected)",
                             device=self.device)
