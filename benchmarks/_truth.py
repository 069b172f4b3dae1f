"""What a simulated rig really did, read from the simulated hardware itself — never through a
driver — for the benchmarks that judge a run by the truth (bench_faults, bench_trip).

- the plate's true path: the simulated stage's trajectory (``sim-3d``; build the rig and set
  ``rig.stage.keep_history = True`` before the run so that the whole path is kept) or the C-863
  emulator's own model (``sim-3d-serial``: :meth:`C863Emulator.true_position`);
- the packing's true force on that path: the SDVES model of the rig's ``[sim]`` table computed
  directly on a 1 ms grid (not through the load cell's chain of filter, noise and ADC);
- the true pressure of a simulated pressure channel.

Units SI: s, m, N, Pa.
"""
from __future__ import annotations

import numpy as np

import models
from drivers.rig import Rig
from protocols.plan import Protocol

__all__ = ["emulator_of", "true_positions", "true_force", "plan_force"]

#: s: the grid on which the true force is computed
TRUTH_DT = 1e-3


def emulator_of(rig: Rig):
    """The C-863 emulator behind ``rig``'s stage (``sim-3d-serial``), None on other rigs."""
    emulators = rig.context.shared.get("emulators") or [None]
    return emulators[0]


def true_positions(rig: Rig, t: np.ndarray) -> np.ndarray:
    """The plate's true positions (m, stage coordinate) at rig times ``t`` (s, shape (n,),
    not later than now), from the emulator's model or the simulated stage's trajectory."""
    emulator = emulator_of(rig)
    if emulator is not None:
        return np.fromiter((emulator.true_position(float(x)) for x in t), dtype=float,
                           count=t.shape[0])
    return rig.stage.trajectory.positions(t)


def true_force(rig: Rig, t0: float, t1: float,
               dt: float = TRUTH_DT) -> tuple[np.ndarray, np.ndarray]:
    """(t, force N) the packing exerts on the plate's true path from rig time ``t0`` to ``t1``
    on a ``dt`` grid, with the SDVES model of the rig's [sim] table (the plate above the
    packing until ``t0``, i.e. the packing unloaded before it)."""
    sim = rig.settings.sim
    t = np.arange(t0, t1, dt)
    u = np.maximum(true_positions(rig, t) - sim.contact_position, 0.0)
    return t, models.sdves_force(t, u, models.preset(sim.params), u_before=0.0)


def plan_force(protocol: Protocol, params: str,
               dt: float = TRUTH_DT) -> tuple[np.ndarray, np.ndarray]:
    """(t from the protocol start, force N) of a packing with the SDVES preset ``params`` on
    the strain plan's ideal path (each ramp at its constant rate from contact, no
    acceleration phases): what the protocol's true force would be without a limit."""
    knots_t, knots_e = [0.0], [0.0]
    for step in protocol.steps:
        knots_t.append(step.t1)
        knots_e.append(step.end)
    t = np.arange(0.0, knots_t[-1] + dt, dt)
    u = np.interp(t, knots_t, knots_e) * float(protocol.height or 0.0)
    return t, models.sdves_force(t, u, models.preset(params), u_before=0.0)
