"""Rigs: a named set of devices plus one clock, with the rig file's safety limits.

This module holds what a *built* rig is (:class:`Rig`) and what back-end builders receive
(:class:`RigContext`). Which back-ends exist, the built-in rigs, reading and checking rig
files and building a rig or its simulated twin live one layer up, in :mod:`rigs`.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .clock import Clock
from .interfaces import Device, ForceSensor, PressureController, Stage, StrainSensor
from .limits import SafetyLimits

ROLES: dict[str, type] = {
    "stage": Stage,
    "force": ForceSensor,
    "pressure": PressureController,
    "strain": StrainSensor,
}


class RigConfigError(ValueError):
    """A rig configuration that cannot be used; the message names the file, line and key.

    Attributes:
        problems: every problem found, one message each (the message joins them by lines).
    """

    def __init__(self, message: str, problems: Sequence[str] = ()):
        self.problems = list(problems) or [message]
        super().__init__(message)


@dataclass
class RigContext:
    """What back-end builders share: the rig clock, the seed, the raw configuration and a
    dictionary for shared objects (the simulated packing all sim devices observe)."""

    clock: Clock
    seed: int
    config: dict
    source: str
    shared: dict = field(default_factory=dict)


def _role(role: str) -> Any:
    """The property ``rig.<role>``: the device playing ``role`` (a key of :data:`ROLES`),
    AttributeError naming the rig when it has none. Properties, not a ``__getattr__``
    fallback: the run loops look the devices up on every block, and a failed normal lookup
    first costs microseconds."""
    def device(rig: "Rig") -> Any:
        found = rig.devices.get(role)
        if found is None:
            raise AttributeError(f"rig {rig.name!r} has no {role} device")
        return found

    return property(device, doc=f"The rig's {role} device (AttributeError if it has none).")


@dataclass
class Rig:
    """A built rig. ``devices`` maps role → device; the clock is shared by all of them."""

    name: str
    clock: Clock
    devices: dict[str, Device]
    config: dict
    source: str
    context: RigContext
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    simulated: bool = False   # True when every device is simulated (its twin is itself)

    def has(self, *roles: str) -> bool:
        return all(r in self.devices for r in roles)

    stage = _role("stage")
    force = _role("force")
    pressure = _role("pressure")
    strain = _role("strain")

    def connect(self) -> dict[str, Any]:
        """Connect every device; returns role → DeviceInfo. On failure closes what was opened."""
        infos = {}
        try:
            for role, dev in self.devices.items():
                infos[role] = dev.connect()
        except BaseException:
            self.close()
            raise
        return infos

    def close(self) -> None:
        """Close every device (and stop emulators the rig started), never raising."""
        for dev in self.devices.values():
            try:
                dev.close()
            except Exception:  # noqa: BLE001 - closing must reach every device
                pass
        for emulator in self.context.shared.pop("emulators", []):
            emulator.stop()
