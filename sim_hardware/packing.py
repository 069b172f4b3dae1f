"""The simulated packings: the physical truth every simulated device observes.

3D (strain control): SDVES force of the packing for the plate's true position; contact at
``contact_position`` (stage coordinate, m, positive down), so u = position − contact_position
and no force while the plate is above the packing.

2D (stress control): the hydraulic pressure p acts on the packing through an effective area,
F = p · effective_area (N); the packing's displacement under F is the inverse SDVES
(:func:`models.displacement_from_force`), and its strain the paper's global strain
ε_g = −ln(1 − u/L) for a packing of length L. Defaults (effective area 4e-6 m², L 8 mm) give
for Table II set "2d-6d" about 4 % elastic strain at 10 kPa; with set "2d-6a" use
``length = 2 mm`` for a similar strain (its elastic displacement is ~6 times smaller).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias, runtime_checkable

import numpy as np

import models
from core.geometry import log_strain_from_displacement
from drivers.rig import RigConfigError, RigContext, SimSettings
from models.plm import PLMDisplacementStream, PLMParams, PLMStream, plm_params_from_spec

#: The packing truths a rig file's [sim] table can choose with ``truth``.
TRUTHS = ("sdves", "plm")

#: What a rig file (or a test) may give as a truth's parameters: an SDVES Table II preset
#: name, a dict of fields (SI), or ready SDVESParams / PLMParams.
PackingParams: TypeAlias = "str | Mapping[str, Any] | models.SDVESParams | PLMParams"


def _truth_params(truth: str, params: PackingParams) -> models.SDVESParams | PLMParams:
    """Parameters of the chosen truth: SDVES (preset name, dict, SDVESParams) or PLM (dict
    or PLMParams, see :mod:`models.plm`). Raises ValueError for an unknown truth."""
    if truth == "sdves":
        if isinstance(params, PLMParams):
            raise ValueError("the SDVES truth takes SDVES parameters (a Table II preset, its "
                             "fields or SDVESParams), got PLMParams: set truth = \"plm\"")
        return models.params_from_spec(params)
    if truth == "plm":
        return plm_params_from_spec(params)
    raise ValueError(f"unknown packing truth {truth!r}; choose one of {', '.join(TRUTHS)}")


class Packing3D:
    """A packing under a compression plate whose force is the chosen truth model.

    Args:
        params: for ``truth = "sdves"`` an SDVESParams, a Table II preset name or a dict of
            fields; for ``truth = "plm"`` a dict of :func:`models.plm.plm_params_from_spec`.
        height: packing height in m.
        contact_position: stage coordinate (m) where the plate touches the packing.
        truth: "sdves" (the paper's model) or "plm" (power-law memory, the lab-like rigs).
    """

    def __init__(self, params: PackingParams = "1a", height: float = 0.08815,
                 contact_position: float = 0.020, truth: str = "sdves") -> None:
        self.truth = truth
        self.params = _truth_params(truth, params)
        self.height = float(height)
        self.contact_position = float(contact_position)
        self._stream = (PLMStream(self.params, u_before=0.0, contact=True)
                        if isinstance(self.params, PLMParams)
                        else models.SDVESStream(self.params, u_before=0.0))

    def force(self, times: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Force (N) at strictly increasing ``times`` (continuing earlier calls).

        The packing's deformation is max(position − contact, 0): when the plate is above
        the packing, the packing is not stretched, so its memory holds zero deformation.
        (The PLM truth also lets the packing lag behind a retracting plate: contact loss.)"""
        return self._stream.push(times, np.maximum(positions - self.contact_position, 0.0))


class Packing2D:
    """A packing compressed by a hydraulic pressure (see module docstring).

    Args:
        params: truth parameters as for :class:`Packing3D` (default Table II "2d-6d").
        effective_area: m² converting pressure (Pa) into model force (N).
        length: packing length L along the compression axis, m.
        truth: "sdves" or "plm".
    """

    def __init__(self, params: PackingParams = "2d-6d", effective_area: float = 4e-6,
                 length: float = 8e-3, truth: str = "sdves") -> None:
        self.truth = truth
        self.params = _truth_params(truth, params)
        if not (effective_area > 0 and length > 0):
            raise ValueError("effective_area and length must be > 0")
        self.effective_area = float(effective_area)
        self.length = float(length)
        self._stream = (PLMDisplacementStream(self.params)
                        if isinstance(self.params, PLMParams)
                        else models.DisplacementStream(self.params))

    def strain(self, times: np.ndarray, pressures: np.ndarray) -> np.ndarray:
        """Global strain at strictly increasing ``times`` under the true pressures (Pa)."""
        u = self._stream.push(times, np.asarray(pressures) * self.effective_area)
        return log_strain_from_displacement(u, self.length)


@runtime_checkable
class PlateForce(Protocol):
    """A packing under a compression plate (:class:`Packing3D`)."""

    def force(self, times: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Force (N) at ``times`` (s) for the plate's ``positions`` (m), shape (n,)."""
        ...


@runtime_checkable
class PressureStrain(Protocol):
    """A packing compressed by a pressure (:class:`Packing2D`)."""

    def strain(self, times: np.ndarray, pressures: np.ndarray) -> np.ndarray:
        """Global strain at ``times`` (s) under the true ``pressures`` (Pa), shape (n,)."""
        ...


class TruePositions(Protocol):
    """A simulated stage as the packing sees it."""

    def true_positions(self, times: np.ndarray) -> np.ndarray:
        """The plate's true positions (m, stage coordinate) at ``times`` (s), same shape."""
        ...


class TruePressures(Protocol):
    """A simulated pressure controller as the packing sees it."""

    def true_pressures(self, times: np.ndarray) -> np.ndarray:
        """The true hydraulic pressures (Pa) at ``times`` (s), same shape."""
        ...


@dataclass
class Truth:
    """What the simulated devices of one rig share (ctx.shared['truth']): the packing and the
    devices that drive it (set by their builders; None while the rig has none)."""

    packing: PlateForce | PressureStrain
    stage: TruePositions | None = None
    pressure: TruePressures | None = None


#: the two kinds of packing, as the [sim] table's ``kind`` names them
_KINDS = {"3d": "plate-compressed", "2d": "pressure-driven"}


def _wrong_kind(device: str, sensor: str, kind: str) -> RigConfigError:
    other = "2d" if kind == "3d" else "3d"
    return RigConfigError(
        f"{device}: a simulated {sensor} needs a {_KINDS[kind]} packing, but this rig's "
        f"[sim] packing is {_KINDS[other]} (kind \"{other}\"); set [sim] kind = \"{kind}\"")


def plate_packing(packing: PlateForce | PressureStrain, device: str) -> PlateForce:
    """``packing`` as a plate-compressed one, for the load cell ``device`` under a stage.
    Raises RigConfigError for a pressure-driven packing ([sim] kind "2d")."""
    if not isinstance(packing, PlateForce):
        raise _wrong_kind(device, "load cell under a stage", "3d")
    return packing


def pressure_packing(packing: PlateForce | PressureStrain, device: str) -> PressureStrain:
    """``packing`` as a pressure-driven one, for the strain camera ``device``. Raises
    RigConfigError for a plate-compressed packing ([sim] kind "3d")."""
    if not isinstance(packing, PressureStrain):
        raise _wrong_kind(device, "strain camera", "2d")
    return packing


def shared_truth(ctx: RigContext) -> Truth:
    """The rig's simulated packing, built once from the rig file's [sim] table."""
    truth = ctx.shared.get("truth")
    if truth is None:
        sim = ctx.settings.sim or SimSettings()
        kind = sim.kind or ("3d" if "stage" in ctx.settings.devices else "2d")
        given = sim.packing_arguments()
        if kind == "3d":
            packing: PlateForce | PressureStrain = Packing3D(**{
                k: v for k, v in given.items() if k not in ("effective_area", "length")})
        else:
            packing = Packing2D(**{k: v for k, v in given.items()
                                   if k not in ("height", "contact_position")})
        truth = ctx.shared["truth"] = Truth(packing=packing)
    return truth
