"""Rig composition: read and check a rig file, build the rig, build its simulated twin.

Sits above ``drivers`` and ``sim_hardware``: back-ends come from :mod:`rigs.registry`, the
schema from :mod:`rigs.schema`. Built-in rig names (``sim-3d``, ``sim-2d``,
``sim-3d-serial``) resolve to the files shipped in ``sim_hardware/rigs``.
"""
from __future__ import annotations

import importlib.resources
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.tomllines import TomlFileError, read_toml_file
from drivers.clock import Clock, MonotonicClock, VirtualClock
from drivers.errors import DeviceError
from drivers.interfaces import Device
from drivers.limits import SafetyLimits
from drivers.rig import ROLES, ClockSettings, Rig, RigConfigError, RigContext, RigSettings

from . import registry
from .schema import check_config, device_settings, settings_of

__all__ = ["BUILTIN_RIGS", "builtin_rig_path", "read_rig_file", "load_rig_config",
           "build_rig", "describe_rig", "RigDescription", "twin_config", "twin_factory"]

BUILTIN_RIGS = ("sim-3d", "sim-2d", "sim-3d-serial", "sim-3d-lab", "sim-2d-lab")


def builtin_rig_path(name: str) -> Path:
    """The file of a built-in rig (``sim-3d`` → ``…/sim_hardware/rigs/sim-3d.toml``)."""
    return Path(str(importlib.resources.files("sim_hardware") / "rigs" / f"{name}.toml"))


def read_rig_file(path: str | Path) -> tuple[dict[str, Any], str]:
    """Read a rig file and check it against the schema without building anything.

    Returns (configuration in SI, file text). Raises RigConfigError naming the file for a
    missing/unreadable/undecodable file, TOML syntax errors and every schema problem.
    """
    path = Path(path)
    try:
        raw, text = read_toml_file(path, "rig .toml file")
    except TomlFileError as exc:
        if exc.missing:
            raise RigConfigError(f"rig configuration {str(path)!r} not found (built-in rigs: "
                                 f"{', '.join(BUILTIN_RIGS)}, or a path to a .toml file)"
                                 ) from None
        raise RigConfigError(str(exc)) from None
    return check_config(raw, str(path), text), text


def load_rig_config(spec: str | Path) -> tuple[dict[str, Any], str]:
    """A checked rig configuration from a built-in name or a TOML path: (config, source)."""
    spec = str(spec)
    path = builtin_rig_path(spec) if spec in BUILTIN_RIGS else Path(spec)
    config, _ = read_rig_file(path)
    return config, str(path)


def _clock(settings: ClockSettings) -> Clock:
    if settings.kind == "virtual":
        return VirtualClock(speed=settings.speed)
    return MonotonicClock()


@dataclass
class RigDescription:
    """What a rig configuration says, without building a device (nothing opened, no
    simulation started): for a process that shows a rig whose devices live elsewhere.

    ``devices`` maps role → back-end name (the roles in the file's order); ``clock`` is a
    fresh clock of the kind the configuration asks for (its type and speed, never read
    as the rig's time); ``config`` is the checked configuration.
    """

    name: str
    source: str
    config: dict[str, Any]
    devices: dict[str, str]
    clock: Clock
    settings: RigSettings
    simulated: bool

    @property
    def limits(self) -> SafetyLimits:
        return self.settings.limits


def _checked(spec: str | Path | Mapping[str, Any], source: str,
             overrides: Mapping[str, Mapping[str, Any]] | None,
             limits: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], str]:
    """(checked configuration, source) of a rig name, path or dict with ``overrides`` (role
    → device settings) and ``limits`` (``[limits]`` keys) merged over it."""
    if isinstance(spec, Mapping):
        raw: dict[str, Any] = dict(spec)
    elif overrides or limits:
        raw, source = load_rig_config(spec)
    else:
        return load_rig_config(spec)
    if overrides:
        raw["devices"] = {r: dict(s) for r, s in raw.get("devices", {}).items()}
        for role, extra in overrides.items():
            raw["devices"].setdefault(role, {}).update(extra)
    if limits:
        raw["limits"] = {**raw.get("limits", {}), **limits}
    return check_config(raw, source), source


def _name(config: Mapping[str, Any], source: str) -> str:
    return str(config.get("name", Path(source).stem))


