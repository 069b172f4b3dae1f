"""``sim-3d-serial``: the real C-863 driver talking GCS over a pseudo-terminal to the C-863
emulator, which runs on the rig clock and moves the simulated packing's plate.

The whole real-driver path (pyserial, framing, ERR? checks, error mapping) is exercised while
the simulated load cell reads the force at the emulator's true plate position.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from core import settings as kinds
from core.settings import Setting
from drivers.pi_c863 import DRIVER_SETTINGS, C863Stage

from .c863_emulator import C863Emulator
from .packing import shared_truth
from .stage import STAGE_GEOMETRY

#: rig-file settings (SI) of the emulated controller → C863Model arguments (mm); the travel
#: comes from min_position/max_position
_TRAVEL_KEYS = ("min_position", "max_position")
_EMULATOR_KEYS = {"max_velocity": "max_velocity", "acceleration": "acceleration",
                  "start_position": "initial_position",
                  "reference_position": "reference_position", "resolution": "resolution"}
#: rig-file settings passed to the emulator as they are (Hz)
_EMULATOR_PLAIN_KEYS = ("servo_bandwidth",)


class EmulatedC863Stage(C863Stage):
    """A C863Stage connected to an emulator the rig started (``Rig.close`` stops it)."""

    def __init__(self, name: str, emulator: C863Emulator, **driver_settings: Any) -> None:
        self.emulator = emulator
        super().__init__(name, port=emulator.port, **driver_settings)


class EmulatorTruth:
    """Adapter giving the simulated load cell the emulator's true plate positions (m)."""

    def __init__(self, emulator: C863Emulator) -> None:
        self.emulator = emulator

    def true_positions(self, times: np.ndarray) -> np.ndarray:
        return np.fromiter((self.emulator.true_position(float(t)) for t in times),
                           dtype=float, count=len(times))


#: rig-file settings of the ``c863_emulated`` stage: the emulated axis and the driver
SETTINGS: dict[str, Setting] = {
    **STAGE_GEOMETRY, **DRIVER_SETTINGS,
    "servo_bandwidth": Setting(kinds.positive("frequency"), "the emulated servo's closed-loop "
                               "bandwidth, Hz (its following error; default: none)"),
}


def build(name: str, settings: dict[str, Any], ctx: Any) -> EmulatedC863Stage:
    """Rig back-end ``c863_emulated``: start an emulator on a pty with the rig clock and connect
    the real driver to it. Emulator geometry in SI like the ``sim`` stage; the remaining keys go
    to the driver (see drivers.pi_c863.build)."""
    emu_args: dict[str, Any] = {}
    driver: dict[str, Any] = {}
    for key, value in settings.items():
        if key in _EMULATOR_KEYS or key in _TRAVEL_KEYS or key in _EMULATOR_PLAIN_KEYS:
            emu_args[key] = value
        else:
            driver[key] = value
    model: dict[str, Any] = {"travel": (1e3 * emu_args.pop("min_position", 0.0),
                                        1e3 * emu_args.pop("max_position", 0.05))}
    for key, value in emu_args.items():
        if key in _EMULATOR_PLAIN_KEYS:
            model[key] = float(value)
        else:
            model[_EMULATOR_KEYS[key]] = 1e3 * float(value)
    emulator = C863Emulator(ctx.clock, **model)
    emulator.start()
    ctx.shared.setdefault("emulators", []).append(emulator)
    shared_truth(ctx).stage = EmulatorTruth(emulator)
    return EmulatedC863Stage(name, emulator, clock=ctx.clock, **driver)
