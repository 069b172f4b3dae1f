"""What every simulated device shares: its name and rig clock, connection state, and the
fault injector (see :mod:`sim_hardware.faults`)."""
from __future__ import annotations

from drivers.clock import Clock
from drivers.errors import NotReady
from drivers.interfaces import DeviceInfo

from .faults import FaultInjector


class SimDevice:
    """Mixin for the simulated back-ends; put it before the interface in the bases."""

    def _init_sim(self, name: str, clock: Clock) -> None:
        self.name = name
        self.clock = clock
        self.faults = FaultInjector(name, clock)
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def _connect(self, info: DeviceInfo) -> DeviceInfo:
        """Connect (an injected fault may refuse it) and return ``info``."""
        self.faults.check("connect")
        self._connected = True
        return info

    def _require(self, operation: str) -> None:
        """NotReady unless connected; then raise any injected fault due for ``operation``."""
        if not self._connected:
            raise NotReady(f"{operation}: not connected", device=self.name)
        self.faults.check(operation)
