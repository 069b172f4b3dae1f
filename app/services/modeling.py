"""Model computations the GUI runs off its thread (and the rig process and the live fit
use): the protocol preview (setpoint and the SDVES prediction on the planned input), its
warnings, the model overlay of a recorded run, and the rig's ranges from what the devices
reported. Pure functions of their arguments (no device I/O), SI units in and out.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import models
from core.geometry import displacement_from_strain_3d, log_strain_from_displacement
from drivers.limits import SafetyLimits
from drivers.rig import RigSettings
from models import SDVESParams
from protocols import DeviceRanges, Protocol
from protocols.engine import DryRunResult
from protocols.runs import protocol_of_run

from .live_fit import LIVE_FIT_MAX_SAMPLES, fit_snapshot
from .live_model import FittedLiveModel
from .model_source import default_preset, packing_params, resolve_model
from .run_summary import fmt_figure

if TYPE_CHECKING:
    from drivers.rig import Rig
    from rigs import RigDescription

    from .live_fit import LiveFitter

__all__ = ["recorded_settings", "model_params_for", "live_model_for", "start_live_fitter",
           "twin_dry_run",
           "predict", "prediction_warnings", "model_overlay",
           "protocol_of_run", "reported_ranges", "expected_rows", "fit_snapshot",
           "LIVE_FIT_MAX_SAMPLES"]


def recorded_settings(metadata: Mapping[str, Any], fallback: RigSettings) -> RigSettings:
    """The settings of the rig a run was recorded on (its metadata's checked ``rig.config``),
    or ``fallback`` when the run recorded none or they no longer pass the schema."""
    from rigs.schema import settings_of

    config = (metadata.get("rig") or {}).get("config")
    if not isinstance(config, Mapping):
        return fallback
    try:
        return settings_of(dict(config))
    except (ValueError, KeyError, TypeError):
        return fallback


def model_params_for(settings: RigSettings, protocol: Protocol | None,
                     preset: str | None = None) -> SDVESParams:
    """SDVES parameters for overlays and previews: those of the model source ``preset`` (a
    Table II set, a fit.json or a run folder) if given, else the rig's simulated packing,
    else the protocol's literature preset. Raises KeyError/ValueError for a bad source."""
    if preset:  # a preset name, a fit.json or a run folder holding a fit
        params = resolve_model(preset, "", settings.sim, protocol).params
        if params is None:
            raise ValueError(f"{preset} is a PLM fit: previews, dry runs and live fits use "
                             "SDVES parameters (choose an SDVES source)")
        return params
    return packing_params(settings.sim) or models.preset(default_preset(protocol))


def live_model_for(rig: Rig | RigDescription, protocol: Protocol, source: str | None,
                   runs_dir: str | Path = "runs") -> FittedLiveModel:
    """The live overlay for a run (see :func:`app.services.model_source.resolve_model` for
    ``source``: a preset name, a fit.json, a run folder, or None for the rig's default)."""
    return FittedLiveModel(resolve_model(source, rig.name, rig.settings.sim, protocol, runs_dir),
                           protocol=protocol)


def start_live_fitter(rig: Rig | RigDescription, protocol: Protocol, folder: str | Path,
                      source: str | None, every: float, hold_tau_w: bool) -> LiveFitter:
    """A :class:`app.services.live_fit.LiveFitter` for a run (in the process that runs it): a fit
    every ``every`` s of run time, starting from the parameters of the model ``source``
    (see :func:`model_params_for`)."""
    from .live_fit import LiveFitter

    start = model_params_for(rig.settings, protocol, source)
    return LiveFitter(folder, protocol, start, every=float(every), control=protocol.control,
                      height=protocol.height, settings=rig.settings, hold_tau_w=hold_tau_w)


def twin_dry_run(protocol: Protocol, rig_config: dict[str, Any], source: str,
                 preset: str | None) -> DryRunResult:
    """``protocols.engine.dry_run`` of ``protocol`` on the simulated twin of the rig with
    this (checked) configuration, with the live model of ``preset`` (the rig's default when
    None; none when it cannot be resolved). Arguments and result are picklable: the GUI
    runs it in a worker process."""
    from protocols.engine import RunOptions, dry_run
    from rigs import describe_rig, twin_factory

    rig = describe_rig(rig_config, source=source)
    try:
        live = live_model_for(rig, protocol, preset)
    except (KeyError, ValueError):
        live = None
    return dry_run(protocol, RunOptions(live_model=live), twin_factory=twin_factory(rig))


def _grid(protocol: Protocol, n: int) -> np.ndarray:
    """Strictly increasing times covering the plan: ``n`` even samples plus every step
    boundary (and a point just before each pressure step, so a step stays a step)."""
    dur = float(protocol.duration)
    pts = [np.linspace(0.0, dur, max(int(n), 2))]
    bounds = np.array([s.t0 for s in protocol.steps] + [dur])
    pts.append(bounds)
    jumps = np.array([s.t0 for s in protocol.steps if s.kind == "step" and s.t0 > 0])
    if jumps.size:
        pts.append(jumps - max(dur, 1.0) * 1e-9)
    t = np.unique(np.concatenate(pts))
    return t[(t >= 0) & (t <= dur)]


def predict(protocol: Protocol, params: SDVESParams, settings: RigSettings,
            n: int = 4000) -> dict[str, Any]:
    """The SDVES response to the planned setpoint (what the preview shows).

    Strain control: force (N) for u = setpoint strain × height (no contact search, the
    packing at rest before t = 0). Stress control: global strain for the force pressure ×
    effective area through the inverse model.

    Returns: dict with ``t`` (s), ``setpoint`` (strain or Pa), ``response`` (N or strain),
    ``quantity`` ("force" / "strain"), ``peak``, ``minimum``, ``final``, ``duration`` (s).
    """
    t = _grid(protocol, n)
    sp = np.asarray(protocol.setpoint(t), dtype=float)
    if protocol.control == "strain":
        height = protocol.height or (settings.sim.height if settings.sim else None)
        if height is None:
            raise ValueError("the protocol has no packing height and the rig file gives none")
        response = models.sdves_force(t, displacement_from_strain_3d(sp, float(height)),
                                      params, u_before=0.0)
        quantity = "force"
    else:
        area, length = settings.stress_geometry()
        u = models.displacement_from_force(t, sp * area, params)
        response = log_strain_from_displacement(u, length)
        quantity = "strain"
    return {"t": t, "setpoint": sp, "response": response, "quantity": quantity,
            "peak": float(np.max(response)), "minimum": float(np.min(response)),
            "final": float(response[-1]), "duration": float(protocol.duration)}


def prediction_warnings(pred: Mapping[str, Any], protocol: Protocol, limits: SafetyLimits,
                        max_force: float | None = None,
                        max_strain: float | None = None, force_unit: str = "N") -> list[str]:
    """Plain-language warnings about a prediction: a safety limit the run would trip, a
    tensile force (the plate may lose contact), a strain beyond the rig's limit; forces in
    ``force_unit`` ("N" or "mN")."""
    out: list[str] = []
    if pred["quantity"] == "force":
        limit = max_force if max_force is not None else limits.max_force
        peak = fmt_figure(pred["peak"], force_unit, 4)
        if limit is not None and pred["peak"] > float(limit):
            out.append(f"predicted peak force {peak} exceeds the rig's max_force "
                       f"{fmt_figure(float(limit), force_unit, 4)}: the run would trip")
        elif limit is not None and pred["peak"] > 0.8 * float(limit):
            out.append(f"predicted peak force {peak} is within 20 % of max_force "
                       f"{fmt_figure(float(limit), force_unit, 4)}")
        if pred["minimum"] < 0:
            out.append(f"the model predicts a tensile force "
                       f"({fmt_figure(pred['minimum'], force_unit, 3)}) while unloading: the "
                       f"plate may lose contact")
    else:
        limit = max_strain if max_strain is not None else limits.max_strain
        if limit is not None and pred["peak"] > float(limit):
            out.append(f"predicted peak strain {100 * pred['peak']:.4g} % exceeds the rig's "
                       f"max_strain {100 * float(limit):.4g} %: the run would trip")
    return out


def model_overlay(data: Mapping[str, np.ndarray], control: str, params: SDVESParams,
                  height: float | None,
                  settings: RigSettings) -> np.ndarray:
    """The SDVES overlay of recorded data with other parameters (history, fits).

    Strain control: model force (N) for u = measured strain × height. Stress control: model
    strain for the recorded force (pressure × area) through the inverse model.
    ``data`` maps column names to arrays (``time``, ``strain``, ``force``).
    """
    t = np.asarray(data["time"], dtype=float)
    if control == "strain":
        if height is None:
            raise ValueError("the run has no packing height")
        return models.sdves_force(t, displacement_from_strain_3d(data["strain"], float(height)),
                                  params, u_before=0.0)
    _, length = settings.stress_geometry()
    u = models.displacement_from_force(t, np.asarray(data["force"], dtype=float), params)
    return log_strain_from_displacement(u, length)


def reported_ranges(roles: Iterable[str], reported: Mapping[str, Mapping[str, Any]]
                    ) -> DeviceRanges | None:
    """The :class:`protocols.DeviceRanges` of a rig whose devices live elsewhere, from what
    they reported on the rig process (:class:`~app.gui.rig_host.RigHost` status ``limits``),
    so that ``protocols.rig_capabilities`` runs without touching a device. None when a device
    the ranges need has not reported yet (not connected)."""
    roles = frozenset(roles)
    stage = reported.get("stage") or {}
    pressure = reported.get("pressure") or {}
    if "stage" in roles and not {"travel_limits", "max_velocity"} <= set(stage):
        return None
    if "pressure" in roles and "limits" not in pressure:
        return None
    travel = stage.get("travel_limits")
    limits = pressure.get("limits")
    return DeviceRanges(
        roles,
        travel_limits=None if travel is None else (float(travel[0]), float(travel[1])),
        max_velocity=None if "max_velocity" not in stage else float(stage["max_velocity"]),
        pressure_limits=None if limits is None else (float(limits[0]), float(limits[1])))


def expected_rows(protocol: Protocol, settings: RigSettings) -> int:
    """Rows to preallocate for a run's in-memory buffers: about what the run records, at most
    2**21 (the buffers grow by doubling beyond)."""
    def setting(role: str, key: str, default: float) -> float:
        spec = settings.devices.get(role)
        return float(spec.settings.get(key, default)) if spec is not None else default

    if protocol.control == "strain":
        rate = setting("force", "rate", 1000.0)
    else:
        rate = float(protocol.frame_rate or setting("strain", "frame_rate", 10.0))
    rows = protocol.duration * rate * 1.3 + 10_000
    return int(min(rows, 1 << 21)) if math.isfinite(rows) else 1 << 16