def describe_rig(spec: str | Path | Mapping[str, Any], *,
                 source: str = "<dict>") -> RigDescription:
    """Describe a rig (built-in name, TOML path or parsed configuration) without building
    it. Raises RigConfigError naming the file, line and key of every problem."""
    config, source = _checked(spec, source, None)
    backends = {role: str(settings["backend"]) for role, settings in config["devices"].items()}
    simulated = all(getattr(registry.backend(role, name), "simulated", False)
                    for role, name in backends.items())
    settings = settings_of(config)
    return RigDescription(name=_name(config, source), source=source, config=config,
                          devices=backends, clock=_clock(settings.clock), settings=settings,
                          simulated=simulated)


def build_rig(spec: str | Path | Mapping[str, Any], *, seed: int = 0,
              clock: Clock | None = None,
              overrides: Mapping[str, Mapping[str, Any]] | None = None,
              limits: Mapping[str, Any] | None = None,
              source: str = "<dict>") -> Rig:
    """Build a rig from a built-in name, a TOML path or an already-parsed configuration.

    The configuration (with ``overrides``: role → settings merged over the file's, and
    ``limits`` over its ``[limits]``) is checked against the schema first; nothing is built
    when it has a problem. Devices are built but not connected.

    Args:
        spec: rig name/path/dict.
        seed: seed for every simulated device (a simulated run is reproducible to the bit).
        clock: use this clock instead of the one the configuration asks for.
        overrides: role → settings merged over the file's device settings.
        limits: ``[limits]`` keys merged over the file's (a lower trip for this rig, say).
        source: where a configuration given as a dict came from, for messages.
    Raises: RigConfigError naming the file, line and key of every problem.
    """
    config, source = _checked(spec, source, overrides, limits)
    rig_settings = settings_of(config)
    clock = _clock(rig_settings.clock) if clock is None else clock
    ctx = RigContext(clock=clock, seed=seed, config=config, source=source,
                     settings=rig_settings)
    devices: dict[str, Device] = {}
    simulated = True
    for role, settings in config["devices"].items():
        backend = registry.backend(role, settings["backend"])
        assert backend is not None          # check_config refused unknown back-ends
        simulated = simulated and backend.simulated
        schema = device_settings(role, backend.name)
        opts = {k: v for k, v in settings.items() if k != "backend" and schema[k].to_device}
        try:
            device = backend.builder()(role, opts, ctx)
        except RigConfigError:
            _close_all(devices, ctx)
            raise
        except (TypeError, ValueError, KeyError, DeviceError) as exc:
            _close_all(devices, ctx)
            raise RigConfigError(f"{source}: [devices.{role}] bad settings: {exc}") from exc
        if not isinstance(device, Device) or not isinstance(device, ROLES[role]):
            _close_all(devices, ctx)
            raise RigConfigError(f"{source}: back-end {backend.target} did not build a "
                                 f"{role} device")
        devices[role] = device
    return Rig(name=_name(config, source), clock=clock, devices=devices, config=config,
               source=source, context=ctx, settings=rig_settings, simulated=simulated)


def _close_all(devices: Mapping[str, Device], ctx: RigContext) -> None:
    """Release what a failed build already made (emulators, opened ports)."""
    Rig(name="", clock=ctx.clock, devices=dict(devices), config=ctx.config, source=ctx.source,
        context=ctx).close()


def twin_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The configuration of a rig's simulated twin: same roles, ``sim`` back-ends, a virtual
    clock, the same [experiment], [limits] and [sim] tables, and of each device's settings
    those the ``sim`` back-end of its role also has (same key, same meaning: the schema)."""
    twin = {k: v for k, v in config.items() if k not in ("devices", "clock")}
    twin["clock"] = {"type": "virtual"}
    twin["devices"] = {}
    for role, spec in config["devices"].items():
        sim_keys = device_settings(role, "sim")
        twin["devices"][role] = {**{k: v for k, v in spec.items() if k in sim_keys},
                                 "backend": "sim"}
    return twin


def twin_factory(rig: Rig | RigDescription) -> Callable[[int], Rig]:
    """A function ``seed → Rig`` building ``rig``'s simulated twin (a simulated rig is its own
    twin: a fresh copy), for dry runs."""
    config = rig.config if rig.simulated else twin_config(rig.config)
    return lambda seed: build_rig(config, seed=seed)
