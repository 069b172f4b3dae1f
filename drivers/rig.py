"""Rigs: a named set of devices plus one clock, with the rig file's settings and safety limits.

This module holds what a *built* rig is (:class:`Rig`), its typed settings
(:class:`RigSettings`: the ``[experiment]``, ``[clock]``, ``[sim]`` and ``[limits]`` tables,
made once by the rig-file schema) and what back-end builders receive (:class:`RigContext`).
Which back-ends exist, the built-in rigs, reading and checking rig files and building a rig
or its simulated twin live one layer up, in :mod:`rigs`.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, cast

from .clock import Clock
from .interfaces import Device, ForceSensor, PressureController, Stage, StrainSensor
from .limits import SafetyLimits

#: the 2D rig's geometry when neither [experiment] nor [sim] gives it (m², m)
DEFAULT_EFFECTIVE_AREA, DEFAULT_LENGTH = 4e-6, 8e-3


@dataclass(frozen=True)
class ExperimentSettings:
    """The rig file's ``[experiment]`` table (SI units; None = not set).

    Attributes:
        start_position: stage coordinate of the start (plate above the packing), m.
        contact_position: known contact, stage coordinate, m (None: the contact search runs).
        approach_velocity: start → contact velocity, m/s.
        safe_state_timeout: budget of the safe state's retries, s.
        tare_duration: averaging time of the force tare, s.
        effective_area, length: 2D rig: force = pressure × area (m²), packing length (m).
        record_rate: recording rate of the oversampled sensor, S/s (None: every sample).
        full_rate_segments: with record_rate, steps also kept at the full rate.
    """

    start_position: float | None = None
    contact_position: float | None = None
    approach_velocity: float = 5e-4
    safe_state_timeout: float = 20.0
    tare_duration: float = 1.0
    effective_area: float | None = None
    length: float | None = None
    record_rate: float | None = None
    full_rate_segments: tuple[int, ...] = ()


@dataclass(frozen=True)
class ClockSettings:
    """The ``[clock]`` table: ``kind`` "monotonic" (wall time) or "virtual", and a virtual
    clock's ``speed`` (simulated s per wall s; inf = as fast as possible)."""

    kind: str = "monotonic"
    speed: float = math.inf


@dataclass(frozen=True)
class SimSettings:
    """The ``[sim]`` table of a simulated rig (None = the simulation's default).

    Attributes:
        kind: "3d" (a stage compresses the packing) or "2d" (a pressure does).
        truth: "sdves" or "plm" (the lab-like rigs' power-law memory).
        params: the truth's parameters: a Table II preset name or a table.
        height, contact_position: 3D packing height and contact (stage coordinate), m.
        effective_area, length: 2D, m² and m.
    """

    kind: str | None = None
    truth: str = "sdves"
    params: Any = None
    height: float | None = None
    contact_position: float | None = None
    effective_area: float | None = None
    length: float | None = None

    def packing_arguments(self) -> dict[str, Any]:
        """The keyword arguments of the simulated packing (the settings that are set)."""
        keys = ("truth", "params", "height", "contact_position", "effective_area", "length")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


@dataclass(frozen=True)
class DeviceSpec:
    """One ``[devices.ROLE]`` table: the back-end's name and its checked settings (SI)."""

    backend: str
    settings: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RigSettings:
    """A checked rig file, typed (made by :func:`rigs.schema.check_config`)."""

    experiment: ExperimentSettings = field(default_factory=ExperimentSettings)
    clock: ClockSettings = field(default_factory=ClockSettings)
    sim: SimSettings | None = None
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    devices: Mapping[str, DeviceSpec] = field(default_factory=dict)

    def stress_geometry(self) -> tuple[float, float]:
        """(effective area m², packing length m) of a stress-controlled rig: [experiment],
        else [sim], else the simulated rig's defaults."""
        sim = self.sim or SimSettings()
        area = self.experiment.effective_area or sim.effective_area or DEFAULT_EFFECTIVE_AREA
        length = self.experiment.length or sim.length or DEFAULT_LENGTH
        return float(area), float(length)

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
    """What back-end builders share: the rig clock, the seed, the typed settings, the checked
    configuration (for the record) and a dictionary for shared objects (the simulated packing
    all sim devices observe)."""

    clock: Clock
    seed: int
    config: dict[str, Any]
    source: str
    settings: RigSettings = field(default_factory=RigSettings)
    shared: dict[str, Any] = field(default_factory=dict)


@dataclass
class Rig:
    """A built rig. ``devices`` maps role → device; the clock is shared by all of them. A
    context manager: ``with build_rig(...) as rig:`` closes every device at the end.

    Attributes:
        name, source: the rig's name and where its configuration came from.
        clock: the rig clock (virtual on simulated rigs).
        devices: role → device, only the roles the rig file names.
        settings: the typed rig file (experiment, clock, sim, limits, device specs).
        config: the checked configuration as a plain dict (recorded in run metadata and used
            to build a twin).
        context: what the back-end builders shared (emulators the rig started, ...).
        simulated: every device is simulated (then the rig is its own twin).
    """

    name: str
    clock: Clock
    devices: dict[str, Device]
    config: dict[str, Any]
    source: str
    context: RigContext
    settings: RigSettings = field(default_factory=RigSettings)
    simulated: bool = False

    @property
    def limits(self) -> SafetyLimits:
        """The rig file's ``[limits]``."""
        return self.settings.limits

    @property
    def experiment(self) -> ExperimentSettings:
        """The rig file's ``[experiment]``."""
        return self.settings.experiment

    def has(self, *roles: str) -> bool:
        return all(r in self.devices for r in roles)

    def _device(self, role: str) -> Device:
        found = self.devices.get(role)
        if found is None:
            raise AttributeError(f"rig {self.name!r} has no {role} device")
        return found

    @property
    def stage(self) -> Stage:
        """The stage (AttributeError naming the rig when it has none)."""
        return cast(Stage, self._device("stage"))

    @property
    def force(self) -> ForceSensor:
        """The force sensor (AttributeError naming the rig when it has none)."""
        return cast(ForceSensor, self._device("force"))

    @property
    def pressure(self) -> PressureController:
        """The pressure controller (AttributeError naming the rig when it has none)."""
        return cast(PressureController, self._device("pressure"))

    @property
    def strain(self) -> StrainSensor:
        """The strain sensor (AttributeError naming the rig when it has none)."""
        return cast(StrainSensor, self._device("strain"))

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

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
